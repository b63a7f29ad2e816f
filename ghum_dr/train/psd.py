"""Initialising and exporting the pose-space deformation network (sec. 3.3).

The network itself, :class:`ghum_dr.model_drjit.PoseSpaceDeformation`, lives with the
model (users evaluate it); training creates it here: a small random ReLU layer (so its
32 units start distinct) and a zero output layer, so D(theta) = 0 and the trained model
starts exactly at the artist model. The export factorises the trained output layer to a
low rank (:func:`factorise`): the model reads that many PSD latents per vertex.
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


def factorise(psd: PoseSpaceDeformation, theta: np.ndarray, rank: int) -> tuple[PoseSpaceDeformation, float]:
    """The PSD with its output layer W (H, 3V) replaced by a rank-``rank`` product P (H, r)
    times W_r (r, 3V) that best reproduces the offsets on the poses ``theta`` (M, n_dofs,
    radians): the SVD of C^(1/2) W, C = E[h h^T] the second moment of the hidden units on
    those poses (the weighted least-squares optimum). The model then reads r PSD latents
    per vertex instead of H.

    Returns (factorised PSD, relative RMS error of its offsets on ``theta``); the PSD
    itself when ``rank`` >= H.
    """
    hidden = int(psd.hidden_weight.shape[1])
    if rank >= hidden:
        return psd, 0.0
    h = psd.hidden(psd.features(TensorXf(np.ascontiguousarray(theta, np.float32)))).numpy().astype(np.float64)
    w = psd.output_weight.numpy().astype(np.float64)
    eigenvalues, vectors = np.linalg.eigh(h.T @ h / len(h))
    keep = eigenvalues > eigenvalues.max() * 1e-10  # directions the poses never excite carry no error
    root = (vectors[:, keep] * np.sqrt(eigenvalues[keep])) @ vectors[:, keep].T
    inverse_root = (vectors[:, keep] / np.sqrt(eigenvalues[keep])) @ vectors[:, keep].T
    u, singular, vt = np.linalg.svd(root @ w, full_matrices=False)
    projection = inverse_root @ u[:, :rank] * singular[:rank]
    output = vt[:rank]
    exact = h @ w
    error = float(np.linalg.norm(h @ projection @ output - exact) / max(np.linalg.norm(exact), 1e-30))
    f32 = lambda a: TensorXf(np.ascontiguousarray(a, np.float32))
    return PoseSpaceDeformation(psd.skeleton, psd.hidden_weight, psd.hidden_bias, f32(output), f32(projection)), error
