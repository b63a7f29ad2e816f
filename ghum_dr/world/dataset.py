"""Reading a scan world: :class:`World`, :class:`WorldItem`, :class:`Scan`, :class:`Truth`.

On disk (``ghum_dr.world/1``)::

    world.json          manifest: format, config, subjects (shape parameters, height, BMI,
                        split), items (id, subject, kind, pose_kind, split)
    scans/<id>.ply      binary little-endian PLY: float x y z nx ny nz red green blue
                        (colours sRGB in [0, 1]), faces as uchar-counted int lists
    truth/<id>.npz      ground truth arrays (see :class:`Truth`), float64
    meta/<id>.json      all generating parameters of the item (written last: an item is
                        complete when its meta file exists)
    contact/s<NNN>.png  contact sheet per subject

Units: metres, Y up, the floor at y = 0 for body scans.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from ghum_dr.io import atomic_path, commit

FORMAT = "ghum_dr.world/1"
KINDS = ("body", "head", "hand_l", "hand_r")
POSE_KINDS = ("neutral", "mocap", "random", "gesture", "expression")
SPLITS = ("train", "val", "test")
_PLY_VERTEX = np.dtype([(n, "<f4") for n in ("x", "y", "z", "nx", "ny", "nz", "red", "green", "blue")])
_PLY_FACE = np.dtype([("n", "u1"), ("v", "<i4", (3,))])


class WorldError(ValueError):
    """A world folder is missing, foreign, or inconsistent."""


@dataclasses.dataclass
class Scan:
    """A scan: points (N, 3) float64 m, normals (N, 3) unit, colors (N, 3) sRGB in [0, 1],
    faces (F, 3) int64 or None (the scan surface; its vertices are the points)."""

    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    faces: np.ndarray | None


@dataclasses.dataclass
class Truth:
    """Ground truth of one scan.

    ghum_vertices (13524, 3): the world body (posed, with expression) in GHUM topology, m.
    ghuml_vertices (3182, 3): the same surface on the GHUML template (correspondence).
    joints (63, 3): GHUM joint centres of the posed body (MakeHuman's joint placement).
    rest_ghum_vertices (13524, 3): the subject's rest (A-pose, zero pose, no expression).
    params: every generating parameter (JSON). arrays: everything else in the npz
    (``theta`` (121,), ``translation`` (3,), ``rest_joints`` (63, 3),
    ``expressed_rest_ghum_vertices`` (13524, 3), ``scan_triangle`` (N,) the GHUM triangle
    each scan point was sampled from, ``scan_barycentric`` (N, 3), ``scan_outlier`` (N,)).
    """

    ghum_vertices: np.ndarray
    ghuml_vertices: np.ndarray
    joints: np.ndarray
    rest_ghum_vertices: np.ndarray
    params: dict
    arrays: dict


@dataclasses.dataclass(frozen=True)
class WorldItem:
    id: str
    subject: int
    kind: str
    pose_kind: str
    split: str
    root: Path

    @property
    def scan_path(self) -> Path:
        return self.root / "scans" / f"{self.id}.ply"

    @property
    def truth_path(self) -> Path:
        return self.root / "truth" / f"{self.id}.npz"

    @property
    def meta_path(self) -> Path:
        return self.root / "meta" / f"{self.id}.json"

    @property
    def complete(self) -> bool:
        return self.meta_path.is_file() and self.scan_path.is_file() and self.truth_path.is_file()

    def load_scan(self) -> Scan:
        return read_ply(self.scan_path)

    def load_truth(self) -> Truth:
        with np.load(self.truth_path) as data:
            arrays = {k: data[k] for k in data.files}
        params = json.loads(self.meta_path.read_text())
        core = {k: arrays.pop(k) for k in ("ghum_vertices", "ghuml_vertices", "joints",
                                           "rest_ghum_vertices")}
        return Truth(**core, params=params, arrays=arrays)


class World:
    """A generated scan world. ``World.open(path)``; ``world.items`` (complete items only)."""

    def __init__(self, root: Path, manifest: dict):
        self.root = Path(root)
        self.manifest = manifest
        self.config = manifest["config"]
        self.subjects = manifest["subjects"]
        self.planned = [WorldItem(root=self.root, **entry) for entry in manifest["items"]]

    @classmethod
    def open(cls, path) -> "World":
        root = Path(path)
        manifest_path = root / "world.json"
        if not manifest_path.is_file():
            raise WorldError(f"{root} is not a scan world: no world.json (make one with "
                             "`ghum-dr world --out DIR` or ghum_dr.world.generate_world).")
        manifest = json.loads(manifest_path.read_text())
        if manifest.get("format") != FORMAT:
            raise WorldError(f"{manifest_path}: format {manifest.get('format')!r}, expected {FORMAT!r}.")
        return cls(root, manifest)

    @property
    def items(self) -> list[WorldItem]:
        return [item for item in self.planned if item.complete]

    def items_in(self, split: str | None = None, kind: str | None = None,
                 pose_kind: str | None = None) -> list[WorldItem]:
        for name, value, allowed in (("split", split, SPLITS), ("kind", kind, KINDS),
                                     ("pose_kind", pose_kind, POSE_KINDS)):
            if value is not None and value not in allowed:
                raise WorldError(f"{name} must be one of {allowed}, got {value!r}.")
        return [i for i in self.items if (split is None or i.split == split)
                and (kind is None or i.kind == kind) and (pose_kind is None or i.pose_kind == pose_kind)]

    def item(self, item_id: str) -> WorldItem:
        for item in self.planned:
            if item.id == item_id:
                return item
        raise KeyError(f"no item {item_id!r} in {self.root}.")

    def __len__(self) -> int:
        return len(self.items)

    def __repr__(self) -> str:
        return (f"World({str(self.root)!r}: {len(self.subjects)} subjects, "
                f"{len(self.items)}/{len(self.planned)} items complete)")


# ----------------------------------------------------------------------------- PLY

def write_ply(path, points, normals, colors, faces=None) -> str:
    """Binary PLY (float xyz, normals, colours in [0, 1], int faces), written atomically."""
    points = np.asarray(points)
    vertex = np.empty(len(points), _PLY_VERTEX)
    for names, values in ((("x", "y", "z"), points), (("nx", "ny", "nz"), normals),
                          (("red", "green", "blue"), colors)):
        for k, name in enumerate(names):
            vertex[name] = np.asarray(values)[:, k]
    faces = np.zeros((0, 3), np.int64) if faces is None else np.asarray(faces)
    face = np.empty(len(faces), _PLY_FACE)
    face["n"] = 3
    face["v"] = faces
    props = "".join(f"property float {n}\n" for n in _PLY_VERTEX.names)
    header = (f"ply\nformat binary_little_endian 1.0\ncomment {FORMAT} scan\n"
              f"element vertex {len(points)}\n{props}"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    path, tmp = atomic_path(path)
    with open(tmp, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertex.tobytes())
        f.write(face.tobytes())
    return commit(tmp, path)


def read_ply(path) -> Scan:
    """Read a scan PLY written by :func:`write_ply` (binary little-endian, that layout)."""
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply\n") or end < 0:
        raise WorldError(f"{path} is not a PLY file.")
    header = raw[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise WorldError(f"{path}: expected binary_little_endian PLY.")
    counts = {line.split()[1]: int(line.split()[2]) for line in header if line.startswith("element")}
    props = [line.split()[-1] for line in header if line.startswith("property float")]
    if tuple(props) != _PLY_VERTEX.names:
        raise WorldError(f"{path}: vertex properties {props}, expected {list(_PLY_VERTEX.names)}.")
    body = end + len(b"end_header\n")
    vertex = np.frombuffer(raw, _PLY_VERTEX, counts["vertex"], body)
    face = np.frombuffer(raw, _PLY_FACE, counts.get("face", 0), body + vertex.nbytes)
    if len(face) and (face["n"] != 3).any():
        raise WorldError(f"{path}: only triangle faces are supported.")
    column = lambda *names: np.stack([vertex[n] for n in names], 1).astype(np.float64)  # noqa: E731
    faces = face["v"].astype(np.int64) if len(face) else None
    return Scan(column("x", "y", "z"), column("nx", "ny", "nz"), column("red", "green", "blue"), faces)
