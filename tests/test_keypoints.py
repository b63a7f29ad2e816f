"""Keypoint definitions (COCO, MediaPipe) on GHUM: the JSON asset, mirror symmetry,
placement, differentiable gathering and the closest-point mapping to other topologies."""
import types

import numpy as np
import pytest

import ghum_dr  # noqa: F401  (backend before drjit)
import drjit as dr

from ghum_dr import keypoints as K
from ghum_dr.model_drjit import Float
from ghum_dr.scenes import SilhouetteRenderer, look_at

COCO = ("nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder",
        "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip",
        "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle")
MP_POSE = ("nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner",
           "right_eye", "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right",
           "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist",
           "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index", "left_thumb",
           "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
           "right_ankle", "left_heel", "right_heel", "left_foot_index", "right_foot_index")
MP_HAND = ("wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip", "index_finger_mcp",
           "index_finger_pip", "index_finger_dip", "index_finger_tip", "middle_finger_mcp",
           "middle_finger_pip", "middle_finger_dip", "middle_finger_tip", "ring_finger_mcp",
           "ring_finger_pip", "ring_finger_dip", "ring_finger_tip", "pinky_mcp", "pinky_pip",
           "pinky_dip", "pinky_tip")
FLIP = np.array([-1.0, 1.0, 1.0])


def _compare(a, b, where=""):
    """JSON-like structures equal, floats to 1e-6."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), where
        for k in a:
            _compare(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _compare(x, y, f"{where}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert a == pytest.approx(b, abs=1e-6), where
    else:
        assert a == b, where


def test_json_asset_equals_builder_output(ghum_artist):
    _compare(K.build_keypoints(ghum_artist), K.keypoint_definitions(), "keypoints.json")


def test_set_sizes_orders_and_kinds():
    assert K.available_sets() == list(K.SET_NAMES)
    assert K.keypoint_set("coco17").names == COCO
    assert K.keypoint_set("mediapipe_pose").names == MP_POSE
    for side in "lr":
        s = K.keypoint_set(f"mediapipe_hand_{side}")
        assert s.names == MP_HAND
        assert s.joints[0] == f"wrist_{side}" and s.surface[4] == f"thumb_tip_{side}"
    face = K.keypoint_set("mediapipe_face")
    assert 10 <= len(face) <= 20
    idx = face.mediapipe_index
    assert list(idx) == sorted(idx) and len(set(idx)) == len(idx) and idx.min() >= 0 and idx.max() < 468
    assert dict(zip(idx, face.names))[33] == "right_eye_outer"
    coco = K.keypoint_set("coco17")
    assert [k for k, n in zip(coco.kinds, coco.names) if n.endswith("shoulder")] == ["joint"] * 2
    assert [k for k, n in zip(coco.kinds, coco.names) if "eye" in n or "ear" in n] == ["surface"] * 4
    with pytest.raises(KeyError, match="No keypoint set"):
        K.keypoint_set("openpose25")


@pytest.mark.parametrize("name", ["coco17", "mediapipe_pose", "mediapipe_face"])
def test_left_right_mirror_consistency(ghum_artist, name):
    """Mirroring the rest body (x -> -x) maps every keypoint onto its counterpart."""
    s = K.keypoint_set(name)
    p = K.keypoints_numpy(ghum_artist, None, name)[0]
    assert len(set(s.mirror)) == len(s)  # a permutation
    np.testing.assert_allclose(p[s.mirror] * FLIP, p, atol=1e-3)
    for i, n in enumerate(s.names):  # the subject's left is +X
        if "left" in n:
            assert p[i, 0] > 0.005, n
        elif "right" in n:
            assert p[i, 0] < -0.005, n
        else:
            assert abs(p[i, 0]) < 1e-3, n


def test_hands_mirror_each_other(ghum_artist):
    left = K.keypoints_numpy(ghum_artist, None, "mediapipe_hand_l")[0]
    right = K.keypoints_numpy(ghum_artist, None, "mediapipe_hand_r")[0]
    np.testing.assert_allclose(right * FLIP, left, atol=1e-3)
    assert np.all(left[:, 0] > 0.3)


def test_face_points_are_plausible(ghum_artist):
    """Geometric sanity of the rule-based points on the mean face (metres)."""
    s = K.keypoint_set("mediapipe_face")
    p = dict(zip(s.names, K.keypoints_numpy(ghum_artist, None, "mediapipe_face")[0]))
    eye_w = p["left_eye_outer"][0] - p["left_eye_inner"][0]
    assert 0.015 < eye_w < 0.04
    assert p["left_eye_upper_lid"][1] > p["left_eye_lower_lid"][1]
    assert 0.035 < p["mouth_left"][0] - p["mouth_right"][0] < 0.065
    assert p["chin"][1] < p["lower_lip"][1] < p["mouth_left"][1] < p["upper_lip"][1] < p["nose_tip"][1]
    assert p["nose_tip"][2] == max(q[2] for q in p.values())  # the most anterior point
    assert p["nose_bridge"][1] == pytest.approx(p["left_eye_inner"][1], abs=1e-6)


def test_projected_coco_keypoints_land_on_the_silhouette(ghum_artist):
    cam = look_at([0.0, 0.0, 4.5], [0.0, 0.0, 0.0], width=96, height=96, fov_y_deg=25.0)
    sil = np.array(SilhouetteRenderer(cam, ghum_artist.faces, ghum_artist.rest_vertices, spp=16).render(seed=0))
    uv = cam.project(K.keypoints_numpy(ghum_artist, None, "coco17")[0])
    assert np.all((uv > 0) & (uv < 96))
    u, v = np.floor(uv).astype(int).T
    assert np.all(sil[v, u] > 0.5), dict(zip(COCO, sil[v, u].round(2)))


def test_model_keypoints_match_numpy_and_differentiate(ghum_artist):
    params = ghum_artist.sample(batch=2, seed=3)
    out = ghum_artist(params)
    for name in ("coco17", "mediapipe_hand_r"):
        kp = K.model_keypoints(ghum_artist, out, name)
        assert tuple(kp.shape) == (2, len(K.keypoint_set(name)), 3)
        np.testing.assert_allclose(kp.numpy(), K.keypoints_numpy(ghum_artist, out, name), atol=1e-6)
    # joint keypoints are the output joints; surface ones lie on the posed surface
    np.testing.assert_allclose(K.keypoints_numpy(ghum_artist, out, "coco17")[:, 5],
                               out.joints.numpy()[:, ghum_artist.skeleton.index("shoulder_l")], atol=1e-7)
    # gradient of a linear function of the keypoints w.r.t. theta and beta_b: AD vs FD
    q = params.to_drjit(requires_grad=True)
    w = np.random.default_rng(0).normal(size=(2, 17, 3))
    kp = K.model_keypoints(ghum_artist, ghum_artist(q), "coco17")
    dr.backward(dr.sum(kp.array * Float(w.ravel())))
    ad_theta, ad_beta = dr.grad(q.theta).numpy(), dr.grad(q.beta_b).numpy()
    for field, i, ad in (("theta", ghum_artist.skeleton.dof_index("elbow_l", "x"), ad_theta[0]),
                         ("theta", ghum_artist.skeleton.dof_index("head", "y"), ad_theta[0]),
                         ("beta_b", 0, ad_beta[0])):
        h = 1e-3
        vals = []
        for sign in (1, -1):
            p = params.numpy()
            getattr(p, field)[0, i] += sign * h
            vals.append((K.keypoints_numpy(ghum_artist, ghum_artist(p), "coco17") * w).sum())
        fd = (vals[0] - vals[1]) / (2 * h)
        assert ad[i] == pytest.approx(fd, rel=1e-2, abs=1e-4), (field, i)


def test_other_topologies_map_by_closest_point(ghum_artist):
    """A model that is not GHUM gets its surface keypoints by closest point on its own rest
    surface: here GHUM's mesh with its triangles shuffled, so the answer is known."""
    order = np.random.default_rng(0).permutation(len(ghum_artist.faces))
    other = types.SimpleNamespace(name="other", faces=ghum_artist.faces[order], skeleton=ghum_artist.skeleton,
                                  rest_vertices=ghum_artist.rest_vertices, n_vertices=ghum_artist.n_vertices)
    joints = ghum_artist.rest_joints()
    for name in ("mediapipe_face", "coco17"):
        mine = K.keypoints_numpy(other, (ghum_artist.rest_vertices, joints), name)
        ref = K.keypoints_numpy(ghum_artist, None, name)
        np.testing.assert_allclose(mine, ref, atol=1e-5)


def test_ghuml_keypoints_close_to_ghum(ghuml_artist, ghum_artist):
    """GHUML (when built) lies on the GHUM surface: its keypoints are within a few mm
    (fingertips ~6 mm: the coarse mesh rounds them off)."""
    for name in ("coco17", "mediapipe_face", "mediapipe_hand_l"):
        a = K.keypoints_numpy(ghuml_artist, None, name)[0]
        b = K.keypoints_numpy(ghum_artist, None, name)[0]
        s = K.keypoint_set(name)
        surface = np.asarray(s.kinds) == "surface"
        err = np.linalg.norm(a - b, axis=1)
        assert err[surface].max(initial=0) < 0.01, (name, err.round(4))
        assert err[~surface].max(initial=0) < 0.01, (name, err.round(4))
