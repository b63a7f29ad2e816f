"""ghum_dr.fit: the fitting engine (fitting.py) and the ``fit`` command (cli.py).

Synthetic recovery: GHUM with known (theta, beta_b, beta_f, root pose) is rendered by known
cameras; the targets are its silhouette (a binary mask from a 64 spp render) and its
``mediapipe_pose`` keypoints projected exactly. ``fit`` starts from the defaults (six
initial configurations). Errors are the mean 3D distance over the 28 body joints with **no
alignment** (the camera is known, so translation and scale are observable; the report also
gives a translation-aligned number). Shape error: mean vertex distance of the rest shapes
(zero pose, pelvis at the origin) against the true one, compared with the mean shape's.
"""
import json
import os

import numpy as np
import pytest

import ghum_dr
from ghum_dr.fit import FitConfig, FitTargets, fit
from ghum_dr.fit.inputs import InputError
from ghum_dr.scenes import SilhouetteRenderer, look_at

KP_SET = "mediapipe_pose"


# ----------------------------------------------------------------------------- helpers
def true_params(model, seed=3):
    p = model.sample(seed=seed, pose_scale=0.12, shape_scale=1.0, expression_scale=0.5)
    p.theta[0, :3] = [0.05, np.radians(20), 0.0]
    p.translation[0] = [0.05, 0.0, 0.1]
    return p


def ring_cameras(n, size, distance=3.4):
    cams = []
    for k in range(n):
        a = np.radians(15 + 360.0 * k / n)
        eye = np.array([0.0, 0.1, 0.0]) + distance * np.array([np.sin(a), 0.05, np.cos(a)])
        cams.append(look_at(eye, [0.0, 0.05, 0.05], width=size, height=size, fov_y_deg=30))
    return cams


def synthetic_targets(model, params, cameras, kp_set=KP_SET, mask=True):
    from ghum_dr.keypoints import keypoints_numpy

    out = model(params)
    v = out.vertices.numpy()[0]
    kp3 = keypoints_numpy(model, out, kp_set)[0]
    targets = []
    for i, cam in enumerate(cameras):
        m = None
        if mask:
            cover = SilhouetteRenderer(cam, model.faces, v, 64, 1).render(None, seed=99).numpy()
            m = (cover >= 0.5).astype(np.float32)
        pts = cam.project(kp3)
        targets.append(FitTargets(camera=cam, mask=m, keypoints={kp_set: (pts, np.ones(len(pts)))},
                                  name=f"cam{i}"))
    return targets, out


def body_joints(model):
    return np.array([i for i, j in enumerate(model.skeleton.joints) if j.group == "body"])


def joint_errors_mm(model, result, out_true):
    b = body_joints(model)
    jt, jf = out_true.joints.numpy()[0][b], result.joints[b]
    raw = np.linalg.norm(jf - jt, axis=1).mean() * 1e3
    aligned = np.linalg.norm((jf - jf.mean(0)) - (jt - jt.mean(0)), axis=1).mean() * 1e3
    return raw, aligned


def rest_shape(model, beta_b):
    q = model.zero_params(1)
    q.beta_b[0] = beta_b
    o = model(q)
    return o.vertices.numpy()[0] - o.joints.numpy()[0][0]


def shape_errors_mm(model, result, p_true):
    vt = rest_shape(model, p_true.beta_b[0])
    fitted = np.linalg.norm(rest_shape(model, result.params.beta_b[0]) - vt, axis=1).mean() * 1e3
    mean = np.linalg.norm(rest_shape(model, np.zeros(model.n_shape)) - vt, axis=1).mean() * 1e3
    return fitted, mean


def quick_config(**kw):
    base = dict(render_size=64, progress=False, inits=("rest",), top_k=1, global_iterations=15,
                body_iterations=20, shape_iterations=10, full_iterations=3, eval_spp=8)
    base.update(kw)
    return FitConfig(**base)


@pytest.fixture(scope="module")
def mono_case(ghum):
    p = true_params(ghum)
    targets, out = synthetic_targets(ghum, p, ring_cameras(1, 96))
    return p, targets, out


# ----------------------------------------------------------------------------- bad inputs
def test_mask_of_wrong_size_is_rejected(ghum, mono_case):
    _, targets, _ = mono_case
    bad = FitTargets(camera=targets[0].camera, mask=np.ones((50, 60), np.float32),
                     keypoints=targets[0].keypoints)
    with pytest.raises(InputError, match="mask is 60x50"):
        fit(ghum, [bad], quick_config())


def test_keypoints_with_wrong_count_are_rejected(ghum, mono_case):
    _, targets, _ = mono_case
    pts, conf = targets[0].keypoints[KP_SET]
    bad = FitTargets(camera=targets[0].camera, mask=targets[0].mask,
                     keypoints={KP_SET: (pts[:30], conf[:30])})
    with pytest.raises(InputError, match="expected 33"):
        fit(ghum, [bad], quick_config())
    bad = FitTargets(camera=targets[0].camera, keypoints={KP_SET: (pts, conf[:5])})
    with pytest.raises(InputError, match="confidences"):
        fit(ghum, [bad], quick_config())
    bad = FitTargets(camera=targets[0].camera, keypoints={"openpose25": (pts, conf)})
    with pytest.raises(InputError, match="openpose25"):
        fit(ghum, [bad], quick_config())


def test_nothing_to_fit_and_bad_config_are_rejected(ghum, mono_case):
    _, targets, _ = mono_case
    pts, _ = targets[0].keypoints[KP_SET]
    with pytest.raises(InputError, match="nothing to fit"):
        fit(ghum, [FitTargets(camera=targets[0].camera,
                              keypoints={KP_SET: (pts, np.zeros(len(pts)))})], quick_config())
    with pytest.raises(InputError, match="optimizer"):
        fit(ghum, targets, quick_config(optimizer="sgd"))
    with pytest.raises(InputError, match="inits"):
        fit(ghum, targets, quick_config(inits=("t_pose",)))


def test_camera_that_does_not_see_the_body_is_rejected(ghum, mono_case):
    p, targets, _ = mono_case
    # a start behind the camera
    behind = p.numpy()
    behind.translation[0] = 2.0 * targets[0].camera.center
    with pytest.raises(InputError, match="does not see the body"):
        fit(ghum, targets, quick_config(init_params=behind))
    # a second calibrated view that looks away from where the first one sees the person
    away = look_at([0.0, 0.1, -3.4], [0.0, 0.1, -8.0], width=96, height=96, fov_y_deg=30)
    second = FitTargets(camera=away, mask=targets[0].mask, keypoints=targets[0].keypoints,
                        name="away")
    with pytest.raises(InputError, match="view away"):
        fit(ghum, [targets[0], second], quick_config())


def test_start_poses_the_camera_does_not_see_are_skipped(ghum, mono_case):
    from ghum_dr.fit.fitting import _starts_in_view

    p, targets, _ = mono_case
    behind = p.numpy()
    behind.translation[0] = 2.0 * targets[0].camera.center
    with pytest.warns(UserWarning, match="behind"):
        kept, unseen = _starts_in_view(ghum, targets, {"seen": p.numpy(), "behind": behind})
    assert list(kept) == ["seen"] and list(unseen) == ["behind"]
    assert "does not see the body" in unseen["behind"]
    with pytest.raises(InputError, match="init 'behind'"):
        _starts_in_view(ghum, targets, {"behind": behind})


def test_cli_bad_inputs_write_nothing(tmp_path, capsys):
    import argparse

    from ghum_dr.fit.cli import add_fit_command, run_fit_command
    from ghum_dr.scenes import save_png

    image = tmp_path / "person.png"
    save_png(image, np.full((40, 30, 3), 128, np.uint8))
    mask = tmp_path / "mask.png"
    save_png(mask, np.zeros((20, 20), np.uint8))
    parser = argparse.ArgumentParser()
    add_fit_command(parser.add_subparsers(dest="command"))
    out = tmp_path / "out"
    args = parser.parse_args(["fit", str(image), "--masks", str(mask), "--out", str(out),
                              "--quiet"])
    assert run_fit_command(args, log=lambda *a: None) == 2
    assert "does not match" in capsys.readouterr().err
    assert not out.exists()
    args = parser.parse_args(["fit", str(image), str(image), "--out", str(out), "--quiet"])
    assert run_fit_command(args, log=lambda *a: None) == 2
    assert "--cameras" in capsys.readouterr().err
    assert not out.exists()


# ----------------------------------------------------------------------------- internals
def test_root_rotation_vector_matches_euler_and_gradients(ghum):
    """The Dr.Jit parameterisation (rotation vector about R_ref -> XYZ Euler) equals the
    numpy one, and its gradient matches central finite differences."""
    import drjit as dr

    from ghum_dr.fit import fitting as F

    rng = np.random.default_rng(0)
    base = ghum.zero_params(1)
    base.theta[0, :3] = [0.3, 1.45, -0.2]  # near the Euler gimbal (b -> 90 deg)
    lower, upper = ghum.joint_limits
    lay = F._Layout(base=base, theta_free=F._free_theta(ghum, ["body"]), root_free=True,
                    R_ref=F._rot_xyz(base.theta[0, :3]), trans_free=True, beta_b_free=True,
                    beta_f_free=False, lower=lower, upper=upper, beta_bound=5.0)
    x = lay.x0() + rng.normal(size=lay.size) * 0.05
    x[lay.sl_theta] = np.clip(x[lay.sl_theta], lower[lay.theta_free], upper[lay.theta_free])
    p_np = lay.params(x)
    p_dr = lay.params_dr(F._jit_float(x))
    assert np.allclose(p_dr.theta.numpy(), p_np.theta, atol=2e-5)
    assert np.allclose(F._rot_xyz(p_np.theta[0, :3]),
                       F._rot_xyz(base.theta[0, :3]) @ F._rodrigues_np(x[lay.sl_root]), atol=1e-9)
    w = rng.normal(size=(ghum.skeleton.n_joints, 3))

    def f(xv, grad=False):
        xf = F._jit_float(xv)
        if grad:
            dr.enable_grad(xf)
        out = ghum(lay.params_dr(xf))
        loss = dr.sum(out.joints.array * F._jit_float(w))
        if grad:
            dr.backward(loss)
            return dr.grad(xf).numpy()
        return float(loss.numpy()[0])

    g = f(x, grad=True)
    for i in [lay.sl_root.start, lay.sl_root.start + 1, lay.sl_root.start + 2,
              lay.sl_trans.start, 5, lay.sl_beta_b.start]:
        e = np.zeros(lay.size)
        e[i] = 1e-3
        fd = (f(x + e) - f(x - e)) / 2e-3
        assert abs(fd - g[i]) < 0.02 * max(1.0, abs(fd)), (i, fd, g[i])


def test_mask_resampling_preserves_area_and_camera_scaling(ghum):
    from ghum_dr.fit import fitting as F

    cam = ring_cameras(1, 101)[0]
    mask = np.zeros((101, 101), np.float32)
    mask[20:80, 33:61] = 1.0
    small = F._scaled_camera(cam, 0.5)
    assert (small.width, small.height) == (51, 51)
    low = F._resample_mask(mask, small, 0.5)
    assert abs(low.sum() / 0.25 - mask.sum()) < 1e-3 * mask.sum()
    pts = np.array([[0.1, 0.5, 0.2], [-0.3, -0.6, 0.1]])
    assert np.allclose(small.project(pts), cam.project(pts) * 0.5, atol=1e-9)
    labels = np.full((101, 101), -1)
    labels[20:80, 33:61] = 4
    assert set(np.unique(F._resample_labels(labels, small, 0.5))) == {-1, 4}


def test_keypoint_only_fit_is_deterministic_and_initialises_translation(ghum, mono_case):
    """No mask: a render-free fit. The translation estimate (depth from the keypoints'
    pixel size) puts the body near the truth before any optimisation; two runs agree."""
    from ghum_dr.fit import fitting as F

    p, targets, out = mono_case
    kp_only = [FitTargets(camera=t.camera, keypoints=t.keypoints) for t in targets]
    cfg = quick_config(optimizer="lbfgsb", inits=("rest", "back"), top_k=2)
    a = fit(ghum, kp_only, cfg)
    b = fit(ghum, kp_only, cfg)
    # same seed, same result -- up to the float-atomic order of Dr.Jit's parallel gradient
    # reductions, which L-BFGS-B amplifies to ~1e-4 rad over a fit
    assert a.init == b.init
    assert np.abs(a.joints - b.joints).max() < 1e-3
    assert np.abs(a.params.theta - b.params.theta).max() < 5e-3
    assert a.iou == [None]
    # initial placement: the rest pose at the estimated depth is within 15% of the true depth
    kpm = F._KeypointModel(ghum)
    views, _ = F._prepare_views(ghum, kp_only, cfg, kpm)
    start = F._init_pose(ghum, "rest", views[0].camera)
    start.translation[0] = F._estimate_translation(ghum, kpm, views, F._observations(views, kpm), start)
    cam = targets[0].camera
    z_est = cam.to_camera(ghum(start).joints.numpy()[0][:1])[0, 2]
    z_true = cam.to_camera(out.joints.numpy()[0][:1])[0, 2]
    assert abs(z_est - z_true) < 0.15 * z_true
    assert a.keypoint_error_px[0][KP_SET]["mean"] < 3.0


def test_save_writes_every_output(ghum, mono_case, tmp_path):
    from ghum_dr.model_drjit import Params

    _, targets, _ = mono_case
    result = fit(ghum, targets, quick_config())
    paths = result.save(tmp_path / "out")
    assert set(paths) == {"params", "params_json", "mesh", "overlay_cam0", "loss", "report"}
    assert all(os.path.isfile(p) for p in paths.values())
    assert not [f for f in os.listdir(tmp_path / "out") if f.startswith(".")]  # no temp files
    back = Params.load(paths["params"])
    assert np.allclose(back.theta, result.params.theta)
    report = json.loads(open(paths["report"]).read())
    for key in ("losses", "silhouette_iou", "keypoint_error_px", "timings_s", "chosen_init",
                "stages", "init_scores"):
        assert key in report
    assert report["chosen_init"] == "rest"
    assert set(report["losses"]) >= {"total", "keypoints", "silhouette"}
    import cv2

    overlay = cv2.imread(paths["overlay_cam0"])
    assert overlay.shape[:2] == (96, 96)
    assert cv2.imread(paths["loss"]) is not None
    pj = json.loads(open(paths["params_json"]).read())
    assert len(pj["theta"]) == ghum.skeleton.n_dofs and "shoulder_l.y" in pj["theta_degrees_by_dof"]


# ----------------------------------------------------------------------------- recovery
@pytest.fixture(scope="module")
def mono_fit(ghum_artist):
    """The fitting engine's monocular regression case: one fixed draw on the artist model.

    One view does not fix depth against body size, so the unaligned error of one draw says
    more about the draw than about the model: over 8 draws per model (``benchmarks/
    bench_fit.py``, ``fit_recovery.json``) the artist and the trained GHUM have the same
    mean translation-aligned error, but this draw is 17 mm unaligned on the artist and
    140 mm on the trained model (its truth is a tall body that the fit shrinks and brings
    closer). The thresholds below are this draw's, so the case stays on the artist model."""
    p = true_params(ghum_artist)
    targets, out = synthetic_targets(ghum_artist, p, ring_cameras(1, 128))
    with ghum_dr.deterministic():  # one case: bit-reproducible, not a draw of threading noise
        return p, out, fit(ghum_artist, targets, FitConfig(progress=False))


@pytest.mark.slow
def test_monocular_recovery_pose(ghum_artist, mono_fit):
    p, out, result = mono_fit
    raw, aligned = joint_errors_mm(ghum_artist, result, out)
    print(f"monocular: mean body joint error {raw:.1f} mm (translation-aligned {aligned:.1f} mm), "
          f"init {result.init}, {result.timings['total']:.0f} s")
    assert raw <= 30.0


@pytest.mark.slow
def test_monocular_recovery_silhouette_and_shape(ghum_artist, mono_fit):
    p, out, result = mono_fit
    assert result.iou[0] >= 0.95
    fitted, mean = shape_errors_mm(ghum_artist, result, p)
    print(f"monocular: IoU {result.iou[0]:.3f}; shape error {fitted:.1f} mm (mean shape {mean:.1f})")
    assert fitted < mean
    assert result.keypoint_error_px[0][KP_SET]["mean"] < 1.5
    assert not ghum_artist.limit_violations(result.params)


@pytest.mark.slow
def test_four_view_recovery(ghum, one_thread):
    p = true_params(ghum)
    targets, out = synthetic_targets(ghum, p, ring_cameras(4, 96))
    result = fit(ghum, targets, FitConfig(progress=False, render_size=64))
    raw, aligned = joint_errors_mm(ghum, result, out)
    fitted, mean = shape_errors_mm(ghum, result, p)
    print(f"4 views: mean body joint error {raw:.1f} mm (aligned {aligned:.1f}), shape {fitted:.1f} "
          f"mm (mean {mean:.1f}), IoU {np.round(result.iou, 3)}, {result.timings['total']:.0f} s")
    assert raw <= 15.0
    assert fitted < mean
    assert min(result.iou) >= 0.9


@pytest.mark.slow
def test_cli_end_to_end(ghum, tmp_path):
    """Image + keypoint JSON + mask PNG + camera JSON -> every output file."""
    import argparse

    from ghum_dr.fit.cli import add_fit_command, run_fit_command
    from ghum_dr.fit.inputs import save_cameras, save_keypoints
    from ghum_dr.scenes import render_shaded, save_png

    p = true_params(ghum)
    cam = ring_cameras(1, 96)[0]
    targets, out = synthetic_targets(ghum, p, [cam])
    image = render_shaded(out.vertices.numpy()[0], ghum.faces, cam, spp=8)
    save_png(tmp_path / "img.png", image)
    save_png(tmp_path / "mask.png", (targets[0].mask * 255).astype(np.uint8))
    save_keypoints(tmp_path / "kp.json", targets[0].keypoints, image_size=(96, 96))
    save_cameras(tmp_path / "cams.json", [cam])
    parser = argparse.ArgumentParser()
    add_fit_command(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["fit", str(tmp_path / "img.png"), "--keypoints", str(tmp_path / "kp.json"),
                              "--masks", str(tmp_path / "mask.png"), "--cameras", str(tmp_path / "cams.json"),
                              "--out", str(tmp_path / "out"), "--size", "64", "--iterations", "5",
                              "--inits", "rest", "back", "--pose-prior", "flow", "--quiet"])
    lines = []
    assert run_fit_command(args, log=lines.append) == 0, lines
    files = sorted(os.listdir(tmp_path / "out"))
    assert files == sorted(["fit_params.npz", "fit_params.json", "fit_mesh.ply", "fit_overlay_img.png",
                            "fit_loss.png", "fit_report.json"])
    report = json.loads((tmp_path / "out" / "fit_report.json").read_text())
    assert report["keypoint_error_px"]["img"][KP_SET]["mean"] < 3.0
    assert report["config"]["pose_prior"] == "flow"


@pytest.mark.slow
def test_part_labels_term(ghum, mono_case):
    """Part-label targets: the part render's coverage doubles as the silhouette (one render)."""
    from ghum_dr.scenes.parts import render_part_labels

    p, targets, out = mono_case
    cam = targets[0].camera
    labels = render_part_labels(out.vertices.numpy()[0], ghum.faces, ghum.part_labels, cam,
                                n_parts=len(ghum.part_names))
    t = FitTargets(camera=cam, mask=targets[0].mask, parts=labels, keypoints=targets[0].keypoints)
    result = fit(ghum, [t], quick_config(full_iterations=4))
    assert result.weighted_losses["parts"] > 0 and result.weighted_losses["silhouette"] > 0
    assert result.stages[-1]["stage"] == "full" and "parts" in result.stages[-1]["terms"]
    bad = FitTargets(camera=cam, parts=labels[:50])
    with pytest.raises(InputError, match="parts must be"):
        fit(ghum, [bad], quick_config())
