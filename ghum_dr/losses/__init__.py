"""Fitting losses, one concept per module. All return width-1 ``mi.Float`` values that
``dr.backward`` differentiates into renders, keypoints and model parameters.

- :mod:`.silhouette`: :func:`silhouette_loss` (mean squared coverage error), :func:`soft_iou`.
- :mod:`.parts`: :func:`part_loss` (soft part image vs. one-hot labels), :func:`one_hot`.
- :mod:`.keypoints`: :func:`keypoint_loss` (confidence-weighted Geman-McClure reprojection).
- :mod:`.priors`: :func:`joint_limit_penalty`, :func:`latent_norm`, :class:`PosePrior`,
  :class:`GaussianPosePrior`, :class:`FlowPosePrior`.
"""
from ghum_dr.losses.keypoints import DEFAULT_SIGMA_PX, gmof, keypoint_loss
from ghum_dr.losses.parts import one_hot, part_loss
from ghum_dr.losses.priors import (FlowPosePrior, GaussianPosePrior, PosePrior, joint_limit_penalty,
                                   latent_norm)
from ghum_dr.losses.silhouette import silhouette_loss, soft_iou

__all__ = ["silhouette_loss", "soft_iou", "part_loss", "one_hot", "keypoint_loss", "gmof",
           "DEFAULT_SIGMA_PX", "joint_limit_penalty", "latent_norm", "PosePrior",
           "GaussianPosePrior", "FlowPosePrior"]
