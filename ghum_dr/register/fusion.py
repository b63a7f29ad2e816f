"""A subject's full-body rest shape from its neutral scans, and posed scans registered to it
(supplementary sections 1.1 and 1.2).

Rest-shape fusion (supp. eq. 7) registers one shared rest shape X-bar(A, b) to all neutral
scans of a subject at once — the body and any head / hand close-ups — each with its own
pose theta^d, translation t^d:

    min_{A, b, {theta^d}}  sum_d w_d E_d(X*^d(X-bar, theta^d), Y^d)  +  s E_s(X-bar(A, b))
                           + w_o E_o(c(X-bar))  +  sum_d p_d |theta^d|^2
    subject to  c_root(X-bar) = c_root(template),  c_i(X-bar) = S c_m(i)(X-bar)

E_d: the point-to-plane ICP terms of :mod:`ghum_dr.register.register` (both directions,
gated, robust weights; per scan normalised by its total weight, so a close-up counts as
much as the body and dominates the region it shows at higher resolution); E_s: the ACAP
energy (eqs. 4-6) about the body registration's shape-space fit; E_o: bone directions
(eq. 8, :mod:`ghum_dr.register.rest_skeleton`); p_d: the weak L2 on close-up poses (their
unseen regions have no data and stay near neutral); the hard constraints by an augmented
Lagrangian (:class:`ghum_dr.register.rest_skeleton.AugmentedLagrangian`).

Solver (block coordinate descent, as in the paper's registration): the body scan is first
registered alone (:func:`ghum_dr.register.register_scan`; its rest shape starts X-bar);
each close-up is aligned from the body's pose (translation ICP, then root + translation,
then all angles, X-bar fixed); then ``rounds`` times: Gauss-Newton steps on z = [A, X-bar]
(the ACAP energy measured from the body's registered rest shape, ``FusionConfig.acap_reference``)
with all scans' data rows in one sparse system (posing is affine in X-bar at fixed bone
transforms) plus the augmented-Lagrangian terms, multipliers updated after each step; then
an LM pose update per scan. Deviation from eq. 7 as written: the Gauss-Newton step holds
each scan's bone transforms fixed (the joint centres' dependence on X-bar enters only
through the next pose update), like the single-scan ACAP step.

Posed scans (supp. 1.2): :func:`register_posed` = ``register_scan(rest_prior=X-bar)``, an
L2 pull of the rest shape towards the subject's fused rest shape, which is also the ACAP
reference. :func:`register_subject` runs both for one subject of a scan world.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ghum_dr.register.acap import ACAP, mesh_edges, template_edges
from ghum_dr.register.register import (Landmarks, RegisterConfig, Registration, _icp_scale, _lm_pose, _Problem,
                                       register_scan)
from ghum_dr.register.rest_skeleton import AugmentedLagrangian, RestSkeleton
from ghum_dr.register.scan import Scan, prepare_scan
from ghum_dr.register.solver import bone_affine_basis, solve_spd

KINDS = ("body", "head", "hand_l", "hand_r")


@dataclasses.dataclass
class SubjectScan:
    """One neutral scan of a subject: ``scan``, its ``kind`` (body, head, hand_l, hand_r),
    optional :class:`Landmarks` and a ``name`` (keys :attr:`RestShape.poses`)."""

    scan: Scan
    kind: str = "body"
    landmarks: Landmarks | None = None
    name: str = ""


@dataclasses.dataclass
class FusionConfig:
    """Fusion settings. Weights are relative to each scan's mean squared ICP residual (m^2)."""

    rounds: int = 3                      # shape steps + pose updates
    acap_stiffness: tuple = (0.05, 0.02, 0.01)   # s per round: stiffer than the body registration's last
                                         # rounds (1e-5, with their tangent lock); fusing at 1e-4 gave GHUML
                                         # s000 a better rest body but a worse head and worse posed
                                         # registrations (docs/registration_history.md, session 12)
    acap_reference: str = "body"         # what the ACAP energy measures X-bar against: "body", the neutral
                                         # body's registered rest shape (the close-ups add to it), or
                                         # "shape_space", its stage-2 shape-space fit (the paper's template
                                         # prior; at these stiffnesses it pulls the registered detail back
                                         # out: GHUM s000 rest body 2.62 -> 3.14 mm, "body" 2.66; session 15)
    bone_weight: float = 1e-3            # w_o of eq. 8
    closeup_pose_prior: float = 1e-6     # p_d on a close-up's non-root angles, per rad^2
    neutral_pose_prior: float = 1e-3     # the same on the neutral body scan (its registration and
                                         # the fusion's pose updates): a neutral scan stands in the
                                         # template's rest pose, and angles no data fixes (eyes, eyelids,
                                         # scapulae, fingers; up to 23 deg with RegisterConfig's 1e-8)
                                         # bend the rest shape instead; so do small hip and spine angles
                                         # (2.4 deg at 1e-5) that trade against the shape space. Small
                                         # world, 3 subjects (s001 / s002 / s000), X-bar error
                                         # 10.6 / 7.6 / 4.7 mm (1e-8), 8.6 / 5.0 / 4.2 (1e-5),
                                         # 4.8 / 5.2 / 3.3 (1e-3). Per rad^2, relative to the mean
                                         # ICP residual^2: 1 deg costs what 0.55 mm rms of ICP does, so
                                         # lower it for neutral scans that stand visibly away from
                                         # the template's rest pose
    penalty: float = 1.0                 # initial augmented-Lagrangian mu (per m^2)
    al_steps: int = 2                    # shape steps (each followed by a multiplier update) per round
    pose_iterations: int = 2             # LM iterations per scan per round
    align_iterations: int = 6            # close-up alignment: rigid, then articulated LM iterations
    closeup_gate: float = 0.004          # close-ups whose median point-to-surface distance stays above (m) are left out
    scan_weights: dict = dataclasses.field(default_factory=lambda: {k: 1.0 for k in KINDS})
    rest_prior: float = 0.1              # posed scans: L2 pull to X-bar (RegisterConfig.rest_prior);
                                         # 6 posed small-world bodies, mean vertex error: 10.4 mm
                                         # without, 7.5 at 0.1, 7.8 at 0.3, 7.9 at 1 (0.1 best on each)
    register: RegisterConfig = dataclasses.field(default_factory=RegisterConfig)


@dataclasses.dataclass
class RestShape:
    """A subject's fused rest shape: vertices (V, 3) X-bar in the template topology, joints
    (J, 3) C X-bar, affine (V, 3, 3) the A_i, reference (V, 3) the ACAP reference x0,
    poses {scan name: {"kind", "theta" (n_dofs,), "translation" (3,)}} of the neutral scans,
    model name, history (per step: energies, constraint violation), report (timings,
    final violation in metres)."""

    vertices: np.ndarray
    joints: np.ndarray
    affine: np.ndarray
    reference: np.ndarray
    poses: dict
    model: str                  # the template family ("ghum" or "ghuml")
    history: list
    report: dict

    def posed(self, model, name: str) -> np.ndarray:
        """(V, 3) the rest shape posed like neutral scan ``name``."""
        from ghum_dr.register.articulation import Articulation

        p = self.poses[name]
        return Articulation(model).pose(self.vertices, np.asarray(p["theta"]), np.asarray(p["translation"])).vertices

    def save(self, path) -> str:
        """Write ``rest_shape.npz`` (atomic): arrays + poses/history/report as JSON."""
        from ghum_dr.io import atomic_path, commit

        path, tmp = atomic_path(path)
        meta = {"poses": {k: {"kind": v["kind"], "theta": np.asarray(v["theta"]).tolist(),
                              "translation": np.asarray(v["translation"]).tolist()} for k, v in self.poses.items()},
                "history": self.history, "report": self.report}
        with open(tmp, "wb") as f:
            np.savez(f, vertices=self.vertices, joints=self.joints, affine=self.affine.astype(np.float32),
                     reference=self.reference, model=np.array(self.model), meta=np.array(json.dumps(meta)))
        return commit(tmp, path)

    @classmethod
    def load(cls, path) -> "RestShape":
        with np.load(path) as f:
            meta = json.loads(str(f["meta"]))
            poses = {k: {"kind": v["kind"], "theta": np.array(v["theta"]), "translation": np.array(v["translation"])}
                     for k, v in meta["poses"].items()}
            return cls(f["vertices"], f["joints"], f["affine"].astype(np.float64), f["reference"], poses,
                       str(f["model"]), meta["history"], meta["report"])


class FusionError(ValueError):
    """The neutral scans cannot be fused (no body scan, unknown kind, ...)."""


# ---------------------------------------------------------------------------------------
class ShapeSystem:
    """Eq. 7's energy in z = [A (9V), X-bar (3V)] at fixed poses and correspondences:

        E(z) = sum_d sum_r W_r (J_r x + k_r)^2 + s E_acap(z) + w_o E_o(x)   (+ AL terms)

    blocks: per scan (J (R, 3V) sparse, k (R,), W (R,)) — the data residuals are affine in x
    at fixed bone transforms. :meth:`gradient` is what the Gauss-Newton steps use (tested
    against finite differences of :meth:`lagrangian`)."""

    def __init__(self, acap: ACAP, skeleton: RestSkeleton, blocks: list, stiffness: float, bone_weight: float,
                 constraints: AugmentedLagrangian | None = None, coarse_basis: sp.csr_matrix | None = None):
        self.acap, self.skeleton, self.blocks = acap, skeleton, blocks
        self.coarse_basis = coarse_basis  # (12V, m) for the solver's coarse level (:mod:`ghum_dr.register.solver`)
        self.stiffness, self.bone_weight, self.constraints = stiffness, bone_weight, constraints
        self.last_violation = None       # |h| (m) after the last step of :meth:`solve`
        V = acap.n_vertices
        self._embed = sp.hstack([sp.csr_matrix((3 * V, 9 * V)), sp.identity(3 * V, format="csr")]).T.tocsr()

    def data_energy(self, z: np.ndarray) -> float:
        x = self.acap.split(z)[1].ravel()
        return float(sum(np.sum(W * (J @ x + k) ** 2) for J, k, W in self.blocks))

    def energy(self, z: np.ndarray) -> float:
        """Data + ACAP + bone-direction energy (m^2, relative units)."""
        x = self.acap.split(z)[1]
        return (self.data_energy(z) + self.stiffness * self.acap.energy(z)
                + self.bone_weight * self.skeleton.bone_energy(x))

    def lagrangian(self, z: np.ndarray) -> float:
        """:meth:`energy` + lam . h + mu / 2 |h|^2."""
        extra = self.constraints.value(self.acap.split(z)[1].ravel()) if self.constraints else 0.0
        return self.energy(z) + extra

    def gradient(self, z: np.ndarray) -> np.ndarray:
        """d lagrangian / dz (12V,)."""
        x = self.acap.split(z)[1].ravel()
        g = 2 * self.stiffness * (self.acap.jacobian(z).T @ self.acap.residuals(z))
        gx = sum((2 * (J.T @ (W * (J @ x + k))) for J, k, W in self.blocks), np.zeros(len(x)))
        Jo = self.skeleton.bone_jacobian
        gx += 2 * self.bone_weight * (Jo.T @ (Jo @ x))
        if self.constraints is not None:
            gx += self.constraints.gradient(x)
        g[len(g) - len(x):] += gx
        return g

    def hessian(self, z: np.ndarray) -> sp.csr_matrix:
        """Gauss-Newton Hessian of :meth:`lagrangian` at z (12V, 12V) sparse."""
        V = self.acap.n_vertices
        Ja = self.acap.jacobian(z)
        Hx = 2 * self.bone_weight * (self.skeleton.bone_jacobian.T @ self.skeleton.bone_jacobian)
        for J, _, W in self.blocks:
            Hx = Hx + 2 * (J.T @ sp.diags(W) @ J)
        if self.constraints is not None:
            Hx = Hx + self.constraints.hessian()
        E = self._embed
        H = 2 * self.stiffness * (Ja.T @ Ja) + E @ Hx @ E.T
        return (H + sp.diags(np.full(12 * V, 1e-12 * H.diagonal().max()))).tocsr()

    def solve(self, z: np.ndarray, steps: int) -> np.ndarray:
        """``steps`` Gauss-Newton steps from z, each followed by a multiplier update; returns
        the new z. Each step is solved by two-level conjugate gradients to a relative
        residual of 1e-8 (the direct solve's step to ~1e-7; on GHUML 2-3x faster than
        SuperLU)."""
        for _ in range(steps):
            z = z + solve_spd(self.hessian(z), -self.gradient(z), rtol=1e-8, maxiter=10000,
                              coarse=self.coarse_basis)
            if self.constraints is not None:
                self.last_violation = self.constraints.update(self.acap.split(z)[1].ravel())
        return z


def data_block(prob: _Problem, posed, rows, weight: float) -> tuple:
    """One scan's ICP rows as an affine map of the rest vertices: (J (R, 3V), k (R,), W (R,))
    with residual = J x + k at the current bone transforms (posed = M x + o)."""
    V = len(posed.vertices)
    M, o = prob.art.linear_map(posed)
    vid, bary, normal, target, w = rows
    coef = np.einsum("rc,rd,rcde->rce", bary, normal, M[vid])              # (R, 3 corners, 3)
    R = len(vid)
    J = sp.csr_matrix((coef.ravel(), (np.repeat(np.arange(R), 9), (vid[:, :, None] * 3 + np.arange(3)).ravel())),
                      shape=(R, 3 * V))
    k = np.einsum("rc,rd,rcd->r", bary, normal, o[vid]) - (normal * target).sum(1)
    return J, k, weight * w / _icp_scale(rows)


# ---------------------------------------------------------------------------------------
def register_neutral(scan: Scan, model, landmarks: Landmarks | None = None,
                     config: FusionConfig | None = None) -> Registration:
    """:func:`register_scan` of a subject's neutral body scan, the start of
    :func:`fuse_rest_shape`: its angles held near the rest pose
    (``config.neutral_pose_prior``)."""
    config = config or FusionConfig()
    return register_scan(scan, model, kind="body", landmarks=landmarks,
                         config=dataclasses.replace(config.register, pose_prior=config.neutral_pose_prior))


def fuse_rest_shape(scans: list, model, config: FusionConfig | None = None,
                    body_registration: Registration | None = None) -> RestShape:
    """Fuse a subject's neutral scans into one rest shape (supp. 1.1; module docstring).

    scans: list of :class:`SubjectScan`, at least one of kind "body" (the first body scan
    starts the rest shape and the poses); scans in metres. body_registration: that first
    body scan's :func:`register_scan` result, when already computed. Returns a
    :class:`RestShape` whose rest joints satisfy the root and symmetry constraints.
    """
    config = config or FusionConfig()
    if config.acap_reference not in ("body", "shape_space"):
        raise FusionError(f"FusionConfig.acap_reference {config.acap_reference!r}: expected 'body' or 'shape_space'.")
    start = time.perf_counter()
    scans = _checked(scans)
    body = next(s for s in scans if s.kind == "body")
    if body_registration is None:
        body_registration = register_neutral(body.scan, model, body.landmarks, config)
    timings = {"body_registration_s": body_registration.report.get("timings", {}).get("total_s")}
    t0 = time.perf_counter()
    skeleton = RestSkeleton.of(model)
    # gauge: move X-bar so its root joint sits at the template root, the poses follow exactly
    shift = skeleton.template_joints[0] - skeleton.joints(body_registration.rest_vertices)[0]
    rest = body_registration.rest_vertices + shift
    if config.acap_reference == "body":
        reference, affine = rest.copy(), np.tile(np.eye(3), (model.n_vertices, 1, 1))
    else:
        basis = np.asarray(model.arrays["shape_basis"], np.float64).reshape(model.n_shape, -1, 3)
        reference = np.asarray(model.rest_vertices, np.float64) + np.tensordot(body_registration.beta_b, basis, axes=1)
        affine = body_registration.affine
    problems, poses = [], []
    for s in scans:
        cfg = dataclasses.replace(config.register, pose_prior=config.neutral_pose_prior if s.kind == "body"
                                  else config.closeup_pose_prior)
        clean, _ = prepare_scan(s.scan, kind=s.kind)
        prob = _Problem(model, clean, s.kind, s.landmarks if s.kind == "body" else None, cfg)
        prob.landmark_scale = cfg.landmark_weight * cfg.landmark_late
        problems.append(prob)
        poses.append([body_registration.theta.copy(), body_registration.translation - shift])
    dropped = {}
    for i, (prob, pose, s) in enumerate(zip(problems, poses, scans)):
        if s is not body:
            pose[:] = _align_closeup(prob, rest, *pose, config)
            fit = _median_distance(prob, prob.art.pose(rest, *pose))
            if fit > config.closeup_gate:      # the close-up did not lock on: leave it out
                dropped[s.name or f"{s.kind}_{i}"] = fit
    keep = [i for i, s in enumerate(scans) if (s.name or f"{s.kind}_{i}") not in dropped]
    scans, problems, poses = [scans[i] for i in keep], [problems[i] for i in keep], [poses[i] for i in keep]
    timings["align_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    acap = ACAP(reference, template_edges(reference, model.faces, model.quads),
                weights=_acap_weights(reference, model, config.register))
    z = np.concatenate([affine.reshape(-1), rest.ravel()])
    coarse_basis = bone_affine_basis(problems[0].art.skin_joints, problems[0].art.skin_weights, reference)
    constraints = AugmentedLagrangian(skeleton.constraint_matrix, skeleton.constraint_target, config.penalty)
    history = [{"stage": "start", **skeleton.violation(rest)}]
    gate = config.register.gate_end
    zero_beta = np.zeros(model.n_shape)
    free = np.arange(model.skeleton.n_dofs + 3)
    for k in range(config.rounds):
        stiffness = config.acap_stiffness[min(k, len(config.acap_stiffness) - 1)]
        last = k == config.rounds - 1
        blocks = []
        for prob, (theta, translation), s in zip(problems, poses, scans):
            posed = prob.art.pose(rest, theta, translation)
            rows = prob.icp_rows(posed, prob.sample(None if last else config.register.sample_points), gate, True)
            blocks.append(data_block(prob, posed, rows, config.scan_weights.get(s.kind, 1.0)))
        system = ShapeSystem(acap, skeleton, blocks, stiffness, config.bone_weight, constraints, coarse_basis)
        z = system.solve(z, config.al_steps)
        norm = system.last_violation
        constraints.adapt(norm)
        rest = acap.split(z)[1]
        history.append({"stage": "shape", "round": k, "stiffness": stiffness, "energy": system.energy(z),
                        "data": system.data_energy(z), "bone": skeleton.bone_energy(rest),
                        "constraint_norm_m": norm, "penalty": constraints.penalty,
                        "multiplier_norm": float(np.linalg.norm(constraints.multipliers)),
                        **skeleton.violation(rest)})
        for prob, pose in zip(problems, poses):
            pose[:] = _lm_pose(prob, lambda b: rest, pose[0], pose[1], zero_beta, free, config.pose_iterations,
                               lambda it: gate, True, None, history, "fusion_pose")[:2]
    timings["fusion_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - start
    names = [s.name or f"{s.kind}_{i}" for i, s in zip(keep, scans)]
    return RestShape(rest.copy(), skeleton.joints(rest), acap.split(z)[0].copy(), reference,
                     {n: {"kind": s.kind, "theta": p[0], "translation": p[1]} for n, s, p in zip(names, scans, poses)},
                     model.family, history, {"timings": timings, "violation": skeleton.violation(rest),
                                           "n_scans": len(scans), "kinds": [s.kind for s in scans],
                                           "dropped_closeups_median_m": dropped})


def _checked(scans) -> list:
    scans = list(scans)
    for s in scans:
        if not isinstance(s, SubjectScan):
            raise FusionError(f"fuse_rest_shape takes SubjectScan entries, got {type(s).__name__}.")
        if s.kind not in KINDS:
            raise FusionError(f"scan {s.name!r}: unknown kind {s.kind!r}; expected one of {KINDS}.")
    if not any(s.kind == "body" for s in scans):
        raise FusionError("rest-shape fusion needs a neutral body scan (close-ups alone leave the rest of the "
                          f"body unconstrained); got kinds {[s.kind for s in scans]}.")
    return scans


def _acap_weights(reference, model, register_config: RegisterConfig) -> tuple:
    """The ACAP weights of :func:`register_scan` (eqs. 4, 6 scaled by the mean edge length^2)."""
    edges = mesh_edges(model.quads)
    ell2 = float(np.mean(np.linalg.norm(reference[edges[:, 0]] - reference[edges[:, 1]], axis=1))) ** 2
    w4, w5, w6 = register_config.acap_weights
    return (w4 * ell2, w5, w6 * ell2)


def _median_distance(prob: _Problem, posed) -> float:
    """Median distance (m) from (up to 5000 of) the scan's points to the posed mesh surface."""
    return float(np.median(prob.index.query(prob.scan.points[prob.sample(5000)], posed.vertices).distance))


def _align_closeup(prob: _Problem, rest, theta, translation, config: FusionConfig):
    """A close-up's pose from the body's: translation ICP of the scanned region (the scan is
    offset from the body scan), then LM on root + translation, then on all angles."""
    region = np.flatnonzero(prob.region)
    tree = cKDTree(prob.scan.points)
    translation = translation.copy()
    for _ in range(10):
        posed = prob.art.pose(rest, theta, translation).vertices[region]
        d, nn = tree.query(posed)
        near = d < max(np.median(d) * 3, 0.01)
        translation += (prob.scan.points[nn[near]] - posed[near]).mean(0)
    s = prob.model.skeleton
    rigid = np.concatenate([np.flatnonzero(s.dof_joint == 0), s.n_dofs + np.arange(3)])
    beta = np.zeros(prob.model.n_shape)
    c = prob.config
    gates = np.geomspace(c.gate_start / 2, c.gate_end, config.align_iterations)
    theta, translation, _ = _lm_pose(prob, lambda b: rest, theta, translation, beta, rigid, config.align_iterations,
                                     lambda it: gates[it], lambda it: it > 0, None, [], "fusion_align")
    theta, translation, _ = _lm_pose(prob, lambda b: rest, theta, translation, beta, np.arange(s.n_dofs + 3),
                                     config.align_iterations, lambda it: gates[it], True, None, [], "fusion_align")
    return theta, translation


# ---------------------------------------------------------------------------------------
def register_posed(scan: Scan, model, rest: RestShape, kind: str = "body", landmarks: Landmarks | None = None,
                   config: FusionConfig | None = None) -> Registration:
    """Register a posed scan of the subject (supp. 1.2): :func:`register_scan` with the fused
    rest shape as ACAP reference and an L2 pull of weight ``config.rest_prior`` towards it."""
    config = config or FusionConfig()
    if rest.model != model.family:
        raise FusionError(f"rest shape is for {rest.model!r}, the model is {model.family!r} ({model.name!r}).")
    return register_scan(scan, model, kind=kind, landmarks=landmarks, rest_prior=rest.vertices,
                         config=dataclasses.replace(config.register, rest_prior=config.rest_prior))


def register_subject(world, subject: int, model, config: FusionConfig | None = None, landmarks=None,
                     closeup_pose_kinds=("neutral",), out=None, progress: bool = False) -> dict:
    """Fuse the rest shape of world ``subject`` from its neutral scans, then register its
    other scans with the pull towards it.

    world: a :class:`ghum_dr.world.World`. landmarks: callable(item) -> Landmarks | None
    (default none). closeup_pose_kinds: which close-ups join the fusion (``"neutral"``;
    ``"gesture"`` hands can too: their finger poses are per-scan unknowns, but the shared
    rest shape then also absorbs their skinning differences). out: folder for
    ``s<subject>_rest_shape.npz`` and ``<item id>/`` registrations (save_registration, with
    ground-truth metrics); with ``out``, a rest shape or registration already there is
    reused (resumable). Returns {"rest": RestShape, "registrations": {id: Registration or
    None when reused}}.
    """
    from tqdm import tqdm

    from ghum_dr.register.output import save_registration

    config = config or FusionConfig()
    landmarks = landmarks or (lambda item: None)
    items = [i for i in world.items if i.subject == subject]
    if not items:
        raise FusionError(f"subject {subject} has no items in {world}.")
    neutral = [i for i in items if (i.kind == "body" and i.pose_kind == "neutral")
               or (i.kind != "body" and i.pose_kind in closeup_pose_kinds)]
    out = Path(out) if out is not None else None
    rest_path = out / f"s{subject:03d}_rest_shape.npz" if out is not None else None
    if rest_path is not None and rest_path.is_file():
        rest = RestShape.load(rest_path)
    else:
        scans = [SubjectScan(_world_scan(i), i.kind, landmarks(i), i.id) for i in neutral]
        rest = fuse_rest_shape(scans, model, config)
        if rest_path is not None:
            rest.save(rest_path)
    registrations = {}
    for item in tqdm([i for i in items if i not in neutral], disable=not progress, desc=f"subject {subject}"):
        if out is not None and (out / item.id / "registration.npz").is_file():
            registrations[item.id] = None
            continue
        reg = register_posed(_world_scan(item), model, rest, kind=item.kind, landmarks=landmarks(item), config=config)
        registrations[item.id] = reg
        if out is not None:
            truth = item.load_truth()
            save_registration(out / item.id, reg, model, item.load_scan().points,
                              truth.ghum_vertices if model.family == "ghum" else truth.ghuml_vertices,
                              extra={"item": item.id, "subject": subject, "kind": item.kind,
                                     "pose_kind": item.pose_kind, "rest_prior": config.rest_prior,
                                     "fused_from": sorted(rest.poses)})
    return {"rest": rest, "registrations": registrations}


def run_fusion_command(args, model) -> int:
    """``ghum-dr register --world DIR --subject-fusion``: :func:`register_subject` for each
    subject of the world (``--split``; ``--limit`` counts subjects here), landmarks detected
    (or reused) per item as in the batch mode, everything under ``--out``; resumable."""
    from ghum_dr.register.cli import detect_landmarks
    from ghum_dr.world import World

    world = World.open(args.world)
    subjects = sorted({i.subject for i in world.items_in(split=args.split)})[:args.limit]

    def landmarks(item):
        return detect_landmarks(_world_scan(item), args, model, args.out / item.id, item.kind, item.scan_path)

    for subject in subjects:
        result = register_subject(world, subject, model, landmarks=landmarks,
                                  closeup_pose_kinds=tuple(args.fusion_closeups), out=args.out,
                                  progress=not args.quiet)
        if not args.quiet:
            v = result["rest"].report["violation"]
            print(f"subject {subject}: rest shape from {sorted(result['rest'].poses)} (root {1e3 * v['root_m']:.4f} mm, "
                  f"symmetry {1e3 * v['symmetry_m']:.4f} mm), {len(result['registrations'])} posed scans -> {args.out}")
    return 0


def _world_scan(item) -> Scan:
    s = item.load_scan()
    return Scan(s.points, s.normals, s.colors, s.faces)
