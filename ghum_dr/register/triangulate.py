"""Robust multi-view triangulation of 2D landmarks (supplementary eq. 9).

    min_L  sum_j  w_j || P_j L - h_j ||^2         (one landmark; j over the views that see it)

Detectors make gross mistakes on some views (a hand detected on the wrong side, a face point
on the back of the head), so each landmark is solved in three steps:

1. RANSAC over view pairs: two-view linear (DLT) triangulations, scored by the summed
   confidence of the views that reproject within ``inlier_px``; the best hypothesis gates
   the views.
2. Weighted DLT on the inlier views (the linear initialisation of eq. 9).
3. Gauss-Newton on eq. 9 (confidence-weighted squared reprojection error in pixels) over the
   inlier views, re-gating after each step.

Inputs are camera projection matrices ``P`` (G, 3, 4) (``K [R | t]`` in OpenCV form, pixel
centres at +0.5, as :meth:`ghum_dr.scenes.Camera.project`) or a list of ``Camera``.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class Triangulation:
    """Triangulated landmarks.

    points: (Q, 3) metres (NaN where ``valid`` is False). valid: (Q,) bool, at least
    ``min_views`` inlier views and a positive depth in all of them. inliers: (G, Q) bool view
    gating. rms_px: (Q,) confidence-weighted RMS reprojection error over the inliers, pixels.
    """

    points: np.ndarray
    valid: np.ndarray
    inliers: np.ndarray
    rms_px: np.ndarray


def projection_matrices(cameras) -> np.ndarray:
    """(G, 3, 4) ``K [R | t]`` for a list of :class:`ghum_dr.scenes.Camera` (or pass-through)."""
    if isinstance(cameras, np.ndarray):
        P = np.asarray(cameras, np.float64)
    else:
        P = np.stack([c.K @ np.concatenate([c.R, c.t[:, None]], axis=1) for c in cameras])
    if P.ndim != 3 or P.shape[1:] != (3, 4):
        raise ValueError(f"Projection matrices must have shape (G, 3, 4), got {P.shape}.")
    return P


def project(P: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project (..., 3) points with (G, 3, 4) matrices: pixels (G, ..., 2) and depths (G, ...)."""
    homo = np.concatenate([points, np.ones(points.shape[:-1] + (1,))], axis=-1)
    x = np.einsum("gij,...j->g...i", P, homo)
    depth = x[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return x[..., :2] / depth[..., None], depth


def dlt(P: np.ndarray, pixels: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted linear triangulation of one point from views (G, 3, 4), (G, 2), (G,) -> (3,).

    Each view contributes rows ``u P3 - P1`` and ``v P3 - P2``, scaled by sqrt(weight) and
    normalised so that views at different distances count alike.
    """
    rows = np.concatenate([pixels[:, :1] * P[:, 2] - P[:, 0], pixels[:, 1:] * P[:, 2] - P[:, 1]])
    scale = np.sqrt(np.concatenate([weights, weights]))
    norms = np.linalg.norm(rows, axis=1)
    rows = rows * (scale / np.where(norms > 0, norms, 1))[:, None]
    _, _, vt = np.linalg.svd(rows)
    X = vt[-1]
    return X[:3] / X[3] if abs(X[3]) > 1e-12 else np.full(3, np.nan)


def _refine(P, pixels, weights, point, iterations=10):
    """Gauss-Newton on eq. 9 for one point (weights already zero on outliers)."""
    for _ in range(iterations):
        homo = np.append(point, 1.0)
        x = P @ homo                                   # (G, 3)
        if np.any(x[weights > 0, 2] <= 0):
            break
        z = x[:, 2:3]
        residual = x[:, :2] / z - pixels               # (G, 2)
        # d(x/z)/dX = (P[:2, :3] - (x/z) P[2, :3]) / z
        J = (P[:, :2, :3] - (x[:, :2] / z)[:, :, None] * P[:, 2:3, :3]) / z[:, :, None]
        w = weights[:, None]
        H = np.einsum("gia,gi,gib->ab", J, np.broadcast_to(w, residual.shape), J)
        g = np.einsum("gia,gi->a", J, w * residual)
        step = np.linalg.solve(H + 1e-9 * np.trace(H) * np.eye(3), g)
        point = point - step
        if np.linalg.norm(step) < 1e-9:
            break
    return point


def triangulate(cameras, pixels, confidences, *, inlier_px: float = 8.0, min_views: int = 2,
                min_confidence: float = 0.3, ransac_pairs: int = 200, seed: int = 0) -> Triangulation:
    """Triangulate Q landmarks seen in G views, robust to outlier detections.

    cameras: (G, 3, 4) projection matrices or G Cameras. pixels: (G, Q, 2) detections
    (NaN where not detected). confidences: (G, Q) in [0, 1] (0 where not detected); views
    below ``min_confidence`` are ignored. ``inlier_px``: reprojection gate in pixels.
    Deterministic in ``seed``.
    """
    P = projection_matrices(cameras)
    pixels = np.asarray(pixels, np.float64)
    conf = np.asarray(confidences, np.float64)
    G = len(P)
    if pixels.ndim != 3 or pixels.shape[0] != G or pixels.shape[2] != 2:
        raise ValueError(f"pixels must be (G={G}, Q, 2), got {pixels.shape}.")
    if conf.shape != pixels.shape[:2]:
        raise ValueError(f"confidences must be (G, Q) = {pixels.shape[:2]}, got {conf.shape}.")
    Q = pixels.shape[1]
    usable = (conf >= min_confidence) & np.isfinite(pixels).all(-1)
    conf = np.where(usable, conf, 0.0)
    rng = np.random.default_rng(seed)
    points = np.full((Q, 3), np.nan)
    inliers = np.zeros((G, Q), bool)
    rms = np.full(Q, np.nan)
    for q in range(Q):
        views = np.flatnonzero(usable[:, q])
        if len(views) < min_views:
            continue
        h, w = pixels[views, q], conf[views, q]
        gate = _ransac(P[views], h, w, inlier_px, ransac_pairs, rng)
        if gate.sum() < min_views:
            continue
        point = dlt(P[views][gate], h[gate], w[gate])
        for _ in range(3):  # refine, re-gate with the refined point, until the gate is stable
            point = _refine(P[views], h, np.where(gate, w, 0.0), point)
            uv, depth = project(P[views], point)
            err = np.linalg.norm(uv - h, axis=-1)
            new_gate = (err < inlier_px) & (depth > 0)
            if new_gate.sum() < min_views or (new_gate == gate).all():
                break
            gate = new_gate
        if gate.sum() < min_views or not np.isfinite(point).all():
            continue
        points[q] = point
        inliers[views[gate], q] = True
        rms[q] = np.sqrt(np.sum(w[gate] * err[gate] ** 2) / np.sum(w[gate]))
    valid = np.isfinite(points).all(1)
    return Triangulation(points, valid, inliers, rms)


def _ransac(P, h, w, inlier_px, n_pairs, rng) -> np.ndarray:
    """Inlier mask (n,) of the two-view hypothesis with the largest inlier confidence."""
    n = len(P)
    pairs = np.array([(a, b) for a in range(n) for b in range(a + 1, n)])
    if len(pairs) > n_pairs:
        pairs = pairs[rng.choice(len(pairs), n_pairs, replace=False)]
    best, best_score = np.ones(n, bool), -1.0
    for a, b in pairs:
        point = dlt(P[[a, b]], h[[a, b]], w[[a, b]])
        if not np.isfinite(point).all():
            continue
        uv, depth = project(P, point)
        gate = (np.linalg.norm(uv - h, axis=-1) < inlier_px) & (depth > 0)
        score = w[gate].sum()
        if score > best_score:
            best, best_score = gate, score
    return best
