"""2D-detector keypoints (COCO, MediaPipe) defined on the GHUM body, as data.

The one source of truth is ``ghum_dr/assets/keypoints.json``, written by
:func:`build_keypoints` (``python -m ghum_dr.keypoints`` regenerates it; a test checks that
the file equals the builder's output). Each keypoint of a set is either

- a **joint**: ``{"name", "joint"}`` — a skeleton joint centre, optionally moved along the
  bone: ``{"joint": a, "toward": b, "fraction": f}`` is ``(1 - f) c_a + f c_b``; or
- a **surface point**: ``{"name", "surface": point}`` naming an entry of the file's
  ``surface_points``: ``triangle`` (index into ``model.faces`` of GHUM), ``barycentric``
  (3 weights of that triangle's corners), ``rest_position`` (metres, on the GHUM mean rest
  shape) and the ``rule`` that found it.

Surface points are found by geometric rules on the GHUM mean rest mesh (A-pose, body facing
+Z, its left at +X), left side first, the right side by the mesh's mirror map
(:data:`SURFACE_RULES` describes each rule). Joint keypoints use joint centres
(shoulders, elbows, wrists, hips, knees, ankles, finger joints), which is what 2D detectors
approximate for those points.

Sets (:data:`SET_NAMES`): ``coco17`` (COCO order), ``mediapipe_pose`` (33, BlazePose order
and names), ``mediapipe_hand_l`` / ``mediapipe_hand_r`` (21 each, MediaPipe Hands order;
the body's left / right hand), ``mediapipe_face`` (:data:`FACE_SUBSET`: 15 FaceMesh points,
each with its ``mediapipe_index``). "left"/"right" always mean the *subject's* side.

Other models: GHUML (or any model with another topology) maps each surface point to the
closest point of its own rest surface (computed once per model and cached); joints are
shared. Use :func:`model_keypoints` (differentiable Dr.Jit, (B, K, 3)) in fitting and
:func:`keypoints_numpy` for data.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import re
import weakref
from importlib import resources

import numpy as np

from ghum_dr import backend  # noqa: F401  (libLLVM + variant before drjit)
import drjit as dr  # noqa: E402
from ghum_dr.model_drjit import model_family  # noqa: E402

_ad = backend.array_namespace()
Float, UInt32, TensorXf = _ad.Float, _ad.UInt32, _ad.TensorXf

KEYPOINTS_FILE = "keypoints.json"
FORMAT = "ghum_dr.keypoints/1"
SET_NAMES = ("coco17", "mediapipe_pose", "mediapipe_hand_l", "mediapipe_hand_r", "mediapipe_face")
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
_ROUND = 7  # decimals kept for floats in the JSON

# Rules (GHUM mean rest mesh, left side; "_r" points are the mirror images).
SURFACE_RULES = {
    "nose_tip": "most anterior (max z) vertex of the head part",
    "chin": "on the midline, among vertices skinned mainly to the jaw: max (z - y), the "
            "anterior-inferior chin point (menton)",
    "nose_bridge": "first hit of a frontal ray (along -z) on the midline at the mean height "
                   "of the two inner eye corners",
    "eye": "most anterior vertex of the eyeball mesh (vertices skinned to eye_<side>): the "
           "cornea apex / pupil",
    "eye_inner": "frontal orthographic ray cast (0.25 mm grid, along -z) around the eyeball: "
                 "the eye aperture is where rays first hit the eyeball; the point is the "
                 "skin hit 0.5 mm medially of the aperture's most medial ray (the canthus)",
    "eye_outer": "as eye_inner, 0.5 mm laterally of the aperture's most lateral ray",
    "eye_upper_lid": "as eye_inner, 0.5 mm above the top of the aperture, on the column "
                     "halfway between the corners (upper eyelid margin)",
    "eye_lower_lid": "as eye_upper_lid, 0.5 mm below the bottom of the aperture",
    "mouth_corner": "the mouth interior is the connected set of vertices hidden from the "
                    "front (a ray along +z from the vertex hits the mesh), grown from the "
                    "deepest midline face vertex between chin and nose; the lip rim is the "
                    "visible vertices adjacent to it (within 15 mm of its most anterior "
                    "vertex); the corner is the rim's most lateral vertex",
    "upper_lip": "most anterior midline vertex less than 15 mm above the mouth corners "
                 "(upper lip vermilion)",
    "lower_lip": "most anterior midline vertex less than 15 mm below the mouth corners "
                 "(lower lip vermilion)",
    "ear": "lateral ray (along -x) hit at the (y, z) centroid of the head vertices within "
           "14 mm of the head's most lateral point (the protruding auricle)",
    "heel": "most posterior (min z) vertex of the foot part",
    "toe_tip": "most anterior (max z) vertex of the foot part (tip of the big toe; "
               "MediaPipe's foot_index)",
    "thumb_tip": "vertex skinned mainly to thumb_3 farthest along that joint's bone axis",
    "index_tip": "as thumb_tip for index_3",
    "middle_tip": "as thumb_tip for middle_3",
    "ring_tip": "as thumb_tip for ring_3",
    "pinky_tip": "as thumb_tip for pinky_3",
}
MIDLINE_POINTS = ("nose_tip", "chin", "nose_bridge", "upper_lip", "lower_lip")
SIDED_POINTS = tuple(k for k in SURFACE_RULES if k not in MIDLINE_POINTS)

# (MediaPipe FaceMesh index, name, definition); right/left = the subject's side.
FACE_SUBSET = (
    (0, "upper_lip", ("surface", "upper_lip")),
    (1, "nose_tip", ("surface", "nose_tip")),
    (17, "lower_lip", ("surface", "lower_lip")),
    (33, "right_eye_outer", ("surface", "eye_outer_r")),
    (61, "mouth_right", ("surface", "mouth_corner_r")),
    (133, "right_eye_inner", ("surface", "eye_inner_r")),
    (145, "right_eye_lower_lid", ("surface", "eye_lower_lid_r")),
    (152, "chin", ("surface", "chin")),
    (159, "right_eye_upper_lid", ("surface", "eye_upper_lid_r")),
    (168, "nose_bridge", ("surface", "nose_bridge")),
    (263, "left_eye_outer", ("surface", "eye_outer_l")),
    (291, "mouth_left", ("surface", "mouth_corner_l")),
    (362, "left_eye_inner", ("surface", "eye_inner_l")),
    (374, "left_eye_lower_lid", ("surface", "eye_lower_lid_l")),
    (386, "left_eye_upper_lid", ("surface", "eye_upper_lid_l")),
)


def _side(s):
    """'l' -> 'left', 'r' -> 'right' (the subject's side)."""
    return "left" if s == "l" else "right"


def _pose_definitions():
    """MediaPipe Pose (BlazePose) 33 landmarks, in order."""
    out = [("nose", ("surface", "nose_tip"))]
    for s in ("l", "r"):
        out += [(f"{_side(s)}_eye_inner", ("surface", f"eye_inner_{s}")),
                (f"{_side(s)}_eye", ("surface", f"eye_{s}")),
                (f"{_side(s)}_eye_outer", ("surface", f"eye_outer_{s}"))]
    out += [("left_ear", ("surface", "ear_l")), ("right_ear", ("surface", "ear_r")),
            ("mouth_left", ("surface", "mouth_corner_l")),
            ("mouth_right", ("surface", "mouth_corner_r"))]
    pairs = [("shoulder", "joint", "shoulder"), ("elbow", "joint", "elbow"),
             ("wrist", "joint", "wrist"),
             ("pinky", "joint", "pinky_1"),    # BlazePose: pinky knuckle (MCP)
             ("index", "joint", "index_1"),    # index knuckle (MCP)
             ("thumb", "joint", "thumb_2"),    # thumb knuckle #2 (MCP)
             ("hip", "joint", "hip"), ("knee", "joint", "knee"), ("ankle", "joint", "ankle"),
             ("heel", "surface", "heel"), ("foot_index", "surface", "toe_tip")]
    for name, kind, ref in pairs:
        for s in ("l", "r"):
            out.append((f"{_side(s)}_{name}", (kind, f"{ref}_{s}")))
    return out


def _coco_definitions():
    out = [("nose", ("surface", "nose_tip"))]
    for part in ("eye", "ear"):
        out += [(f"left_{part}", ("surface", f"{part}_l")), (f"right_{part}", ("surface", f"{part}_r"))]
    for part in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle"):
        out += [(f"left_{part}", ("joint", f"{part}_l")), (f"right_{part}", ("joint", f"{part}_r"))]
    return out


def _hand_definitions(s):
    """MediaPipe Hands 21 landmarks. thumb_1/2/3 are the CMC/MCP/IP joints, <finger>_1/2/3
    the MCP/PIP/DIP joints (MakeHuman finger bones)."""
    out = [("wrist", ("joint", f"wrist_{s}"))]
    for i, name in enumerate(("cmc", "mcp", "ip")):
        out.append((f"thumb_{name}", ("joint", f"thumb_{i + 1}_{s}")))
    out.append(("thumb_tip", ("surface", f"thumb_tip_{s}")))
    for finger in FINGERS[1:]:
        label = f"{finger}_finger" if finger in ("index", "middle", "ring") else finger
        for i, name in enumerate(("mcp", "pip", "dip")):
            out.append((f"{label}_{name}", ("joint", f"{finger}_{i + 1}_{s}")))
        out.append((f"{label}_tip", ("surface", f"{finger}_tip_{s}")))
    return out


def set_definitions() -> dict:
    """Set name -> (description, [(keypoint name, (kind, reference), extra dict), ...])."""
    face = [(name, ref, {"mediapipe_index": idx}) for idx, name, ref in FACE_SUBSET]
    return {
        "coco17": ("COCO person keypoints (17), COCO order.",
                   [(n, r, {}) for n, r in _coco_definitions()]),
        "mediapipe_pose": ("MediaPipe Pose / BlazePose landmarks (33), in MediaPipe order.",
                           [(n, r, {}) for n, r in _pose_definitions()]),
        "mediapipe_hand_l": ("MediaPipe Hands landmarks (21) of the subject's left hand.",
                             [(n, r, {}) for n, r in _hand_definitions("l")]),
        "mediapipe_hand_r": ("MediaPipe Hands landmarks (21) of the subject's right hand.",
                             [(n, r, {}) for n, r in _hand_definitions("r")]),
        "mediapipe_face": ("A subset of MediaPipe FaceMesh (468/478) landmarks: eye corners, "
                           "eyelid centres, nose tip and bridge, lips, mouth corners, chin; "
                           "`mediapipe_index` gives the FaceMesh index. MediaPipe's own "
                           "ordering of FaceMesh points is by index, kept here.", face),
    }


# ---------------------------------------------------------------------------- rules
def dense_skin_weights(model) -> np.ndarray:
    """(V, J) skinning weights of ``model`` as a dense array."""
    n = model.n_vertices
    w = np.zeros((n, model.skeleton.n_joints))
    np.add.at(w, (np.repeat(np.arange(n), model.arrays["skin_joints"].shape[1]),
                  model.arrays["skin_joints"].ravel()), model.arrays["skin_weights"].ravel())
    return w


def _vertex_point(v, faces):
    """(triangle, barycentric) of mesh vertex v (first triangle using it)."""
    t, corner = np.argwhere(faces == v)[0]
    return int(t), np.eye(3)[corner]


class _Mesh:
    """GHUM rest mesh helpers for the rules: ray casts and mirror maps."""

    def __init__(self, model):
        from ghum_dr.scenes.parts import cast_rays

        self.v = np.asarray(model.rest_vertices, np.float64)
        self.f = np.asarray(model.faces, np.int64)
        self.mirror = np.asarray(model.mirror, np.int64)
        self._cast = cast_rays
        self._tri_of = {tuple(sorted(t)): i for i, t in enumerate(self.f.tolist())}

    def cast(self, origins, directions):
        return self._cast(self.v, self.f, origins, directions)

    def point(self, tri, bary):
        return (self.v[self.f[tri]] * np.asarray(bary)[:, None]).sum(axis=0)

    def mirror_point(self, tri, bary):
        """The mirror image (x -> -x) of a surface point, as (triangle, barycentric)."""
        corners = self.mirror[self.f[tri]]
        t = self._tri_of[tuple(sorted(corners.tolist()))]
        order = [int(np.flatnonzero(corners == c)[0]) for c in self.f[t]]
        return t, np.asarray(bary)[order]


def _eye_aperture_points(mesh, eye_ids, side_sign):
    """Canthi and lid-margin points of one eye by a frontal orthographic ray cast."""
    c = mesh.v[eye_ids].mean(axis=0)
    step = 2.5e-4
    xs = c[0] + np.arange(-0.025, 0.025 + step / 2, step)
    ys = c[1] + np.arange(-0.02, 0.02 + step / 2, step)
    gx, gy = np.meshgrid(xs, ys)
    o = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, 1.0)], axis=1)
    d = np.tile([0.0, 0.0, -1.0], (len(o), 1))
    tri, _, _ = mesh.cast(o, d)
    is_eye = np.zeros(len(mesh.v), bool)
    is_eye[eye_ids] = True
    aperture = (tri >= 0) & is_eye[mesh.f[np.maximum(tri, 0)]].all(axis=1)
    ap = o[aperture]
    medial = ap[np.argmin(ap[:, 0] * side_sign)]      # smallest |x| side for this eye
    lateral = ap[np.argmax(ap[:, 0] * side_sign)]
    mid_x = 0.5 * (medial[0] + lateral[0])
    column = ap[np.abs(ap[:, 0] - mid_x) <= step]
    top, bottom = column[np.argmax(column[:, 1])], column[np.argmin(column[:, 1])]
    shift = 5e-4
    targets = {"eye_inner": medial - [side_sign * shift, 0, 0],
               "eye_outer": lateral + [side_sign * shift, 0, 0],
               "eye_upper_lid": top + [0, shift, 0], "eye_lower_lid": bottom - [0, shift, 0]}
    out = {}
    for name, origin in targets.items():
        t, b, _ = mesh.cast(origin[None], np.array([[0.0, 0.0, -1.0]]))
        if t[0] < 0 or is_eye[mesh.f[t[0]]].any():
            raise RuntimeError(f"keypoint rule {name}: the ray did not hit the eyelid skin.")
        out[name] = (int(t[0]), b[0])
    return out


def _mouth_points(model, mesh, head_ids):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v, f = mesh.v, mesh.f
    n = len(v)
    tri, _, _ = mesh.cast(v + [0.0, 0.0, 1e-4], np.tile([0.0, 0.0, 1.0], (n, 1)))
    visible = tri < 0
    nose = head_ids[np.argmax(v[head_ids, 2])]
    chin = _chin_vertex(model, mesh)
    midline = np.flatnonzero((np.abs(v[:, 0]) < 1e-6) & model.face_mask
                             & (v[:, 1] > v[chin, 1]) & (v[:, 1] < v[nose, 1]))
    seed = midline[np.argmin(v[midline, 2])]
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    hidden = ~visible
    keep = hidden[edges[:, 0]] & hidden[edges[:, 1]]
    graph = coo_matrix((np.ones(keep.sum()), (edges[keep, 0], edges[keep, 1])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    inside = comp == comp[seed]
    rim = np.unique(np.concatenate([edges[inside[edges[:, 0]] & visible[edges[:, 1]], 1],
                                    edges[inside[edges[:, 1]] & visible[edges[:, 0]], 0]]))
    rim = rim[v[rim, 2] > v[rim, 2].max() - 0.015]
    left = rim[v[rim, 0] > 0]
    corner = int(left[np.argmax(v[left, 0])])
    y0 = 0.5 * (v[corner, 1] + v[mesh.mirror[corner], 1])
    mid = np.flatnonzero((np.abs(v[:, 0]) < 1e-6) & visible & model.face_mask)
    upper = mid[(v[mid, 1] > y0) & (v[mid, 1] < y0 + 0.015)]
    lower = mid[(v[mid, 1] < y0) & (v[mid, 1] > y0 - 0.015)]
    return {"mouth_corner": corner, "upper_lip": int(upper[np.argmax(v[upper, 2])]),
            "lower_lip": int(lower[np.argmax(v[lower, 2])])}


def _chin_vertex(model, mesh):
    v = mesh.v
    weights = dense_skin_weights(model)
    head = np.flatnonzero(model.part_labels == model.part_names.index("head"))
    midline = head[np.abs(v[head, 0]) < 1e-6]
    jaw = midline[weights[midline].argmax(axis=1) == model.skeleton.index("jaw")]
    return int(jaw[np.argmax(v[jaw, 2] - v[jaw, 1])])


def surface_points(model) -> dict:
    """Rule name -> (triangle, barycentric) on ``model`` (the GHUM mean rest mesh).

    Sided rules give ``<rule>_l`` (found) and ``<rule>_r`` (mirror image)."""
    mesh = _Mesh(model)
    v, f = mesh.v, mesh.f
    sk = model.skeleton
    names = model.part_names
    part = {p: np.flatnonzero(model.part_labels == i) for i, p in enumerate(names)}
    head = part["head"]
    weights = dense_skin_weights(model)
    dominant = weights.argmax(axis=1)
    frames = np.asarray(model.joint_frames, np.float64)
    centres = model.rest_joints()

    vertex = {"nose_tip": int(head[np.argmax(v[head, 2])]), "chin": _chin_vertex(model, mesh)}
    left = {}  # left-side rule -> (triangle, barycentric)
    eye_ids = model.vertices_of("eye_l", 0.5)
    left["eye"] = _vertex_point(int(eye_ids[np.argmax(v[eye_ids, 2])]), f)
    left.update(_eye_aperture_points(mesh, eye_ids, +1.0))
    mouth = _mouth_points(model, mesh, head)
    vertex["upper_lip"], vertex["lower_lip"] = mouth["upper_lip"], mouth["lower_lip"]
    left["mouth_corner"] = _vertex_point(mouth["mouth_corner"], f)
    # ear: centroid of the protruding auricle, seen from the side
    x_max = v[head, 0].max()
    auricle = head[v[head, 0] > x_max - 0.014]
    y, z = v[auricle, 1].mean(), v[auricle, 2].mean()
    t, b, _ = mesh.cast(np.array([[1.0, y, z]]), np.array([[-1.0, 0.0, 0.0]]))
    left["ear"] = (int(t[0]), b[0])
    foot = part["foot_l"]
    left["heel"] = _vertex_point(int(foot[np.argmin(v[foot, 2])]), f)
    left["toe_tip"] = _vertex_point(int(foot[np.argmax(v[foot, 2])]), f)
    for finger in FINGERS:
        j = sk.index(f"{finger}_3_l")
        ids = np.flatnonzero(dominant == j)
        along = (v[ids] - centres[j]) @ frames[j][:, 2]
        left[f"{finger}_tip"] = _vertex_point(int(ids[np.argmax(along)]), f)

    out = {name: _vertex_point(i, f) for name, i in vertex.items()}
    # nose bridge: frontal ray on the midline at the height of the inner eye corners
    inner = mesh.point(*left["eye_inner"])
    t, b, _ = mesh.cast(np.array([[0.0, inner[1], 1.0]]), np.array([[0.0, 0.0, -1.0]]))
    out["nose_bridge"] = (int(t[0]), b[0])
    for name, (t, b) in left.items():
        out[f"{name}_l"] = (int(t), np.asarray(b, np.float64))
        out[f"{name}_r"] = mesh.mirror_point(t, b)
    return {k: out[k] for k in _point_order()}


def _point_order():
    return list(MIDLINE_POINTS) + [f"{k}_{s}" for k in SIDED_POINTS for s in ("l", "r")]


def build_keypoints(model=None) -> dict:
    """The keypoint definitions as a JSON-ready dict (deterministic), from the GHUM model
    (the artist's, ``ghum_dr.load('ghum-artist')``, when ``model`` is None)."""
    if model is None:
        from ghum_dr.model_drjit import load
        model = load("ghum-artist")
    if model_family(model.name) != "ghum":
        raise ValueError("Keypoints are defined on GHUM; other models map them at load.")
    mesh = _Mesh(model)
    points = {}
    for name, (t, b) in surface_points(model).items():
        b = np.clip(np.asarray(b, np.float64), 0.0, 1.0)
        b = b / b.sum()
        if name in SURFACE_RULES:  # midline point
            rule = SURFACE_RULES[name]
        elif name.endswith("_l"):
            rule = SURFACE_RULES[name[:-2]] + " (left side)"
        else:
            rule = SURFACE_RULES[name[:-2]] + " (mirror image of the left-side point)"
        points[name] = {
            "triangle": int(t),
            "barycentric": [round(float(x), _ROUND) + 0.0 for x in b],
            "rest_position": [round(float(x), _ROUND) + 0.0 for x in mesh.point(t, b)],
            "rule": rule,
        }
    joints = set(model.skeleton.names)
    sets = {}
    for set_name, (description, items) in set_definitions().items():
        entries = []
        for name, (kind, ref), extra in items:
            if kind == "joint":
                if ref not in joints:
                    raise KeyError(f"{set_name}.{name}: no joint {ref!r}")
                entries.append({"name": name, "joint": ref, **extra})
            else:
                if ref not in points:
                    raise KeyError(f"{set_name}.{name}: no surface point {ref!r}")
                entries.append({"name": name, "surface": ref, **extra})
        sets[set_name] = {"description": description, "keypoints": entries}
    return {
        "format": FORMAT,
        "model": "ghum",
        "n_vertices": int(model.n_vertices),
        "n_faces": int(len(model.faces)),
        "generated_by": "python -m ghum_dr.keypoints (ghum_dr.keypoints.build_keypoints)",
        "conventions": ("Metres, GHUM mean rest shape (A-pose), Y up, the body faces +Z, its "
                        "left is +X; 'left'/'right' are the subject's sides. Surface points: "
                        "triangle indexes GHUM's model.faces, barycentric weights its corners "
                        "in order. Joint keypoints: joint centres (model output joints); "
                        "optional 'toward' + 'fraction' move along the bone."),
        "surface_points": points,
        "sets": sets,
    }


def write_keypoints(path=None, model=None) -> str:
    """Regenerate the JSON asset (default: the package's ``assets/keypoints.json``)."""
    from ghum_dr.io import atomic_path, commit

    if path is None:
        path = str(resources.files("ghum_dr.assets").joinpath(KEYPOINTS_FILE))
    text = json.dumps(build_keypoints(model), indent=1)
    # one line per short number list ([x, y, z]) keeps the file readable
    text = re.sub(r"\[\s+([-0-9.e, \n]+?)\s+\]",
                  lambda m: "[" + ", ".join(v.strip() for v in m.group(1).split(",")) + "]", text)
    # and one line per set entry ({"name": ..., "joint"/"surface": ...})
    text = re.sub(r'\{\s+("name": [^{}\[\]]+?)\s+\}',
                  lambda m: "{" + " ".join(v.strip() for v in m.group(1).splitlines()) + "}", text)
    path, tmp = atomic_path(path)
    with open(tmp, "w") as fh:
        fh.write(text + "\n")
    commit(tmp, path)
    keypoint_definitions.cache_clear()
    keypoint_set.cache_clear()
    return path


# ---------------------------------------------------------------------------- sets
@functools.lru_cache(maxsize=None)
def keypoint_definitions() -> dict:
    """The parsed ``keypoints.json`` (cached; treat as read-only)."""
    text = resources.files("ghum_dr.assets").joinpath(KEYPOINTS_FILE).read_text()
    data = json.loads(text)
    if data.get("format") != FORMAT:
        raise ValueError(f"{KEYPOINTS_FILE} is not a {FORMAT} file; regenerate it with "
                         "`python -m ghum_dr.keypoints`.")
    return data


def _mirror_name(name: str) -> str:
    for a, b in (("left", "right"), ("right", "left")):
        if a in name:
            return name.replace(a, b)
    return name


@dataclasses.dataclass(frozen=True)
class KeypointSet:
    """One keypoint set, as arrays (K keypoints).

    names (K,); kinds (K,) 'joint' | 'surface'; joints (K,) joint name ('' for surface);
    toward (K,) second joint for an offset along the bone ('' if none); fraction (K,);
    surface (K,) surface-point name ('' for joints); triangle (K,) int (-1 for joints) and
    barycentric (K, 3) on GHUM; rest_position (K, 3) on the GHUM rest shape for surface
    points (NaN for joints); mirror (K,) index of each keypoint's left/right counterpart in
    this set (itself on the midline; hands: the same index in the other hand's set);
    mediapipe_index (K,) FaceMesh index (-1 if none).
    """

    name: str
    description: str
    names: tuple
    kinds: tuple
    joints: tuple
    toward: tuple
    fraction: np.ndarray
    surface: tuple
    triangle: np.ndarray
    barycentric: np.ndarray
    rest_position: np.ndarray
    mirror: np.ndarray
    mediapipe_index: np.ndarray

    def __len__(self):
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)


def available_sets() -> list[str]:
    return list(keypoint_definitions()["sets"])


@functools.lru_cache(maxsize=None)
def keypoint_set(name: str) -> KeypointSet:
    """The keypoint set ``name`` (one of :data:`SET_NAMES`)."""
    data = keypoint_definitions()
    if name not in data["sets"]:
        raise KeyError(f"No keypoint set {name!r}; sets are {list(data['sets'])}.")
    entries = data["sets"][name]["keypoints"]
    points = data["surface_points"]
    k = len(entries)
    names = tuple(e["name"] for e in entries)
    kinds = tuple("joint" if "joint" in e else "surface" for e in entries)
    tri = np.full(k, -1, np.int64)
    bary = np.zeros((k, 3))
    rest = np.full((k, 3), np.nan)
    for i, e in enumerate(entries):
        if "surface" in e:
            p = points[e["surface"]]
            tri[i], bary[i], rest[i] = p["triangle"], p["barycentric"], p["rest_position"]
    if name.startswith("mediapipe_hand"):
        mirror = np.arange(k)
    else:
        index = {n: i for i, n in enumerate(names)}
        mirror = np.array([index.get(_mirror_name(n), i) for i, n in enumerate(names)])
    return KeypointSet(
        name=name, description=data["sets"][name]["description"], names=names, kinds=kinds,
        joints=tuple(e.get("joint", "") for e in entries),
        toward=tuple(e.get("toward", "") for e in entries),
        fraction=np.array([float(e.get("fraction", 0.0)) for e in entries]),
        surface=tuple(e.get("surface", "") for e in entries), triangle=tri, barycentric=bary,
        rest_position=rest, mirror=mirror,
        mediapipe_index=np.array([int(e.get("mediapipe_index", -1)) for e in entries]))


# ---------------------------------------------------------------------------- evaluation
@dataclasses.dataclass(frozen=True)
class _Weights:
    """Keypoints as sparse linear maps: K x 3 (vertex id, weight) and K x 2 (joint id, weight)."""

    vertex_ids: np.ndarray   # (K, 3) int
    vertex_w: np.ndarray     # (K, 3)
    joint_ids: np.ndarray    # (K, 2) int
    joint_w: np.ndarray      # (K, 2)


def _surface_on_model(model, kset: KeypointSet):
    """(K, 3) vertex ids and weights of the surface keypoints on ``model``'s topology."""
    ids = np.zeros((len(kset), 3), np.int64)
    w = np.zeros((len(kset), 3))
    surf = np.flatnonzero(np.asarray(kset.kinds) == "surface")
    if not len(surf):
        return ids, w
    if _is_ghum_topology(model):
        ids[surf] = np.asarray(model.faces)[kset.triangle[surf]]
        w[surf] = kset.barycentric[surf]
        return ids, w
    tri, bary = _closest_points(model, tuple(map(tuple, kset.rest_position[surf].tolist())))
    ids[surf] = np.asarray(model.faces)[tri]
    w[surf] = bary
    return ids, w


def _is_ghum_topology(model) -> bool:
    data = keypoint_definitions()
    return (model_family(model.name) == "ghum" and len(model.faces) == data["n_faces"]  # artist or trained
            and model.n_vertices == data["n_vertices"])


def _closest_points(model, points: tuple):
    """Closest points of GHUM rest positions on ``model``'s rest surface."""
    from ghum_dr.template.mesh import closest_surface_points

    tri, bary = closest_surface_points(np.asarray(points, np.float64),
                                       np.asarray(model.rest_vertices, np.float64),
                                       np.asarray(model.faces, np.int64))
    return np.asarray(tri, np.int64), np.asarray(bary, np.float64)


def keypoint_weights(model, set_name: str) -> _Weights:
    """The sparse linear map from (vertices, joints) to the keypoints of a set on ``model``."""
    kset = keypoint_set(set_name)
    vid, vw = _surface_on_model(model, kset)
    names = model.skeleton.names
    jid = np.zeros((len(kset), 2), np.int64)
    jw = np.zeros((len(kset), 2))
    for i, (kind, a, b, frac) in enumerate(zip(kset.kinds, kset.joints, kset.toward, kset.fraction)):
        if kind != "joint":
            continue
        jid[i, 0], jw[i, 0] = names.index(a), 1.0 - frac
        if b:
            jid[i, 1], jw[i, 1] = names.index(b), frac
        else:
            jw[i, 0] = 1.0
    return _Weights(vid, vw, jid, jw)


_CACHE = weakref.WeakKeyDictionary()  # model -> {key: cached weights / index arrays}


def _model_cache(model) -> dict:
    try:
        return _CACHE.setdefault(model, {})
    except TypeError:  # objects without weak references: no caching
        return {}


def _model_weights(model, set_name):
    cache = _model_cache(model)
    if set_name not in cache:
        cache[set_name] = keypoint_weights(model, set_name)
    return cache[set_name]


def keypoints_numpy(model, output=None, set_name: str = "coco17") -> np.ndarray:
    """Keypoints (B, K, 3) float64, metres, of a set on posed meshes.

    output: a model :class:`~ghum_dr.model_drjit.Output`, a ``(vertices (B, V, 3),
    joints (B, J, 3))`` pair of arrays, or None for the mean rest shape (B = 1).
    """
    if output is None:
        vertices, joints = model.rest_vertices[None], model.rest_joints()[None]
    elif isinstance(output, tuple):
        vertices, joints = output
    else:
        vertices, joints = output.vertices.numpy(), output.joints.numpy()
    vertices = np.asarray(vertices, np.float64)
    joints = np.asarray(joints, np.float64)
    if vertices.ndim == 2:
        vertices, joints = vertices[None], joints[None]
    w = _model_weights(model, set_name)
    return (np.einsum("kc,bkcx->bkx", w.vertex_w, vertices[:, w.vertex_ids])
            + np.einsum("kc,bkcx->bkx", w.joint_w, joints[:, w.joint_ids]))


def model_keypoints(model, output, set_name: str = "coco17") -> "TensorXf":
    """Differentiable keypoints ``TensorXf`` (B, K, 3), metres, gathered from
    ``output.vertices`` (B, V, 3) and ``output.joints`` (B, J, 3) of ``model(params)``.
    Gradients flow back to the parameters through ``dr.backward``."""
    w = _model_weights(model, set_name)
    b, n_v = output.vertices.shape[0], output.vertices.shape[1]
    n_j = output.joints.shape[1]
    k = len(w.vertex_w)
    cache = _model_cache(model)
    key = ("index", set_name, b, n_v, n_j)
    if key not in cache:
        rows = np.arange(b)[:, None, None, None]
        comp = np.arange(3)[None, None, None, :]
        vidx = ((rows * n_v + w.vertex_ids[None, :, :, None]) * 3 + comp)   # (B, K, 3, 3)
        jidx = ((rows * n_j + w.joint_ids[None, :, :, None]) * 3 + comp)    # (B, K, 2, 3)
        vw = np.broadcast_to(w.vertex_w[None, :, :, None], vidx.shape)
        jw = np.broadcast_to(w.joint_w[None, :, :, None], jidx.shape)
        cache[key] = ([(UInt32(np.ascontiguousarray(vidx[:, :, s].ravel(), np.uint32)),
                        Float(np.ascontiguousarray(vw[:, :, s].ravel(), np.float64)))
                       for s in range(3)],
                      [(UInt32(np.ascontiguousarray(jidx[:, :, s].ravel(), np.uint32)),
                        Float(np.ascontiguousarray(jw[:, :, s].ravel(), np.float64)))
                       for s in range(2)])
    vslots, jslots = cache[key]
    verts, joints = output.vertices.array, output.joints.array
    out = dr.zeros(Float, b * k * 3)
    for idx, weight in vslots:
        out += weight * dr.gather(Float, verts, idx, mode=dr.ReduceMode.Direct)
    for idx, weight in jslots:
        out += weight * dr.gather(Float, joints, idx, mode=dr.ReduceMode.Direct)
    return TensorXf(out, (b, k, 3))


def project_keypoints(camera, points) -> "TensorXf":
    """Differentiable pinhole projection of ``TensorXf`` (B, K, 3) world points to
    ``TensorXf`` (B, K, 2) pixels (OpenCV conventions, see :class:`ghum_dr.scenes.Camera`)."""
    import mitsuba as mi

    b, k, _ = points.shape
    n = b * k
    idx = dr.arange(UInt32, n) * 3
    p = mi.Point3f(*(dr.gather(Float, points.array, idx + c, mode=dr.ReduceMode.Direct)
                     for c in range(3)))
    uv = camera.project_dr(p)
    out = dr.zeros(Float, 2 * n)
    j = dr.arange(UInt32, n) * 2
    dr.scatter(out, uv.x, j)
    dr.scatter(out, uv.y, j + 1)
    return TensorXf(out, (b, k, 2))


if __name__ == "__main__":  # pragma: no cover
    print(write_keypoints())
