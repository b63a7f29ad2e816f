"""Pose estimator (sec. 3.3): per-item theta by L-BFGS-B, joint limits as box constraints.

For a batch of B target meshes (B, V, 3) with data filters (B, V), minimises the sum over
items of each item's eq. (4) error (mean distance over its kept vertices) with respect to
theta (B, n_dofs) within the anatomical limits, the root translation (B, 3) and, where
asked, the latents. Items are independent, so one L-BFGS-B run over the stacked variables
optimises them all; gradients come from Dr.Jit through the model.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import minimize

import drjit as dr
from ghum_dr.model_drjit import Float, Params, _aligned_float
from ghum_dr.train.losses import _vertex_norms

FIELDS = ("theta", "translation", "beta_b", "beta_f")


@dataclasses.dataclass
class PoseFit:
    params: Params          # numpy, (B, ...)
    errors: np.ndarray      # (B,) eq. (4) error per item, metres
    iterations: int


def item_weights(masks: np.ndarray) -> Float:
    """(B*V,) 1 / (kept vertices of the item) on kept vertices, 0 elsewhere."""
    masks = np.asarray(masks, np.float64)
    w = masks / np.maximum(masks.sum(axis=1, keepdims=True), 1)
    return _aligned_float(w.ravel())


def per_item_errors(model, params: Params, targets: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """(B,) eq. (4) error of each item, metres (numpy, no gradients)."""
    diff = model(params).vertices.numpy() - targets
    d = np.linalg.norm(diff, axis=-1)
    return (d * masks).sum(axis=1) / np.maximum(masks.sum(axis=1), 1)


def estimate_poses(model, targets: np.ndarray, masks: np.ndarray, init: Params,
                   free=("theta", "translation"), iterations: int = 60,
                   global_iterations: int = 15, beta_bound: float = 5.0,
                   theta_free: np.ndarray | None = None, loss_scale: float = 1e3) -> PoseFit:
    """Fit ``free`` fields of ``init`` (numpy Params, B rows) to ``targets`` (B, V, 3).

    A first L-BFGS-B run moves only the root (rotation and translation), a second all of
    ``free``. theta_free: indices of the theta DOFs that may move (default all); the others
    stay at ``init`` (bounds pinned to their value). loss_scale multiplies the squared
    error (m^2): L-BFGS-B stops on an absolute gradient tolerance, so sub-millimetre fits
    need a larger scale (1e6: mm^2). Returns the fitted numpy Params and
    per-item errors.
    """
    targets = np.asarray(targets, np.float64)
    target = _aligned_float(targets.ravel())
    weights = item_weights(masks)
    params = init.numpy()
    lower, upper = model.joint_limits
    if theta_free is not None:  # pinned DOFs: per-item bounds equal to the initial value
        pinned = np.setdiff1d(np.arange(len(lower)), np.asarray(theta_free, int))
        lower, upper = np.tile(lower, (params.batch_size, 1)), np.tile(upper, (params.batch_size, 1))
        lower[:, pinned] = upper[:, pinned] = params.theta[:, pinned]
    root = np.flatnonzero(model.skeleton.dof_joint == 0)
    total = 0
    stages = [("translation", "theta_root"), tuple(free)] if global_iterations else [tuple(free)]
    for stage, its in zip(stages, [global_iterations, iterations][-len(stages):]):
        params, n = _run(model, params, target, weights, stage, its, lower, upper, root, beta_bound, loss_scale)
        total += n
    return PoseFit(params, per_item_errors(model, params, targets, masks), total)


def _run(model, params: Params, target, weights, free, iterations, lower, upper, root, beta_bound,
         loss_scale=1e3):
    batch = params.batch_size
    blocks = []  # (field, column index or None) packed in order
    for f in free:
        if f == "theta_root":
            blocks.append(("theta", root))
        else:
            blocks.append((f, None))
    shapes = [(batch, len(cols)) if cols is not None else getattr(params, f).shape for f, cols in blocks]
    sizes = [int(np.prod(s)) for s in shapes]

    def unpack(x):
        p = params.numpy()
        offset = 0
        for (f, cols), shape, n in zip(blocks, shapes, sizes):
            value = x[offset:offset + n].reshape(shape)
            if cols is None:
                setattr(p, f, value)
            else:
                getattr(p, f)[:, cols] = value
            offset += n
        return p

    def objective(x):
        p = unpack(x).to_drjit()
        fields = {f: getattr(p, f) for f in FIELDS}
        for f in {f for f, _ in blocks}:
            dr.enable_grad(fields[f])
        out = model(Params(*(fields[f] for f in FIELDS)))
        d = out.vertices.array - target
        loss = dr.sum(_vertex_norms(d) * weights) if ROBUST else loss_scale * dr.sum(_squared(d) * weights)
        dr.backward(loss)
        grads = []
        for (f, cols), shape in zip(blocks, shapes):
            g = dr.grad(fields[f]).numpy().reshape(getattr(params, f).shape)
            grads.append((g if cols is None else g[:, cols]).ravel())
        return float(loss.numpy()[0]), np.concatenate(grads).astype(np.float64)

    x0, bounds = [], []
    for (f, cols), shape in zip(blocks, shapes):
        value = getattr(params, f) if cols is None else getattr(params, f)[:, cols]
        x0.append(np.asarray(value, np.float64).ravel())
        if f == "theta":
            lo, hi = (lower, upper) if cols is None else (lower[..., cols], upper[..., cols])
            lo, hi = (np.broadcast_to(b, (batch, np.shape(b)[-1])).ravel() for b in (lo, hi))
            bounds += list(zip(lo, hi))
        elif f.startswith("beta"):
            bounds += [(-beta_bound, beta_bound)] * int(np.prod(shape))
        else:
            bounds += [(None, None)] * int(np.prod(shape))
    x0 = np.clip(np.concatenate(x0), [b[0] if b[0] is not None else -np.inf for b in bounds],
                 [b[1] if b[1] is not None else np.inf for b in bounds])
    result = minimize(objective, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                      options={"maxiter": iterations, "maxcor": 20})
    return unpack(result.x), int(result.nit)


ROBUST = False


def _squared(diff: Float) -> Float:
    from ghum_dr.model_drjit import Array3f, UInt32
    d = dr.gather(Array3f, diff, dr.arange(UInt32, dr.width(diff) // 3), mode=dr.ReduceMode.Direct)
    return dr.squared_norm(d)
