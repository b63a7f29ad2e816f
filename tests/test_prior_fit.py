"""The flow prior inside fitting: latent-space layout (theta = f(z) for body + hands, ambient
face and fixed joints), its gradients, and keypoint fits with the flow prior."""
import numpy as np
import pytest

from ghum_dr.fit import FitConfig, FitTargets, fit
from ghum_dr.fit.inputs import InputError

from test_fit import KP_SET, mono_case, quick_config  # noqa: F401  (mono_case: a fixture)


@pytest.fixture(scope="module")
def kinematic(ghum):
    from ghum_dr.prior import load_kinematic_prior

    return load_kinematic_prior(ghum.skeleton)


def latent_layout(ghum, kinematic, groups, base=None):
    from ghum_dr.fit import fitting as F

    base = base if base is not None else ghum.zero_params(1)
    lower, upper = ghum.joint_limits
    return F._Layout(base=base, theta_free=F._free_theta(ghum, groups), root_free=True,
                     R_ref=F._rot_xyz(base.theta[0, :3]), trans_free=True, beta_b_free=False,
                     beta_f_free=False, lower=lower, upper=upper, beta_bound=5.0, latent=kinematic)


def test_latent_layout_round_trip_and_hybrid(ghum, kinematic):
    from ghum_dr.fit import fitting as F
    from ghum_dr.prior import sample_poses

    base = ghum.zero_params(1)
    base.theta[0] = sample_poses(1, seed=2, skeleton=ghum.skeleton, face="uniform")[0]
    lay = latent_layout(ghum, kinematic, ["body", "hand_l", "hand_r", "face"], base)
    assert set(lay.latent_blocks) == {"body", "hand_l", "hand_r"}
    x = lay.x0()
    # float32 round trip; sampled angles close to a limit lose most (tanh/atanh there)
    np.testing.assert_allclose(lay.params(x).theta, base.theta, atol=1e-3)
    np.testing.assert_allclose(lay.params_dr(F._jit_float(x)).theta.numpy(), base.theta, atol=1e-3)
    # latent slots are unbounded-ish; ambient face / fixed joints keep the joint limits
    lo, hi = lay.bounds()
    slots = lay.latent_blocks["body"][1]
    assert np.all(lo[slots] == -F.LATENT_BOUND)
    face = ghum.skeleton.group_dofs("face")
    np.testing.assert_allclose(lo[lay.theta_map[face]], ghum.skeleton.lower[face])
    # any latent decodes inside the joint limits
    z = x.copy()
    z[slots] = np.random.default_rng(0).normal(size=len(slots)) * 3
    assert not ghum.limit_violations(lay.params(z))
    # body only: hands stay in angle space (not free), no hand latents
    assert set(latent_layout(ghum, kinematic, ["body"]).latent_blocks) == {"body"}


def test_latent_objective_gradient_matches_finite_differences(ghum, kinematic, mono_case):
    from ghum_dr.fit import fitting as F

    p, targets, _ = mono_case
    cfg = quick_config(pose_prior="flow")
    kpm = F._KeypointModel(ghum)
    views, _ = F._prepare_views(ghum, [FitTargets(camera=t.camera, keypoints=t.keypoints)
                                       for t in targets], cfg, kpm)
    obj = F._Objective(ghum, views, cfg, kpm, F._Losses())
    assert obj.latent_prior() is kinematic
    start = p.numpy()  # away from the optimum (the truth), where the keypoint term is flat
    free = F._free_theta(ghum, ["body"])
    # and 5 % of each range inside the limits, where the flow's squashing clips (gradient 0)
    # and a central difference would straddle the kink
    lower, upper = ghum.joint_limits
    bounded = np.isfinite(lower) & np.isfinite(upper)
    margin = np.where(bounded, 0.05 * (upper - lower), 0.0)
    start.theta[0, free] = np.clip(start.theta[0] + 0.15, lower + margin, upper - margin)[free]
    lay = latent_layout(ghum, kinematic, ["body"], start)
    terms = {"keypoints", "pose_prior", "joint_limits"}
    x = lay.x0()
    f0, g, values = obj(lay, x, terms, 0)
    assert "pose_prior" in values
    slots = lay.latent_blocks["body"][1]
    strongest = slots[np.argsort(-np.abs(g[slots]))[:3]]  # well above float32 FD noise
    for i in [*strongest, lay.sl_trans.start]:
        e = np.zeros(lay.size)
        e[i] = 1e-3
        fd = (obj(lay, x + e, terms, 0, grad=False)[0] - obj(lay, x - e, terms, 0, grad=False)[0]) / 2e-3
        assert abs(fd - g[i]) < 0.03 * max(abs(fd), 1e-3 * abs(f0)), (i, fd, g[i])


def test_flow_prior_config_and_keypoint_fit(ghum, mono_case):
    p, targets, out = mono_case
    kp_only = [FitTargets(camera=t.camera, keypoints=t.keypoints) for t in targets]
    with pytest.raises(InputError, match="pose_prior must be one of"):
        FitConfig(pose_prior="vae").validate()
    with pytest.raises(InputError, match="needs a flow pose prior"):
        fit(ghum, kp_only, quick_config(pose_prior="gaussian", pose_latent=True))
    result = fit(ghum, kp_only, quick_config(pose_prior="flow"))
    assert not ghum.limit_violations(result.params)
    assert result.keypoint_error_px[0][KP_SET]["mean"] < 5.0
    assert result.report()["config"]["pose_prior"] == "flow"


def test_staged_latent_fitting_layouts(ghum, kinematic, mono_case):
    """pose_latent="staged" (the flow default): angle space + Gaussian prior before the
    full stage, the flow's latent space from the full stage on."""
    from ghum_dr.fit import fitting as F
    from ghum_dr.losses import GaussianPosePrior

    p, targets, _ = mono_case
    kpm = F._KeypointModel(ghum)
    views, _ = F._prepare_views(ghum, [FitTargets(camera=t.camera, keypoints=t.keypoints)
                                       for t in targets], quick_config(), kpm)

    def objective(**kw):
        return F._Objective(ghum, views, quick_config(**kw).validate(), kpm, F._Losses())

    staged = objective(pose_prior="flow")
    assert staged.latent_mode() == "staged"
    assert isinstance(staged.angle_prior, GaussianPosePrior)
    assert [staged.latent_prior(s) is kinematic for s in F.STAGES] == [False, False, False, True]
    every = objective(pose_prior="flow", pose_latent=True)
    assert all(every.latent_prior(s) is kinematic for s in F.STAGES)
    assert every.angle_prior is every.prior
    angles = objective(pose_prior="flow", pose_latent=False)
    assert all(angles.latent_prior(s) is None for s in F.STAGES)
    assert objective(pose_prior="gaussian").latent_mode() is False
    with pytest.raises(InputError, match="pose_latent must be one of"):
        quick_config(pose_prior="flow", pose_latent="sometimes").validate()
    with pytest.raises(InputError, match="needs a flow pose prior"):
        objective(pose_prior="gaussian", pose_latent="staged")

    # the angle-space stages' objective: the Gaussian prior's value, gradient vs differences
    start = p.numpy()
    free = F._free_theta(ghum, ["body"])
    start.theta[0, free] = ghum.skeleton.clamp(start.theta[0] + 0.15)[free]
    lower, upper = ghum.joint_limits
    lay = F._Layout(base=start, theta_free=free, root_free=True, R_ref=F._rot_xyz(start.theta[0, :3]),
                    trans_free=True, beta_b_free=False, beta_f_free=False, lower=lower, upper=upper,
                    beta_bound=5.0, latent=staged.latent_prior("body"))
    assert not lay.latent_blocks
    x = lay.x0()
    _, g, values = staged(lay, x, {"pose_prior"}, 0)
    theta = F._jit_float(start.theta[0])
    expect = float(GaussianPosePrior(ghum.skeleton).nll(mi_tensor(theta, start.theta.shape)).numpy()[0])
    assert values["pose_prior"] == pytest.approx(quick_config().w_pose_prior * expect, rel=1e-4)
    for i in np.argsort(-np.abs(g))[:3]:
        e = np.zeros(lay.size)
        e[i] = 1e-3
        fd = (staged(lay, x + e, {"pose_prior"}, 0, grad=False)[0]
              - staged(lay, x - e, {"pose_prior"}, 0, grad=False)[0]) / 2e-3
        assert fd == pytest.approx(g[i], rel=0.02), (i, fd, g[i])


def mi_tensor(flat, shape):
    import mitsuba as mi

    return mi.TensorXf(flat, tuple(shape))


@pytest.mark.slow
def test_flow_prior_recovers_at_least_as_well_as_no_prior(ghum, one_thread):
    """Monocular keypoint-only recovery of eight held-out mocap poses (96 px, 3 inits, short
    budgets): with the flow prior, the mean translation-aligned body-joint error is no worse than
    without a prior.

    One thread (``one_thread``), eight cases and a 5 mm margin: with 2 threads the scatter-add
    reductions make the gradients differ in the last bits from run to run, and a monocular
    fit amplifies that, up to 36 mm aligned on one case of the trained GHUM; threaded, this
    test failed 2 of 7 runs. Threaded, 3 runs: mean difference flow - none -1.3, -0.9,
    -1.0 mm (means 99-110 mm)."""
    from ghum_dr.keypoints import keypoints_numpy
    from ghum_dr.prior import load_mocap_poses

    from test_fit import ring_cameras, true_params

    frames = load_mocap_poses("test")
    body = [i for i, j in enumerate(ghum.skeleton.joints) if j.group == "body"]
    cam = ring_cameras(1, 96)[0]
    cases = 8
    errors = {"none": [], "flow": []}
    for case in range(cases):
        p = true_params(ghum, seed=21 + case)
        p.theta[0, 3:] = ghum.skeleton.clamp(frames[(case + 1) * len(frames) // (cases + 1)])[3:]
        out = ghum(p)
        pts = cam.project(keypoints_numpy(ghum, out, KP_SET)[0])
        targets = [FitTargets(camera=cam, keypoints={KP_SET: (pts, np.ones(len(pts)))})]
        truth = out.joints.numpy()[0][body]
        for name, kw in (("none", dict(w_pose_prior=0.0)), ("flow", dict(pose_prior="flow"))):
            r = fit(ghum, targets, quick_config(inits=("rest", "turn_left", "turn_right"), top_k=2,
                                                global_iterations=30, body_iterations=60,
                                                shape_iterations=40, full_iterations=30, **kw))
            d = r.joints[body] - truth
            errors[name].append(np.linalg.norm(d - d.mean(0), axis=1).mean() * 1e3)
    none, flow = np.mean(errors["none"]), np.mean(errors["flow"])
    diffs = np.subtract(errors["flow"], errors["none"])
    print(f"flow-prior recovery, translation-aligned: flow {flow:.1f} mm, none {none:.1f} mm; per case {np.round(diffs, 1)}")
    assert flow <= none + 5.0, f"flow {flow:.1f} vs none {none:.1f} mm; per case {np.round(diffs, 1)}"
