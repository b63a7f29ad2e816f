"""The hand-pose library does what its names say, on both hands: measured on GHUM's posed
mean-shape mesh (fingertips = the ``mediapipe_hand_*`` surface keypoints, knuckles and
wrist = joint centres), not on the angle values."""
import numpy as np
import pytest

from ghum_dr.keypoints import keypoint_set, keypoints_numpy

CM = 0.01


@pytest.fixture(scope="module")
def hands(ghum):
    """{side: {pose: {keypoint name: (3,) metres}}} for every library pose on both hands."""
    from ghum_dr.prior import hand_pose_library

    lib = hand_pose_library(ghum.skeleton)
    names = list(lib)
    params = ghum.zero_params(len(names))
    params.theta[:] = np.stack([lib[n] for n in names])
    out = ghum(params.to_drjit())
    result = {}
    for side in "lr":
        kset = keypoint_set(f"mediapipe_hand_{side}")
        kp = keypoints_numpy(ghum, out, f"mediapipe_hand_{side}")
        result[side] = {n: dict(zip(kset.names, kp[i])) for i, n in enumerate(names)}
    return result


def gap(points, a, b):
    return float(np.linalg.norm(points[a] - points[b]))


def palm(points):
    """The palm centre: mean of the wrist and the four finger MCP joints."""
    return np.mean([points[k] for k in ("wrist", "index_finger_mcp", "middle_finger_mcp",
                                        "ring_finger_mcp", "pinky_mcp")], axis=0)


TIPS = ("index_finger_tip", "middle_finger_tip", "ring_finger_tip", "pinky_tip")


@pytest.mark.parametrize("side", ["l", "r"])
def test_thumb_meets_the_index_in_pinches(hands, side):
    h = hands[side]
    for name in ("pinch", "ok_sign"):
        assert gap(h[name], "thumb_tip", "index_finger_tip") < 1.5 * CM, name
    tripod = h["tripod"]
    pads = {"c": 0.5 * (tripod["index_finger_tip"] + tripod["middle_finger_tip"]), "t": tripod["thumb_tip"]}
    assert gap(pads, "c", "t") < 1.5 * CM
    lateral = h["lateral_pinch"]  # key grip: thumb pad on the side of the index's middle phalanx
    side_of_index = {"p": 0.5 * (lateral["index_finger_pip"] + lateral["index_finger_dip"]),
                     "t": lateral["thumb_tip"]}
    assert gap(side_of_index, "p", "t") < 2.0 * CM
    # and without the thumb's opposition they are apart
    assert gap(h["flat"], "thumb_tip", "index_finger_tip") > 6 * CM


@pytest.mark.parametrize("side", ["l", "r"])
def test_fist_closes_fingers_onto_the_palm_with_the_thumb_over_them(hands, side):
    h = hands[side]
    for tip in TIPS:
        assert np.linalg.norm(h["fist"][tip] - palm(h["fist"])) < 5 * CM, tip
        assert np.linalg.norm(h["flat"][tip] - palm(h["flat"])) > 7 * CM, tip
    fist = h["fist"]
    over = {"f": 0.5 * (fist["index_finger_pip"] + fist["middle_finger_pip"]), "t": fist["thumb_tip"]}
    assert gap(over, "f", "t") < 3 * CM                                   # thumb over the fingers
    # the tuck brings the thumb towards the palm, not away from it
    assert np.linalg.norm(fist["thumb_tip"] - palm(fist)) < \
        np.linalg.norm(h["flat"]["thumb_tip"] - palm(h["flat"])) - 2 * CM
    # point / V sign: only the named fingers stay out
    assert np.linalg.norm(h["point"]["index_finger_tip"] - palm(h["point"])) > 7 * CM
    assert np.linalg.norm(h["point"]["middle_finger_tip"] - palm(h["point"])) < 5 * CM
    for tip in TIPS[:2]:
        assert np.linalg.norm(h["v_sign"][tip] - palm(h["v_sign"])) > 7 * CM
    # thumbs up: fingers in, thumb out, away from the curled fingers
    up = h["thumbs_up"]
    assert gap(up, "thumb_tip", "middle_finger_pip") > gap(fist, "thumb_tip", "middle_finger_pip") + 3 * CM


@pytest.mark.parametrize("side", ["l", "r"])
def test_spread_orders_finger_and_thumb_gaps(hands, side):
    h = hands[side]
    spread = [gap(h[n], "index_finger_tip", "pinky_tip") for n in ("spread", "flat", "fist")]
    assert spread[0] > spread[1] + 2 * CM and spread[1] > spread[2] + 2 * CM
    assert gap(h["v_sign"], "index_finger_tip", "middle_finger_tip") > \
        gap(h["flat"], "index_finger_tip", "middle_finger_tip") + 1 * CM
    assert gap(h["spread"], "thumb_tip", "index_finger_tip") > \
        gap(h["flat"], "thumb_tip", "index_finger_tip") + 3 * CM
    # grasps hold an object: thumb opposite the fingers, a few centimetres from them
    assert 2 * CM < gap(h["power_grasp"], "thumb_tip", "index_finger_tip") < 5 * CM


def test_right_hand_is_the_mirror_image(hands, ghum):
    """Same shapes on both sides: every distance above agrees between the hands (the
    right hand's y / z senses flip through ``mirror_theta``)."""
    for name in hands["l"]:
        left, right = hands["l"][name], hands["r"][name]
        for a, b in (("thumb_tip", "index_finger_tip"), ("thumb_tip", "wrist"),
                     ("index_finger_tip", "pinky_tip")):
            assert gap(left, a, b) == pytest.approx(gap(right, a, b), abs=2e-3), (name, a, b)
        # and the right hand is the x-reflection of the left (GHUM's rest pose is symmetric)
        np.testing.assert_allclose(right["thumb_tip"] * [-1, 1, 1], left["thumb_tip"], atol=3e-3)
