"""Pose sources for synthetic samples: the model's latent prior, the flow prior, mocap.

:func:`pose_source` returns None for ``"model"`` (angles come with
:meth:`GhumModel.sample`), else a callable ``rng -> theta (n_dofs,)`` radians drawn from
:mod:`ghum_dr.prior`:

- ``"flow"``: :func:`ghum_dr.prior.sample_poses` — body and both hands from the shipped
  normalizing flows at ``pose.temperature`` (root rotation zero).
- ``"mocap"``: a uniformly chosen frame of :func:`ghum_dr.prior.load_mocap_poses`
  (retargeted CMU body poses with the mocap's root orientation), hands from
  :func:`ghum_dr.prior.sample_hand_poses` (variations of named grasps and gestures).

The face DOFs (jaw, eyelids, eyes) always come from the model source. A source whose data
is not installed gives a :class:`PoseSourceError` naming what is missing.
"""
from __future__ import annotations

import numpy as np

from ghum_dr.synth.config import ConfigError


class PoseSourceError(ConfigError):
    """The configured pose source is not available."""


def pose_source(config, model):
    """The pose callable of ``config.pose.source`` for ``model`` (None for ``"model"``)."""
    source = config.pose.source
    if source == "model":
        return None
    try:
        import ghum_dr.prior as prior
    except ImportError as error:
        raise PoseSourceError(f"pose.source {source!r} needs ghum_dr.prior ({error}); "
                              "use pose.source = \"model\".") from None
    if source == "flow":
        return _flow_source(prior, config, model)
    return _mocap_source(prior, model)


def _flow_source(prior, config, model):
    try:
        prior.load_kinematic_prior(model.skeleton)
    except (FileNotFoundError, OSError, ValueError) as error:
        raise PoseSourceError(f"pose.source \"flow\": the flow pose prior is not available "
                              f"({error}); train it (docs/priors.md) or use pose.source = "
                              "\"model\" or \"mocap\".") from None
    temperature = float(config.pose.temperature)

    def draw(rng):
        seed = int(rng.integers(2**31))
        return prior.sample_poses(1, seed=seed, skeleton=model.skeleton, temperature=temperature)[0]

    return draw


def _mocap_source(prior, model):
    try:
        poses = np.asarray(prior.load_mocap_poses(), np.float64)
    except (FileNotFoundError, OSError, ValueError) as error:
        raise PoseSourceError(f"pose.source \"mocap\": no retargeted mocap poses ({error}); "
                              "use pose.source = \"model\".") from None
    n = model.skeleton.n_dofs
    if poses.ndim != 2 or poses.shape[1] != n or not len(poses):
        raise PoseSourceError(f"mocap poses must be (N, {n}), got {poses.shape}.")
    hands = np.concatenate([model.skeleton.group_dofs("hand_l"), model.skeleton.group_dofs("hand_r")])

    def draw(rng):
        theta = poses[int(rng.integers(len(poses)))].copy()
        hand_theta, _ = prior.sample_hand_poses(1, seed=int(rng.integers(2**31)), skeleton=model.skeleton)
        theta[hands] = hand_theta[0, hands]
        return theta

    return draw
