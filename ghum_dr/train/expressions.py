"""Facial expression data by un-posing the head (sec. 3.2): articulation first, then residual.

A head example is a posed mesh X* (V, 3) of a subject whose rest shape X~ (V, 3) is known
(metres, model topology). :func:`unpose_expressions` fits the articulated head motion
first -- the DOFs of :data:`HEAD_JOINTS` (neck, head, jaw, eyelids, eyes), with the root
and every other joint held at the item's pose -- by the pose estimator (L-BFGS-B under the
joint limits, Dr.Jit gradients) on the head region, with no expression (beta_f = 0). The
residual is then mapped back to the rest frame by inverse linear blend skinning: with
A_v = sum_k w_vk R_jk the blended rotation of vertex v, X*_v - X(theta)_v = A_v r_v, so

    r_v = A_v^-1 (X*_v - X(theta)_v)          (metres, rest frame)

is the expression displacement on the face region (``expression_vertices``) -- the data
of the expression VAE/PCA. :func:`world_expression_items` makes such examples with the
scan world's own generator (its subjects, expression poses and MakeHuman face units, no
range scanning: the ground truth is what training uses).
"""
from __future__ import annotations

import dataclasses

import numpy as np
from tqdm import tqdm

from ghum_dr.kinematics import forward_kinematics
from ghum_dr.model_drjit import GhumModel, Params
from ghum_dr.train.data import DataError, region_mask
from ghum_dr.train.pose_estimator import estimate_poses

HEAD_JOINTS = ("neck_upper", "head", "jaw", "eyelid_l", "eyelid_r", "eye_l", "eye_r")
# L-BFGS-B stages: the neck and head move many vertices far, the eyes and eyelids a few a
# little (a condition number L-BFGS-B alone crawls through), so they are fitted in turn,
# then together.
STAGES = (("neck_upper", "head"), ("jaw", "eyelid_l", "eyelid_r", "eye_l", "eye_r"), HEAD_JOINTS)
DECODER_PREFIXES = ("shape_decoder_", "expression_decoder_")


def head_dofs(skeleton, joints=HEAD_JOINTS) -> np.ndarray:
    """theta indices of the DOFs of ``joints`` (default :data:`HEAD_JOINTS`, the articulated
    head motion)."""
    joints = [skeleton.index(n) for n in joints]
    return np.flatnonzero(np.isin(skeleton.dof_joint, joints))


# ---------------------------------------------------------------------- examples

@dataclasses.dataclass
class ExpressionItems:
    """M head examples in a model's topology (numpy, metres).

    targets (M, V, 3) posed meshes; rest {subject: (V, 3)} neutral rest shapes; subjects
    (M,); splits (M,) "train"|"test"; theta (M, n_dofs) the generating pose (radians);
    translation (M, 3); true_offsets (M, V, 3) the face-unit offsets applied in the rest
    frame (the expression part of the truth); ids.
    """

    targets: np.ndarray
    rest: dict
    subjects: np.ndarray
    splits: np.ndarray
    theta: np.ndarray
    translation: np.ndarray
    true_offsets: np.ndarray
    ids: list

    def subset(self, split) -> "ExpressionItems":
        idx = np.flatnonzero(np.isin(self.splits, np.atleast_1d(split)))
        keep = {int(s) for s in self.subjects[idx]}
        return ExpressionItems(self.targets[idx], {s: r for s, r in self.rest.items() if s in keep},
                               self.subjects[idx], self.splits[idx], self.theta[idx],
                               self.translation[idx], self.true_offsets[idx], [self.ids[i] for i in idx])


def world_expression_items(models: dict, subject_splits: dict, per_subject: int, seed: int = 0,
                           world_seed: int = 0, progress: bool = True) -> dict:
    """Expression heads of scan-world subjects, in each model's topology.

    models: name -> model (GHUM and/or GHUML). subject_splits: world subject index ->
    "train"|"test" (subjects of the world with seed ``world_seed``: the same people as in
    that world). per_subject: expressions per subject, each drawn like the world's
    "expression" items (random neck/head/face angles and 2-5 face units) from its own
    generator (world_seed, subject, 1000 + seed * per_subject + k), disjoint from the world's
    item streams. Returns name -> :class:`ExpressionItems`.
    """
    from ghum_dr.train.shapes import to_model_topology
    from ghum_dr.world import generate as world

    config = world.WorldConfig(subjects=max(subject_splits) + 1, seed=world_seed,
                               val_subjects=0, test_subjects=0)
    rows = []
    for s in tqdm(sorted(subject_splits), desc="expression heads", disable=not progress):
        subject = world.make_subject(config, int(s))
        for k in range(per_subject):
            stream = 1000 + seed * per_subject + k
            rng = np.random.default_rng([world_seed, int(s), stream])
            entry = {"id": f"s{s:03d}_x{stream:05d}", "subject": int(s), "kind": "head",
                     "pose_kind": "expression", "split": subject_splits[s]}
            theta, expression, _ = world._item_pose(entry, rng, None)
            posed, _, translation, expressed = world.pose_subject(subject, theta, expression, rng)
            rows.append((entry, theta, translation, posed, subject.rest_ghum, expressed - subject.rest_ghum))
    out = {}
    for name, model in models.items():
        convert = lambda a: to_model_topology(model, np.asarray(a)[None])[0]  # noqa: E731
        rest = {}
        for entry, *_, neutral, _ in rows:
            rest.setdefault(entry["subject"], convert(neutral))
        out[name] = ExpressionItems(
            np.stack([convert(r[3]) for r in rows]), rest,
            np.array([r[0]["subject"] for r in rows]), np.array([r[0]["split"] for r in rows]),
            np.stack([r[1] for r in rows]), np.stack([r[2] for r in rows]),
            np.stack([convert(r[5]) for r in rows]), [r[0]["id"] for r in rows])
    return out


# ---------------------------------------------------------------------- un-posing

def subject_model(model: GhumModel, rest: np.ndarray, expression: dict | None = None) -> GhumModel:
    """``model``'s rig (skinning, joint regressor, PSD) on the known rest shape ``rest``
    (V, 3) m (linear shape space kept, beta_b = 0 is ``rest``). expression: arrays holding
    ``expression_basis`` (and optional ``expression_decoder_*``) to use; default ``model``'s
    own basis without its decoder (linear)."""
    rest = np.asarray(rest, np.float64)
    if rest.shape != (model.n_vertices, 3) or not np.isfinite(rest).all():
        raise DataError(f"rest shape must be finite with shape {(model.n_vertices, 3)} for model "
                        f"{model.name!r}; got {rest.shape}{'' if np.isfinite(rest).all() else ' with NaN/inf'}.")
    arrays = {k: v for k, v in model.arrays.items() if not k.startswith(DECODER_PREFIXES)}
    arrays["vertices"] = rest.astype(np.float32)
    if expression is not None:
        arrays["expression_basis"] = np.asarray(expression["expression_basis"], np.float32)
        arrays.update({k: v for k, v in expression.items() if k.startswith("expression_decoder_")})
    return GhumModel(model.name, arrays, model.skeleton)


def check_items(model: GhumModel, items: ExpressionItems) -> None:
    """DataError unless ``items`` are finite meshes in ``model``'s topology."""
    expected = (model.n_vertices, 3)
    if items.targets.ndim != 3 or items.targets.shape[1:] != expected:
        raise DataError(f"expression targets have shape {items.targets.shape}; model {model.name!r} "
                        f"needs (M, {expected[0]}, 3) (wrong topology?).")
    if len(items.targets) == 0:
        raise DataError("no expression items: need at least one.")
    if not np.isfinite(items.targets).all():
        bad = np.flatnonzero(~np.isfinite(items.targets).all(axis=(1, 2)))
        raise DataError(f"expression targets of items {[items.ids[i] for i in bad[:5]]} contain NaN/inf.")
    missing = sorted({int(s) for s in items.subjects} - set(items.rest))
    if missing:
        raise DataError(f"no rest shape for subjects {missing}.")


def blended_rotations(model: GhumModel, theta: np.ndarray) -> np.ndarray:
    """(B, V, 3, 3) A_v = sum_k w_vk R_jk: the linear part of each vertex's skinning
    transform for theta (B, n_dofs) (the translation part cancels in residuals)."""
    theta = np.atleast_2d(theta)
    rot, _ = forward_kinematics(model.skeleton, theta, np.zeros((len(theta), 3)),
                                model.rest_joints(), model.joint_frames)
    joints = np.asarray(model.arrays["skin_joints"], int)
    weights = np.asarray(model.arrays["skin_weights"], np.float64)
    return np.einsum("vk,bvkij->bvij", weights, rot[:, joints])


def inverse_skin(model: GhumModel, theta: np.ndarray, posed_offsets: np.ndarray) -> np.ndarray:
    """(B, V, 3) rest-frame offsets r with A_v r_v = ``posed_offsets`` (B, V, 3), m."""
    return np.linalg.solve(blended_rotations(model, theta), posed_offsets[..., None])[..., 0]


@dataclasses.dataclass
class Unposed:
    """Result of :func:`unpose_expressions` for M items (numpy, metres / radians).

    theta (M, n_dofs) fitted poses; translation (M, 3); residuals (M, Vf, 3) rest-frame
    expression displacements on ``expression_vertices``; full_residuals (M, V, 3) the same
    on every vertex; error_before (M,) head-region mean vertex error (m) of the subject's
    neutral rest in the item's pose with the head DOFs at zero (neck, head, jaw, eyes,
    eyelids unmoved), error_articulated (M,) after fitting them (what is left for the
    expression space); face_before / face_articulated (M,) the same on the face region.
    """

    theta: np.ndarray
    translation: np.ndarray
    residuals: np.ndarray
    full_residuals: np.ndarray
    error_before: np.ndarray
    error_articulated: np.ndarray
    face_before: np.ndarray
    face_articulated: np.ndarray


def unpose_expressions(model: GhumModel, items: ExpressionItems, iterations: int = 30,
                       free_translation: bool = False, progress: bool = True) -> Unposed:
    """Fit the articulated head motion of every item, then inverse-skin the residual.

    Per subject (its known rest shape, :func:`subject_model`), one batched L-BFGS-B run
    over the theta DOFs of :func:`head_dofs` (start: zero head DOFs, the rest of the item's
    ``theta``; the root translation stays the item's unless ``free_translation``), minimising the mean vertex distance on the head
    region (``region_mask(model, "head")``) with beta_f = 0.
    """
    check_items(model, items)
    dofs = head_dofs(model.skeleton)
    head = region_mask(model, "head")
    face = np.zeros(model.n_vertices, bool)
    face[model.arrays["expression_vertices"]] = True
    m = len(items.targets)
    out = Unposed(np.zeros_like(items.theta), np.zeros((m, 3)),
                  np.zeros((m, len(model.arrays["expression_vertices"]), 3)), np.zeros_like(items.targets),
                  *(np.zeros(m) for _ in range(4)))
    for s in tqdm(sorted(set(int(s) for s in items.subjects)), desc="un-posing", disable=not progress):
        idx = np.flatnonzero(items.subjects == s)
        rig = subject_model(model, items.rest[s])
        init = rig.zero_params(len(idx)).numpy()
        init.theta = items.theta[idx].copy()
        init.theta[:, dofs] = 0.0
        init.translation = items.translation[idx].copy()
        targets = items.targets[idx]
        before = _distances(rig, init, targets)
        fit = fit_head(rig, targets, np.tile(head, (len(idx), 1)), init, iterations,
                       ("theta", "translation") if free_translation else ("theta",))
        posed = rig(fit.to_drjit()).vertices.numpy().astype(np.float64)
        rest_offsets = inverse_skin(rig, fit.theta, targets - posed)
        after = np.linalg.norm(targets - posed, axis=-1)
        out.theta[idx], out.translation[idx] = fit.theta, fit.translation
        out.full_residuals[idx] = rest_offsets
        out.residuals[idx] = rest_offsets[:, model.arrays["expression_vertices"]]
        out.error_before[idx], out.error_articulated[idx] = before[:, head].mean(1), after[:, head].mean(1)
        out.face_before[idx], out.face_articulated[idx] = before[:, face].mean(1), after[:, face].mean(1)
    return out


def fit_head(model: GhumModel, targets: np.ndarray, masks: np.ndarray, init: Params,
             iterations: int, free=("theta",), polish: int = 10):
    """:func:`estimate_poses` over the head DOFs in :data:`STAGES` (``iterations`` each),
    squared error in mm^2, then ``polish`` steps of :func:`levenberg_marquardt` on the head
    DOFs (neck_upper and head rotate about nearby centres: a long, narrow valley that
    L-BFGS-B leaves ~0.3 mm short of the minimum). Returns the numpy Params."""
    params = init
    for joints in STAGES:
        params = estimate_poses(model, targets, masks, params, free=free, iterations=iterations,
                                global_iterations=0, theta_free=head_dofs(model.skeleton, joints),
                                loss_scale=1e6).params
    return levenberg_marquardt(model, targets, masks, params, head_dofs(model.skeleton), polish)


def levenberg_marquardt(model: GhumModel, targets: np.ndarray, masks: np.ndarray, params: Params,
                        dofs: np.ndarray, steps: int, step: float = 1e-4, latents: bool = False,
                        beta_bound: float = 5.0) -> Params:
    """Projected Levenberg-Marquardt on theta[:, dofs] (and beta_f when ``latents``), per
    item, inside the joint limits (and |beta_f| <= beta_bound), for the squared distances
    on ``masks`` (B, V); the Jacobian by forward differences (``step``, rad or latent
    units), all items and variables in one batched model evaluation per step."""
    lower, upper = model.joint_limits
    params = params.numpy()
    kf = params.beta_f.shape[1] if latents else 0
    lo = np.concatenate([lower[dofs], np.full(kf, -beta_bound)])
    hi = np.concatenate([upper[dofs], np.full(kf, beta_bound)])
    x = np.concatenate([params.theta[:, dofs], params.beta_f[:, :kf]], axis=1)
    b, n = x.shape
    damping = np.full(b, 1e-3)
    rows = [np.flatnonzero(m) for m in masks]
    probes = _repeat(params, n + 1)  # per item: the current point, then one variable moved each

    def set_rows(p, values, reps):
        theta = np.repeat(params.theta, reps, axis=0)
        theta[:, dofs] = values[:, :len(dofs)]
        p.theta = theta
        if kf:
            p.beta_f = values[:, len(dofs):]
        return p

    for _ in range(steps):
        probe = np.repeat(x, n + 1, axis=0).reshape(b, n + 1, n)
        probe[:, 1 + np.arange(n), np.arange(n)] += step
        set_rows(probes, probe.reshape(b * (n + 1), n), n + 1)
        verts = model(probes.to_drjit()).vertices.numpy().astype(np.float64).reshape(b, n + 1, -1, 3)
        for i in range(b):
            kept = verts[i][:, rows[i]]  # (n + 1, kept vertices, 3)
            r = (kept[0] - targets[i, rows[i]]).ravel()
            jac = ((kept[1:] - kept[:1]).reshape(n, -1) / step).T
            jtj, g = jac.T @ jac, jac.T @ r
            for _try in range(4):  # raise the damping until the step lowers the error
                trial = np.clip(x[i] - np.linalg.solve(jtj + damping[i] * np.diag(np.diag(jtj) + 1e-12), g), lo, hi)
                one = _row_with(params, i, dofs, trial, kf)
                new = np.sum((model(one.to_drjit()).vertices.numpy()[0].astype(np.float64)[rows[i]]
                              - targets[i, rows[i]]) ** 2)
                if new <= r @ r:
                    x[i], damping[i] = trial, max(damping[i] / 3, 1e-7)
                    break
                damping[i] *= 10
    params.theta[:, dofs] = x[:, :len(dofs)]
    if kf:
        params.beta_f = x[:, len(dofs):]
    return params


def _row_with(params: Params, i: int, dofs: np.ndarray, values: np.ndarray, kf: int) -> Params:
    """Row ``i`` of ``params`` (batch 1) with theta[dofs] (and beta_f) from ``values``."""
    p = params.numpy()
    for f in ("theta", "translation", "beta_b", "beta_f"):
        setattr(p, f, getattr(p, f)[i:i + 1].copy())
    p.theta[0, dofs] = values[:len(dofs)]
    if kf:
        p.beta_f[0] = values[len(dofs):]
    return p


def _repeat(params: Params, k: int) -> Params:
    """numpy Params with every row repeated ``k`` times (rows i*k .. i*k+k-1 = row i)."""
    p = params.numpy()
    for f in ("theta", "translation", "beta_b", "beta_f"):
        setattr(p, f, np.repeat(getattr(p, f), k, axis=0))
    return p


def _distances(model: GhumModel, params: Params, targets: np.ndarray) -> np.ndarray:
    return np.linalg.norm(model(params.to_drjit()).vertices.numpy() - targets, axis=-1)


# ---------------------------------------------------------------------- evaluation

def fit_with_expression(model: GhumModel, items: ExpressionItems, expression: dict,
                        iterations: int = 60, start_theta: np.ndarray | None = None,
                        polish: int = 10, progress: bool = True) -> dict:
    """Full head fit (head DOFs + beta_f; translation the item's) of every item with the
    expression space ``expression`` (arrays: ``expression_basis`` and optional decoder) on
    each subject's known rest shape. start_theta (M, n_dofs): the articulation to start
    from (e.g. :func:`unpose_expressions`' theta; default: fit it first like un-posing).
    L-BFGS-B (``iterations``), then ``polish`` Levenberg-Marquardt steps on both. Returns {"face_mm": (M,) face-region mean vertex error, "head_mm": (M,) head-region
    error, "theta": (M, n_dofs), "beta_f": (M, Kf)}."""
    check_items(model, items)
    dofs = head_dofs(model.skeleton)
    head = region_mask(model, "head")
    face_idx = model.arrays["expression_vertices"]
    m = len(items.targets)
    kf = np.asarray(expression["expression_basis"]).shape[0]
    res = {"face_mm": np.zeros(m), "head_mm": np.zeros(m), "theta": np.zeros_like(items.theta),
           "beta_f": np.zeros((m, kf))}
    for s in tqdm(sorted(set(int(s) for s in items.subjects)), desc="expression fit", disable=not progress):
        idx = np.flatnonzero(items.subjects == s)
        rig = subject_model(model, items.rest[s], expression)
        init = rig.zero_params(len(idx)).numpy()
        init.theta = items.theta[idx].copy()
        init.theta[:, dofs] = 0.0
        init.translation = items.translation[idx].copy()
        mask = np.tile(head, (len(idx), 1))
        # articulation first (as in un-posing), then articulation and expression together
        if start_theta is None:
            first = fit_head(rig, items.targets[idx], mask, init, iterations // 2)
        else:
            first = init
            first.theta = np.asarray(start_theta, np.float64)[idx].copy()
        fit = estimate_poses(rig, items.targets[idx], mask, first,
                             free=("theta", "beta_f"), iterations=iterations,
                             global_iterations=0, theta_free=dofs, loss_scale=1e6)
        best = levenberg_marquardt(rig, items.targets[idx], mask, fit.params, dofs, polish, latents=True)
        d = _distances(rig, best, items.targets[idx])
        res["face_mm"][idx] = 1e3 * d[:, face_idx].mean(1)
        res["head_mm"][idx] = 1e3 * d[:, head].mean(1)
        res["theta"][idx], res["beta_f"][idx] = best.theta, best.beta_f
    return res


def expression_arrays(space) -> dict:
    """{"expression_basis", "expression_decoder_*"} of a VAE or (mean, basis) PCA pair
    (the arrays :func:`ghum_dr.train.assemble.model_arrays` installs)."""
    from ghum_dr.train.assemble import _parts

    _, basis, decoder = _parts(space)
    out = {"expression_basis": np.asarray(basis, np.float32)}
    if decoder is not None:
        out.update(decoder.arrays("expression_decoder"))
    return out
