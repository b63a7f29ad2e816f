"""Landmark-free close-up starts (principal axes + hand-pose library)."""
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from ghum_dr.register import RegisterConfig, Scan, register_scan
from ghum_dr.register.register import _principal_axis_rotations, _vertex_areas


def test_principal_axes_find_a_rotated_cloud(rng):
    """One of the 8 candidates is the rotation that made the cloud (axes well separated)."""
    source = rng.normal(size=(4000, 3)) * [0.10, 0.05, 0.02]
    R = Rotation.from_rotvec([0.4, -1.9, 0.7]).as_matrix()
    target = source @ R.T + [0.3, 1.0, -0.2]
    candidates = _principal_axis_rotations(source, target)
    assert len(candidates) == 8
    assert all(np.isclose(np.linalg.det(c), 1.0) for c in candidates)
    assert min(np.linalg.norm(c - R) for c in candidates) < 0.05


def test_principal_axes_weight_a_denser_part_down(rng):
    """A template whose vertices are 10x denser in two quadrants (like GHUM's fingertips)
    has skewed unweighted axes; weighted by 1/density they are the scan's again."""
    cloud = rng.normal(size=(4000, 3)) * [0.10, 0.05, 0.02]
    dense = cloud[:, 0] * cloud[:, 1] > 0
    source = np.concatenate([cloud] + [cloud[dense]] * 9)
    weights = np.concatenate([np.where(dense, 0.1, 1.0)] + [np.full(dense.sum(), 0.1)] * 9)
    R = Rotation.from_rotvec([0.4, -1.9, 0.7]).as_matrix()
    target = cloud @ R.T + [0.3, 1.0, -0.2]

    def best(candidates):
        return min(np.linalg.norm(c - R) for c in candidates)

    assert best(_principal_axis_rotations(source, target, weights)) < 0.05
    assert best(_principal_axis_rotations(source, target)) > 0.2


def test_vertex_areas_share_out_the_triangle_areas():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    areas = _vertex_areas(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    assert areas.shape == (len(mesh.vertices),) and (areas > 0).all()
    assert np.isclose(areas.sum(), mesh.area)


@pytest.mark.slow
def test_hand_closeup_without_landmarks(ghuml_artist):
    """A fisted left hand, turned arbitrarily, scanned alone (no landmarks: MediaPipe finds
    no hand in renders of a lone fist): the principal-axes / hand-pose starts register it."""
    from ghum_dr.world.poses import gesture_pose

    theta = gesture_pose("fist", "l", skeleton=ghuml_artist.skeleton)
    theta[:3] = [0.8, -1.2, 0.4]
    p = ghuml_artist.sample(seed=2, pose_scale=0.0)
    p.theta[0] = np.clip(theta, *ghuml_artist.joint_limits)
    p.translation[0] = [0.1, 1.1, 0.0]
    p.beta_f[:] = 0
    truth = ghuml_artist(p).vertices.numpy()[0].astype(np.float64)
    mesh = trimesh.Trimesh(truth, ghuml_artist.faces, process=False)
    points, face = trimesh.sample.sample_surface(mesh, 60000, seed=0)
    keep = ghuml_artist.hand_l_mask[ghuml_artist.faces[face]].all(1)               # the hand only, a cropped scan
    scan = Scan(points[keep], mesh.face_normals[face[keep]])
    config = RegisterConfig(sample_points=4000, param_iterations=8, acap_rounds=2, init_iterations=3)
    with pytest.warns(UserWarning, match="principal axes"):
        reg = register_scan(scan, ghuml_artist, kind="hand_l", config=config)
    assert reg.report["init"] == "principal axes (no landmarks)"
    error = np.linalg.norm(reg.vertices - truth, axis=1)[ghuml_artist.hand_l_mask]
    assert error.mean() < 4e-3, error.mean()


@pytest.mark.slow
def test_ghum_hand_closeup_in_a_library_gesture(ghum_artist):
    """GHUM's right hand in a jittered "tripod" grasp, turned arbitrarily, scanned alone with
    area-uniform points: GHUM's fingertips are far denser in vertices than its palm, so
    this needs the area-weighted principal axes (unweighted, every rigid start was 60-180
    deg off on a world close-up like this one) and the library's finger starts."""
    from ghum_dr.world.poses import gesture_pose

    model = ghum_artist
    theta = gesture_pose("tripod", "r", np.random.default_rng(3), skeleton=model.skeleton)
    theta[:3] = [-0.6, 2.1, 0.9]
    p = model.sample(seed=4, pose_scale=0.0)
    p.theta[0] = np.clip(theta, *model.joint_limits)
    p.translation[0] = [-0.2, 1.0, 0.1]
    p.beta_f[:] = 0
    truth = model(p).vertices.numpy()[0].astype(np.float64)
    mesh = trimesh.Trimesh(truth, model.faces, process=False)
    points, face = trimesh.sample.sample_surface(mesh, 60000, seed=0)
    keep = model.hand_r_mask[model.faces[face]].all(1)
    scan = Scan(points[keep], mesh.face_normals[face[keep]])
    config = RegisterConfig(sample_points=4000, param_iterations=8, acap_rounds=2, init_iterations=3)
    with pytest.warns(UserWarning, match="principal axes"):
        reg = register_scan(scan, model, kind="hand_r", config=config)
    error = np.linalg.norm(reg.vertices - truth, axis=1)[model.hand_r_mask]
    assert error.mean() < 3e-3, error.mean()
