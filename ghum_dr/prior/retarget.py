"""Retargeting motion capture onto the GHUM skeleton (the paper's supplementary section 2.1).

Each BVH clip is fitted independently with one body shape ``beta_b`` per clip and one pose
(root rotation, translation, body joint angles under the joint limits) per frame. The
paper fitted mocap *markers* annotated on the mesh; here the "markers" are the mocap
rig's joint centres (and a few end sites), each attached to one GHUM segment at a nominal
point (a GHUM joint centre) plus a per-clip offset that the fit estimates. The objective,
over all frames at once, is

    E = sum_f sum_i w_i |m_i(theta_f, t_f, beta, o_i) - p_if|^2          (marker positions, m^2)
      + w_dir sum_f sum_(a,b) L_ab^2 |dir(m_b - m_a) - dir(p_b - p_a)|^2   (bone directions)
      + w_theta sum_f |theta_f|^2 + lambda_beta |beta|^2 + lambda_o sum_i |o_i|^2

with m_i = P_seg(i) + R_seg(i) (q_i(beta) - c_seg(i)(beta) + o_i) (P, R: posed joint
positions and rotations relative to rest; q_i: the nominal GHUM point in the rest pose).
Coordinate descent, for all frames simultaneously (supp. 2.1):

1. pose: root rotation (rotation vector about the current one), translation and the body
   angles of every frame by L-BFGS-B with the joint limits as bounds (analytic
   revolute-joint gradients, vectorised numpy);
2. shape and markers: beta and the marker offsets o by linear least squares (with the
   rotations fixed, marker positions are linear in both);

repeated ``iterations`` times after a Kabsch initialisation of each frame's root. The
DOFs the mocap rigs cannot observe separately stay at zero (:data:`FIXED_JOINTS`: GHUM has
four spine segments and a clavicle + scapula chain where the rigs have three and one;
toes; hands and face). The correspondence of every rig is :data:`RIGS` (the one table;
``docs/priors.md`` renders it).
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from ghum_dr.kinematics import axis_rotation as _axis_rot_np
from ghum_dr.prior.bvh import BvhError, Motion


@dataclasses.dataclass(frozen=True)
class Rig:
    """A mocap skeleton's correspondence to GHUM.

    markers: (mocap joint, GHUM segment joint, nominal GHUM point, weight); a mocap name
    ending in ``.end`` is that joint's End Site, ``a|b`` lists alternative names.
    bones: pairs of marker indices whose directions are matched. unit: metres per file
    unit; up: the file's up axis; drop_first: frames to skip (a prepended T-pose).
    """

    name: str
    markers: tuple
    bones: tuple
    unit: float
    up: str = "y"
    drop_first: int = 0
    identify: tuple = ()   # joint names whose presence identifies the rig


def _sided(rows):
    out = []
    for row in rows:
        if "{" in row[0]:
            for s, g, side in (("Left", "l", "L"), ("Right", "r", "R")):
                out.append(tuple(c.format(s=s, g=g, S=side, c=side[0]) if isinstance(c, str) else c
                                 for c in row))
        else:
            out.append(row)
    return tuple(out)


#: Names of the same CMU joints in the cgspeed release's other naming (subject 131, ...).
_CMU_ALT_NAMES = {"Spine": "Chest", "Spine1": "Chest2", "Neck1": "Neck", "{s}UpLeg": "{s}Hip",
                  "{s}Leg": "{s}Knee", "{s}Foot": "{s}Ankle", "{s}ToeBase": "{s}Toe",
                  "{s}Arm": "{s}Shoulder", "{s}ForeArm": "{s}Elbow", "{s}Hand": "{s}Wrist",
                  "{s}HandIndex1|{c}Fingers": "{c}Fingers"}


def _renamed(rows, names):
    out = []
    for mocap, *rest in rows:
        base, end = (mocap[:-4], ".end") if mocap.endswith(".end") else (mocap, "")
        out.append((names.get(base, base) + end, *rest))
    return out


_CMU_ROWS = [
    ("Hips", "pelvis", "spine_lumbar", 1.0),
    ("Spine", "spine_lumbar", "spine_thoracic_lower", 1.0),
    ("Spine1", "spine_thoracic_upper", "chest", 1.0),
    ("Neck1", "neck_lower", "neck_upper", 1.0),
    ("Head", "head", "head", 1.0),
    ("Head.end", "head", "head", 1.0),
    ("{s}UpLeg", "hip_{g}", "hip_{g}", 1.0),
    ("{s}Leg", "knee_{g}", "knee_{g}", 1.0),
    ("{s}Foot", "ankle_{g}", "ankle_{g}", 1.0),
    ("{s}ToeBase", "ankle_{g}", "toes_{g}", 1.0),
    ("{s}ToeBase.end", "ankle_{g}", "toes_{g}", 0.5),
    ("{s}Arm", "shoulder_{g}", "shoulder_{g}", 1.0),
    ("{s}ForeArm", "elbow_{g}", "elbow_{g}", 1.0),
    ("{s}Hand", "wrist_{g}", "wrist_{g}", 1.0),
    ("{s}HandIndex1|{c}Fingers", "wrist_{g}", "middle_1_{g}", 0.5),
    ("{c}Thumb.end", "wrist_{g}", "thumb_2_{g}", 0.5),
]
_CMU_MARKERS = _sided(_CMU_ROWS)
_CMU_ALT_MARKERS = _sided(_renamed(_CMU_ROWS, _CMU_ALT_NAMES))

_CC3_MARKERS = _sided([
    ("CC_Base_Hip", "pelvis", "pelvis", 1.0),
    ("CC_Base_Waist", "spine_lumbar", "spine_lumbar", 1.0),
    ("CC_Base_Spine01", "spine_lumbar", "spine_thoracic_lower", 1.0),
    ("CC_Base_Spine02", "spine_thoracic_upper", "chest", 1.0),
    ("CC_Base_NeckTwist01", "neck_lower", "neck_lower", 1.0),
    ("CC_Base_NeckTwist02", "neck_upper", "neck_upper", 1.0),
    ("CC_Base_Head", "head", "head", 1.0),
    ("CC_Base_{S}_Eye", "head", "eye_{g}", 1.0),
    ("CC_Base_{S}_Clavicle", "chest", "clavicle_{g}", 0.5),
    ("CC_Base_{S}_Thigh", "hip_{g}", "hip_{g}", 1.0),
    ("CC_Base_{S}_Calf", "knee_{g}", "knee_{g}", 1.0),
    ("CC_Base_{S}_Foot", "ankle_{g}", "ankle_{g}", 1.0),
    ("CC_Base_{S}_ToeBase", "ankle_{g}", "toes_{g}", 1.0),
    ("CC_Base_{S}_Upperarm", "shoulder_{g}", "shoulder_{g}", 1.0),
    ("CC_Base_{S}_Forearm", "elbow_{g}", "elbow_{g}", 1.0),
    ("CC_Base_{S}_Hand", "wrist_{g}", "wrist_{g}", 1.0),
    ("CC_Base_{S}_Mid1", "wrist_{g}", "middle_1_{g}", 0.5),
    ("CC_Base_{S}_Index1", "wrist_{g}", "index_1_{g}", 0.5),
    ("CC_Base_{S}_Pinky1", "wrist_{g}", "pinky_1_{g}", 0.5),
])


def _bones(markers, pairs):
    index = {}
    for k, m in enumerate(markers):
        index.setdefault(m[0].split("|")[0], k)
    out = []
    for a, b in pairs:
        for s, c, side in (("Left", "L", "L"), ("Right", "R", "R")):
            na, nb = (x.format(s=s, c=c, S=side) for x in (a, b))
            if na in index and nb in index and (index[na], index[nb]) not in out:
                out.append((index[na], index[nb]))
    return tuple(out)


#: The mocap rigs known to the retargeter (see the module docstring).
RIGS = {
    "cmu31": Rig("cmu31", _CMU_MARKERS,
                 _bones(_CMU_MARKERS, [("{s}UpLeg", "{s}Leg"), ("{s}Leg", "{s}Foot"),
                                       ("{s}Foot", "{s}ToeBase"), ("{s}Arm", "{s}ForeArm"),
                                       ("{s}ForeArm", "{s}Hand"), ("Hips", "Spine1"),
                                       ("Spine1", "Head"), ("Head", "Head.end")]),
                 unit=(1.0 / 0.45) * 2.54 / 100.0, up="y", identify=("Hips", "LeftUpLeg", "LeftArm")),
    "cmu31_alt": Rig("cmu31_alt", _CMU_ALT_MARKERS,
                     _bones(_CMU_ALT_MARKERS, [("{s}Hip", "{s}Knee"), ("{s}Knee", "{s}Ankle"),
                                               ("{s}Ankle", "{s}Toe"), ("{s}Shoulder", "{s}Elbow"),
                                               ("{s}Elbow", "{s}Wrist"), ("Hips", "Chest2"),
                                               ("Chest2", "Head"), ("Head", "Head.end")]),
                     unit=(1.0 / 0.45) * 2.54 / 100.0, up="y",
                     identify=("Hips", "LeftHip", "LeftKnee", "Chest2")),
    "cc3": Rig("cc3", _CC3_MARKERS,
               _bones(_CC3_MARKERS, [("CC_Base_{S}_Thigh", "CC_Base_{S}_Calf"),
                                     ("CC_Base_{S}_Calf", "CC_Base_{S}_Foot"),
                                     ("CC_Base_{S}_Foot", "CC_Base_{S}_ToeBase"),
                                     ("CC_Base_{S}_Upperarm", "CC_Base_{S}_Forearm"),
                                     ("CC_Base_{S}_Forearm", "CC_Base_{S}_Hand"),
                                     ("CC_Base_{S}_Hand", "CC_Base_{S}_Mid1"),
                                     ("CC_Base_Hip", "CC_Base_Spine02"),
                                     ("CC_Base_Spine02", "CC_Base_Head")]),
               unit=0.01, up="y", drop_first=1, identify=("CC_Base_Hip", "CC_Base_L_Thigh")),
}

#: Body joints kept at zero angles in retargeting (not separately observable; see above).
FIXED_JOINTS = ("spine_thoracic_lower", "scapula_l", "scapula_r", "toes_l", "toes_r")
#: Torso markers (GHUM nominal points) used for the Kabsch root initialisation.
_TORSO_POINTS = ("pelvis", "spine_lumbar", "hip_l", "hip_r", "shoulder_l", "shoulder_r", "chest",
                 "neck_lower", "neck_upper", "spine_thoracic_lower")


def detect_rig(motion: Motion) -> Rig:
    """The :data:`RIGS` entry whose identifying joints the clip has, else :class:`BvhError`."""
    for rig in RIGS.values():
        if all(n in motion.names for n in rig.identify):
            return rig
    raise BvhError(f"{motion.path}: unknown skeleton: none of the known rigs matches its joints "
                   f"({', '.join(motion.names[:8])}, ...); known rigs and the joints that identify "
                   f"them: " + "; ".join(f"{r.name}: {', '.join(r.identify)}" for r in RIGS.values()))


def marker_targets(motion: Motion, rig: Rig):
    """(names (M,), targets (F, M, 3) metres, Y up) of the rig's markers in ``motion``.

    Raises :class:`BvhError` naming the joints the rig needs and the clip lacks."""
    pos, ends = motion.positions(unit=rig.unit, up=rig.up, end_sites=True)
    out, missing = [], []
    for mocap, *_ in rig.markers:
        base, end = (mocap[:-4], True) if mocap.endswith(".end") else (mocap, False)
        hit = next((n for n in base.split("|") if n in motion.names), None)
        if hit is None or (end and motion.names.index(hit) not in ends):
            missing.append(mocap)
            continue
        k = motion.names.index(hit)
        out.append(ends[k] if end else pos[:, k])
    if missing:
        raise BvhError(f"{motion.path}: the {rig.name!r} rig needs joints {missing} that the clip "
                       "does not have (unknown or renamed joints)")
    targets = np.stack(out, axis=1)[rig.drop_first:]
    return [m[0] for m in rig.markers], targets


# ============================================================================ model side
@dataclasses.dataclass
class _Ghum:
    """What retargeting needs from the model: skeleton, frames, joint centres (beta)."""

    skeleton: object
    frames: np.ndarray          # (J, 3, 3)
    joint_mean: np.ndarray      # (J, 3)
    joint_shape: np.ndarray     # (K, J, 3)

    @classmethod
    def from_model(cls, model):
        bases = model._joint_bases()
        j = model.skeleton.n_joints
        return cls(model.skeleton, np.asarray(model.joint_frames, float),
                   np.asarray(bases["joint_mean"].numpy(), float).reshape(j, 3),
                   np.asarray(bases["joint_shape"].numpy(), float).reshape(-1, j, 3))

    def joints(self, beta):
        return self.joint_mean + np.tensordot(beta, self.joint_shape, 1)


def _free_dofs(skeleton):
    """Body theta indices optimised per frame (root excluded: it has its own rotation)."""
    fixed = {skeleton.index(n) for n in FIXED_JOINTS}
    body = skeleton.group_dofs("body")
    return np.array([d for d in body if skeleton.dof_joint[d] != 0
                     and skeleton.dof_joint[d] not in fixed])


def _euler_np(angles):
    """(F, 3) XYZ Euler angles -> (F, 3, 3) Rx Ry Rz."""
    return (_axis_rot_np(0, angles[:, 0]) @ _axis_rot_np(1, angles[:, 1])
            @ _axis_rot_np(2, angles[:, 2]))


def euler_xyz(R):
    """(F, 3, 3) -> (F, 3) angles (a, b, c) with R = Rx(a) Ry(b) Rz(c)."""
    b = np.arcsin(np.clip(R[:, 0, 2], -1.0, 1.0))
    a = np.arctan2(-R[:, 1, 2], R[:, 2, 2])
    c = np.arctan2(-R[:, 0, 1], R[:, 0, 0])
    return np.stack([a, b, c], axis=1)


def kabsch(source, target, weights=None):
    """Rotation R and translation t minimising sum w |R s + t - p|^2, batched over frames.

    source (M, 3) or (F, M, 3), target (F, M, 3) -> R (F, 3, 3), t (F, 3)."""
    source = np.broadcast_to(source, target.shape)
    w = np.ones(target.shape[1]) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    cs = np.einsum("m,fmi->fi", w, source)
    ct = np.einsum("m,fmi->fi", w, target)
    H = np.einsum("m,fmi,fmj->fij", w, source - cs[:, None], target - ct[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)))
    D = np.zeros_like(H)
    D[:, 0, 0], D[:, 1, 1], D[:, 2, 2] = 1, 1, d
    R = np.swapaxes(Vt, 1, 2) @ D @ np.swapaxes(U, 1, 2)
    return R, ct - np.einsum("fij,fj->fi", R, cs)


# ============================================================================ the fit
@dataclasses.dataclass
class RetargetConfig:
    """Settings of :func:`retarget`. fps: frames are subsampled to this rate first.
    iterations: coordinate-descent rounds; pose_iterations: L-BFGS-B iterations per round
    (first round twice as many). Weights as in the module docstring (marker terms in m^2
    per frame, lambda_* per frame)."""

    fps: float = 30.0
    iterations: int = 3
    pose_iterations: int = 60
    w_direction: float = 1.0
    w_theta: float = 1e-5
    lambda_beta: float = 1e-4
    lambda_offset: float = 1e-2
    beta_bound: float = 3.0


@dataclasses.dataclass
class RetargetResult:
    """One clip: theta (F, 121) rad, translation (F, 3) m, beta_b (K,), frames (F,) index in
    the file, error_mm (F,) mean marker distance per frame, marker_error_mm (M,) mean per
    marker, offsets (M, 3) m, seconds; names of the markers; fps after subsampling."""

    clip: str
    rig: str
    theta: np.ndarray
    translation: np.ndarray
    beta_b: np.ndarray
    frames: np.ndarray
    error_mm: np.ndarray
    marker_error_mm: np.ndarray
    offsets: np.ndarray
    marker_names: list
    fps: float
    seconds: float

    def summary(self) -> dict:
        e = self.error_mm
        return {"clip": self.clip, "rig": self.rig, "frames": int(len(e)), "fps": self.fps,
                "mean_mm": float(e.mean()), "median_mm": float(np.median(e)),
                "p95_mm": float(np.percentile(e, 95)), "seconds": self.seconds,
                "seconds_per_1000_frames": 1000.0 * self.seconds / max(len(e), 1),
                "marker_mean_mm": dict(zip(self.marker_names, map(float, self.marker_error_mm)))}


class _Problem:
    """Marker positions and the objective as numpy functions of the per-frame pose.

    Per frame the variables are the free body angles, a relative root rotation (XYZ Euler
    angles about ``R_ref``, small after each re-centring) and the translation. Gradients
    are the revolute-joint Jacobians: rotating DOF d of joint j (world axis a_d) moves
    every point p downstream by a_d x (p - P_j) per radian.
    """

    def __init__(self, ghum: _Ghum, rig: Rig, targets: np.ndarray, config: RetargetConfig):
        s = ghum.skeleton
        self.ghum, self.rig, self.config = ghum, rig, config
        self.targets = targets
        self.n_frames = targets.shape[0]
        self.free = _free_dofs(s)
        self.body_joints = [j for j in range(s.n_joints) if s.joints[j].group == "body"]
        self.seg = np.array([s.index(m[1]) for m in rig.markers])
        self.nominal = np.array([s.index(m[2]) for m in rig.markers])
        self.weights = np.array([m[3] for m in rig.markers], float)
        self.bones = rig.bones
        d = np.stack([targets[:, b] - targets[:, a] for a, b in self.bones], 1)
        self.bone_scale = np.mean(np.linalg.norm(d, axis=-1), axis=0) ** 2        # (Bn,) m^2
        self.bone_dir = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
        # downstream[j, i]: marker i moves with joint j
        anc = np.zeros((s.n_joints, s.n_joints), bool)
        for j in range(s.n_joints):
            k = j
            while k >= 0:
                anc[k, j] = True
                k = s.parents[k]
        self.downstream = anc[:, self.seg]
        # (variable row, joint, axis) of each angle variable; root rows use joint 0
        n = len(self.free)
        self.var_joint = np.concatenate([s.dof_joint[self.free], [0, 0, 0]])
        self.var_axis = np.concatenate([s.dof_axis[self.free], [0, 1, 2]])
        self.n_angles = n + 3

    def n_vars(self):
        return len(self.free) + 6

    def fk(self, x, R_ref, beta, offsets):
        """markers (F, M, 3), joint positions {j: (F, 3)}, dof world axes (n_angles, F, 3)."""
        s = self.ghum.skeleton
        rest = self.ghum.joints(beta)
        f = x.shape[1]
        n = len(self.free)
        angle_of = {}
        for row, (j, ax) in enumerate(zip(self.var_joint, self.var_axis)):
            angle_of[(int(j), int(ax))] = row
        axes = np.zeros((self.n_angles, f, 3))
        rot, pos = {}, {}
        for j in self.body_joints:
            p = s.parents[j]
            if p < 0:
                base, F = R_ref, np.eye(3)
                pos[j] = rest[j] + x[n + 3:n + 6].T
            else:
                base, F = rot[p], self.ghum.frames[j]
                pos[j] = pos[p] + base @ (rest[j] - rest[p])
            acc = base @ F                                                     # (F, 3, 3)
            for ax in range(3):
                row = angle_of.get((j, ax))
                if row is None:
                    continue
                axes[row] = acc[:, :, ax]
                acc = acc @ _axis_rot_np(ax, x[row])
            rot[j] = acc @ F.T
        markers = np.stack([pos[sg] + rot[sg] @ (rest[nm] - rest[sg] + offsets[i])
                            for i, (sg, nm) in enumerate(zip(self.seg, self.nominal))], 1)
        return markers, rot, pos, axes

    def objective(self, x, R_ref, beta, offsets, grad=True):
        """(E, dE/dx (n_vars, F)) for x (n_vars, F) = [free angles, root Euler (3), translation (3)]."""
        c = self.config
        n = len(self.free)
        markers, _, pos, axes = self.fk(x, R_ref, beta, offsets)
        w = self.weights[None, :, None]
        r = markers - self.targets
        loss = float(np.sum(w * r * r))
        G = 2.0 * w * r                                                        # dE/dmarkers
        for k, (a, b) in enumerate(self.bones):
            v = markers[:, b] - markers[:, a]
            length = np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)
            u = v / length
            e = u - self.bone_dir[:, k]
            scale = c.w_direction * self.bone_scale[k]
            loss += scale * float(np.sum(e * e))
            gu = 2.0 * scale * e
            gv = (gu - u * np.sum(u * gu, axis=1, keepdims=True)) / length
            G[:, b] += gv
            G[:, a] -= gv
        theta = x[:n]
        loss += c.w_theta * float(np.sum(theta * theta))
        if not grad:
            return loss, None
        g = np.zeros_like(x)
        for row in range(self.n_angles):
            j = self.var_joint[row]
            down = self.downstream[j]
            moment = np.cross(markers[:, down] - pos[j][:, None], G[:, down]).sum(1)  # (F, 3)
            g[row] = np.sum(axes[row] * moment, axis=1)
        g[:n] += 2.0 * c.w_theta * theta
        g[n + 3:n + 6] = G.sum(1).T
        return loss, g

    def posed(self, x, R_ref, beta, offsets):
        markers, rot, pos, _ = self.fk(x, R_ref, beta, offsets)
        return markers, rot, pos


def _pose_step(problem, x, R_ref, beta, offsets, iterations):
    from scipy.optimize import minimize

    s = problem.ghum.skeleton
    nv, f = x.shape
    lo = np.full((nv, f), -np.inf)
    hi = np.full((nv, f), np.inf)
    n = len(problem.free)
    lo[:n] = s.lower[problem.free][:, None]
    hi[:n] = s.upper[problem.free][:, None]
    x = np.clip(x, lo, hi)
    norm = 1.0 / f

    def fun(z):
        val, g = problem.objective(z.reshape(nv, f), R_ref, beta, offsets)
        return val * norm, g.ravel() * norm

    from ghum_dr.fit.fitting import _SingleThreadedBlas

    with _SingleThreadedBlas():  # OpenBLAS' spinning threads otherwise take the cores
        res = minimize(fun, x.ravel(), jac=True, method="L-BFGS-B",
                       bounds=list(zip(lo.ravel(), hi.ravel())),
                       options={"maxiter": iterations, "maxcor": 10, "ftol": 1e-12, "gtol": 1e-9})
    return np.clip(res.x.reshape(nv, f), lo, hi)


def _shape_step(problem, x, R_ref, beta, offsets):
    """Linear least squares for (beta, offsets) with the rotations fixed."""
    ghum, c = problem.ghum, problem.config
    s = ghum.skeleton
    _, rot, pos = problem.posed(x, R_ref, beta, offsets)
    n = len(problem.free)
    t = x[n + 3:n + 6].T
    f, m = problem.targets.shape[:2]
    k = ghum.joint_shape.shape[0]
    parents = s.parents

    # markers are affine in the rest joints (root at rest_root + t) and the offsets
    def marker_lin(rest, offs, with_t):
        pj = {}
        for j in problem.body_joints:
            p = parents[j]
            pj[j] = (rest[j] + (t if with_t else 0.0)) * np.ones((f, 1)) if p < 0 else \
                pj[p] + np.einsum("fik,k->fi", rot[p], rest[j] - rest[p])
        return np.stack([pj[sg] + np.einsum("fik,k->fi", rot[sg], rest[nm] - rest[sg] + offs[i])
                         for i, (sg, nm) in enumerate(zip(problem.seg, problem.nominal))], 1)

    zero_off = np.zeros((m, 3))
    base = marker_lin(ghum.joint_mean, zero_off, True)                       # (F, M, 3)
    cols = [marker_lin(ghum.joint_shape[q], zero_off, False) for q in range(k)]
    for i in range(m):  # offset columns: R_seg e_c for marker i
        for cc in range(3):
            col = np.zeros((f, m, 3))
            col[:, i] = rot[problem.seg[i]][:, :, cc]
            cols.append(col)
    A = np.stack(cols, -1)                                                    # (F, M, 3, P)
    sw = np.sqrt(problem.weights)[None, :, None, None]
    A_w = (A * sw).reshape(-1, A.shape[-1])
    b_w = ((problem.targets - base) * sw[..., 0]).reshape(-1)
    reg = np.concatenate([np.full(k, c.lambda_beta), np.full(3 * m, c.lambda_offset)]) * f
    sol = np.linalg.solve(A_w.T @ A_w + np.diag(reg), A_w.T @ b_w)
    return np.clip(sol[:k], -c.beta_bound, c.beta_bound), sol[k:].reshape(m, 3)


def fit_markers(targets: np.ndarray, model, rig: Rig, config: RetargetConfig | None = None) -> dict:
    """Coordinate-descent fit of one sequence of marker positions (F, M, 3) metres, Y up,
    in ``rig.markers`` order. Returns {theta (F, 121), translation (F, 3), beta_b (K,),
    offsets (M, 3), markers (F, M, 3) fitted positions}."""
    config = config or RetargetConfig()
    ghum = model if isinstance(model, _Ghum) else _Ghum.from_model(model)
    targets = np.asarray(targets, float)
    if targets.ndim != 3 or targets.shape[1:] != (len(rig.markers), 3) or not len(targets):
        raise ValueError(f"targets must be (F >= 1, {len(rig.markers)}, 3), got {targets.shape}.")
    problem = _Problem(ghum, rig, targets, config)
    s = ghum.skeleton
    beta = np.zeros(ghum.joint_shape.shape[0])
    offsets = np.zeros((len(rig.markers), 3))
    # Kabsch root initialisation on the torso markers
    torso = [i for i, m in enumerate(rig.markers) if m[2] in _TORSO_POINTS]
    rest = ghum.joints(beta)
    R_ref, t_ref = kabsch(rest[problem.nominal[torso]] - rest[0], targets[:, torso])
    n = len(problem.free)
    x = np.zeros((problem.n_vars(), len(targets)))
    x[n + 3:n + 6] = (t_ref - rest[0]).T  # the root joint sits at rest_root + t
    for it in range(config.iterations):
        x = _pose_step(problem, x, R_ref, beta, offsets,
                       config.pose_iterations * (2 if it == 0 else 1))
        beta, offsets = _shape_step(problem, x, R_ref, beta, offsets)
        # re-centre the root rotation: R_ref <- R_ref R(x), x <- 0 (keeps the Euler angles small)
        R_ref = R_ref @ _euler_np(x[n:n + 3].T)
        x[n:n + 3] = 0.0
    x = _pose_step(problem, x, R_ref, beta, offsets, config.pose_iterations)
    markers, _, _ = problem.posed(x, R_ref, beta, offsets)
    theta = np.zeros((len(targets), s.n_dofs))
    theta[:, :3] = euler_xyz(R_ref @ _euler_np(x[n:n + 3].T))
    theta[:, problem.free] = x[:n].T
    return {"theta": np.clip(theta, s.lower, s.upper), "translation": x[n + 3:n + 6].T.copy(),
            "beta_b": beta, "offsets": offsets, "markers": markers}


def retarget(motion: Motion, model, config: RetargetConfig | None = None, rig: Rig | None = None,
             clip: str = "") -> RetargetResult:
    """Fit ``model``'s skeleton to one mocap clip (see the module docstring): the clip is
    subsampled to ``config.fps``, the rig's markers extracted and :func:`fit_markers` run."""
    t0 = time.perf_counter()
    config = config or RetargetConfig()
    rig = rig or detect_rig(motion)
    step = max(1, int(round(motion.fps / config.fps)))
    names, targets = marker_targets(motion, rig)
    frames = np.arange(rig.drop_first, motion.n_frames)[::step]
    targets = targets[::step]
    if len(targets) == 0:
        raise BvhError(f"{motion.path}: no frames left after dropping {rig.drop_first} "
                       "(the rig's T-pose) frames")
    fit = fit_markers(targets, model, rig, config)
    err = np.linalg.norm(fit["markers"] - targets, axis=-1) * 1000.0  # (F, M) mm
    return RetargetResult(clip=clip or motion.path, rig=rig.name, theta=fit["theta"],
                          translation=fit["translation"], beta_b=fit["beta_b"], frames=frames,
                          error_mm=err.mean(1), marker_error_mm=err.mean(0), offsets=fit["offsets"],
                          marker_names=names, fps=motion.fps / step,
                          seconds=time.perf_counter() - t0)


def joint_positions(model, theta, translation, beta_b):
    """(F, J, 3) GHUM joint centres for retargeted poses (numpy reference FK), metres."""
    from ghum_dr.kinematics import forward_kinematics

    ghum = model if isinstance(model, _Ghum) else _Ghum.from_model(model)
    _, pos = forward_kinematics(ghum.skeleton, theta, translation, ghum.joints(beta_b), ghum.frames)
    return pos


__all__ = ["RIGS", "FIXED_JOINTS", "Rig", "RetargetConfig", "RetargetResult", "detect_rig",
           "correspondence_markdown",
           "marker_targets", "fit_markers", "retarget", "kabsch", "euler_xyz", "joint_positions"]


def correspondence_markdown() -> str:
    """The marker correspondence of every rig in :data:`RIGS` as Markdown tables (rendered
    into ``docs/priors.md``; a test checks that the doc contains this text)."""
    lines = []
    for rig in RIGS.values():
        lines += [f"**{rig.name}** (identified by {', '.join(rig.identify)}; {rig.unit:.5g} m per "
                  f"file unit, {rig.up.upper()} up" + (f", first {rig.drop_first} frame dropped"
                                                       if rig.drop_first else "") + ")", "",
                  "| mocap joint | GHUM segment | nominal GHUM point | weight |", "|---|---|---|---|"]
        lines += [f"| {m.replace('|', ' or ')} | {seg} | {nom} | {w:g} |" for m, seg, nom, w in rig.markers]
        names = [m[0].split("|")[0] for m in rig.markers]
        lines += ["", "Bone directions: " + ", ".join(f"{names[a]}-{names[b]}" for a, b in rig.bones) + ".", ""]
    return "\n".join(lines)
