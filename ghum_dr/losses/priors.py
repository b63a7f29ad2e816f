"""Pose and shape regularisers: joint-limit penalty, latent norm, and pose priors.

Pose priors share the :class:`PosePrior` interface (``nll(theta) -> mi.Float``, ``name``):
:class:`GaussianPosePrior` (independent Gaussians per DOF) and :class:`FlowPosePrior` (the
normalizing-flow kinematic prior of ``ghum_dr.prior``). All functions take Dr.Jit ``TensorXf`` (B, D) inputs,
sum over the batch (each body's gradient is independent of B) and return a width-1
``mi.Float``.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ghum_dr import backend  # noqa: F401
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

from ghum_dr.scenes.body import to_jit  # noqa: E402


def _jit_float(array) -> "mi.Float":
    """numpy -> a Dr.Jit-owned (aligned) flat float32 ``mi.Float`` copy."""
    return to_jit(np.asarray(array, np.float32))

DEFAULT_STD_FRACTION = 0.25


def _rows(x, name):
    if not isinstance(x, mi.TensorXf) or len(x.shape) != 2:
        raise ValueError(f"{name} must be a TensorXf of shape (B, D), got {type(x).__name__}"
                         f"{tuple(x.shape) if hasattr(x, 'shape') else ''}.")
    return tuple(x.shape)


def _tiled(values, batch):
    return _jit_float(np.tile(np.asarray(values, np.float64), batch))


def joint_limit_penalty(theta, lower, upper) -> "mi.Float":
    """Squared excess over box limits: ``sum_b,d max(lower_d - theta, 0)^2 + max(theta - upper_d, 0)^2``.

    theta: TensorXf (B, D) radians. lower, upper: (D,) radians (numpy; +-inf = unbounded),
    e.g. ``model.joint_limits``. Units rad^2; 0 inside the limits, C1 at the bounds.
    """
    b, d = _rows(theta, "theta")
    lo, hi = (np.asarray(v, np.float64) for v in (lower, upper))
    if lo.shape != (d,) or hi.shape != (d,):
        raise ValueError(f"lower/upper must have shape ({d},), got {lo.shape}, {hi.shape}.")
    if np.any(lo > hi):
        raise ValueError("lower must be <= upper.")
    big = 1e6  # finite stand-in for unbounded sides (float32-safe, never reached)
    lo_j, hi_j = _tiled(np.clip(lo, -big, big), b), _tiled(np.clip(hi, -big, big), b)
    x = theta.array
    below, above = dr.maximum(lo_j - x, 0.0), dr.maximum(x - hi_j, 0.0)
    return dr.sum(below * below + above * above)


def latent_norm(beta) -> "mi.Float":
    """Squared norm of shape / expression latents, ``sum_b,k beta_bk^2``.

    beta: TensorXf (B, K) (``beta_b`` or ``beta_f``; unit-variance latents, so this is twice
    the negative log-density of a standard normal, minus a constant).
    """
    _rows(beta, "beta")
    return dr.sum(beta.array * beta.array)


@runtime_checkable
class PosePrior(Protocol):
    """A pose prior: ``nll(theta TensorXf (B, D)) -> mi.Float`` (summed over the batch;
    negative log-likelihood up to a constant, differentiable) and a ``name``."""

    name: str

    def nll(self, theta) -> "mi.Float":
        ...


class GaussianPosePrior:
    """Independent Gaussians per rotation DOF around the rest A-pose (theta = 0).

    skeleton: :class:`ghum_dr.kinematics.Skeleton` (``model.skeleton``).
    std_fraction: std of DOF d = ``std_fraction * min(upper_d - lower_d, pi)``, radians
    (default 0.25: a quarter of the range of motion, so the limits sit ~2-4 std away).
    exclude_root: the root's 3 rotations (global orientation) get no prior (default).
    dofs: optional subset of theta indices to constrain (e.g. ``skeleton.group_dofs('body')``).

    ``nll(theta) = 0.5 sum_b sum_d w_d (theta_bd / std_d)^2`` with w_d = 0 for excluded
    DOFs (dimensionless). Attributes: ``std`` (D,), ``weight`` (D,) 0/1, ``name``.
    """

    def __init__(self, skeleton, std_fraction: float = DEFAULT_STD_FRACTION, exclude_root=True,
                 dofs=None):
        if not float(std_fraction) > 0:
            raise ValueError(f"std_fraction must be > 0, got {std_fraction}.")
        span = np.minimum(np.asarray(skeleton.upper) - np.asarray(skeleton.lower), np.pi)
        self.n_dofs = int(skeleton.n_dofs)
        self.std = float(std_fraction) * np.maximum(span, 1e-3)
        weight = np.ones(self.n_dofs)
        if exclude_root:
            weight[np.asarray(skeleton.dof_joint) == 0] = 0.0
        if dofs is not None:
            keep = np.zeros(self.n_dofs, bool)
            keep[np.asarray(dofs, np.int64)] = True
            weight[~keep] = 0.0
        self.weight = weight
        self.std_fraction = float(std_fraction)
        self.name = f"gaussian(std={self.std_fraction:g} range)"
        self._cache = {}

    def nll(self, theta) -> "mi.Float":
        b, d = _rows(theta, "theta")
        if d != self.n_dofs:
            raise ValueError(f"theta has {d} DOFs; the prior was built for {self.n_dofs}.")
        if b not in self._cache:
            self._cache[b] = _tiled(0.5 * self.weight / self.std ** 2, b)
        x = theta.array
        return dr.sum(self._cache[b] * x * x)


class FlowPosePrior:
    """The normalizing-flow kinematic prior (``ghum_dr.prior``) behind the PosePrior interface.

    kinematic: a :class:`ghum_dr.prior.KinematicPrior` (default: the shipped flows, via
    ``ghum_dr.prior.load_kinematic_prior``). ``nll(theta TensorXf (B, 121))`` = the body and
    hand flows' negative log-densities (nats, from the 48 body + 2 x 25 hand angles) plus the
    ambient Gaussian over face and fixed body angles; the root rotation gets no prior. For
    latent-space fitting, ``kinematic`` also gives ``decode_dr`` / ``encode``.
    """

    def __init__(self, kinematic=None):
        if kinematic is None:
            from ghum_dr.prior.kinematic import load_kinematic_prior

            kinematic = load_kinematic_prior()
        self.kinematic = kinematic
        self.n_dofs = int(kinematic.skeleton.n_dofs)
        self.name = kinematic.name

    def nll(self, theta) -> "mi.Float":
        b, d = _rows(theta, "theta")
        if d != self.n_dofs:
            raise ValueError(f"theta has {d} DOFs; the prior was built for {self.n_dofs}.")
        return self.kinematic.nll(theta)
