"""The kinematic prior over the full 121-DOF theta: body flow + hand flow + ambient angles.

- body: a :class:`Flow` over the 48 angles of :data:`BODY_FLOW_JOINTS` (22 joints: the
  body group without the root and without :data:`ghum_dr.prior.retarget.FIXED_JOINTS`,
  which the mocap cannot observe), trained on retargeted CMU mocap;
- hands: one :class:`Flow` over the 25 angles of the left hand (15 joints), trained on
  the synthetic hand-pose set; the right hand uses it through the mirror map
  (``theta_left = mirror(theta_right)``: x angles kept, y and z negated);
- ambient: the root rotation (global orientation, no prior), the face joints (jaw,
  eyelids, eyes) and the fixed body joints stay in angle space with their limits and an
  independent Gaussian (``ambient_std_fraction`` of their range), the paper's hybrid.

``log_prob`` returns the flows' log densities per body; ``nll`` (Dr.Jit) is what fitting
adds; ``sample`` gives full theta for datasets; ``decode``/``encode`` map latents.
"""
from __future__ import annotations

from importlib import resources

import numpy as np

from ghum_dr import backend  # noqa: F401
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

from ghum_dr.prior.flow import Flow  # noqa: E402
from ghum_dr.prior.retarget import FIXED_JOINTS  # noqa: E402

BODY_ASSET = "prior_body_flow.npz"
HAND_ASSET = "prior_hand_flow.npz"
BLOCKS = ("body", "hand_l", "hand_r")


def body_flow_joints(skeleton) -> list[str]:
    """The 22 joints the body flow covers (body group, no root, no fixed joints)."""
    return [j.name for i, j in enumerate(skeleton.joints)
            if j.group == "body" and skeleton.parents[i] >= 0 and j.name not in FIXED_JOINTS]


def block_dofs(skeleton, block: str) -> np.ndarray:
    """theta indices of a flow block: 'body' (48), 'hand_l' (25) or 'hand_r' (25)."""
    if block == "body":
        names = set(body_flow_joints(skeleton))
        return np.array([d for d in range(skeleton.n_dofs)
                         if skeleton.joints[skeleton.dof_joint[d]].name in names])
    if block in ("hand_l", "hand_r"):
        return skeleton.group_dofs(block)
    raise KeyError(f"unknown block {block!r}; blocks are {BLOCKS}.")


def mirror_sign(skeleton, dofs) -> np.ndarray:
    """+1 for x angles, -1 for y / z (the mirror map of right-side angles)."""
    return np.where(skeleton.dof_axis[dofs] == 0, 1.0, -1.0)


def dof_labels(skeleton, dofs) -> list[str]:
    return [f"{skeleton.names[skeleton.dof_joint[d]]}.{'xyz'[skeleton.dof_axis[d]]}" for d in dofs]


class KinematicPrior:
    """Body and hand flows plus ambient angles over theta (B, 121) (module docstring).

    skeleton: ``model.skeleton``; body_flow, hand_flow: :class:`Flow` (hand flow over the
    left hand's 25 angles in ``skeleton.group_dofs('hand_l')`` order).
    """

    def __init__(self, skeleton, body_flow: Flow, hand_flow: Flow, ambient_std_fraction: float = 0.25):
        self.skeleton = skeleton
        self.flows = {"body": body_flow, "hand_l": hand_flow, "hand_r": hand_flow}
        self.dofs = {b: block_dofs(skeleton, b) for b in BLOCKS}
        for b in BLOCKS:
            if len(self.dofs[b]) != self.flows[b].dim:
                raise ValueError(f"{b} flow has {self.flows[b].dim} dims; the skeleton's {b} "
                                 f"block has {len(self.dofs[b])} DOFs.")
        self.sign = {"body": np.ones(len(self.dofs["body"])), "hand_l": np.ones(25),
                     "hand_r": mirror_sign(skeleton, self.dofs["hand_r"])}
        covered = np.zeros(skeleton.n_dofs, bool)
        for b in BLOCKS:
            covered[self.dofs[b]] = True
        root = skeleton.dof_joint == 0
        self.ambient = np.flatnonzero(~covered & ~root)
        span = np.minimum(skeleton.upper - skeleton.lower, np.pi)
        self.ambient_std = ambient_std_fraction * np.maximum(span[self.ambient], 1e-3)
        self.name = "flow(body 48 + hands 2x25, ambient face)"
        self._index = {}

    # -- numpy -------------------------------------------------------------------------
    def block(self, theta: np.ndarray, block: str) -> np.ndarray:
        """(B, D) the block's angles in the flow's convention (right hand mirrored)."""
        return np.atleast_2d(theta)[:, self.dofs[block]] * self.sign[block]

    def log_prob(self, theta) -> dict:
        """{block: (B,) log density (nats)} of numpy theta (B, 121) under each flow."""
        theta = np.atleast_2d(np.asarray(theta, float))
        return {b: self.flows[b].log_prob(self.block(theta, b)) for b in BLOCKS}

    def sample(self, n: int, seed: int = 0, temperature: float = 1.0, face: str = "zero") -> np.ndarray:
        """(n, 121) theta: body and both hands from the flows (independent draws), root
        rotation zero, fixed body joints zero, face 'zero' or 'uniform' within its limits."""
        s = self.skeleton
        seeds = np.random.SeedSequence(seed).spawn(4)
        theta = np.zeros((int(n), s.n_dofs))
        for b, ss in zip(BLOCKS, seeds):
            sub = int(ss.generate_state(1)[0])
            theta[:, self.dofs[b]] = self.flows[b].sample(n, sub, temperature) * self.sign[b]
        if face == "uniform":
            f = s.group_dofs("face")
            rng = np.random.default_rng(seeds[3])
            theta[:, f] = rng.uniform(s.lower[f], s.upper[f], size=(int(n), len(f)))
        elif face != "zero":
            raise ValueError(f"face must be 'zero' or 'uniform', got {face!r}.")
        return s.clamp(theta)

    def encode(self, theta, block: str) -> np.ndarray:
        """Latent z (B, D) of a block of numpy theta (B, 121)."""
        return self.flows[block].encode(self.block(theta, block))

    def decode(self, z, block: str) -> np.ndarray:
        """Block angles in theta's convention (B, D) from latents (numpy)."""
        return self.flows[block].decode(np.atleast_2d(z)) * self.sign[block]

    # -- Dr.Jit ------------------------------------------------------------------------
    def decode_dr(self, z, block: str) -> "mi.TensorXf":
        """TensorXf (B, D) latents -> (B, D) block angles (theta's convention), differentiable."""
        out = self.flows[block].decode(z)
        if block == "hand_r":
            out = out * _tensor_row(self.sign[block])
        return out

    def _gather_index(self, batch: int, dofs) -> "mi.UInt32":
        key = (batch, tuple(dofs))
        if key not in self._index:
            n = self.skeleton.n_dofs
            idx = (np.arange(batch)[:, None] * n + np.asarray(dofs)[None]).ravel()
            self._index[key] = mi.UInt32(idx.astype(np.uint32))
        return self._index[key]

    def _columns(self, theta, dofs, sign=None):
        b = theta.shape[0]
        cols = dr.gather(mi.Float, theta.array, self._gather_index(b, dofs), mode=dr.ReduceMode.Direct)
        out = mi.TensorXf(cols, (b, len(dofs)))
        return out if sign is None else out * _tensor_row(sign)

    def nll(self, theta) -> "mi.Float":
        """Negative log-likelihood of theta TensorXf (B, 121) summed over the batch: the
        flows' -log p (nats) plus the ambient Gaussian's 0.5 (x / std)^2; width-1 mi.Float."""
        b, d = theta.shape
        if d != self.skeleton.n_dofs:
            raise ValueError(f"theta has {d} DOFs; the prior was built for {self.skeleton.n_dofs}.")
        total = mi.Float(0.0)
        for blk in BLOCKS:
            x = self._columns(theta, self.dofs[blk], None if blk != "hand_r" else self.sign[blk])
            total = total - dr.sum(self.flows[blk].log_prob(x).array)
        if len(self.ambient):
            x = self._columns(theta, self.ambient)
            w = _tensor_row(0.5 / self.ambient_std ** 2)
            total = total + dr.sum((w * x * x).array)
        return total

    def ambient_nll(self, theta, dofs=None) -> "mi.Float":
        """The ambient Gaussian term alone, over ``dofs`` (default: all ambient DOFs)."""
        keep = self.ambient if dofs is None else np.intersect1d(self.ambient, dofs)
        if not len(keep):
            return mi.Float(0.0)
        std = self.ambient_std[np.searchsorted(self.ambient, keep)]
        x = self._columns(theta, keep)
        return dr.sum((_tensor_row(0.5 / std ** 2) * x * x).array)


def _tensor_row(values) -> "mi.TensorXf":
    from ghum_dr.prior.flow import _tensor

    return _tensor(np.asarray(values, np.float32)[None])


def load_flows():
    """(body flow, hand flow) shipped in ``ghum_dr/assets``."""
    assets = resources.files("ghum_dr.assets")
    return Flow.load(assets.joinpath(BODY_ASSET)), Flow.load(assets.joinpath(HAND_ASSET))


_CACHE = {}


def load_kinematic_prior(skeleton=None) -> KinematicPrior:
    """The shipped :class:`KinematicPrior` (cached per skeleton)."""
    from ghum_dr.kinematics import load_skeleton

    skeleton = skeleton or load_skeleton()
    key = id(skeleton)
    if key not in _CACHE:
        _CACHE[key] = KinematicPrior(skeleton, *load_flows())
    return _CACHE[key]


def sample_poses(n: int, seed: int = 0, skeleton=None, temperature: float = 1.0,
                 face: str = "zero") -> np.ndarray:
    """(n, 121) theta sampled from the shipped priors (see :meth:`KinematicPrior.sample`)."""
    return load_kinematic_prior(skeleton).sample(n, seed, temperature, face)
