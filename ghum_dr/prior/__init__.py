"""Kinematic priors: mocap reading and retargeting, hand poses, normalizing-flow pose priors.

Quick start::

    import ghum_dr.prior as prior
    theta = prior.sample_poses(8, seed=0)              # (8, 121) body + hands from the flows
    lp = prior.load_kinematic_prior().log_prob(theta)  # {'body': (8,), 'hand_l': ..., 'hand_r': ...}
    poses = prior.load_mocap_poses()                   # (F, 121) retargeted CMU body poses
    hands = prior.hand_pose_library()                  # {'fist': (121,), 'pinch': ..., ...}
    pose_prior = prior.load_pose_prior()               # a ghum_dr.losses.PosePrior for fitting

See ``docs/priors.md``.
"""
from ghum_dr.prior.bvh import BvhError, Motion, read_bvh
from ghum_dr.prior.dataset import load_mocap_poses, load_pose_dataset
from ghum_dr.prior.flow import Flow
from ghum_dr.prior.hand_poses import POSES as HAND_POSES, hand_pose_library, sample_hand_poses
from ghum_dr.prior.kinematic import KinematicPrior, load_kinematic_prior, sample_poses
from ghum_dr.prior.retarget import RIGS, RetargetConfig, retarget


def load_pose_prior(skeleton=None):
    """The shipped flow prior as a :class:`ghum_dr.losses.PosePrior` (``FlowPosePrior``)."""
    from ghum_dr.losses.priors import FlowPosePrior

    return FlowPosePrior(load_kinematic_prior(skeleton))


__all__ = ["BvhError", "Motion", "read_bvh", "load_mocap_poses", "load_pose_dataset", "Flow",
           "HAND_POSES", "hand_pose_library", "sample_hand_poses", "KinematicPrior",
           "load_kinematic_prior", "sample_poses", "RIGS", "RetargetConfig", "retarget",
           "load_pose_prior"]
