"""ghum_dr.prior: RealNVP flows (invertibility, log-det, gradients), training + resume,
baselines, the shipped priors (limits, determinism), hand poses, retargeting recovery."""
import numpy as np
import pytest

import ghum_dr
from ghum_dr.prior.flow import Flow, _tensor


@pytest.fixture(scope="module")
def skeleton():
    return ghum_dr.load_skeleton()


def random_flow(dim=6, seed=0, couplings=4):
    """A small flow with random (non-identity) coupling outputs and normalisation."""
    rng = np.random.default_rng(seed)
    lower = -rng.uniform(0.3, 2.0, dim)
    upper = rng.uniform(0.3, 2.0, dim)
    f = Flow(lower, upper, n_couplings=couplings, width=12, seed=seed)
    f.set_params({k: rng.normal(size=v.shape) * (0.4 if k.endswith(("w_s", "w_t")) else 0.2)
                  for k, v in f.params.items() if k.endswith(("w_s", "w_t", "b_s", "b_t", "mu"))})
    f.set_params({"log_sigma": rng.normal(size=dim) * 0.2})
    return f, rng.uniform(lower * 0.9, upper * 0.9, size=(5, dim))


def test_invertibility(skeleton):
    f, theta = random_flow()
    z = f.encode(theta)
    assert np.abs(f.decode(z) - theta).max() < 1e-5
    z2 = np.random.default_rng(1).normal(size=(7, f.dim))
    assert np.abs(f.encode(f.decode(z2)) - z2).max() < 1e-4
    d = skeleton.group_dofs("hand_l")
    hand = Flow(skeleton.lower[d], skeleton.upper[d])
    assert hand.n_parameters(per_coupling=True) == 12750 + 4 * 50  # FC50 x5 + PReLU slopes


def test_log_prob_matches_numerical_jacobian():
    f, theta = random_flow(seed=2)
    x = theta[0]
    eps = 1e-3
    J = np.stack([(f.encode(x + eps * e) - f.encode(x - eps * e)) / (2 * eps)
                  for e in np.eye(f.dim)], axis=1)
    z = f.encode(x)
    expected = -0.5 * z @ z - 0.5 * f.dim * np.log(2 * np.pi) + np.linalg.slogdet(J)[1]
    assert abs(f.log_prob(x) - expected) < 2e-3


def test_gradients_match_finite_differences():
    import drjit as dr

    # PReLU makes the density piecewise smooth: these (deterministic) points have no kink
    # within the finite-difference step (seed 3's first point has one 1e-3 away)
    f, theta = random_flow(seed=4)
    x = theta[:2]
    t = _tensor(x)
    dr.enable_grad(t)
    dr.backward(dr.sum(f.log_prob(t).array))
    g = np.asarray(dr.grad(t).numpy(), float)
    zt = _tensor(f.encode(x))
    dr.enable_grad(zt)
    w = np.random.default_rng(0).normal(size=x.shape)
    dr.backward(dr.sum((f.decode(zt) * _tensor(w)).array))
    gz = np.asarray(dr.grad(zt).numpy(), float)
    z = f.encode(x)
    eps = 1e-3
    for i, j in [(0, 0), (1, 3), (0, 5)]:
        e = np.zeros_like(x)
        e[i, j] = eps
        fd = (f.log_prob(x + e).sum() - f.log_prob(x - e).sum()) / (2 * eps)
        assert abs(fd - g[i, j]) < 2e-2 * max(1.0, abs(fd)), (i, j, fd, g[i, j])
        fdz = (np.sum(f.decode(z + e) * w) - np.sum(f.decode(z - e) * w)) / (2 * eps)
        assert abs(fdz - gz[i, j]) < 2e-2 * max(1.0, abs(fdz)), (i, j, fdz, gz[i, j])
    # parameter gradient (what training uses)
    p = f.jit_params(requires_grad=True)
    dr.backward(dr.sum(f.log_prob(_tensor(x), p).array))
    key = "c1.w2"
    gp = np.asarray(dr.grad(p[key]).numpy(), float).reshape(f.params[key].shape)
    base = {k: v.copy() for k, v in f.params.items()}
    for idx in [(0, 1), (3, 4)]:
        vals = []
        for sgn in (1, -1):
            q = base[key].copy()
            q[idx] += sgn * 1e-2
            f.set_params({key: q})
            vals.append(f.log_prob(x).sum())
        f.set_params({key: base[key]})
        fd = (vals[0] - vals[1]) / 2e-2
        assert abs(fd - gp[idx]) < 3e-2 * max(1.0, abs(fd)), (idx, fd, gp[idx])


def test_training_improves_and_resumes_exactly(tmp_path):
    from ghum_dr.prior.train import train_flow

    rng = np.random.default_rng(0)
    lower, upper = -np.ones(4), np.ones(4)
    a = rng.normal(size=(600, 1))
    data = np.clip(np.hstack([a, 0.8 * a, -0.5 * a, rng.normal(size=(600, 1))]) * 0.3
                   + rng.normal(size=(600, 4)) * 0.05, -0.95, 0.95)
    train, val = data[:500], data[500:]
    kw = dict(steps=40, batch=64, eval_every=10, checkpoint_every=20, progress=False, lr=3e-3)
    f1 = Flow(lower, upper, width=16, seed=1)
    h1 = train_flow(f1, train, val, tmp_path / "a", **kw)
    assert h1["val_nll"][-1] < h1["val_nll"][0] - 0.3
    assert (tmp_path / "a" / "loss_curve.png").is_file()
    f2 = Flow(lower, upper, width=16, seed=1)
    train_flow(f2, train, val, tmp_path / "b", **kw, stop_at=25)  # interrupted
    f3 = Flow(lower, upper, width=16, seed=1)
    h3 = train_flow(f3, train, val, tmp_path / "b", **kw)  # resumes at step 25
    assert h3["step"] == h1["step"]
    for k in f1.params:
        np.testing.assert_allclose(f3.params[k], f1.params[k], atol=1e-5)


def test_baselines():
    from ghum_dr.prior.train import DiagonalGaussian, GaussianMixture

    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(-2, 0.3, size=(300, 2)), rng.normal(2, 0.3, size=(300, 2))])
    g = DiagonalGaussian(x)
    m = GaussianMixture(x, 2, seed=0)
    ref = -0.5 * np.sum(((x - x.mean(0)) / x.std(0)) ** 2, 1) - np.log(x.std(0)).sum() - np.log(2 * np.pi)
    np.testing.assert_allclose(g.log_prob(x), ref, atol=1e-9)
    assert m.log_prob(x).mean() > g.log_prob(x).mean() + 1.0
    assert sorted(np.round(m.means[:, 0])) == [-2, 2]


# ----------------------------------------------------------------------------- shipped priors
def test_shipped_priors_sample_within_limits_and_deterministically(skeleton):
    from ghum_dr.prior import load_kinematic_prior, sample_poses

    prior = load_kinematic_prior(skeleton)
    assert prior.flows["body"].dim == 48 and prior.flows["hand_l"].dim == 25
    assert len(set(skeleton.dof_joint[prior.dofs["body"]])) == 22
    a = sample_poses(500, seed=5, skeleton=skeleton)
    b = sample_poses(500, seed=5, skeleton=skeleton)
    assert a.shape == (500, 121) and np.array_equal(a, b)
    assert not np.array_equal(a, sample_poses(500, seed=6, skeleton=skeleton))
    inside = np.all((a >= skeleton.lower - 1e-9) & (a <= skeleton.upper + 1e-9), axis=1)
    assert inside.mean() >= 0.99
    assert np.all(a[:, skeleton.group_dofs("face")] == 0)
    for block in ("body", "hand_l"):
        raw = prior.flows[block].sample(1000, seed=1)
        ok = np.all((raw >= prior.flows[block].lower) & (raw <= prior.flows[block].upper), axis=1)
        assert ok.mean() >= 0.99


def test_shipped_body_prior_prefers_mocap_to_random_poses(skeleton):
    from ghum_dr.prior import load_kinematic_prior, load_mocap_poses

    prior = load_kinematic_prior(skeleton)
    test = load_mocap_poses("test")
    rng = np.random.default_rng(0)
    random = rng.uniform(skeleton.lower, skeleton.upper, size=(200, skeleton.n_dofs))
    assert prior.log_prob(test[:200])["body"].mean() > prior.log_prob(random)["body"].mean() + 20


def test_kinematic_nll_matches_log_prob_and_gradient(skeleton):
    import drjit as dr

    from ghum_dr.losses import FlowPosePrior, PosePrior
    from ghum_dr.prior import load_kinematic_prior, sample_poses

    kin = load_kinematic_prior(skeleton)
    prior = FlowPosePrior(kin)
    assert isinstance(prior, PosePrior)
    theta = sample_poses(2, seed=3, skeleton=skeleton, face="uniform")
    lp = kin.log_prob(theta)
    amb = kin.ambient
    expected = -sum(v.sum() for v in lp.values()) + np.sum(0.5 * (theta[:, amb] / kin.ambient_std) ** 2)
    t = _tensor(theta)
    dr.enable_grad(t)
    nll = prior.nll(t)
    assert abs(float(nll.numpy()[0]) - expected) < 1e-3 * max(1, abs(expected))
    dr.backward(nll)
    g = np.asarray(dr.grad(t).numpy(), float)
    for d in [kin.dofs["body"][5], kin.dofs["hand_r"][3], kin.dofs["hand_l"][0], amb[-1]]:
        e = np.zeros_like(theta)
        e[1, d] = 1e-3

        def f(th):
            return float(prior.nll(_tensor(th)).numpy()[0])
        fd = (f(theta + e) - f(theta - e)) / 2e-3
        assert abs(fd - g[1, d]) < 3e-2 * max(1.0, abs(fd)), (d, fd, g[1, d])


def test_hand_pose_library_and_sampler(skeleton):
    from ghum_dr.prior import HAND_POSES, hand_pose_library, sample_hand_poses

    lib = hand_pose_library(skeleton)
    assert {"fist", "flat", "spread", "pinch", "point", "relaxed", "power_grasp"} <= set(lib)
    left, right = skeleton.group_dofs("hand_l"), skeleton.group_dofs("hand_r")
    for name, theta in lib.items():
        assert theta.shape == (121,)
        assert not skeleton.violations(theta), name
        np.testing.assert_allclose(skeleton.mirror_theta(theta)[left], theta[left], atol=1e-12)
    fist, flat = lib["fist"], lib["flat"]
    assert fist[skeleton.dof_index("index_2_l", "x")] < np.radians(-60)  # flexion is -x
    assert np.all(flat[left] == 0)
    a, la = sample_hand_poses(300, seed=4, skeleton=skeleton)
    b, lb = sample_hand_poses(300, seed=4, skeleton=skeleton)
    assert np.array_equal(a, b) and np.array_equal(la, lb)
    assert np.all((a >= skeleton.lower) & (a <= skeleton.upper))
    other = np.setdiff1d(np.arange(121), np.concatenate([left, right]))
    assert np.all(a[:, other] == 0) and len(set(la)) > len(HAND_POSES)


def test_mocap_dataset_and_dedupe(skeleton):
    from ghum_dr.prior.dataset import dedupe, load_pose_dataset

    data = load_pose_dataset()
    theta = data["theta"]
    assert theta.shape[1] == 121 and len(theta) > 1000
    assert set(data["split"]) == {"train", "test"}
    assert np.all((theta >= skeleton.lower - 1e-6) & (theta <= skeleton.upper + 1e-6))
    assert np.all(theta[:, skeleton.group_dofs("hand_l")] == 0)
    assert data["error_mm"].mean() < 15
    x = np.zeros((5, 121))
    x[1, 7] = 0.01
    x[2, 7] = 0.2
    x[4, 7] = 0.21
    assert dedupe(x, np.arange(121), np.radians(3)).tolist() == [0, 2]


# ----------------------------------------------------------------------------- retargeting
def test_retarget_recovers_synthetic_markers(skeleton):
    """Markers generated by GHUM itself (known shape, poses from the mocap set, translation):
    the coordinate descent recovers them to < 2 mm and the joint angles to a few degrees."""
    from ghum_dr.kinematics import forward_kinematics
    from ghum_dr.prior import load_mocap_poses
    from ghum_dr.prior.retarget import FIXED_JOINTS, RetargetConfig, Rig, _Ghum, fit_markers

    model = ghum_dr.load("ghum")
    ghum = _Ghum.from_model(model)
    body = [j.name for j in skeleton.joints if j.group == "body"]
    extra = [("wrist_l", "middle_1_l"), ("wrist_r", "middle_1_r"), ("wrist_l", "thumb_2_l"),
             ("wrist_r", "thumb_2_r"), ("head", "eye_l"), ("head", "eye_r")]
    markers = tuple((n, n, n, 1.0) for n in body if n not in FIXED_JOINTS) + \
        tuple((f"{a}>{b}", a, b, 1.0) for a, b in extra)
    rig = Rig("synthetic", markers, bones=((markers.index(("knee_l",) * 3 + (1.0,)),
                                            markers.index(("ankle_l",) * 3 + (1.0,))),),
              unit=1.0)
    theta = load_mocap_poses("test")[::60][:6].copy()
    beta = np.random.default_rng(0).normal(size=ghum.joint_shape.shape[0]) * 0.7
    trans = np.array([0.3, 0.9, -1.2])
    rest = ghum.joints(beta)
    rot, pos = forward_kinematics(skeleton, theta, np.broadcast_to(trans, (len(theta), 3)), rest, ghum.frames)
    seg = [skeleton.index(m[1]) for m in markers]
    nom = [skeleton.index(m[2]) for m in markers]
    targets = np.stack([pos[:, s] + np.einsum("fij,j->fi", rot[:, s], rest[n] - rest[s])
                        for s, n in zip(seg, nom)], axis=1)
    fit = fit_markers(targets, ghum, rig, RetargetConfig(iterations=3, pose_iterations=60,
                                                         lambda_offset=1.0))
    err = np.linalg.norm(fit["markers"] - targets, axis=-1) * 1e3
    assert err.mean() < 2.0, err.mean()
    free = [d for d in skeleton.group_dofs("body") if skeleton.dof_joint[d] != 0
            and skeleton.names[skeleton.dof_joint[d]] not in FIXED_JOINTS]
    angle_err = np.degrees(np.abs(fit["theta"][:, free] - theta[:, free]))
    assert np.median(angle_err) < 2.0, np.median(angle_err)
    np.testing.assert_allclose(fit["translation"], np.broadcast_to(trans, (len(theta), 3)), atol=0.02)


def test_docs_render_the_correspondence_table():
    import os

    from ghum_dr.prior.retarget import correspondence_markdown

    doc = os.path.join(os.path.dirname(__file__), "..", "docs", "priors.md")
    with open(doc) as fh:
        assert correspondence_markdown() in fh.read()


def test_cli_sample_and_bad_input(tmp_path, capsys):
    from ghum_dr.cli import main

    assert main(["prior", "sample", "--n", "3", "--seed", "1", "--out", str(tmp_path / "p.npz")]) == 0
    with np.load(tmp_path / "p.npz") as z:
        assert z["theta"].shape == (3, 121)
    assert main(["prior", "retarget", str(tmp_path / "missing.bvh"), "--out", str(tmp_path / "r")]) == 2
    assert "no such BVH file" in capsys.readouterr().err
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n}\nMOTION\nFrames: 2\n"
                   "Frame Time: 0.1\n1\n")
    assert main(["prior", "retarget", str(bad), "--out", str(tmp_path / "r"), "--quiet"]) == 2
    assert "truncated" in capsys.readouterr().err
