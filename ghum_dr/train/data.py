"""Training data: registrations X* (or the scan world's ground truth) in the model topology.

A :class:`RegistrationSet` holds, for M items of S subjects (numpy, metres):
``vertices`` (M, V, 3) targets X*, ``masks`` (M, V) bool data filter F of eq. (4)
(full bodies constrain every vertex, head close-ups only the head, hand close-ups only
their hand), ``subjects`` (M,) subject ids, ``kinds`` (M,) "body"|"head"|"hand_l"|"hand_r",
``pose_kinds``, ``splits``, ``ids``; ``rest`` {subject: (V, 3)} unposed A-pose rest shapes;
optional ``theta`` (M, n_dofs) / ``translation`` (M, 3) initial poses.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

KINDS = ("body", "head", "hand_l", "hand_r")
REGION_PARTS = {"head": ("head", "neck"), "hand_l": ("hand_l",), "hand_r": ("hand_r",)}
MODEL_KEYS = {"ghum": "ghum_vertices", "ghuml": "ghuml_vertices"}


class DataError(ValueError):
    """Training data that cannot be used (empty, wrong topology, non-finite values)."""


def region_mask(model, kind: str) -> np.ndarray:
    """(V,) bool data filter F for an item of ``kind`` on ``model``."""
    if kind == "body":
        return np.ones(model.n_vertices, bool)
    if kind not in REGION_PARTS:
        raise DataError(f"unknown item kind {kind!r}; expected one of {KINDS}.")
    parts = [model.part_names.index(p) for p in REGION_PARTS[kind]]
    mask = np.isin(model.part_labels, parts)
    return mask | model.face_mask if kind == "head" else mask


@dataclasses.dataclass
class RegistrationSet:
    vertices: np.ndarray
    masks: np.ndarray
    subjects: np.ndarray
    kinds: np.ndarray
    pose_kinds: np.ndarray
    splits: np.ndarray
    ids: list
    rest: dict
    theta: np.ndarray | None = None
    translation: np.ndarray | None = None
    source: str = ""

    def __post_init__(self):
        if len(self.vertices) == 0:
            raise DataError(f"empty training set ({self.source or 'no items'}): need at least one item.")
        n = len(self.vertices)
        for name in ("masks", "subjects", "kinds", "pose_kinds", "splits"):
            if len(getattr(self, name)) != n:
                raise DataError(f"{name} has {len(getattr(self, name))} entries for {n} items.")
        missing = sorted(set(int(s) for s in self.subjects) - set(self.rest))
        if missing:
            raise DataError(f"no rest shape for subjects {missing}.")

    def __len__(self) -> int:
        return len(self.vertices)

    @property
    def n_vertices(self) -> int:
        return self.vertices.shape[1]

    def check_topology(self, model) -> None:
        """Raise DataError unless the meshes are in ``model``'s topology and finite."""
        expected = (model.n_vertices, 3)
        if self.vertices.shape[1:] != expected:
            raise DataError(f"registrations have {self.vertices.shape[1:]} vertices per item; "
                            f"model {model.name!r} needs {expected} (wrong topology?).")
        for s, rest in self.rest.items():
            if np.shape(rest) != expected:
                raise DataError(f"rest shape of subject {s} has shape {np.shape(rest)}; expected {expected}.")

    def subset(self, split=None, kind=None) -> "RegistrationSet":
        keep = np.ones(len(self), bool)
        if split is not None:
            keep &= np.isin(self.splits, np.atleast_1d(split))
        if kind is not None:
            keep &= np.isin(self.kinds, np.atleast_1d(kind))
        idx = np.flatnonzero(keep)
        subjects = set(int(s) for s in self.subjects[idx])
        return RegistrationSet(
            self.vertices[idx], self.masks[idx], self.subjects[idx], self.kinds[idx],
            self.pose_kinds[idx], self.splits[idx], [self.ids[i] for i in idx],
            {s: r for s, r in self.rest.items() if s in subjects},
            None if self.theta is None else self.theta[idx],
            None if self.translation is None else self.translation[idx],
            f"{self.source} [split={split}, kind={kind}]")

    # -- constructors ---------------------------------------------------------------
    @classmethod
    def from_arrays(cls, model, vertices, subjects, kinds, rest: dict, splits=None, pose_kinds=None,
                    ids=None, theta=None, translation=None, source: str = "arrays") -> "RegistrationSet":
        """Validated set from in-memory meshes (checks topology and NaNs)."""
        vertices = np.asarray(vertices, np.float64)
        n = len(vertices)
        if n == 0:
            raise DataError(f"empty training set ({source}): need at least one item.")
        if vertices.ndim != 3:
            raise DataError(f"vertices must be (M, V, 3); got shape {vertices.shape}.")
        kinds = np.asarray(kinds, str)
        bad = sorted(set(kinds) - set(KINDS))
        if bad:
            raise DataError(f"unknown item kinds {bad}; expected {KINDS}.")
        out = cls(vertices, np.stack([region_mask(model, k) for k in kinds]) if vertices.shape[1] == model.n_vertices
                  else np.ones(vertices.shape[:2], bool),
                  np.asarray(subjects, int), kinds,
                  np.asarray(pose_kinds if pose_kinds is not None else ["unknown"] * n, str),
                  np.asarray(splits if splits is not None else ["train"] * n, str),
                  list(ids) if ids is not None else [f"item{i:05d}" for i in range(n)],
                  {int(k): np.asarray(v, np.float64) for k, v in rest.items()},
                  None if theta is None else np.asarray(theta, np.float64),
                  None if translation is None else np.asarray(translation, np.float64), source)
        out.check_topology(model)
        bad_items = [out.ids[i] for i in np.flatnonzero(~np.isfinite(vertices).all(axis=(1, 2)))]
        if bad_items:
            raise DataError(f"{len(bad_items)} registrations contain NaN/inf vertices: {bad_items[:5]}.")
        bad_rest = [s for s, r in out.rest.items() if not np.isfinite(r).all()]
        if bad_rest:
            raise DataError(f"rest shapes of subjects {bad_rest} contain NaN/inf values.")
        return out

    @classmethod
    def from_world_truth(cls, world_path, model, splits=("train", "val", "test"), kinds=KINDS,
                         limit: int | None = None) -> "RegistrationSet":
        """The scan world's ground-truth meshes (``truth/<id>.npz``) as registrations."""
        world = _open_world(world_path)
        items = [it for it in world.items if it.split in splits and it.kind in kinds][:limit]
        key = MODEL_KEYS[model.family]
        verts, rest, subjects, meta, theta, trans = [], {}, [], [], [], []
        for it in items:
            truth = it.load_truth()
            verts.append(getattr(truth, key))
            theta.append(np.asarray(truth.arrays["theta"]))  # the generating pose: a registration's
            trans.append(np.asarray(truth.arrays["translation"]))  # pose estimate stands in for it
            subjects.append(it.subject)
            if it.subject not in rest:
                rest[it.subject] = _rest_in(model, truth)
            meta.append(it)
        return cls.from_arrays(model, np.asarray(verts) if verts else np.zeros((0, model.n_vertices, 3)),
                               subjects, [m.kind for m in meta], rest, [m.split for m in meta],
                               [m.pose_kind for m in meta], [m.id for m in meta],
                               np.asarray(theta) if theta else None, np.asarray(trans) if trans else None,
                               source=f"world truth {world_path}")

    @classmethod
    def from_registrations(cls, folder, world_path, model, splits=("train", "val", "test"),
                           kinds=KINDS) -> "RegistrationSet":
        """Registrations ``<folder>/<id>/registration.npz`` (item metadata from the world)."""
        world = _open_world(world_path)
        folder = Path(folder)
        verts, rest, subjects, meta, theta, trans = [], {}, [], [], [], []
        for it in world.items:
            path = folder / it.id / "registration.npz"
            if it.split not in splits or it.kind not in kinds or not path.is_file():
                continue
            with np.load(path, allow_pickle=False) as r:
                if str(r["model"]) != model.family:
                    raise DataError(f"{path} registers model {str(r['model'])!r}, not {model.family!r}.")
                expected = {"vertices": (model.n_vertices, 3), "rest_vertices": (model.n_vertices, 3),
                            "theta": (model.skeleton.n_dofs,), "translation": (3,)}
                for key, shape in expected.items():
                    if np.shape(r[key]) != shape:
                        raise DataError(f"{path}: {key} has shape {np.shape(r[key])}; model {model.name!r} "
                                        f"needs {shape} (wrong topology?).")
                verts.append(np.asarray(r["vertices"]))
                theta.append(np.asarray(r["theta"]))
                trans.append(np.asarray(r["translation"]))
                if it.subject not in rest or it.pose_kind == "neutral":
                    rest[it.subject] = np.asarray(r["rest_vertices"])
            subjects.append(it.subject)
            meta.append(it)
        if not verts:
            raise DataError(f"no registrations for splits {splits} under {folder}.")
        return cls.from_arrays(model, np.asarray(verts), subjects, [m.kind for m in meta], rest,
                               [m.split for m in meta], [m.pose_kind for m in meta], [m.id for m in meta],
                               np.asarray(theta), np.asarray(trans), source=f"registrations {folder}")


def _rest_in(model, truth) -> np.ndarray:
    """The subject's rest shape in ``model``'s topology (GHUML via its correspondence)."""
    rest = np.asarray(truth.rest_ghum_vertices, np.float64)
    if model.family == "ghum":
        return rest
    a = model.arrays
    if "correspondence_triangle" not in a:
        raise DataError("GHUML asset lacks its GHUM correspondence; rebuild the assets.")
    from ghum_dr.model_drjit import load
    triangles = load("ghum-artist").faces
    corners = triangles[a["correspondence_triangle"]]
    return np.einsum("vk,vkc->vc", a["correspondence_barycentric"], rest[corners])


def _open_world(path):
    path = Path(path)
    if not path.exists():
        raise DataError(f"world folder {path} does not exist.")
    try:
        from ghum_dr.world import World
    except ImportError as error:
        raise DataError("ghum_dr.world is not installed; cannot read a scan world.") from error
    return World.open(path)


def save_json(path, data) -> None:
    from ghum_dr.io import atomic_path, commit
    path, tmp = atomic_path(path)
    tmp.write_text(json.dumps(data, indent=1))
    commit(tmp, path)
