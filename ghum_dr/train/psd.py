"""Initialising and regularising the pose-space deformation network (sec. 3.3).

The network itself, :class:`ghum_dr.model_drjit.PoseSpaceDeformation`, lives with the
model (users evaluate it); training creates it here: a small random ReLU layer (so its
32 units start distinct) and a zero output layer, so D(theta) = 0 and the trained model
starts exactly at the artist model.
"""
from __future__ import annotations

import numpy as np

from ghum_dr.kinematics import Skeleton
from ghum_dr.model_drjit import PoseSpaceDeformation, TensorXf

HIDDEN_UNITS = 32


def initial_psd(skeleton: Skeleton, n_vertices: int, seed: int, hidden: int = HIDDEN_UNITS,
                scale: float = 1.0) -> PoseSpaceDeformation:
    """Zero-output PSD with a random (seeded) hidden layer: W ~ N(0, scale^2 / 9J), b = 0.1."""
    rng = np.random.default_rng(seed)
    n_in = 9 * skeleton.n_joints
    w = (rng.normal(size=(n_in, hidden)) * scale / np.sqrt(n_in)).astype(np.float32)
    b = np.full((1, hidden), 0.1, np.float32)
    return PoseSpaceDeformation(skeleton, TensorXf(w), TensorXf(b),
                                TensorXf(np.zeros((hidden, 3 * n_vertices), np.float32)))
