"""Articulated ACAP registration of a template to a scan (supplementary eqs. 1-3, 1.2).

    min_{A, b, theta}  E_d(X*(X-bar, theta), Y, L) + E_s(X-bar(A, b))

Three stages, all Gauss-Newton / Levenberg-Marquardt on closed-form Jacobians (numpy +
scipy.sparse), closest points re-computed from spatial indices at every outer iteration:

1. **Initial alignment**: root yaw (4 starts for a body, unless landmarks fix it; a
   close-up without landmarks starts from its principal axes, see
   :func:`_principal_axis_rotations`) and translation, rigid LM on the ICP terms; the
   start with the lowest cost wins.
2. **Parametric fit**: pose theta (joint limits by projection), translation and body shape
   beta_b of the model's own shape space, LM on ICP + landmark terms and a weak pose prior.
   Its rest shape is the ACAP reference ``x0`` below.
3. **Free-form ACAP**: per-vertex affine maps (A_i, b_i) and rest vertices X-bar under the
   ACAP energy (:mod:`ghum_dr.register.acap`), alternated with pose updates; the ACAP
   stiffness is annealed downwards (1 -> 1e-5) so the deformation starts stiff; in the
   rounds at the last stiffness each vertex may move along its normal but hardly along the
   surface (``tangent_lock``), so the correspondence the stiffer rounds found stays while
   the mesh fits the surface closely; each Gauss-Newton system is solved by conjugate
   gradients with a coarse level of per-bone affine maps (:mod:`ghum_dr.register.solver`).

Data terms (eq. 2): point-to-plane residuals ``n . (B_i(X*) - Y_i)`` from scan points to
their closest points on the posed mesh (n: mesh normal there), plus the reverse direction
(template vertices to their nearest scan point, scan normal) which keeps unscanned-looking
regions such as fingers from being ignored; both gated by distance (annealed) and normal
agreement, with Geman-McClure reweighting; template vertices deeper than ``hidden_depth``
behind the scan's surface (the fingers inside a fist) get no reverse row, since no scanner
sees them. The fingers' distal joints are held near 2/3 of their middle joints' flexion
(``finger_coupling``). Landmarks: surface points (triangle +
barycentric, 3D target) and joints (joint index, 3D target: eq. 3 with the posed joint
centres). Posed-scan registration (supp. 1.2) passes ``rest_prior`` — an L2 pull of X-bar
towards the subject's rest shape, which is then also the ACAP reference.
"""
from __future__ import annotations

import dataclasses
import functools
import time
import warnings

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from ghum_dr.register.acap import ACAP, detached_vertices, mesh_edges, template_edges
from ghum_dr.register.articulation import Articulation, Posed
from ghum_dr.register.closest import MeshIndex, vertex_normals
from ghum_dr.register.metrics import OUTLIER_DISTANCE
from ghum_dr.register.scan import Scan, prepare_scan
from ghum_dr.register.solver import bone_affine_basis, solve_spd

REGIONS = ("body", "head", "hand_l", "hand_r")
# A finger's distal joint (DIP) flexes about 2/3 as far as its middle joint (PIP): one
# tendon drives both (the rule of Rijpkema & Girard, SIGGRAPH 1991)
DIP_PIP_RATIO = 2.0 / 3.0


@dataclasses.dataclass
class Landmarks:
    """3D landmark targets (metres). surface: list of (triangle id, barycentric (3,), target
    (3,)) on the template's triangles; joints: list of (joint index, target (3,)) or
    (joint a, target, joint b, fraction): the point ``fraction`` of the way from a to b.

    A detector's systematic bias (:mod:`ghum_dr.register.calibration`) moves each model point
    by ``offsets`` (L, 3), metres in rest coordinates, turned with joint ``anchors`` (L,):
    point = surface or joint point + R_anchor @ offset. Order: surface entries, then joints.
    None: no offsets."""

    surface: list = dataclasses.field(default_factory=list)
    joints: list = dataclasses.field(default_factory=list)
    anchors: np.ndarray | None = None
    offsets: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.surface) + len(self.joints)

    def __post_init__(self):
        if (self.anchors is None) != (self.offsets is None):
            raise ValueError("Landmarks: give both anchors (L,) and offsets (L, 3), or neither.")
        if self.offsets is not None:
            self.anchors = np.asarray(self.anchors, np.int64).reshape(-1)
            self.offsets = np.asarray(self.offsets, np.float64).reshape(-1, 3)
            if len(self.anchors) != len(self) or len(self.offsets) != len(self):
                raise ValueError(f"Landmarks: {len(self)} landmarks but {len(self.anchors)} anchors and "
                                 f"{len(self.offsets)} offsets; expected one of each per landmark.")

    def subset(self, keep: np.ndarray) -> "Landmarks":
        """The landmarks where ``keep`` (L,) bool is set (surface first, then joints)."""
        keep = np.asarray(keep, bool)
        n_s = len(self.surface)
        out = Landmarks([e for e, k in zip(self.surface, keep[:n_s]) if k],
                        [e for e, k in zip(self.joints, keep[n_s:]) if k])
        if self.offsets is not None:
            out.anchors, out.offsets = self.anchors[keep], self.offsets[keep]
        return out

    def offset_points(self, posed: Posed) -> np.ndarray:
        """(L, 3) R_anchor @ offset on ``posed`` (zeros without offsets)."""
        if self.offsets is None:
            return np.zeros((len(self), 3))
        return np.einsum("lab,lb->la", posed.rotations[self.anchors], self.offsets)


@dataclasses.dataclass
class RegisterConfig:
    """Solver settings. Distances in metres; weights relative (see module docstring)."""

    sample_points: int = 20000        # scan points per ICP iteration (all points in the last one)
    init_iterations: int = 4          # rigid LM iterations per start
    param_iterations: int = 12        # stage 2 LM iterations
    acap_rounds: int = 10             # stage 3 (shape solve + pose update) rounds
    gate_start: float = 0.10          # correspondence distance gate, annealed to gate_end
    gate_end: float = 0.02
    robust_scale: float = 0.005       # Geman-McClure scale of ICP residuals (at least gate / 3)
    normal_agreement: float = 0.3     # min cos between scan and mesh normals (after stage 1)
    reverse_weight: float = 0.5       # template-to-scan term relative to scan-to-template
    final_reverse_weight: float = 0.1  # the same in the ACAP rounds at the last stiffness: the reverse
                                      # term holds each vertex on the scan's surface, so a coarse mesh
                                      # keeps the chord error of its flat triangles (GHUML's body region
                                      # floor, 0.89 mm); measured on noise-free GHUML posed bodies: ICP
                                      # 0.846 / 0.832 -> 0.793 / 0.779 mm (docs/registration_history.md, session 9)
    hidden_depth: float = 0.003       # template vertices this far (m) behind the surface at their nearest scan
                                      # point are hidden (inside a fist), not missing: no template -> scan row
    landmark_weight: float = 1e-3     # per landmark (m^2), relative to the mean ICP residual^2;
                                      # annealed with (gate / gate_start)^2, x landmark_late in stage 3
    landmark_late: float = 0.01
    landmark_robust: float = 0.04     # Geman-McClure scale (m) of the landmark-only pose start
    landmark_pose_prior: float = 1e-4  # its L2 on non-root angles, m^2 / rad^2
    landmark_outlier: float = 0.08    # landmarks this far (m) from the aligned model are dropped
    finger_landmark_gate: float = 0.02  # finger landmarks this far (m) from the hand restarts' result are
                                      # dropped (the restarts fit the fingers to the scan alone)
    pose_prior: float = 1e-8          # weak L2 on theta, rad^-2 (relative to the mean ICP residual^2, m^2)
    shape_prior: float = 1e-8         # L2 on beta_b (same scale)
    acap_weights: tuple = (1.0, 1.0, 1.0)   # (eq. 4, eq. 5, eq. 6) before scaling by edge length
    # ACAP weight per round, annealed (the last repeats). Measured on a noise-free GHUML world
    # body: ending at 1e-2 (4 rounds) leaves ICP 1.75 mm; at 3e-5 0.80 mm and a lower vertex
    # error (2.8 mm); at 1e-5 0.73 mm, but vertices slide along the surface (3.9 mm) unless
    # the rounds at the last stiffness hold them (tangent_lock)
    acap_stiffness: tuple = (1.0, 0.1, 0.01, 1e-3, 3e-4, 1e-4, 1e-4, 1e-5)
    closeup_stiffness_floor: float = 3e-4  # close-ups stop annealing here: all their data sits on one
                                      # region, so per vertex it weighs more; measured on a noise-free
                                      # head: 3e-5 gives ICP 0.32 / vertex error 3.9 mm, 3e-4 0.39 / 2.9 mm
    acap_pose_iterations: int = 1     # pose LM iterations after each ACAP round
    cg_rtol: float = 1e-4             # relative residual of the ACAP stage's conjugate-gradient solve
    exact_joint_centres: bool = True   # the ACAP steps see that X-bar moves the joint centres regressed from it
                                      # (:func:`_rest_jacobian`; the eyeball-regressed joints held); off, they
                                      # hold all centres, which the re-posed mesh then does not. Noise-free world
                                      # hands, GHUML / GHUM s000_01 / 02: off 2.56 / 3.39 / 2.91 / 3.40 mm, on
                                      # 2.60 / 2.98 / 2.50 / 3.11 at the same speed (docs/registration_history.md, session 14)
    param_starts: int = 3             # stage-1 starts carried through stage 2, the lowest Chamfer kept: on the
                                      # small world's 6 posed GHUML bodies (calibrated landmarks) 1 start left
                                      # s000_02 at 26.9 mm, 3 starts 5.3 mm; mean 8.5 mm (session 6)
    hand_restart_iterations: int = 6  # finger LM iterations per restart of a body scan's hand
                                      # (0: no restarts; see _restart_hands)
    hand_restart_starts: int = 3      # hand-pose library gestures refined per body-scan hand (after screening)
    closeup_starts: int = 3           # the same for a close-up without landmarks (principal-axis starts)
    finger_coupling: float = 1e-6     # L2 on each finger's DIP - DIP_PIP_RATIO * PIP flexion, rad^-2 (same
                                      # scale as pose_prior): holds the joints of fingers the scan hides
    tangent_lock: float = 1.0         # in the rounds at the last stiffness, L2 on each rest vertex's motion
                                      # along its surface since those rounds began (not the hands'), relative
                                      # to the data term (0: off); they still move along their normals.
                                      # Noise-free GHUML s000_01 with the 1e-5 stiffness: body vertex error
                                      # 5.16 -> 4.76 mm, ICP 0.793 -> 0.766 mm (docs/registration_history.md, session 11)
    rest_prior: float = 0.0           # L2 pull of X-bar to the rest prior (posed scans), per vertex
    max_uncovered: float = 0.02       # warn (RegistrationWarning) when more of the scan's points than this lie
                                      # > OUTLIER_DISTANCE from the result: the 95 world-body results in
                                      # benchmarks/results leave <= 0.92 %, two landmark-free posed bodies
                                      # that failed 5.5 / 16 % (docs/registration_history.md, session 16)
    seed: int = 0


class RegistrationWarning(UserWarning):
    """The result leaves part of the scan unexplained: probably a failed registration."""


@dataclasses.dataclass
class Registration:
    """Result: vertices (V, 3) posed registered mesh; rest_vertices (V, 3) X-bar; theta
    (n_dofs,); translation (3,); beta_b the stage-2 shape; affine (V, 3, 3) the A_i;
    model name; history list of per-stage costs; report dict (timings, scan report)."""

    vertices: np.ndarray
    rest_vertices: np.ndarray
    theta: np.ndarray
    translation: np.ndarray
    beta_b: np.ndarray
    affine: np.ndarray
    model: str
    history: list
    report: dict

    def save(self, path) -> str:
        """Write ``registration.npz`` (atomic) with the contract's fields."""
        from ghum_dr.io import atomic_path, commit

        path, tmp = atomic_path(path)
        with open(tmp, "wb") as f:
            np.savez(f, vertices=self.vertices, rest_vertices=self.rest_vertices, theta=self.theta,
                     translation=self.translation, beta_b=self.beta_b, affine=self.affine.astype(np.float32),
                     model=np.array(self.model))
        return commit(tmp, path)


class _Problem:
    """Shared state of one registration: model tables, scan indices, correspondences."""

    def __init__(self, model, scan: Scan, kind: str, landmarks: Landmarks | None, config: RegisterConfig):
        self.model, self.config, self.kind = model, config, kind
        self.art = Articulation(model)
        self.faces = np.asarray(model.faces, np.int64)
        self.index = MeshIndex(self.faces, model.n_vertices)
        self.scan = scan
        self.scan_tree = cKDTree(scan.points)
        self.landmarks = landmarks or Landmarks()
        self.rng = np.random.default_rng(config.seed)
        self.n_dofs = model.skeleton.n_dofs
        self.lower, self.upper = model.joint_limits
        # regions a close-up does not see keep the template's reverse term off
        self.region = _region_mask(model, kind)
        self.coupling = np.pad(finger_coupling(model.skeleton), ((0, 0), (0, 3)))   # over [theta, translation]
        self.landmark_scale = config.landmark_weight   # current landmark weight (annealed)

    @functools.cached_property
    def centre_regressor(self) -> sp.csr_matrix:
        """(3J, 12V) P of the exact ACAP step (:func:`_centre_regressor`), the eyeball joints held."""
        return _centre_regressor(self.art, detached_joints(self.art, self.faces))

    def sample(self, n: int | None) -> np.ndarray:
        N = len(self.scan.points)
        if n is None or n >= N:
            return np.arange(N)
        return self.rng.choice(N, n, replace=False)

    # -- correspondences -> linear residual models --------------------------------------
    def icp_rows(self, posed: Posed, ids: np.ndarray, gate: float, use_normals: bool,
                 reverse_weight: float | None = None):
        """Residual rows of both ICP directions at the current pose (``reverse_weight``:
        the template-to-scan weight, ``config.reverse_weight`` if None).

        Returns (vertex ids (R, 3), bary (R, 3), normal (R, 3), target (R, 3), weight (R,)):
        residual_r = normal_r . (sum_c bary_rc X*[vid_rc] - target_r).
        """
        c = self.config
        y, ny = self.scan.points[ids], self.scan.normals[ids]
        hits = self.index.query(y, posed.vertices)
        ok = hits.distance < gate
        if use_normals:
            ok &= (hits.normals * ny).sum(1) > c.normal_agreement
        fwd = (self.faces[hits.triangles[ok]], hits.bary[ok], hits.normals[ok], y[ok])
        w_fwd = np.full(ok.sum(), 1.0 / max(len(ids), 1))
        # reverse: template vertices (of the scanned region) to their nearest scan point
        verts = np.flatnonzero(self.region)
        dist, nn = self.scan_tree.query(posed.vertices[verts])
        normals = vertex_normals(posed.vertices, self.faces)[verts]
        ok_r = (dist < gate) & ~self.hidden(posed.vertices[verts], nn)
        if use_normals:
            ok_r &= (normals * self.scan.normals[nn]).sum(1) > c.normal_agreement
        v = verts[ok_r]
        rev = (np.stack([v, v, v], 1), np.tile([1.0, 0.0, 0.0], (len(v), 1)), self.scan.normals[nn[ok_r]],
               self.scan.points[nn[ok_r]])
        reverse_weight = c.reverse_weight if reverse_weight is None else reverse_weight
        w_rev = np.full(len(v), reverse_weight / max(len(verts), 1))
        rows = tuple(np.concatenate([a, b]) for a, b in zip(fwd, rev))
        weight = np.concatenate([w_fwd, w_rev])
        residual = self.icp_residuals(posed.vertices, rows)
        weight = weight * _geman_mcclure(residual, max(c.robust_scale, gate / 3))
        return rows + (weight,)

    def hidden(self, vertices: np.ndarray, nearest: np.ndarray) -> np.ndarray:
        """(n,) bool: ``vertices`` (n, 3) lying more than ``config.hidden_depth`` behind the
        scan's surface at their nearest scan points ``nearest`` (n,). A scanner sees no
        surface there (the fingers inside a fist), so no scan point is missing for them."""
        if self.config.hidden_depth <= 0:
            return np.zeros(len(vertices), bool)
        depth = ((vertices - self.scan.points[nearest]) * self.scan.normals[nearest]).sum(1)
        return depth < -self.config.hidden_depth

    @staticmethod
    def icp_residuals(vertices, rows):
        vid, bary, normal, target = rows[:4]
        x = np.einsum("rc,rcd->rd", bary, vertices[vid])
        return ((x - target) * normal).sum(1)

    def landmark_residuals(self, posed: Posed) -> np.ndarray:
        """(3L,) model landmark positions minus their targets."""
        if not len(self.landmarks):
            return np.zeros(0)
        targets = [y for _, _, y in self.landmarks.surface] + [e[1] for e in self.landmarks.joints]
        return (_landmark_points(self, posed) - np.reshape(targets, (-1, 3))).ravel()

    def cost(self, posed: Posed, rows, theta, beta=None) -> float:
        c = self.config
        r = self.icp_residuals(posed.vertices, rows)
        total = float(np.sum(rows[4] * r ** 2))
        total += self.landmark_scale * _icp_scale(rows) * float(np.sum(self.landmark_residuals(posed) ** 2))
        total += c.pose_prior * _icp_scale(rows) * float(np.sum(theta[self._prior_dofs()] ** 2))
        total += c.finger_coupling * _icp_scale(rows) * float(np.sum((self.coupling[:, :self.n_dofs] @ theta) ** 2))
        if beta is not None:
            total += c.shape_prior * _icp_scale(rows) * float(np.sum(beta ** 2))
        return total

    def _prior_dofs(self) -> np.ndarray:
        return np.flatnonzero(self.model.skeleton.dof_joint != 0)


def _joint_point(joints, entry):
    """Position of a joint landmark entry (see :class:`Landmarks`) on posed joints (J, 3)."""
    if len(entry) == 2:
        return joints[entry[0]]
    a, _, b, f = entry
    return (1 - f) * joints[a] + f * joints[b]


def _icp_scale(rows) -> float:
    """Total ICP weight: priors and landmarks are expressed relative to it."""
    return float(np.sum(rows[4])) + 1e-12


def _geman_mcclure(r, scale):
    return 1.0 / (1.0 + (r / scale) ** 2) ** 2


def _region_mask(model, kind: str) -> np.ndarray:
    """Template vertices a scan of ``kind`` shows (for the template-to-scan term)."""
    if kind == "body":
        return np.ones(model.n_vertices, bool)
    if kind == "head":
        part = np.array(model.part_names)[model.part_labels]
        return np.isin(part, ["head", "neck"]) | model.face_mask
    return model.hand_l_mask if kind == "hand_l" else model.hand_r_mask


# ---------------------------------------------------------------------------------------
# Pose / shape-space Levenberg-Marquardt (stages 1 and 2)
# ---------------------------------------------------------------------------------------
def _pose_system(prob: _Problem, rest, posed: Posed, rows, free: np.ndarray, beta, shape_basis=None):
    """Normal equations (H, g) over [theta, translation][free] (+ beta_b if shape_basis)."""
    c = prob.config
    vid, bary, normal = rows[:3]
    weight = rows[4]
    used = np.unique(vid)
    lookup = np.full(len(rest), -1)
    lookup[used] = np.arange(len(used))
    Jv = prob.art.jacobian(posed, rest, used)[:, :, free]                  # (U, 3, P)
    if shape_basis is not None:
        Jv = np.concatenate([Jv, _shape_jacobian(prob, posed, shape_basis)[used]], axis=2)
    Jrow = np.einsum("rc,rd,rcdp->rp", bary, normal, Jv[lookup[vid]])     # (R, P)
    r = prob.icp_residuals(posed.vertices, rows)
    H = Jrow.T @ (weight[:, None] * Jrow)
    g = Jrow.T @ (weight * r)
    scale = _icp_scale(rows)
    lr = prob.landmark_residuals(posed)
    if len(lr):
        Jl = _landmark_jacobian(prob, posed, rest, free, shape_basis)
        H += prob.landmark_scale * scale * Jl.T @ Jl
        g += prob.landmark_scale * scale * Jl.T @ lr
    # weak L2 prior on the non-root angles, and on beta_b
    n_pose = len(free)
    prior = np.zeros(H.shape[0])
    prior[:n_pose][np.isin(free, prob._prior_dofs())] = c.pose_prior * scale
    current = np.concatenate([posed.theta, posed.translation])[free]
    if shape_basis is not None:
        prior[n_pose:] = c.shape_prior * scale
        current = np.concatenate([current, beta])
    H, g = H + np.diag(prior), g + prior * current
    if c.finger_coupling > 0:
        C = prob.coupling[:, free]
        w = c.finger_coupling * scale
        H[:n_pose, :n_pose] += w * C.T @ C
        g[:n_pose] += w * C.T @ (prob.coupling @ np.concatenate([posed.theta, posed.translation]))
    return H, g


def finger_coupling(skeleton) -> np.ndarray:
    """(8, n_dofs) C: ``(C @ theta)_k`` is the DIP flexion minus ``DIP_PIP_RATIO`` times the
    PIP flexion (x angles, radians) of finger k (index to pinky, left then right hand;
    the thumb's joints are not coupled this way)."""
    from ghum_dr.prior.hand_poses import FINGERS

    rows = []
    for side in "lr":
        for finger in FINGERS:
            row = np.zeros(skeleton.n_dofs)
            row[skeleton.dof_index(f"{finger}_3_{side}", "x")] = 1.0
            row[skeleton.dof_index(f"{finger}_2_{side}", "x")] = -DIP_PIP_RATIO
            rows.append(row)
    return np.array(rows)


def _shape_jacobian(prob: _Problem, posed: Posed, basis: np.ndarray) -> np.ndarray:
    """(V, 3, K) d posed vertices / d beta_b: posing is affine in the rest shape at a fixed
    pose (joint centres included), so each column is pose(S_k) - pose(0) exactly."""
    zero = np.zeros(3)
    base = prob.art.pose(np.zeros_like(posed.vertices), posed.theta, zero).vertices
    cols = [prob.art.pose(basis[k], posed.theta, zero).vertices - base for k in range(len(basis))]
    return np.stack(cols, axis=2)


def _landmark_jacobian(prob, posed, rest, free, shape_basis):
    rows = []
    if prob.landmarks.surface:
        tris = np.array([t for t, _, _ in prob.landmarks.surface])
        bary = np.array([b for _, b, _ in prob.landmarks.surface])
        vid = prob.faces[tris]
        Jv = prob.art.jacobian(posed, rest, vid.ravel()).reshape(len(tris), 3, 3, -1)[..., free]
        if shape_basis is not None:
            Js = _shape_jacobian(prob, posed, shape_basis)[vid]
            Jv = np.concatenate([Jv, Js], axis=3)
        rows.append(np.einsum("lc,lcdp->ldp", bary, Jv).reshape(-1, Jv.shape[-1]))
    if prob.landmarks.joints:
        J = len(posed.joints)
        mix = np.zeros((len(prob.landmarks.joints), J))   # landmark = mix @ joints
        for i, entry in enumerate(prob.landmarks.joints):
            mix[i] += _joint_point(np.eye(J), entry)
        Jj = np.einsum("lj,jdp->ldp", mix, prob.art.joint_jacobian(posed)[..., free])
        if shape_basis is not None:
            zero = np.zeros(3)
            base = prob.art.pose(np.zeros_like(rest), posed.theta, zero).joints
            Js = np.stack([prob.art.pose(shape_basis[k], posed.theta, zero).joints - base
                           for k in range(len(shape_basis))], axis=2)
            Jj = np.concatenate([Jj, np.einsum("lj,jdk->ldk", mix, Js)], axis=2)
        rows.append(Jj.reshape(-1, Jj.shape[-1]))
    J = np.concatenate(rows)
    if prob.landmarks.offsets is not None:
        J[:, :len(free)] += _offset_jacobian(prob, posed)[..., free].reshape(-1, len(free))
    return J


def _offset_jacobian(prob, posed) -> np.ndarray:
    """(L, 3, n_dofs + 3) d (R_anchor @ offset) / d [theta, translation]: an angle of joint j
    turns the offset about its world axis u_k when j is the anchor or one of its ancestors."""
    lm = prob.landmarks
    arm = lm.offset_points(posed)                                        # (L, 3)
    moves = prob.art.subtree[prob.model.skeleton.dof_joint][:, lm.anchors]   # (n_dofs, L)
    J = moves[..., None] * np.cross(prob.art.dof_axes(posed)[:, None, :], arm[None])
    out = np.zeros((len(arm), 3, prob.n_dofs + 3))
    out[:, :, :prob.n_dofs] = np.transpose(J, (1, 2, 0))
    return out


def _lm_pose(prob: _Problem, rest_fn, theta, translation, beta, free, iterations, gate_fn,
             use_normals, shape_basis=None, history=None, label=""):
    """LM over theta[free] / translation (+ beta). ``rest_fn(beta)`` gives the rest shape."""
    lam = 1e-3
    n_free = len(free)
    for it in range(iterations):
        rest = rest_fn(beta)
        posed = prob.art.pose(rest, theta, translation)
        normals_on = use_normals(it) if callable(use_normals) else use_normals
        gate = gate_fn(it)
        if label == "param":
            prob.landmark_scale = prob.config.landmark_weight * min(1.0, (gate / prob.config.gate_start) ** 2)
        rows = prob.icp_rows(posed, prob.sample(prob.config.sample_points), gate, normals_on)
        if len(rows[0]) < 10:
            break
        cost = prob.cost(posed, rows, theta, beta if shape_basis is not None else None)
        H, g = _pose_system(prob, rest, posed, rows, free, beta, shape_basis)
        for _ in range(6):
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12 * np.trace(H)), g)
            t_new, tr_new, b_new = _apply(theta, translation, beta, free, step, n_free, prob)
            new_posed = prob.art.pose(rest_fn(b_new), t_new, tr_new)
            new_cost = prob.cost(new_posed, rows, t_new, b_new if shape_basis is not None else None)
            if new_cost < cost:
                theta, translation, beta, lam = t_new, tr_new, b_new, max(lam / 3, 1e-7)
                break
            lam *= 10
        if history is not None:
            history.append({"stage": label, "iteration": it, "cost": cost, "n_rows": int(len(rows[0]))})
    return theta, translation, beta


def _apply(theta, translation, beta, free, step, n_free, prob):
    x = np.concatenate([theta, translation])
    x[free] += step[:n_free]
    t_new = np.clip(x[:prob.n_dofs], prob.lower, prob.upper)
    b_new = beta + step[n_free:] if len(step) > n_free else beta
    return t_new, x[prob.n_dofs:], b_new


# ---------------------------------------------------------------------------------------
# Free-form ACAP shape step (stage 3)
# ---------------------------------------------------------------------------------------
def _acap_step(prob: _Problem, acap: ACAP, z: np.ndarray, posed: Posed, rows, stiffness: float,
               rest_prior: np.ndarray | None, anchor: tuple | None, coarse_basis: sp.csr_matrix) -> np.ndarray:
    """One Gauss-Newton step on [A, X-bar] at a fixed pose: data and surface landmarks
    (affine in X-bar through the posing map; the joint centres held, or moving with X-bar if
    ``config.exact_joint_centres``: :func:`_rest_jacobian`), ACAP (eq. 6 linearised),
    optional L2 pull to ``rest_prior``, optional ``anchor`` = (x (V, 3), unit normals
    (V, 3)): an L2 on X-bar - x projected on each vertex's tangent plane, weight
    ``config.tangent_lock`` / V. Solved by two-level conjugate gradients over
    ``coarse_basis`` (12V, m) (:mod:`ghum_dr.register.solver`)."""
    V = acap.n_vertices
    vid, bary, normal, target, weight = rows
    r = prob.icp_residuals(posed.vertices, rows[:4])
    w = weight / _icp_scale(rows)
    if prob.landmarks.surface:
        # surface landmarks act on X-bar through the posing map like ICP rows, one per axis
        tris = np.array([t for t, _, _ in prob.landmarks.surface])
        L = len(tris)
        vid = np.concatenate([vid, np.repeat(prob.faces[tris], 3, axis=0)])
        bary = np.concatenate([bary, np.repeat([b for _, b, _ in prob.landmarks.surface], 3, axis=0)])
        normal = np.concatenate([normal, np.tile(np.eye(3), (L, 1))])
        r = np.concatenate([r, prob.landmark_residuals(posed)[:3 * L]])
        w = np.concatenate([w, np.full(3 * L, prob.landmark_scale)])
    exact = prob.config.exact_joint_centres
    Jd, Jt, G = _rest_jacobian(prob.art, posed, vid, bary, normal, centres=exact)
    _, x = acap.split(z)
    Ja = acap.jacobian(z)
    ra = acap.residuals(z)
    H = (Jd.T @ sp.diags(w) @ Jd) + stiffness * (Ja.T @ Ja)
    g = Jd.T @ (w * r) + stiffness * (Ja.T @ ra)
    diag = np.full(12 * V, 1e-9)
    # vertices a close-up does not see are held by ACAP alone: damp their steps a little so
    # the system stays well conditioned for conjugate gradients
    unseen = np.flatnonzero(~prob.region)
    diag[9 * V + (3 * unseen[:, None] + np.arange(3)).ravel()] += 1e-2 * stiffness
    if rest_prior is not None and prob.config.rest_prior > 0:
        weight_prior = prob.config.rest_prior / V
        diag[9 * V:] += weight_prior
        g = g + np.concatenate([np.zeros(9 * V), weight_prior * (x - rest_prior).ravel()])
    if anchor is not None and prob.config.tangent_lock > 0:
        H, g = _add_tangent_lock(H, g, x, anchor, prob.config.tangent_lock / V)
    H = (H + sp.diags(diag)).tocsr()
    if not exact:
        return z + solve_spd(H, -g, rtol=prob.config.cg_rtol, coarse=coarse_basis)
    operator, diagonal, g, E = _with_centre_terms(H, g, Jd, Jt, G, w, r, prob.centre_regressor,
                                                  coarse_basis)
    return z + solve_spd(operator, -g, rtol=prob.config.cg_rtol, diagonal=diagonal, coarse=coarse_basis,
                         coarse_matrix=E)


def _rest_jacobian(art: Articulation, posed: Posed, vid, bary, normal, centres: bool = True) -> tuple:
    """Residual rows ``normal_r . sum_c bary_rc X*[vid_rc]`` (R,) as functions of the rest
    vertices at ``posed``'s fixed pose: (Jd (R, 12V) sparse over [A, X-bar], Jt (R, 3J)
    sparse over the bones' skinning translations, G (3J, 3J); both None unless ``centres``).
    The full derivative in X-bar is Jd + Jt G P with P the regressor
    (:func:`_centre_regressor`): moving X-bar moves the joint centres regressed from it, and
    with them every bone below. (Holding the centres fixed, the Gauss-Newton step and the
    re-posed mesh disagree: a forearm deformed towards the scan moves the wrist and the hand
    with it; from the true angles and rest shape GHUM's noise-free s000_01 hands drift from
    1.63 / 5.28 to 5.20 / 4.84 mm that way, and stay at 1.39 / 0.57 with the full derivative.)"""
    V, I = art.skin_weights.shape
    M, _ = art.linear_map(posed)
    R = len(vid)
    coef = np.einsum("rc,rd,rcde->rce", bary, normal, M[vid])              # (R, 3 corners, 3)
    Jd = sp.csr_matrix((coef.reshape(-1), (np.repeat(np.arange(R), 9), 9 * V + (vid[:, :, None] * 3
                        + np.arange(3)).reshape(-1))), shape=(R, 12 * V))
    if not centres:
        return Jd, None, None
    # d residual / d t_k = sum_c bary_c w_{vid_c, k} normal (duplicates summed by scipy)
    weight = bary[:, :, None] * art.skin_weights[vid]                       # (R, 3, I)
    rows = np.repeat(np.arange(R), 3 * I * 3)
    cols = (3 * art.skin_joints[vid][..., None] + np.arange(3)).reshape(-1)
    values = (weight[..., None] * normal[:, None, None, :]).reshape(-1)
    n_t = 3 * art.skeleton.n_joints
    Jt = sp.csr_matrix((values, (rows, cols)), shape=(R, n_t))
    return Jd, Jt, art.translation_map(posed)


def _centre_regressor(art: Articulation, held: np.ndarray | None = None) -> sp.csr_matrix:
    """(3J, 12V) P: the rest joint centres (flattened) as P z of the [A, X-bar] unknowns;
    the rows of the ``held`` joints ((J,) bool) are zero."""
    V = art.skin_weights.shape[0]
    C = sp.csr_matrix(art.regressor)
    if held is not None:
        C = sp.diags((~held).astype(float)) @ C
    C3 = sp.kron(C, sp.eye(3), format="csr")
    return sp.hstack([sp.csr_matrix((C3.shape[0], 9 * V)), C3], format="csr")


def detached_joints(art: Articulation, faces: np.ndarray) -> np.ndarray:
    """(J,) bool: the joints regressed from mesh components apart from the main surface (the
    eyeballs: eye and eyelid joints). The exact ACAP step holds their centres: a coupled
    eyelid centre makes its eyeball a handle on the eyelid skin (session 13's partial-scan
    test, before the eyeballs had ACAP tethers: eyeballs 63 mm off that way, 13 mm held)."""
    detached = detached_vertices(faces, art.skin_weights.shape[0]).astype(float)
    return (abs(sp.csr_matrix(art.regressor)) @ detached) > 0


def _with_centre_terms(H, g, Jd, Jt, G, w, r, P, Z=None):
    """The Gauss-Newton system of ``H`` (holding the joint centres fixed) completed with
    the centres' path (J = Jd + Jt G P, :func:`_rest_jacobian`): (operator, its diagonal,
    gradient, Z^T operator Z (m, m) for a coarse basis ``Z`` (12V, m) or None). The added
    terms are low rank (3J columns), so they stay factored: H + B G P + P^T G^T B^T + P^T K P
    with B = Jd^T W Jt (12V, 3J) and K = G^T Jt^T W Jt G (3J, 3J)."""
    WJt = sp.diags(w) @ Jt
    B = (Jd.T @ WJt).tocsr()
    K = G.T @ (Jt.T @ WJt).toarray() @ G
    BT, PT = B.T.tocsr(), P.T.tocsr()
    g = g + PT @ (G.T @ (Jt.T @ (w * r)))
    used = np.unique(P.indices)
    Pu = P[:, used].T.toarray()                                            # (n used, 3J)
    diagonal = H.diagonal()
    diagonal[used] += 2 * ((B[used] @ G) * Pu).sum(1) + ((Pu @ K) * Pu).sum(1)

    def matvec(v):
        c = P @ v
        return H @ v + B @ (G @ c) + PT @ (G.T @ (BT @ v) + K @ c)

    E = None
    if Z is not None:
        PZ, ZBG = (P @ Z).toarray(), (Z.T @ B).toarray() @ G
        E = (Z.T @ (H @ Z)).toarray() + ZBG @ PZ + PZ.T @ ZBG.T + PZ.T @ K @ PZ
    return spla.LinearOperator(H.shape, matvec=matvec, dtype=np.float64), diagonal, g, E


def _add_tangent_lock(H, g, x, anchor, weight):
    """H, g of the [A, X-bar] system plus weight * |(I - n n^T)(X-bar - x_anchor)|^2 per vertex."""
    V = len(x)
    x_anchor, n = anchor
    P = np.eye(3)[None] - n[:, :, None] * n[:, None, :]                    # (V, 3, 3) tangent projectors
    P[~n.any(1)] = 0.0                                                     # zero normal: vertex not locked
    idx = 9 * V + 3 * np.arange(V)[:, None] + np.arange(3)                 # (V, 3) X-bar unknowns
    rr = np.broadcast_to(idx[:, :, None], (V, 3, 3)).ravel()
    cc = np.broadcast_to(idx[:, None, :], (V, 3, 3)).ravel()
    H = H + sp.csr_matrix((weight * P.ravel(), (rr, cc)), shape=H.shape)
    g = g.copy()
    g[9 * V:] += weight * np.einsum("vij,vj->vi", P, x - x_anchor).ravel()
    return H, g


def _check_template(model) -> None:
    """Registration deforms a linear template with plain LBS (the artist model, as in the
    paper); a trained model's VAE decoders and pose-space deformation have no place in it."""
    learned = [name for name in ("shape_decoder", "expression_decoder", "pose_correctives")
               if getattr(model, name, None) is not None]
    if learned:
        raise ValueError(f"register_scan deforms the artist template, but model {model.name!r} has "
                         f"learned layers ({', '.join(learned)}); pass ghum_dr.load({model.family + '-artist'!r}).")


def _edge_length(vertices, edges) -> float:
    return float(np.mean(np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)))


# ---------------------------------------------------------------------------------------
def register_scan(scan: Scan, model, kind: str = "body", landmarks: Landmarks | None = None,
                  rest_prior: np.ndarray | None = None, config: RegisterConfig | None = None,
                  units: str = "m", init: dict | None = None, progress: bool = False) -> Registration:
    """Register ``model``'s template (GHUM or GHUML) to ``scan``.

    kind: "body", "head", "hand_l" or "hand_r" (close-ups register only that region's
    data; the rest follows the pose prior). landmarks: optional :class:`Landmarks`.
    rest_prior: (V, 3) subject rest shape for posed scans (supp. 1.2; sets the ACAP
    reference and an L2 pull of weight ``config.rest_prior``). init: optional dict with
    "theta", "translation", "beta_b" to skip the yaw search. Returns a :class:`Registration`.
    """
    config = config or RegisterConfig()
    _check_template(model)
    start = time.perf_counter()
    scan, scan_report = prepare_scan(scan, kind=kind, units=units)
    prob = _Problem(model, scan, kind, landmarks, config)
    basis = np.asarray(model.arrays["shape_basis"], np.float64).reshape(model.n_shape, -1, 3)
    mean = np.asarray(model.rest_vertices, np.float64)
    history: list = []
    timings = {}
    n_all = prob.n_dofs + 3

    def rest_of(beta):
        return mean + np.tensordot(beta, basis, axes=1)

    # Stage 1: root orientation and translation (and a first pose from landmarks)
    t0 = time.perf_counter()
    stage1_rest = rest_of if rest_prior is None else (lambda b: rest_prior)
    if init is not None:
        starts = [(0.0, np.asarray(init["theta"], float).copy(), np.asarray(init["translation"], float).copy())]
        beta0 = np.asarray(init.get("beta_b", np.zeros(model.n_shape)), float).copy()
    else:
        starts = _initial_alignment(prob, stage1_rest, np.zeros(model.n_shape), history)
        beta0 = np.zeros(model.n_shape)
    timings["align_s"] = time.perf_counter() - t0

    # Stage 2: pose (+ shape space) fit, from the best config.param_starts starts (the
    # stage-1 score cannot always tell which articulated start ends in the right minimum)
    t0 = time.perf_counter()
    gates = np.geomspace(config.gate_start, config.gate_end, max(config.param_iterations, 1))
    free = np.arange(n_all)
    all_landmarks = prob.landmarks
    best = None
    n_starts = max(config.param_starts, 1)
    if init is None and kind != "body" and len(prob.landmarks) < 4:
        n_starts = max(n_starts, config.closeup_starts)
        init_kind = "principal axes (no landmarks)"
        warnings.warn(f"register_scan: {kind} close-up with {len(prob.landmarks)} landmarks: started from the "
                      f"scan's principal axes (8 rigid starts per finger pose, the best {n_starts} fitted articulated), "
                      "which can confuse symmetric poses; supply landmarks if the result is wrong.",
                      stacklevel=2)
    elif init is None:
        init_kind = "landmarks" if len(prob.landmarks) >= 4 else "yaw starts (no landmarks)"
    else:
        init_kind = "given"
    rest_fn, shape_basis = (rest_of, basis) if rest_prior is None else (stage1_rest, None)

    for k, (_, theta, translation) in enumerate(starts[:n_starts]):
        prob.landmarks = all_landmarks
        dropped = drop_landmark_outliers(prob, prob.art.pose(stage1_rest(beta0), theta, translation))
        theta, translation, beta = _lm_pose(prob, rest_fn, theta, translation, beta0, free, config.param_iterations,
                                            lambda it: gates[it], True, shape_basis, history, "param")
        score = _truncated_chamfer(prob, prob.art.pose(stage1_rest(beta), theta, translation), config.gate_end)
        history.append({"stage": "param_start", "start": k, "chamfer": score})
        if best is None or score < best[0]:
            best = (score, theta, translation, beta, prob.landmarks, dropped)
    _, theta, translation, beta, prob.landmarks, n_dropped = best
    x0 = rest_of(beta) if rest_prior is None else np.asarray(rest_prior, np.float64)
    timings["param_s"] = time.perf_counter() - t0
    acap_free = free
    if kind == "body" and config.hand_restart_iterations > 0:
        t0 = time.perf_counter()
        theta = _restart_hands(prob, x0, theta, translation, beta, history)
        n_dropped += sum(h["dropped"] for h in history if h["stage"] == "finger_landmarks")
        # the fingers the restarts chose stay: with the rest shape deforming under them, the
        # ACAP rounds' pose updates traded middle-joint for knuckle flexion (fists 15 deg open)
        fingers = np.concatenate([model.skeleton.group_dofs(f"hand_{side}") for side in "lr"])
        acap_free = np.setdiff1d(free, fingers)
        timings["hands_s"] = time.perf_counter() - t0

    # Stage 3: free-form ACAP rounds alternated with pose updates
    t0 = time.perf_counter()
    prob.landmark_scale = config.landmark_weight * config.landmark_late
    ell2 = _edge_length(x0, mesh_edges(model.quads)) ** 2
    w4, w5, w6 = config.acap_weights
    acap = ACAP(x0, template_edges(x0, prob.faces, model.quads), weights=(w4 * ell2, w5, w6 * ell2))
    z = ACAP.identity(x0)
    A, rest = acap.split(z)
    anchor = None
    coarse_basis = bone_affine_basis(prob.art.skin_joints, prob.art.skin_weights, x0)
    for k in range(config.acap_rounds):
        step = min(k, len(config.acap_stiffness) - 1)
        final = step == len(config.acap_stiffness) - 1      # the rounds at the last stiffness
        stiffness = config.acap_stiffness[step]
        if kind != "body":
            stiffness = max(stiffness, config.closeup_stiffness_floor)
        last = k == config.acap_rounds - 1
        ids = prob.sample(None if last else config.sample_points)
        posed = prob.art.pose(rest, theta, translation)
        rows = prob.icp_rows(posed, ids, config.gate_end, True, config.final_reverse_weight if final else None)
        if final and anchor is None:
            locked = ~(model.hand_l_mask | model.hand_r_mask)
            anchor = (rest.copy(), vertex_normals(rest, prob.faces) * locked[:, None])
        z = _acap_step(prob, acap, z, posed, rows, stiffness, rest_prior, anchor if final else None,
                       coarse_basis)
        A, rest = acap.split(z)
        history.append({"stage": "acap", "iteration": k, "stiffness": stiffness,
                        "acap_energy": acap.energy(z), "n_rows": int(len(rows[0]))})
        theta, translation, _ = _lm_pose(prob, lambda b: rest, theta, translation, beta, acap_free,
                                         config.acap_pose_iterations, lambda it: config.gate_end, True, None,
                                         history, "acap_pose")
    timings["acap_s"] = time.perf_counter() - t0
    posed = prob.art.pose(rest, theta, translation)
    uncovered = _check_coverage(prob, posed, init_kind)
    timings["total_s"] = time.perf_counter() - start
    return Registration(posed.vertices, rest.copy(), theta, translation, beta, A.copy(), model.family, history,
                        {"timings": timings, "scan": scan_report, "kind": kind,
                         "n_landmarks": len(prob.landmarks), "n_landmarks_dropped": n_dropped,
                         "init": init_kind, "uncovered_fraction": uncovered})


def _check_coverage(prob: _Problem, posed: Posed, init_kind: str) -> float:
    """Fraction of the scan's points farther than ``OUTLIER_DISTANCE`` from the registered
    mesh (the metrics' ``outlier_fraction``); warns with a :class:`RegistrationWarning`
    above ``config.max_uncovered``. A registration that converged covers its scan; one
    that did not leaves a limb, or the whole body turned, off it."""
    uncovered = float(np.mean(prob.index.query(prob.scan.points, posed.vertices).distance >= OUTLIER_DISTANCE))
    if uncovered > prob.config.max_uncovered:
        advice = ("It was started without landmarks: supply them (capture_landmarks, which renders a scan without "
                  "colour in grey) or an init pose." if init_kind.startswith(("yaw", "principal"))
                  else "Check the landmarks, or crop what is not the body out of the scan.")
        warnings.warn(f"register_scan: {100 * uncovered:.1f}% of the {prob.kind} scan's points lie more than "
                      f"{100 * OUTLIER_DISTANCE:.0f} cm from the registered template (a converged registration "
                      f"of a scan of a person alone leaves at most {100 * prob.config.max_uncovered:.0f}%): it "
                      f"has probably failed, or the scan holds more than the person (drapery, a pedestal, other "
                      f"objects). {advice}", RegistrationWarning, stacklevel=3)
    return uncovered


def _initial_alignment(prob: _Problem, rest_fn, beta, history):
    """Root rotation, translation and (with landmarks) a first pose. With >= 4 landmarks:
    the rigid (Kabsch) alignment of the rest-pose landmarks to the targets, turned by 0,
    90, 180, -90 degrees about the vertical, each followed by the robust landmark-only
    articulated pose (:func:`_landmark_pose`), plus the rigid Kabsch start unposed;
    otherwise 4 root yaw starts. Each start is refined by rigid LM on the ICP terms.
    Returns [(truncated Chamfer, theta, translation)] best first."""
    from scipy.spatial.transform import Rotation

    c = prob.config
    s = prob.model.skeleton
    root_dofs = np.flatnonzero(s.dof_joint == 0)
    zero = np.zeros(s.n_dofs)
    rest = rest_fn(beta)
    posed0 = prob.art.pose(rest, zero, np.zeros(3))
    starts = []
    if len(prob.landmarks) >= 4:
        source = _landmark_points(prob, posed0)
        target = np.concatenate([y for _, _, y in prob.landmarks.surface] + [e[1] for e in prob.landmarks.joints]
                                ).reshape(-1, 3)
        R = _kabsch(source, target)
        frame = prob.art.frames[0]
        base = Rotation.from_matrix(frame.T @ R @ frame)
        # Kabsch on landmarks of a strongly posed body (crouch, twist) can be far off in
        # yaw: also start from it turned about the vertical by +-90 and 180 degrees
        up = frame.T @ np.array([0.0, 1.0, 0.0])
        for yaw in (0.0, 0.5 * np.pi, np.pi, -0.5 * np.pi):
            theta = zero.copy()
            theta[root_dofs] = (Rotation.from_rotvec(yaw * up) * base).as_euler("XYZ")
            starts.append((theta, True))
        starts.append((starts[0][0], False))   # the rigid start alone: landmark noise can bend a mild pose wrongly
    elif prob.kind != "body":
        # a close-up without landmarks (MediaPipe often finds no hand in renders of a lone
        # hand): the region's principal axes matched to the scan's, under every sign /
        # minor-axis-order ambiguity, refined by rigid ICP; the best start wins below
        frame = prob.art.frames[0]
        candidates = []
        for hand in _closeup_hand_poses(prob):
            posed_hand = prob.art.pose(rest, hand, np.zeros(3))
            area = _vertex_areas(posed_hand.vertices, prob.faces)[prob.region]
            for R in _principal_axis_rotations(posed_hand.vertices[prob.region], prob.scan.points, area):
                theta = hand.copy()
                theta[root_dofs] = Rotation.from_matrix(frame.T @ R @ frame).as_euler("XYZ")
                candidates.append(theta)
        starts = [(theta, False) for theta in _screen_starts(prob, rest, candidates, CLOSEUP_RIGID_STARTS)]
    else:
        axes = prob.art.dof_axes(posed0)[root_dofs]
        yaw_dof = root_dofs[np.argmax(np.abs(axes[:, 1]))]
        sign = np.sign(axes[np.argmax(np.abs(axes[:, 1])), 1])
        for yaw in (0.0, 0.5 * np.pi, np.pi, -0.5 * np.pi):
            theta = zero.copy()
            theta[yaw_dof] = yaw * sign
            starts.append((theta, False))
    free = np.concatenate([root_dofs, s.n_dofs + np.arange(3)])
    best = []
    for theta, articulated in starts:
        theta = np.clip(theta, prob.lower, prob.upper)
        posed = prob.art.pose(rest, theta, np.zeros(3))
        if len(prob.landmarks) >= 4:
            translation = (target - _landmark_points(prob, posed)).mean(0)
            if articulated:
                theta, translation = _landmark_pose(prob, rest, theta, translation)
        elif prob.kind != "body":
            translation = _to_scan_centroid(prob, posed)
        else:  # measured on close-ups only; a body without landmarks keeps the vertex centroid
            translation = prob.scan.points.mean(0) - posed.vertices.mean(0)
        theta, translation, _ = _lm_pose(prob, rest_fn, theta, translation, beta, free, c.init_iterations,
                                         lambda it: c.gate_start * 2, False, None, [], "align")
        cost = _truncated_chamfer(prob, prob.art.pose(rest, theta, translation), c.gate_start)
        history.append({"stage": "align", "root_deg": np.degrees(theta[root_dofs]).round(1).tolist(),
                        "cost": float(cost)})
        best.append((cost, theta, translation))
    return sorted(best, key=lambda entry: entry[0])


def _landmark_pose(prob: _Problem, rest, theta, translation, iterations: int = 20):
    """Articulated pose from the landmarks alone (robust, under joint limits): LM over all
    angles and the translation on Geman-McClure-reweighted landmark residuals (scale
    annealed 0.5 m -> ``config.landmark_robust``) plus an L2 pull of the non-root angles to zero
    (``config.landmark_pose_prior``, m^2 / rad^2). Gives the ICP stages a start near the
    right limb configuration, which rigid alignment alone does not for posed bodies."""
    c = prob.config
    free = np.arange(prob.n_dofs + 3)
    prior = np.zeros(len(free))
    prior[prob._prior_dofs()] = c.landmark_pose_prior
    lam = 1e-2
    # the robust scale is annealed: a limb far from its landmarks (a crouch started from
    # the straight rest pose is 0.5 m off) must pull before outliers are down-weighted
    scales = np.geomspace(0.5, c.landmark_robust, iterations)

    def cost_of(posed, th, w):
        r = prob.landmark_residuals(posed).reshape(-1, 3)
        return float(np.sum(w * (r ** 2).sum(1)) + np.sum(prior[:prob.n_dofs] * th ** 2))

    for it in range(iterations):
        posed = prob.art.pose(rest, theta, translation)
        r = prob.landmark_residuals(posed)
        w = _geman_mcclure(np.linalg.norm(r.reshape(-1, 3), axis=1), scales[it])
        J = _landmark_jacobian(prob, posed, rest, free, None)
        W = np.repeat(w, 3)
        H = J.T @ (W[:, None] * J) + np.diag(prior)
        g = J.T @ (W * r) + prior * np.concatenate([theta, translation])
        cost = cost_of(posed, theta, w)
        for _ in range(6):
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), g)
            t_new, tr_new, _ = _apply(theta, translation, None, free, step, len(free), prob)
            if cost_of(prob.art.pose(rest, t_new, tr_new), t_new, w) < cost:
                theta, translation, lam = t_new, tr_new, max(lam / 3, 1e-6)
                break
            lam *= 10
    return theta, translation


def drop_landmark_outliers(prob: _Problem, posed: Posed) -> int:
    """Remove landmarks farther than ``config.landmark_outlier`` (and 3x the median) from
    the aligned model: mis-detections (a hand on the wrong side, a swapped knee) would
    otherwise pull the ICP stages into a wrong minimum. Returns how many were dropped."""
    if not len(prob.landmarks):
        return 0
    r = np.linalg.norm(prob.landmark_residuals(posed).reshape(-1, 3), axis=1)
    keep = r <= max(prob.config.landmark_outlier, 3 * float(np.median(r)))
    prob.landmarks = prob.landmarks.subset(keep)
    return int((~keep).sum())


def _landmark_points(prob: _Problem, posed: Posed) -> np.ndarray:
    """(L, 3) model positions of the landmarks (surface first, then joints) on ``posed``."""
    pts = [np.einsum("c,cd->d", b, posed.vertices[prob.faces[t]]) for t, b, _ in prob.landmarks.surface]
    pts += [_joint_point(posed.joints, e) for e in prob.landmarks.joints]
    return np.asarray(pts).reshape(-1, 3) + prob.landmarks.offset_points(posed)


CLOSEUP_RIGID_STARTS = 16  # close-up starts (finger pose x axis candidate) refined by rigid LM, after screening


def _restart_hands(prob: _Problem, rest: np.ndarray, theta, translation, beta, history) -> np.ndarray:
    """Finger and wrist angles of a body scan's hands: the stage-2 hand as it is, or
    refined by LM on the fingers, wrist and forearm twist (gate annealed 4 cm ->
    ``gate_end``; the other landmarks stay in the fit), or one of the hand-pose library's gestures
    (``ghum_dr.prior.hand_poses``) on that refined wrist, refined the same way, whichever
    has the lowest hand-region truncated Chamfer. The gestures are screened unfitted by
    that score and the best ``config.hand_restart_starts`` refined.

    Articulated ICP from straight fingers rarely curls them (the scan's fingers lie beyond
    the gate, or a curled finger takes its neighbour's place); MediaPipe often finds no
    hand in a full-body render, and the hands it finds in fists and grasps are often wrong
    (on 3 world bodies whose hands it found, the restarts took the hand error from 6.4 /
    5.8 / 8.6 to 3.8 / 5.5 / 1.9 mm). A wrist that stage 2 left turned misranks the
    gestures: screened on the refined wrist, GHUM's noise-free s000_01 pinch went from
    10.2 to 1.4 mm (the small world's crouch s001_01 lost: its left hand 2.5 -> 43.6 mm;
    docs/registration_history.md, session 9).

    The hand's finger landmarks stay out of these fits: MediaPipe's fingers in a fist
    were 2-11 cm off on GHUM's noise-free s000_02 and pulled every candidate open. After
    the choice, those farther than ``config.finger_landmark_gate`` from it are dropped from
    ``prob.landmarks`` (history: stage "finger_landmarks"). Returns theta (n_dofs,)."""
    c, skeleton = prob.config, prob.model.skeleton
    gates = np.geomspace(0.04, c.gate_end, c.hand_restart_iterations)
    for side in "lr":
        dofs = skeleton.group_dofs(f"hand_{side}")
        wrist = [skeleton.names.index(f"{n}_{side}") for n in ("forearm", "wrist")]
        fit_dofs = np.concatenate([np.flatnonzero(np.isin(skeleton.dof_joint, wrist)), dofs])
        mask = prob.model.hand_l_mask if side == "l" else prob.model.hand_r_mask

        def score(th):
            return _region_chamfer(prob, prob.art.pose(rest, th, translation), mask, c.gate_end)

        def refine(start):
            return _lm_pose(prob, lambda b: rest, start, translation, beta, fit_dofs,
                            c.hand_restart_iterations, lambda it: gates[it], True)[0]

        everything = prob.landmarks
        on_fingers = _finger_landmarks(prob, side)
        prob.landmarks = everything.subset(~on_fingers)   # MediaPipe's fingers in a fist are often far off
        refined = refine(theta)
        scored = [(score(theta), "stage 2", theta), (score(refined), "stage 2 refined", refined)]
        screened = []
        for name, gesture in _library_hand_poses(prob, side).items():
            start = refined.copy()      # on the refined wrist: a turned one misranks the gestures
            start[dofs] = gesture[dofs]
            screened.append((score(start), name, start))
        for _, name, start in sorted(screened, key=lambda entry: entry[0])[:c.hand_restart_starts]:
            fitted = refine(start)
            scored.append((score(fitted), name, fitted))
        for value, name, _ in scored:
            history.append({"stage": "hand_restart", "side": side, "start": name, "chamfer": value})
        theta = min(scored, key=lambda entry: entry[0])[2]
        prob.landmarks = everything
        dropped = drop_finger_landmarks(prob, prob.art.pose(rest, theta, translation), on_fingers)
        history.append({"stage": "finger_landmarks", "side": side, "kept": int(on_fingers.sum()) - dropped,
                        "dropped": dropped})
    return theta


def _finger_landmarks(prob: _Problem, side: str) -> np.ndarray:
    """(L,) bool: the landmarks on hand ``side``'s fingers (joint landmarks of its finger
    joints, surface landmarks on its region; the wrist is not a finger joint)."""
    skeleton = prob.model.skeleton
    fingers = np.unique(skeleton.dof_joint[skeleton.group_dofs(f"hand_{side}")])
    mask = prob.model.hand_l_mask if side == "l" else prob.model.hand_r_mask
    surface = [bool(mask[prob.faces[t]].all()) for t, _, _ in prob.landmarks.surface]
    joints = [entry[0] in fingers or (len(entry) == 4 and entry[2] in fingers) for entry in prob.landmarks.joints]
    return np.array(surface + joints, bool)


def drop_finger_landmarks(prob: _Problem, posed: Posed, on_fingers: np.ndarray) -> int:
    """Drop the finger landmarks (``on_fingers`` (L,) bool) farther than
    ``config.finger_landmark_gate`` from ``posed``; returns how many."""
    far = np.linalg.norm(prob.landmark_residuals(posed).reshape(-1, 3), axis=1) > prob.config.finger_landmark_gate
    drop = on_fingers & far
    prob.landmarks = prob.landmarks.subset(~drop)
    return int(drop.sum())


def _region_chamfer(prob: _Problem, posed: Posed, mask: np.ndarray, gate: float) -> float:
    """:func:`_truncated_chamfer` of one template region (a hand): its vertices to the scan
    (hidden ones, see :meth:`_Problem.hidden`, count 0), and the scan points within
    ``gate`` of its bounding box to the whole template's surface."""
    vertices = posed.vertices[mask]
    lo, hi = vertices.min(0) - gate, vertices.max(0) + gate
    near = np.flatnonzero(((prob.scan.points >= lo) & (prob.scan.points <= hi)).all(1))
    d_rev, nearest = prob.scan_tree.query(vertices)
    d_rev = np.where(prob.hidden(vertices, nearest), 0.0, np.minimum(d_rev, gate))
    d_fwd = np.minimum(prob.index.query(prob.scan.points[near], posed.vertices).distance, gate) if len(near) else np.zeros(1)
    return float(np.mean(d_fwd ** 2) + np.mean(d_rev ** 2))


def _closeup_hand_poses(prob: _Problem) -> list:
    """Start poses (n_dofs,) for a close-up without landmarks: a hand in each gesture of the
    hand-pose library (``ghum_dr.prior.hand_poses``: from straight fingers, articulated ICP
    often puts a curled finger into its neighbour's place), a head in the rest pose."""
    if prob.kind not in ("hand_l", "hand_r"):
        return [np.zeros(prob.n_dofs)]
    return list(_library_hand_poses(prob, prob.kind[-1]).values())


def _library_hand_poses(prob: _Problem, side: str) -> dict:
    """{gesture name: theta (n_dofs,)} of the hand-pose library (``ghum_dr.prior.hand_poses``)
    on hand ``side`` ('l' / 'r'), other angles zero, inside the joint limits."""
    from ghum_dr.prior.hand_poses import POSES
    from ghum_dr.world.poses import gesture_pose

    return {name: np.clip(gesture_pose(name, side, skeleton=prob.model.skeleton), prob.lower, prob.upper)
            for name in POSES}


def _screen_starts(prob: _Problem, rest: np.ndarray, thetas: list, keep: int) -> list:
    """The ``keep`` poses of ``thetas`` whose region, moved onto the scan's centroid, has the
    lowest truncated Chamfer (at ``gate_start``): a cheap ranking before rigid LM."""
    if len(thetas) <= keep:
        return list(thetas)
    scores = []
    for theta in thetas:
        theta = np.clip(theta, prob.lower, prob.upper)
        posed = prob.art.pose(rest, theta, np.zeros(3))
        shift = _to_scan_centroid(prob, posed)      # a translation only moves the posed mesh
        moved = dataclasses.replace(posed, vertices=posed.vertices + shift, joints=posed.joints + shift,
                                    translation=shift)
        scores.append(_truncated_chamfer(prob, moved, prob.config.gate_start))
    return [thetas[i] for i in np.argsort(scores)[:keep]]


def _to_scan_centroid(prob: _Problem, posed: Posed) -> np.ndarray:
    """(3,) translation taking the area-weighted centroid of the region's surface onto the
    scan's (area-uniform) point centroid."""
    area = _vertex_areas(posed.vertices, prob.faces)[prob.region]
    return prob.scan.points.mean(0) - np.average(posed.vertices[prob.region], axis=0, weights=area)


def _vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,) a third of the area of the triangles around each vertex (m^2)."""
    corners = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    return np.bincount(faces.ravel(), np.repeat(area / 3, 3), minlength=len(vertices))


def _principal_axis_rotations(source: np.ndarray, target: np.ndarray, source_weights=None) -> list:
    """Rotations (3, 3) taking the principal axes of ``source`` points (N, 3) onto those of
    ``target`` (M, 3): the 4 proper sign choices, for the two orders of the minor axes
    (their spread is often similar: a fist, a head) = 8 candidates.

    source_weights: (N,) e.g. vertex areas, so that a template whose vertices are denser
    in places (GHUM's fingertips) has the axes of its surface, like the area-uniform scan
    points; unweighted, GHUM's hand axes were off by 60-180 deg on a world close-up."""
    def axes(points, weights):
        _, vectors = np.linalg.eigh(np.cov(points.T, aweights=weights))
        return vectors[:, ::-1]                      # columns: major, middle, minor

    a, b = axes(source, source_weights), axes(target, None)
    out = []
    for order in ((0, 1, 2), (0, 2, 1)):
        for s0, s1 in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            signs = np.array([s0, s1, 1.0])
            bb = b[:, order] * signs
            if np.linalg.det(bb @ a.T) < 0:
                bb[:, 2] *= -1
            out.append(bb @ a.T)
    return out


def _kabsch(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rotation R (3, 3) minimising sum ||R (s - s_mean) - (t - t_mean)||^2."""
    a, b = source - source.mean(0), target - target.mean(0)
    u, _, vt = np.linalg.svd(b.T @ a)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1, 1, d]) @ vt


def _truncated_chamfer(prob: _Problem, posed: Posed, gate: float) -> float:
    """Mean squared distance, truncated at ``gate``, scan -> template and template region ->
    scan: a score of a start that does not depend on how many correspondences pass a gate."""
    ids = prob.sample(prob.config.sample_points)
    d_fwd = np.minimum(cKDTree(posed.vertices).query(prob.scan.points[ids])[0], gate)
    d_rev = np.minimum(prob.scan_tree.query(posed.vertices[prob.region])[0], gate)
    return float(np.mean(d_fwd ** 2) + np.mean(d_rev ** 2))
