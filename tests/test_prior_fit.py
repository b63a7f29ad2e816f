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
    start.theta[0, free] = ghum.skeleton.clamp(start.theta[0] + 0.15)[free]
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
