"""The scan world's rig posing: MakeHuman's 163-bone rig, GHUM theta mapped onto it, DQS."""
import numpy as np
import pytest

from ghum_dr.kinematics import forward_kinematics, load_skeleton, skin
from ghum_dr.template import makehuman as mh
from ghum_dr.template import population as pop
from ghum_dr.template.mesh import ghum_mesh
from ghum_dr.world import poses, rig
from ghum_dr.world.generate import model_frames


@pytest.fixture(scope="module")
def subject():
    body = pop.body_vertices(pop.sample_population(1, seed=3)[0])
    rest = rig.rest_rig(body, frames=model_frames())
    mesh = ghum_mesh()
    W = rig.skin_weight_matrix(mesh.source.astype(np.int64).tobytes())
    return body, rest, body[mesh.source], W


def _random_theta(seed, scale=0.3):
    skeleton = load_skeleton()
    theta, _ = poses.random_pose(np.random.default_rng(seed), scale=scale)
    theta[skeleton.dof_joint == 0] = np.radians([10.0, 35.0, -5.0])
    return theta


def test_bone_plan_covers_every_listed_bone():
    plan = rig.bone_plan()
    skeleton = load_skeleton()
    assert len(plan.names) == len(mh.rig()) == 163
    listed = {b for j in skeleton.joints for b in j.makehuman_bones}
    assert {plan.names[b] for b in np.flatnonzero(plan.joint >= 0)} == listed
    roles = dict(zip(plan.names, plan.role))
    assert roles["upperarm02.L"] == rig.CHAIN and roles["neck03"] == rig.CHAIN
    assert roles["metacarpal2.R"] == rig.FOLLOWER and roles["root"] == rig.DRIVER
    for b in np.flatnonzero(plan.parent >= 0):  # parents come first
        assert plan.parent[b] < b


def test_quaternions_round_trip_against_scipy():
    from scipy.spatial.transform import Rotation

    rotations = Rotation.random(500, random_state=0)
    q = rig.quat_from_matrix(rotations.as_matrix())
    expected = rotations.as_quat()[:, [3, 0, 1, 2]]
    expected *= np.sign(expected[:, :1])
    np.testing.assert_allclose(q, expected, atol=1e-12)
    np.testing.assert_allclose(rig.matrix_from_quat(q), rotations.as_matrix(), atol=1e-12)
    assert tuple(rig.quat_from_matrix(np.eye(3))) == (1.0, 0.0, 0.0, 0.0)


def test_zero_pose_reproduces_the_rest_mesh(subject):
    body, rest, vertices, W = subject
    R, t = rig.bone_transforms(rest, np.zeros(load_skeleton().n_dofs))
    np.testing.assert_allclose(R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(rig.dual_quaternion_skin(vertices, W, R, t), vertices, atol=1e-9)
    np.testing.assert_allclose(rig.linear_blend_skin(vertices, W, R, t), vertices, atol=1e-9)
    np.testing.assert_allclose(rig.posed_joints(rest, R, t), rest.centres, atol=1e-12)


def test_rest_rig_matches_makehuman_joint_placement(subject):
    """Bone heads come from MakeHuman's own rig spec (joint cubes / vertex means) on this body."""
    body, rest, _, _ = subject
    rig_spec = mh.rig()
    plan = rig.bone_plan()
    for name in ("upperarm01.L", "lowerleg01.R", "head", "finger2-1.L"):
        b = plan.names.index(name)
        np.testing.assert_allclose(rest.heads[b], mh.bone_point(rig_spec[name]["head"], body))
    # the weights are MakeHuman's artist weights, each vertex's summing to 1
    assert np.allclose(subject[3].sum(1), 1.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_posed_joints_equal_ghum_forward_kinematics(subject, seed):
    """theta drives the rig so that the joint centres move exactly as GHUM's FK says."""
    _, rest, _, _ = subject
    theta, translation = _random_theta(seed), np.array([0.1, -0.2, 0.3])
    R, t = rig.bone_transforms(rest, theta, translation)
    _, expected = forward_kinematics(load_skeleton(), theta[None], translation[None],
                                     rest.centres, model_frames())
    np.testing.assert_allclose(rig.posed_joints(rest, R, t), expected[0], atol=1e-10)


def test_bone_transforms_are_rigid_and_twist_is_split(subject):
    _, rest, _, _ = subject
    skeleton = load_skeleton()
    theta = np.zeros(skeleton.n_dofs)
    theta[skeleton.dof_index("shoulder_l", "z")] = np.radians(60.0)  # upper-arm twist
    R, t = rig.bone_transforms(rest, theta)
    assert np.allclose(np.einsum("bij,bkj->bik", R, R), np.eye(3), atol=1e-12)
    plan = rig.bone_plan()
    angle = lambda name: np.degrees(np.arccos((np.trace(R[plan.names.index(name)]) - 1) / 2))  # noqa: E731
    # the twist is shared by upperarm01/02: about half after the first bone (the template's
    # z axis and this subject's bone differ slightly, so a little swing remains), all after
    # the second
    assert angle("upperarm01.L") == pytest.approx(30.0, abs=1.0)
    assert angle("upperarm02.L") == pytest.approx(60.0, abs=1e-6)
    assert angle("lowerarm01.L") == pytest.approx(60.0, abs=1e-6)


def test_dqs_is_rigid_where_one_bone_rules_and_differs_from_lbs_elsewhere(subject):
    _, rest, vertices, W = subject
    R, t = rig.bone_transforms(rest, _random_theta(2))
    dqs = rig.dual_quaternion_skin(vertices, W, R, t)
    lbs = rig.linear_blend_skin(vertices, W, R, t)
    single = W.max(axis=1) > 1 - 1e-9
    assert single.sum() > 1000
    np.testing.assert_allclose(dqs[single], lbs[single], atol=1e-9)
    gap = np.linalg.norm(dqs - lbs, axis=1)
    assert gap.max() > 0.005  # DQS keeps volume where LBS collapses (elbows, shoulders)


def test_63_joint_lbs_cannot_reproduce_the_rig(subject):
    """What the GHUM model's own skinning gives for the same theta differs by mm-cm."""
    _, rest, vertices, W = subject
    theta = _random_theta(4)
    R, t = rig.bone_transforms(rest, theta)
    world = rig.dual_quaternion_skin(vertices, W, R, t)
    with np.load(__import__("ghum_dr.assets", fromlist=["x"]).__path__[0] + "/ghum.npz") as a:
        joints, weights = a["skin_joints"], a["skin_weights"].astype(float)
    rot, pos = forward_kinematics(load_skeleton(), theta[None], np.zeros((1, 3)), rest.centres,
                                  model_frames())
    lbs63 = skin(rot, pos, rest.centres, vertices, joints, weights)[0]
    error = np.linalg.norm(lbs63 - world, axis=1)
    assert np.median(error) < 0.01      # same pose, same body ...
    assert error.max() > 0.01           # ... but not the same deformation


def _fingertips(theta, rest):
    skeleton = load_skeleton()
    rot, pos = forward_kinematics(skeleton, theta[None], np.zeros((1, 3)), rest.centres, model_frames())
    tips = {}
    for finger in ("thumb", "index", "middle", "pinky"):
        j = skeleton.index(f"{finger}_3_l")
        tips[finger] = rot[0, j] @ (rest.joint_tails[j] - rest.centres[j]) + pos[0, j]
    return tips, pos[0]


def test_gestures_do_what_their_names_say(subject):
    _, rest, _, _ = subject
    skeleton = load_skeleton()
    tips = {name: _fingertips(poses.gesture_pose(name, "l"), rest) for name in poses.GESTURES}
    gap = lambda name, a, b: np.linalg.norm(tips[name][0][a] - tips[name][0][b])  # noqa: E731
    assert gap("pinch", "thumb", "index") < 0.02                      # thumb meets index
    assert gap("spread", "index", "pinky") > gap("relaxed", "index", "pinky") + 0.03
    palm = lambda name: tips[name][1][skeleton.index("middle_1_l")]  # noqa: E731
    for finger in ("index", "middle", "pinky"):
        assert np.linalg.norm(tips["fist"][0][finger] - palm("fist")) < 0.05
    assert np.linalg.norm(tips["point"][0]["index"] - palm("point")) > 0.07  # index stays out
    thumb_over = np.linalg.norm(tips["fist"][0]["thumb"] - tips["fist"][1][skeleton.index("middle_2_l")])
    assert thumb_over < 0.035                                          # thumb tucked over fingers
    from ghum_dr.prior.hand_poses import POSES
    assert poses.GESTURES is POSES  # one table: the world poses hands from the prior's library
    right = poses.gesture_pose("fist", "r")
    np.testing.assert_allclose(skeleton.mirror_theta(right), poses.gesture_pose("fist", "l"), atol=1e-12)
    assert not skeleton.violations(right)


def test_mocap_poses_are_turned_but_keep_their_lean():
    from scipy.spatial.transform import Rotation

    mocap = poses.mocap_poses()
    if mocap is None:
        pytest.skip("ghum_dr.prior ships no mocap poses")
    skeleton = load_skeleton()
    root = [skeleton.dof_index("pelvis", a) for a in "xyz"]
    rng = np.random.default_rng(0)
    for _ in range(5):
        theta, info = poses.mocap_pose(mocap, rng)
        source = mocap[info["mocap_frame"]]
        forward = Rotation.from_euler("XYZ", theta[root]).apply([0, 0, 1.0])
        assert np.degrees(np.arctan2(forward[0], forward[2])) == pytest.approx(info["yaw_deg"], abs=1e-6)
        up_new = Rotation.from_euler("XYZ", theta[root]).apply([0, 1.0, 0])[1]
        up_old = Rotation.from_euler("XYZ", source[root]).apply([0, 1.0, 0])[1]
        assert up_new == pytest.approx(up_old, abs=1e-9)               # same lean
        body = np.setdiff1d(skeleton.group_dofs("body"), root)
        np.testing.assert_allclose(theta[body], source[body])
