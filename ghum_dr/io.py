"""Small file helpers shared by the toolkit: atomic writes and mesh export."""
from __future__ import annotations

import io
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np


def atomic_path(path) -> tuple[Path, Path]:
    """(final path, temporary sibling path): write to the temporary one, then :func:`commit`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    return path, Path(tmp)


def commit(tmp: Path, path: Path) -> str:
    os.chmod(tmp, 0o644)  # mkstemp creates 0600 files
    os.replace(tmp, path)
    return str(path)


_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def npz_bytes(arrays: dict) -> bytes:
    """``numpy.savez``-compatible bytes with fixed zip entry dates and sorted keys
    (``np.savez`` stamps the current time, so equal arrays would give different files)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for key in sorted(arrays):
            entry = io.BytesIO()
            np.lib.format.write_array(entry, np.asanyarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            info.external_attr = 0o644 << 16
            zf.writestr(info, entry.getvalue())
    return buf.getvalue()


def write_mesh(path, vertices: np.ndarray, faces: np.ndarray) -> str:
    """Write a PLY or OBJ mesh atomically. faces: (F, 3) or (F, 4) with -1 padding."""
    import trimesh

    path, tmp = atomic_path(path)
    if path.suffix.lower() not in (".ply", ".obj"):
        raise ValueError(f"Unsupported mesh format {path.suffix!r}; use .ply or .obj.")
    faces = np.asarray(faces)
    if faces.shape[1] == 4:
        polys = [f[f >= 0] for f in faces]
        tris = np.concatenate([[p[[0, 1, 2]]] + ([p[[0, 2, 3]]] if len(p) == 4 else []) for p in polys])
        if path.suffix.lower() == ".obj":
            return _write_obj_polygons(tmp, path, vertices, polys)
        faces = tris
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), faces, process=False)
    mesh.export(tmp, file_type=path.suffix[1:].lower())
    return commit(tmp, path)


def _write_obj_polygons(tmp: Path, path: Path, vertices, polys) -> str:
    with open(tmp, "w") as f:
        f.writelines(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in vertices)
        f.writelines("f " + " ".join(str(i + 1) for i in p) + "\n" for p in polys)
    return commit(tmp, path)
