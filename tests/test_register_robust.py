"""Robust registration starts: landmark-driven articulated pose, landmark outlier rejection,
head-scan unit estimation, landmark JSON round trip."""
import dataclasses

import numpy as np
import pytest

from ghum_dr.register import RegisterConfig, Scan, prepare_scan
from ghum_dr.register.register import Landmarks, _landmark_pose, _Problem, drop_landmark_outliers
from ghum_dr.register.scan import head_scale


def crouched_truth(model):
    """A deep crouch (hips and knees ~1.9 rad, as in the world's failing mocap body)."""
    theta = np.zeros(model.skeleton.n_dofs)
    names = [model.skeleton.names[j] for j in model.skeleton.dof_joint]
    for k, name in enumerate(names):
        if name in ("hip_l", "hip_r") and model.skeleton.dof_axis[k] == 0:
            theta[k] = -1.9
        if name in ("knee_l", "knee_r") and model.skeleton.dof_axis[k] == 0:
            theta[k] = 1.9
    theta = np.clip(theta, *model.joint_limits)
    assert np.abs(theta).max() > 1.5            # the limits allow the crouch
    return theta, np.array([0.0, 0.45, 0.0])


def test_landmark_pose_recovers_a_crouch_despite_outliers(ghuml_artist, rng):
    """Joint landmarks of a crouched body (+ 2 cm noise and two 40 cm mis-detections):
    the landmark-only pose start puts the joints within a few cm from the straight rest
    pose, and the outliers are then the landmarks dropped."""
    theta, translation = crouched_truth(ghuml_artist)
    rest = np.asarray(ghuml_artist.rest_vertices, np.float64)
    scan = Scan(rest[::5] + [0, 1, 0], np.tile([0, 0, 1.0], (len(rest[::5]), 1)))
    prob = _Problem(ghuml_artist, prepare_scan(scan)[0], "body", None, RegisterConfig())
    truth = prob.art.pose(rest, theta, translation)
    used = [ghuml_artist.skeleton.index(n) for n in ("hip_l", "hip_r", "knee_l", "knee_r", "ankle_l", "ankle_r",
                                                "shoulder_l", "shoulder_r", "elbow_l", "elbow_r", "wrist_l",
                                                "wrist_r", "head", "neck_lower", "toes_l", "toes_r")]
    targets = truth.joints[used] + rng.normal(scale=0.02, size=(len(used), 3))
    bad = [2, 9]
    targets[bad] += [0.4, 0.0, 0.0]
    prob.landmarks = Landmarks(joints=[(j, y) for j, y in zip(used, targets)])
    theta0 = np.zeros_like(theta)
    theta0[:3] = theta[:3]
    start_error = np.linalg.norm(prob.art.pose(rest, theta0, translation).joints[used] - truth.joints[used], axis=1)
    th, tr = _landmark_pose(prob, rest, theta0, translation + [0.05, 0.3, 0])
    posed = prob.art.pose(rest, th, tr)
    error = np.linalg.norm(posed.joints[used] - truth.joints[used], axis=1)
    good = np.setdiff1d(np.arange(len(used)), bad)
    assert start_error[good].max() > 0.3                 # the rest pose is far off
    assert np.median(error[good]) < 0.04, error
    assert drop_landmark_outliers(prob, posed) == 2
    assert len(prob.landmarks) == len(used) - 2
    assert all(not np.allclose(y, targets[b]) for _, y in prob.landmarks.joints for b in bad)


@pytest.mark.parametrize("unit", [1.0, 0.048, 0.01])
def test_head_units_from_the_neck(ghuml_artist, unit):
    """A head-and-shoulders crop of a sampled (not mean) body, in metres, in an odd unit
    (the Lee Perry-Smith scan's ~4.8 cm) and in cm: the neck gives the scale within 15 %,
    where the bounding box would call the 4.8 cm bust decimetres."""
    import trimesh

    p = ghuml_artist.sample(seed=3, pose_scale=0.0)
    mesh = trimesh.Trimesh(ghuml_artist(p).vertices.numpy()[0].astype(np.float64), ghuml_artist.faces, process=False)
    v = trimesh.sample.sample_surface(mesh, 60000, seed=0)[0]       # dense, like a scan
    bust = v[v[:, 1] > v[:, 1].max() - 0.36]
    bust = bust[np.abs(bust[:, 0]) < 0.22]               # crop the arms like a bust
    estimate = head_scale(bust / unit)
    assert abs(np.log(estimate / unit)) < np.log(1.15), estimate
    clean, report = prepare_scan(Scan(bust / unit), kind="head", units="auto")
    assert abs(np.log(report["unit_scale"] / unit)) < np.log(1.15)
    assert head_scale(np.random.default_rng(0).uniform(size=(20000, 3))) is None  # no neck in a box


def test_scan_landmarks_round_trip(tmp_path):
    from ghum_dr.register.landmarks import ScanLandmarks

    pts = np.array([[0.1, 1.2, 0.0], [np.nan, np.nan, np.nan]])
    sets = {"mediapipe_pose": {"names": ["a", "b"], "kinds": np.array(["joint", "surface"]), "points": pts,
                               "n_views": np.array([3, 0]), "rms_px": np.array([1.5, np.nan])}}
    ScanLandmarks(sets, 18, 4).save(tmp_path / "l.json")
    back = ScanLandmarks.load(tmp_path / "l.json")
    assert back.n_renders == 18 and back.n_detected == 4
    np.testing.assert_array_equal(back.sets["mediapipe_pose"]["points"], pts)
    assert list(back.sets["mediapipe_pose"]["kinds"]) == ["joint", "surface"]


def test_hand_restart_curls_the_fingers_the_stage_2_fit_left_straight(ghuml_artist):
    """A body scan whose left hand points (index straight, the others curled) and right
    hand is relaxed, with the stage-2 pose right except for straight fingers (what
    articulated ICP leaves when no hand landmarks are found) and a left wrist turned by
    20 / 11 deg and its forearm twisted by 17 deg: the restarts from the hand-pose library,
    with the wrist free and screened on the refined stage-2 wrist, bring the hands to the
    truth (left hand 43.8 -> 0.8 mm; 27.1 mm with the fingers alone free, 5.8 mm screened
    on the stage-2 wrist), also a hand with hand-detector landmarks: 1 cm noisy ones are
    kept, the straight hand's (as MediaPipe reports some fists) are kept out of the fits and
    dropped (in the fits they hold the hand straight, 43.6 mm off)."""
    import trimesh

    from ghum_dr.register.register import _restart_hands
    from ghum_dr.world.poses import gesture_pose

    sk = ghuml_artist.skeleton
    theta = gesture_pose("point", "l", skeleton=sk)
    theta = gesture_pose("relaxed", "r", theta=theta, skeleton=sk)
    theta = np.clip(theta, *ghuml_artist.joint_limits)
    translation = np.array([0.0, 0.9, 0.0])
    rest = np.asarray(ghuml_artist.rest_vertices, np.float64)
    config = RegisterConfig(sample_points=8000)
    mesh = trimesh.Trimesh(rest, ghuml_artist.faces, process=False)
    prob0 = _Problem(ghuml_artist, prepare_scan(Scan(rest, mesh.vertex_normals))[0], "body", None, config)
    truth = prob0.art.pose(rest, theta, translation).vertices
    mesh = trimesh.Trimesh(truth, ghuml_artist.faces, process=False)
    points, face = trimesh.sample.sample_surface(mesh, 60000, seed=1)
    prob = _Problem(ghuml_artist, prepare_scan(Scan(points, mesh.face_normals[face]))[0], "body", None, config)
    straight = theta.copy()
    fingers = {s: sk.group_dofs(f"hand_{s}") for s in "lr"}
    straight[np.concatenate(list(fingers.values()))] = 0.0
    for joint, offset in (("wrist_l", [0.35, 0.2]), ("forearm_l", [0.3])):
        straight[sk.dof_joint == sk.names.index(joint)] += offset

    def hand_error(th, side):
        mask = ghuml_artist.hand_l_mask if side == "l" else ghuml_artist.hand_r_mask
        return np.linalg.norm(prob.art.pose(rest, th, translation).vertices[mask] - truth[mask], axis=1).mean()

    history = []
    restarted = _restart_hands(prob, rest, straight, translation, np.zeros(ghuml_artist.n_shape), history)
    assert hand_error(straight, "l") > 0.015                     # the straight hand is >1.5 cm off
    assert hand_error(restarted, "l") < 0.004, hand_error(restarted, "l")
    assert hand_error(restarted, "r") < hand_error(straight, "r")
    from ghum_dr.prior.hand_poses import POSES

    for side in "lr":
        starts = [h["start"] for h in history if h["stage"] == "hand_restart" and h["side"] == side]
        assert starts[:2] == ["stage 2", "stage 2 refined"]
        assert len(starts) == 2 + RegisterConfig().hand_restart_starts and set(starts[2:]) <= set(POSES)
    # a hand with detector landmarks is restarted too, the fingers' landmarks out of the
    # fits (stage 2 may have left it wrong as well); 1 cm noisy ones are kept afterwards
    true_joints = prob.art.pose(rest, theta, translation).joints
    noise = np.random.default_rng(0).normal(scale=0.01 / np.sqrt(3), size=true_joints.shape)
    finger_joints = sorted(set(sk.dof_joint[fingers["l"]].tolist()))
    wrist = (sk.index("wrist_l"), true_joints[sk.index("wrist_l")])
    prob.landmarks = Landmarks(joints=[(j, true_joints[j] + noise[j]) for j in finger_joints] + [wrist])
    history = []
    restarted = _restart_hands(prob, rest, straight, translation, np.zeros(ghuml_artist.n_shape), history)
    assert hand_error(restarted, "l") < 0.004, hand_error(restarted, "l")
    kept = {h["side"]: h for h in history if h["stage"] == "finger_landmarks"}
    assert kept["l"]["dropped"] == 0 and len(prob.landmarks) == len(finger_joints) + 1
    # MediaPipe's fingers in a fist can be centimetres off (here: the straight hand's): they
    # do not hold the hand open, and those more than 2 cm from its result are dropped
    straight_joints = prob.art.pose(rest, straight, translation).joints
    prob.landmarks = Landmarks(joints=[(j, straight_joints[j]) for j in finger_joints] + [wrist])
    history = []
    restarted = _restart_hands(prob, rest, straight, translation, np.zeros(ghuml_artist.n_shape), history)
    assert hand_error(restarted, "l") < 0.004, hand_error(restarted, "l")
    dropped = {h["side"]: h["dropped"] for h in history if h["stage"] == "finger_landmarks"}
    assert dropped["l"] >= 6 and len(prob.landmarks) == len(finger_joints) + 1 - dropped["l"]
    residual = np.linalg.norm(prob.landmark_residuals(prob.art.pose(rest, restarted, translation)).reshape(-1, 3), axis=1)
    assert residual.max() <= RegisterConfig().finger_landmark_gate


def _posed_scan(model, theta, translation, n_points=60000):
    """(prob with a surface-sampled scan of ``model`` posed at theta, rest vertices)."""
    import trimesh

    rest = np.asarray(model.rest_vertices, np.float64)
    posed = _Problem(model, prepare_scan(Scan(rest + [0, 1, 0]))[0], "body", None, RegisterConfig()).art.pose(
        rest, theta, translation)
    mesh = trimesh.Trimesh(posed.vertices, model.faces, process=False)
    points, face = trimesh.sample.sample_surface(mesh, n_points, seed=1)
    return prepare_scan(Scan(points, mesh.face_normals[face]))[0], rest, posed


def test_finger_coupling_rows_and_gradient(ghuml_artist):
    """Each coupling row is DIP - 2/3 PIP of one finger (zero for a hand that obeys the
    rule), and the LM gradient with the coupling on matches central finite differences of
    the registration cost over the fingers and the wrist."""
    from ghum_dr.register.register import DIP_PIP_RATIO, _pose_system, finger_coupling
    from ghum_dr.world.poses import gesture_pose

    sk = ghuml_artist.skeleton
    C = finger_coupling(sk)
    assert C.shape == (8, sk.n_dofs) and ((C != 0).sum(1) == 2).all()
    obeying = np.zeros(sk.n_dofs)
    for side in "lr":
        for finger in ("index", "middle", "ring", "pinky"):
            obeying[sk.dof_index(f"{finger}_2_{side}", "x")] = -0.9
            obeying[sk.dof_index(f"{finger}_3_{side}", "x")] = -0.9 * DIP_PIP_RATIO
    np.testing.assert_allclose(C @ obeying, 0.0, atol=1e-12)
    assert np.abs(C @ gesture_pose("fist", "l", skeleton=sk)).max() > 0.05   # the library's fist does not

    theta = np.clip(gesture_pose("relaxed", "l", skeleton=sk), *ghuml_artist.joint_limits)
    translation = np.array([0.0, 0.9, 0.0])
    scan, rest, _ = _posed_scan(ghuml_artist, theta, translation, 20000)
    prob = _Problem(ghuml_artist, scan, "body", None, RegisterConfig(finger_coupling=1e-3))
    start = theta + np.random.default_rng(0).normal(scale=0.1, size=len(theta)) * np.isin(
        np.arange(len(theta)), sk.group_dofs("hand_l"))
    posed = prob.art.pose(rest, start, translation)
    rows = prob.icp_rows(posed, prob.sample(None), 0.05, False)
    free = np.concatenate([np.flatnonzero(sk.dof_joint == sk.index("wrist_l")), sk.group_dofs("hand_l")])
    _, g = _pose_system(prob, rest, posed, rows, free, np.zeros(ghuml_artist.n_shape))

    def cost(th):
        return prob.cost(prob.art.pose(rest, th, translation), rows, th)

    eps = 1e-6
    fd = np.array([(cost(start + eps * np.eye(len(start))[k]) - cost(start - eps * np.eye(len(start))[k])) / (2 * eps)
                   for k in free])
    np.testing.assert_allclose(2 * g, fd, rtol=1e-4, atol=1e-6 * np.abs(fd).max())


def test_vertices_behind_the_scan_surface_are_hidden(ghuml_artist):
    """A template vertex 1 cm behind the scan's surface (inside the body) is hidden and gets
    no template -> scan row; 1 mm behind (noise) or 1 cm in front it is not hidden."""
    import trimesh

    scan, rest, posed = _posed_scan(ghuml_artist, np.zeros(ghuml_artist.skeleton.n_dofs), np.zeros(3))
    prob = _Problem(ghuml_artist, scan, "body", None, RegisterConfig())
    normals = trimesh.Trimesh(posed.vertices, ghuml_artist.faces, process=False).vertex_normals
    torso = np.flatnonzero(np.array(ghuml_artist.part_names)[ghuml_artist.part_labels] == "abdomen")[:200]
    for depth, hidden in ((-0.01, True), (-0.001, False), (0.01, False)):
        moved = posed.vertices[torso] + depth * normals[torso]
        found = prob.hidden(moved, prob.scan_tree.query(moved)[1])
        assert found.mean() > 0.9 if hidden else found.mean() < 0.1, (depth, found.mean())
    inside = posed.vertices[torso] - 0.01 * normals[torso]
    off = _Problem(ghuml_artist, scan, "body", None, RegisterConfig(hidden_depth=0.0))
    assert not off.hidden(inside, off.scan_tree.query(inside)[1]).any()     # hidden_depth=0: nothing hidden
    sunk = posed.vertices.copy()
    sunk[torso] = inside
    sunk_posed = dataclasses.replace(posed, vertices=sunk)
    ids = np.arange(len(scan.points))
    kept, without_rule = (len(p.icp_rows(sunk_posed, ids, 0.05, False)[0]) for p in (prob, off))
    assert without_rule - kept > 0.9 * len(torso), (without_rule, kept)
