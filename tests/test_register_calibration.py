"""Landmark calibration: offsets carried by anchor joints (Jacobian vs finite differences),
measured from synthetic biased detections, kept only where they help, JSON round trip, and
the packaged table."""
import numpy as np
import pytest

from ghum_dr.keypoints import keypoint_set, keypoints_numpy
from ghum_dr.register import RegisterConfig, Scan, prepare_scan
from ghum_dr.register.articulation import Articulation
from ghum_dr.register.calibration import (LandmarkCalibration, Sample, anchor_chain, anchor_joints,
                                          default_calibration, measure_calibration)
from ghum_dr.register.landmarks import ScanLandmarks
from ghum_dr.register.register import Landmarks, _landmark_jacobian, _Problem

# biases (metres, rest coordinates) of left keypoints; the right ones are mirror images
BIAS = {"left_shoulder": [0.0, 0.025, 0.004], "left_hip": [-0.012, 0.010, 0.014], "left_ear": [0.0, -0.006, -0.022]}
UNBIASED = "nose"   # detected with noise only: its offset must not be kept


def random_pose(model, rng, scale=0.3):
    lower, upper = model.joint_limits
    return np.clip(rng.normal(scale=scale, size=model.skeleton.n_dofs), lower, upper)


def test_offset_landmark_jacobian_matches_finite_differences(ghuml_artist, rng):
    rest = np.asarray(ghuml_artist.rest_vertices, np.float64)
    scan = Scan(rest[::7] + [0, 1, 0], np.tile([0, 0, 1.0], (len(rest[::7]), 1)))
    prob = _Problem(ghuml_artist, prepare_scan(scan)[0], "body", None, RegisterConfig())
    s = ghuml_artist.skeleton
    joints = [s.index("elbow_l"), s.index("shoulder_r")]
    anchors = [s.index("head"), s.index("wrist_r"), s.index("elbow_l"), s.index("shoulder_r")]
    prob.landmarks = Landmarks(surface=[(10, np.array([0.2, 0.3, 0.5]), np.zeros(3)),
                                        (500, np.array([0.6, 0.2, 0.2]), np.zeros(3))],
                               joints=[(joints[0], np.zeros(3)), (joints[1], np.zeros(3), s.index("elbow_r"), 0.3)],
                               anchors=anchors, offsets=rng.normal(scale=0.03, size=(4, 3)))
    theta, translation = random_pose(ghuml_artist, rng), np.array([0.1, 0.9, -0.2])
    free = np.arange(s.n_dofs + 3)
    J = _landmark_jacobian(prob, prob.art.pose(rest, theta, translation), rest, free, None)
    x0 = np.concatenate([theta, translation])
    eps = 1e-6
    fd = np.empty_like(J)
    for k in range(len(x0)):
        x = x0.copy()
        x[k] += eps
        plus = prob.landmark_residuals(prob.art.pose(rest, x[:-3], x[-3:]))
        x[k] -= 2 * eps
        minus = prob.landmark_residuals(prob.art.pose(rest, x[:-3], x[-3:]))
        fd[:, k] = (plus - minus) / (2 * eps)
    assert np.abs(fd).max() > 0.1
    np.testing.assert_allclose(J, fd, atol=2e-6)
    # the offsets move the model points by R_anchor @ offset
    posed = prob.art.pose(rest, theta, translation)
    moved = prob.landmark_residuals(posed).reshape(-1, 3)
    turned = np.einsum("lab,lb->la", posed.rotations[anchors], prob.landmarks.offsets)
    prob.landmarks = Landmarks(prob.landmarks.surface, prob.landmarks.joints)
    np.testing.assert_allclose(moved - prob.landmark_residuals(posed).reshape(-1, 3), turned, atol=1e-12)


def test_landmarks_reject_mismatched_offsets():
    with pytest.raises(ValueError, match="both anchors"):
        Landmarks(joints=[(0, np.zeros(3))], anchors=[0])
    with pytest.raises(ValueError, match="1 landmarks but 2 anchors"):
        Landmarks(joints=[(0, np.zeros(3))], anchors=[0, 1], offsets=np.zeros((2, 3)))


def biased_samples(ghum, rng, n_scans=6, noise=0.003):
    """Scans of randomly posed GHUM mean bodies whose 'detections' are the keypoints moved by
    R_anchor @ BIAS (mirrored on the right) plus noise; the nose has noise only."""
    kset = keypoint_set("mediapipe_pose")
    anchors = [ghum.skeleton.index(a) for a in anchor_joints(ghum, "mediapipe_pose")]
    art = Articulation(ghum)
    rest = np.asarray(ghum.rest_vertices, np.float64)
    bias = np.zeros((len(kset), 3))
    for name, b in BIAS.items():
        bias[kset.index(name)] = b
        bias[kset.index(name.replace("left", "right"))] = np.diag([-1.0, 1, 1]) @ b
    used = [kset.index(n) for n in BIAS] + [kset.index(n.replace("left", "right")) for n in BIAS] + [kset.index(UNBIASED)]
    samples = []
    for _ in range(n_scans):
        posed = art.pose(rest, random_pose(ghum, rng, 0.15), rng.normal(scale=0.1, size=3))
        truth = keypoints_numpy(ghum, (posed.vertices, posed.joints), "mediapipe_pose")[0]
        points = np.full((len(kset), 3), np.nan)
        points[used] = (truth[used] + np.einsum("kab,kb->ka", posed.rotations[anchors][used], bias[used])
                        + rng.normal(scale=noise, size=(len(used), 3)))
        sets = {"mediapipe_pose": {"names": list(kset.names), "kinds": np.array(kset.kinds), "points": points,
                                   "n_views": np.full(len(kset), 6), "rms_px": np.ones(len(kset))}}
        samples.append(Sample(ScanLandmarks(sets, 18, 18), posed.vertices, posed.joints, posed.rotations))
    return samples, bias


def test_calibration_recovers_known_biases_and_drops_noise(ghum_artist, rng, tmp_path):
    samples, bias = biased_samples(ghum_artist, rng)
    calibration = measure_calibration(samples, ghum_artist)
    kset = keypoint_set("mediapipe_pose")
    found = {name for (_, name) in calibration.entries}
    expected = set(BIAS) | {n.replace("left", "right") for n in BIAS}
    assert found == expected, found
    for name in expected:
        anchor, offset = calibration.offset("mediapipe_pose", name)
        np.testing.assert_allclose(offset, bias[kset.index(name)], atol=0.003)
    assert calibration.offset("mediapipe_pose", "left_shoulder")[0] == "shoulder_l"
    assert calibration.offset("mediapipe_pose", "left_ear")[0] == "head"   # surface keypoint: skinning anchor
    stats = calibration.report["leave_one_scan_out"]
    assert not stats["mediapipe_pose/nose"]["used"]
    assert stats["mediapipe_pose/left_shoulder"]["calibrated_median_mm"] < 0.3 * stats["mediapipe_pose/left_shoulder"]["median_mm"]
    calibration.save(tmp_path / "c.json")
    back = LandmarkCalibration.load(tmp_path / "c.json")
    assert back.entries.keys() == calibration.entries.keys()
    np.testing.assert_allclose(back.offset("mediapipe_pose", "left_hip")[1],
                               calibration.offset("mediapipe_pose", "left_hip")[1], atol=1e-5)
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="format 'other', expected"):
        LandmarkCalibration.load(tmp_path / "bad.json")
    (tmp_path / "cut.json").write_text('{"format": "ghum_dr.landmark')
    with pytest.raises(ValueError, match="cut.json: not a landmark calibration JSON"):
        LandmarkCalibration.load(tmp_path / "cut.json")
    with pytest.raises(ValueError, match="no samples"):
        measure_calibration([], ghum_artist)


def test_calibrated_landmarks_fit_the_truth_better(ghum_artist, ghuml_artist, rng):
    """for_model attaches the offsets (surface entries first, then joints) on either
    topology; on the truth pose the calibrated residuals are about the noise."""
    samples, _ = biased_samples(ghum_artist, rng, n_scans=6, noise=0.001)
    calibration = measure_calibration(samples, ghum_artist)
    sample = samples[0]
    rest = np.asarray(ghum_artist.rest_vertices, np.float64)
    scan = Scan(rest[::9], np.tile([0, 0, 1.0], (len(rest[::9]), 1)))
    prob = _Problem(ghum_artist, prepare_scan(scan)[0], "body", None, RegisterConfig())
    posed = prob.art.pose(rest, np.zeros(ghum_artist.skeleton.n_dofs), np.zeros(3))
    posed.vertices, posed.joints, posed.rotations = sample.vertices, sample.joints, sample.rotations
    errors = {}
    for label, cal in (("plain", None), ("calibrated", calibration)):
        prob.landmarks = sample.landmarks.for_model(ghum_artist, calibration=cal)
        errors[label] = np.linalg.norm(prob.landmark_residuals(posed).reshape(-1, 3), axis=1)
    assert np.median(errors["plain"]) > 0.015
    assert np.median(errors["calibrated"]) < 0.004, errors["calibrated"]
    lm = sample.landmarks.for_model(ghuml_artist, calibration=calibration)
    assert len(lm.offsets) == len(lm) == 7
    n_s = len(lm.surface)
    names = [ghuml_artist.skeleton.names[a] for a in lm.anchors[:n_s]]
    assert names == ["pelvis", "head", "head"] and not lm.offsets[0].any()   # the nose (not calibrated), ears
    assert np.abs(lm.offsets[n_s:]).sum(1).min() > 0.01   # shoulders and hips moved
    assert sample.landmarks.for_model(ghuml_artist, calibration=None).offsets is None


def test_packaged_calibration_names_real_keypoints_and_joints(ghum_artist):
    calibration = default_calibration()
    assert len(calibration.entries) >= 20
    assert calibration.report["measured_on"]
    for (set_name, name), (anchor, offset) in calibration.entries.items():
        assert name in keypoint_set(set_name).names
        ghum_artist.skeleton.index(anchor)
        assert offset.shape == (3,) and np.abs(offset).max() < 0.06
    # the shoulders' bias that motivated it: MediaPipe's shoulder is above the joint centre
    assert calibration.offset("mediapipe_pose", "left_shoulder")[1][1] > 0.01
    # body-set keypoints never ride on finger joints (their angles are unobserved without hand landmarks)
    s = ghum_artist.skeleton
    fingers = {s.names[j] for j in s.dof_joint[np.concatenate([s.group_dofs("hand_l"), s.group_dofs("hand_r")])]}
    body_anchors = {anchor for (set_name, _), (anchor, _) in calibration.entries.items() if set_name == "mediapipe_pose"}
    assert body_anchors and not body_anchors & fingers
    assert anchor_chain(ghum_artist, "thumb_2_l", fingers=False)[0] == "wrist_l"
    assert anchor_chain(ghum_artist, "thumb_2_l", fingers=True)[:2] == ["thumb_2_l", "thumb_1_l"]
