"""Robust triangulation (supplementary eq. 9): recovery of known 3D points from noisy 2D."""
import numpy as np
import pytest

from ghum_dr.register.triangulate import dlt, project, projection_matrices, triangulate
from ghum_dr.scenes import Camera


def spiral_cameras(n=24, radius=2.5, size=512):
    cams = []
    for k in range(n):
        a = 2 * np.pi * 3 * k / n
        h = -0.8 + 1.6 * k / (n - 1)
        eye = np.array([radius * np.sin(a), 1.0 + h, radius * np.cos(a)])
        cams.append(Camera.look_at(eye, (0, 1.0, 0), width=size, height=size, fov_y_deg=45))
    return cams


def synthetic(rng, n_points=30, noise_px=1.0, outlier_rate=0.2):
    cams = spiral_cameras()
    P = projection_matrices(cams)
    truth = rng.uniform([-0.3, 0.2, -0.2], [0.3, 1.8, 0.2], size=(n_points, 3))
    uv, _ = project(P, truth)
    uv = uv + rng.normal(scale=noise_px, size=uv.shape)
    conf = rng.uniform(0.5, 1.0, size=uv.shape[:2])
    outlier = rng.random(uv.shape[:2]) < outlier_rate
    uv[outlier] += rng.uniform(30, 150, size=(outlier.sum(), 2)) * rng.choice([-1, 1], size=(outlier.sum(), 2))
    missing = rng.random(uv.shape[:2]) < 0.1
    uv[missing] = np.nan
    conf[missing] = 0
    return cams, truth, uv, conf, outlier & ~missing


def test_projection_matches_camera():
    cams = spiral_cameras(4)
    pts = np.random.default_rng(0).normal(size=(5, 3)) * 0.2 + [0, 1, 0]
    uv, depth = project(projection_matrices(cams), pts)
    for g, c in enumerate(cams):
        np.testing.assert_allclose(uv[g], c.project(pts), atol=1e-9)
    assert (depth > 0).all()


def test_dlt_exact_without_noise(rng):
    cams, truth, _, _, _ = synthetic(rng, n_points=3)
    P = projection_matrices(cams)
    uv, _ = project(P, truth)
    for q in range(3):
        np.testing.assert_allclose(dlt(P, uv[:, q], np.ones(len(P))), truth[q], atol=1e-8)


def test_recovers_points_with_noise_and_outliers(rng):
    cams, truth, uv, conf, outlier = synthetic(rng, noise_px=1.0, outlier_rate=0.25)
    result = triangulate(cams, uv, conf, inlier_px=6.0, seed=0)
    assert result.valid.all()
    err_mm = 1000 * np.linalg.norm(result.points - truth, axis=1)
    assert np.median(err_mm) < 3.0 and err_mm.max() < 8.0, err_mm
    # the gate rejects the injected outliers and keeps most good views
    assert not (result.inliers & outlier).any()
    good = (conf > 0) & ~outlier
    assert (result.inliers & good).sum() > 0.9 * good.sum()
    assert np.nanmax(result.rms_px) < 3.0
    # plain weighted least squares over all views is ruined by the same outliers
    P = projection_matrices(cams)
    naive = np.array([dlt(P[conf[:, q] > 0], uv[conf[:, q] > 0, q], conf[conf[:, q] > 0, q])
                      for q in range(len(truth))])
    assert np.median(1000 * np.linalg.norm(naive - truth, axis=1)) > 3 * np.median(err_mm)


def test_too_few_views_is_invalid(rng):
    cams, truth, uv, conf, _ = synthetic(rng, n_points=2, outlier_rate=0.0)
    conf[:, 0] = 0
    conf[0, 0] = 1.0   # one view only
    result = triangulate(cams, uv, conf)
    assert not result.valid[0] and result.valid[1]
    assert np.isnan(result.points[0]).all()


def test_bad_shapes_raise():
    cams = spiral_cameras(3)
    with pytest.raises(ValueError, match="pixels must be"):
        triangulate(cams, np.zeros((2, 4, 2)), np.ones((2, 4)))
    with pytest.raises(ValueError, match="confidences must be"):
        triangulate(cams, np.zeros((3, 4, 2)), np.ones((3, 5)))
