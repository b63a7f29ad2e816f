"""Fit inputs: images, masks, keypoint and camera files, default cameras, COCO ground truth.

Everything here is fast (no detector); the COCO cases read the shared data folder and skip
when it is absent.
"""
import json
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ghum_dr.fit import inputs
from ghum_dr.fit.coco import coco_ground_truth, pck
from ghum_dr.fit.inputs import (KEYPOINT_SETS, InputError, Keypoints, check_camera_sees,
                                default_camera, default_focal, load_cameras, load_image,
                                load_keypoints, load_mask, save_cameras, save_keypoints)
from ghum_dr.scenes import Camera


def shared_data() -> Path:
    env = os.environ.get("GHUM_DR_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


SKIER = shared_data() / "images" / "coco_val2017_000000000785.jpg"
needs_images = pytest.mark.skipif(not SKIER.is_file(), reason=f"shared data absent ({SKIER})")


def _rgb(h=12, w=16, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


# ----------------------------------------------------------------------------- images
def test_load_image_formats(tmp_path):
    img = _rgb()
    Image.fromarray(img).save(tmp_path / "a.png")
    out = load_image(tmp_path / "a.png")
    assert out.dtype == np.uint8 and out.shape == (12, 16, 3) and out.flags.c_contiguous
    np.testing.assert_array_equal(out, img)
    smooth = np.zeros((24, 32, 3), np.uint8)
    smooth[..., 0] = np.linspace(0, 255, 32)[None]  # red rises to the right
    smooth[..., 2] = np.linspace(0, 255, 24)[:, None]
    Image.fromarray(smooth).save(tmp_path / "a.jpg", quality=95)
    jpg = load_image(tmp_path / "a.jpg")
    assert np.abs(jpg.astype(int) - smooth).mean() < 3  # lossy, but RGB order kept
    import cv2
    assert np.abs(jpg.astype(int) - cv2.imread(str(tmp_path / "a.jpg"))[..., ::-1]).max() <= 3
    Image.fromarray(img[..., 0]).save(tmp_path / "grey.png")
    np.testing.assert_array_equal(load_image(tmp_path / "grey.png"), np.repeat(img[..., :1], 3, 2))
    rgba = np.concatenate([img, np.full((12, 16, 1), 7, np.uint8)], axis=2)
    Image.fromarray(rgba).save(tmp_path / "rgba.png")
    np.testing.assert_array_equal(load_image(tmp_path / "rgba.png"), img)  # alpha dropped
    Image.fromarray((img[..., 0].astype(np.uint16) * 257)).save(tmp_path / "deep.png")
    np.testing.assert_array_equal(load_image(tmp_path / "deep.png")[..., 1], img[..., 0])


def test_load_image_exif_orientation(tmp_path):
    img = _rgb(10, 20)
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 deg clockwise to display
    Image.fromarray(img).save(tmp_path / "rot.jpg", exif=exif, quality=100)
    assert load_image(tmp_path / "rot.jpg").shape == (20, 10, 3)


@pytest.mark.parametrize("case", ["missing", "empty", "text", "truncated_jpg", "truncated_png",
                                  "directory"])
def test_load_image_errors_name_the_file(tmp_path, case):
    path = tmp_path / f"bad_{case}.jpg"
    if case == "empty":
        path.write_bytes(b"")
    elif case == "text":
        path.write_text("this is not an image\n")
    elif case in ("truncated_jpg", "truncated_png"):
        fmt = "JPEG" if case.endswith("jpg") else "PNG"
        Image.fromarray(_rgb(64, 64)).save(path, format=fmt)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif case == "directory":
        path.mkdir()
    with pytest.raises(InputError) as err:
        load_image(path)
    assert path.name in str(err.value)
    expected = {"missing": "not found", "empty": "empty", "text": "not an image",
                "truncated_jpg": "truncated", "truncated_png": "truncated",
                "directory": "not a file"}[case]
    assert expected in str(err.value)


# ----------------------------------------------------------------------------- masks
def test_load_mask(tmp_path):
    m = np.zeros((12, 16), np.uint8)
    m[3:9, 4:10] = 255
    Image.fromarray(m).save(tmp_path / "m.png")
    out = load_mask(tmp_path / "m.png", size=(16, 12))
    assert out.dtype == np.float32 and out.shape == (12, 16)
    np.testing.assert_array_equal(out, m / 255.0)
    rgba = np.zeros((12, 16, 4), np.uint8)
    rgba[..., 3] = m
    Image.fromarray(rgba).save(tmp_path / "alpha.png")
    np.testing.assert_array_equal(load_mask(tmp_path / "alpha.png"), m / 255.0)
    np.save(tmp_path / "m.npy", m > 0)
    np.testing.assert_array_equal(load_mask(tmp_path / "m.npy", (16, 12)), m / 255.0)
    np.save(tmp_path / "soft.npy", np.full((12, 16), 0.25, np.float64))
    assert load_mask(tmp_path / "soft.npy").max() == 0.25


def test_load_mask_errors(tmp_path):
    Image.fromarray(np.zeros((12, 16), np.uint8)).save(tmp_path / "m.png")
    with pytest.raises(InputError, match=r"m\.png.*expected 32x24 \(width x height\)") as err:
        load_mask(tmp_path / "m.png", size=(32, 24))
    assert "16x12" in str(err.value)
    np.save(tmp_path / "big.npy", np.full((4, 4), 2.5))
    with pytest.raises(InputError, match=r"big\.npy.*\[0, 1\]"):
        load_mask(tmp_path / "big.npy")
    np.save(tmp_path / "cube.npy", np.zeros((4, 4, 3)))
    with pytest.raises(InputError, match="2D"):
        load_mask(tmp_path / "cube.npy")
    with pytest.raises(InputError, match="not found"):
        load_mask(tmp_path / "nope.png")


# ----------------------------------------------------------------------------- keypoints
def _sets(seed=0):
    rng = np.random.default_rng(seed)
    return {"coco17": (rng.uniform(0, 100, (17, 2)), rng.uniform(0, 1, 17)),
            "mediapipe_hand_l": (rng.uniform(0, 100, (21, 2)), np.ones(21))}


def test_keypoint_sets_table():
    assert {k: len(v) for k, v in KEYPOINT_SETS.items()} == {
        "mediapipe_pose": 33, "mediapipe_hand_l": 21, "mediapipe_hand_r": 21,
        "mediapipe_face": 478, "coco17": 17, "coco_wholebody": 133}


def test_keypoints_round_trip(tmp_path):
    path = save_keypoints(tmp_path / "kp.json", _sets(), image_size=(640, 425))
    data = json.loads(Path(path).read_text())
    assert data["format"] == "ghum_dr.keypoints/1" and data["image_size"] == [640, 425]
    kp = load_keypoints(path)
    assert isinstance(kp, Keypoints) and kp.image_size == (640, 425) and "coco17" in kp
    for name, (pts, conf) in _sets().items():
        np.testing.assert_array_equal(kp[name][0], pts)
        np.testing.assert_array_equal(kp[name][1], conf)
    # Confidence is optional in the file (defaults to 1).
    data["sets"]["coco17"].pop("confidence")
    (tmp_path / "noconf.json").write_text(json.dumps(data))
    assert load_keypoints(tmp_path / "noconf.json")["coco17"][1].tolist() == [1.0] * 17
    assert sorted(os.listdir(tmp_path)) == ["kp.json", "noconf.json"]  # no temporary files


def _write(tmp_path, obj, name="kp.json"):
    path = tmp_path / name
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return path


def _doc(**sets):
    return {"format": "ghum_dr.keypoints/1", "image_size": [64, 48], "sets": sets}


@pytest.mark.parametrize("doc, message", [
    (_doc(coco17={"points": [[1, 2]] * 16}), r"set 'coco17': expected 17 points, got 16"),
    (_doc(mediapipe_pose={"points": [[1, 2]] * 34}), r"'mediapipe_pose': expected 33 points, got 34"),
    (_doc(coco17={"points": [[1, 2, 3]] * 17}), r"'coco17': points must be 17 \[x, y\] pairs"),
    (_doc(coco17={"points": [[1, 2]] * 17, "confidence": [1] * 3}),
     r"'coco17': expected 17 confidence values"),
    (_doc(coco17={"points": [[1, 2]] * 17, "confidence": [2] * 17}), r"\[0, 1\]"),
    (_doc(coco_17={"points": [[1, 2]] * 17}), r"unknown keypoint set 'coco_17'"),
    (_doc(coco17=[[1, 2]] * 17), r"'coco17' must be an object"),
    (_doc(), r"non-empty"),
    ({"format": "openpose", "sets": {}}, r"format is 'openpose', expected 'ghum_dr.keypoints/1'"),
    ({**_doc(coco17={"points": [[1, 2]] * 17}), "image_size": [64]}, r"image_size"),
    ('{"format": "ghum_dr.keypoints/1", "image_size": [64, 48], "sets": '
     '{"coco17": {"points": [[NaN, 1]]}}}', r"NaN is not allowed"),
    ('{"format": "ghum_dr.keypoints/1",', r"not valid JSON"),
    ("", r"empty"),
])
def test_load_keypoints_errors(tmp_path, doc, message):
    path = _write(tmp_path, doc)
    with pytest.raises(InputError, match=message) as err:
        load_keypoints(path)
    assert str(path) in str(err.value)


def test_load_keypoints_unknown_set_allowed_when_not_strict(tmp_path):
    path = _write(tmp_path, _doc(my_markers={"points": [[1, 2]] * 5}))
    assert load_keypoints(path, strict=False)["my_markers"][0].shape == (5, 2)


def test_save_keypoints_validates_before_writing(tmp_path):
    good = save_keypoints(tmp_path / "kp.json", _sets(), image_size=(64, 48))
    before = Path(good).read_bytes()
    bad = _sets()
    bad["coco17"][0][3] = np.nan
    with pytest.raises(InputError, match="NaN"):
        save_keypoints(good, bad, image_size=(64, 48))
    with pytest.raises(InputError, match=r"'coco17': expected 17 points, got 5"):
        save_keypoints(good, {"coco17": (np.zeros((5, 2)), np.ones(5))}, image_size=(64, 48))
    with pytest.raises(InputError, match="image_size"):
        save_keypoints(tmp_path / "other.json", _sets())
    assert Path(good).read_bytes() == before  # the old file is intact
    assert os.listdir(tmp_path) == ["kp.json"]  # nothing half-written


# ----------------------------------------------------------------------------- cameras
def _cam(name_shift=0.0):
    return Camera.look_at([0.3 + name_shift, 1.2, 3.0], [0.0, 0.9, 0.0], width=320, height=240,
                          fov_y_deg=45.0)


def test_cameras_round_trip(tmp_path):
    cams = {"front": _cam(), "side": _cam(0.5)}
    path = save_cameras(tmp_path / "cams.json", cams)
    back = load_cameras(path)
    assert list(back) == ["front", "side"]
    for k in cams:
        np.testing.assert_allclose(back[k].K, cams[k].K)
        np.testing.assert_allclose(back[k].R, cams[k].R)
        np.testing.assert_allclose(back[k].t, cams[k].t)
        assert (back[k].width, back[k].height) == (320, 240)
    data = json.loads(Path(path).read_text())
    del data["cameras"][1]["name"]
    assert list(load_cameras(_write(tmp_path, data, "unnamed.json"))) == ["front", "view1"]


def _view(**over):
    c = _cam()
    view = {"name": "v", "K": c.K.tolist(), "R": c.R.tolist(), "t": c.t.tolist(),
            "width": 320, "height": 240}
    view.update(over)
    return {"format": "ghum_dr.cameras/1", "cameras": [view]}


@pytest.mark.parametrize("doc, message", [
    (_view(K=[[1, 0], [0, 1]]), r"camera 'v': K must have shape \(3, 3\), got \(2, 2\)"),
    (_view(t=[0, 0]), r"camera 'v': t must have shape \(3,\), got \(2,\)"),
    (_view(R=np.diag([1, 1, 2]).tolist()), r"camera 'v': R must be a rotation"),
    (_view(R=np.diag([1, 1, -1]).tolist()), r"camera 'v': R must be a rotation"),
    (_view(K=[[-5, 0, 1], [0, 5, 1], [0, 0, 1]]), r"camera 'v': K needs positive focal"),
    (_view(width=0), r"camera 'v': width must be a positive integer"),
    (_view(height=2.5), r"camera 'v': height must be a positive integer"),
    (_view(R="eye"), r"camera 'v': R must"),
    ({"format": "ghum_dr.cameras/1", "cameras": [{"name": "v", "K": np.eye(3).tolist()}]},
     r"camera 'v': missing R, t, width, height"),
    ({"format": "ghum_dr.cameras/1", "cameras": _view()["cameras"] * 2}, r"duplicate"),
    ({"format": "ghum_dr.cameras/1", "cameras": []}, r"non-empty"),
    ({"cameras": []}, r"format is None"),
])
def test_load_cameras_errors(tmp_path, doc, message):
    path = _write(tmp_path, doc, "cams.json")
    with pytest.raises(InputError, match=message) as err:
        load_cameras(path)
    assert str(path) in str(err.value)


def test_default_camera():
    cam = default_camera(640, 480)
    assert cam.fx == cam.fy == pytest.approx(800.0)  # focal = diagonal (53.13 deg diagonal)
    assert (cam.cx, cam.cy) == (320.0, 240.0)
    assert inputs.DEFAULT_DIAGONAL_FOV_DEG == pytest.approx(53.13, abs=0.01)
    assert default_focal(640, 480, fov_deg=90.0) == pytest.approx(400.0)
    # The canonical body (Y up, facing +Z) at the origin: upright, its left (+X) on the
    # image right, 1.7 m tall spanning 80% of the image height.
    head, feet, left = [0.0, 0.85, 0.0], [0.0, -0.85, 0.0], [0.3, 0.0, 0.0]
    uv = check_camera_sees(cam, np.array([head, feet, left]))
    assert uv[0, 1] < uv[1, 1] and uv[2, 0] > 320
    assert uv[1, 1] - uv[0, 1] == pytest.approx(0.8 * 480, rel=1e-6)
    np.testing.assert_allclose(cam.center, [0.0, 0.0, cam.t[2]])
    assert default_camera(480, 640).fx == pytest.approx(800.0)  # portrait: same focal
    with pytest.raises(ValueError):
        default_camera(0, 480)
    with pytest.raises(ValueError):
        default_focal(640, 480, fov_deg=180)


def test_check_camera_sees_errors():
    cam = default_camera(640, 480, distance=3.0)
    body = np.random.default_rng(0).uniform(-0.3, 0.3, (50, 3))
    assert check_camera_sees(cam, body).shape == (50, 2)
    with pytest.raises(InputError, match=r"50 of 50 points are behind the camera"):
        check_camera_sees(cam, body + [0.0, 0.0, 5.0])
    with pytest.raises(InputError, match=r"behind the camera"):
        check_camera_sees(cam, body + [0.0, 0.0, 2.8])  # camera inside the body
    with pytest.raises(InputError, match=r"only 0% of the points project inside the 640x480"):
        check_camera_sees(cam, body + [4.0, 0.0, 0.0])
    check_camera_sees(cam, body + [1.6, 0.0, 0.0], min_inside=0.0)  # partly out: allowed
    with pytest.raises(InputError, match=r"shape \(N, 3\)"):
        check_camera_sees(cam, np.zeros((4, 2)))
    with pytest.raises(InputError, match="Camera"):
        check_camera_sees("camera", body)


# ----------------------------------------------------------------------------- COCO, PCK
def test_pck():
    gt = np.array([[10.0, 10.0], [50.0, 50.0], [90.0, 10.0], [0.0, 0.0]])
    vis = np.array([2, 1, 2, 0])
    bbox = [0, 0, 100, 60]  # threshold 0.1 * 100 = 10 px
    pred = gt + [[9.0, 0.0], [0.0, 11.0], [3.0, 4.0], [500.0, 500.0]]
    assert pck(pred, gt, vis, bbox) == pytest.approx(2 / 3)  # the unlabelled point is skipped
    assert pck(pred, gt, vis, bbox, alpha=0.2) == 1.0
    assert pck(pred, gt, vis, bbox, pred_conf=[1, 1, 0, 1], min_conf=0.5) == pytest.approx(1 / 3)
    with pytest.raises(ValueError):
        pck(pred[:3], gt, vis, bbox)
    with pytest.raises(ValueError):
        pck(pred, gt, np.zeros(4), bbox)


@needs_images
def test_coco_ground_truth_skier():
    pts, vis, bbox = coco_ground_truth(SKIER)  # the shared copy's name carries the COCO id
    assert pts.shape == (17, 2) and vis.shape == (17,) and (vis == 2).all()
    np.testing.assert_allclose(bbox, [280.79, 44.73, 218.7, 346.68])
    assert pts[0].tolist() == [367.0, 81.0]  # nose
    assert pts[:, 0].min() >= bbox[0] - 1 and pts[:, 1].max() <= bbox[1] + bbox[3] + 1
    same, _, _ = coco_ground_truth("000000000785.jpg")
    np.testing.assert_array_equal(same, pts)
    wb, wvis, wbox = coco_ground_truth(SKIER, kind="coco_wholebody")
    assert wb.shape == (133, 2) and len(KEYPOINT_SETS["coco_wholebody"]) == 133
    np.testing.assert_array_equal(wb[:17], pts)
    assert (wvis[17 + 6 + 68:17 + 6 + 68 + 21] == 0).all()  # left hand not labelled
    assert (wvis[-21:] > 0).sum() > 10  # right hand labelled
    with pytest.raises(InputError, match="no COCO image matches"):
        coco_ground_truth("holiday.jpg")
