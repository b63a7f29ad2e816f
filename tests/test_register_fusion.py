"""Rest-shape fusion (supp. 1.1, eqs. 7-8), its constraints, and posed registration with the
rest prior (supp. 1.2)."""
import dataclasses

import numpy as np
import pytest
import scipy.sparse.linalg as spla
import trimesh

from ghum_dr.register import RegisterConfig, Registration, Scan, register_scan
from ghum_dr.register.acap import ACAP, detached_vertices, mesh_edges
from ghum_dr.register.articulation import Articulation
from ghum_dr.register.fusion import (FusionConfig, FusionError, RestShape, ShapeSystem, SubjectScan, data_block,
                                     fuse_rest_shape, register_posed)
from ghum_dr.register.metrics import region_masks
from ghum_dr.register.register import _Problem
from ghum_dr.register.rest_skeleton import MIRROR, AugmentedLagrangian, RestSkeleton
from ghum_dr.register.solver import bone_affine_basis


@pytest.fixture(scope="module")
def skeleton(ghuml_artist):
    return RestSkeleton.of(ghuml_artist)


def template(model):
    return np.asarray(model.rest_vertices, np.float64)


# -- eq. 8 -------------------------------------------------------------------------------
def test_bone_directions_zero_for_the_template_and_a_stretch_positive_for_a_turned_arm(ghuml_artist, skeleton):
    x = template(ghuml_artist)
    assert skeleton.bone_energy(x) < 1e-16
    root = skeleton.template_joints[0]
    # scaling about the root keeps every bone's direction (only lengths change)
    assert skeleton.bone_energy(root + 1.2 * (x - root)) < 1e-16
    # turning the left arm about the shoulder changes its bones' directions
    from scipy.spatial.transform import Rotation

    s = ghuml_artist.skeleton
    shoulder = s.index("shoulder_l")
    art = Articulation(ghuml_artist)
    # skin weight of each vertex on the shoulder's subtree (the arm moves with it)
    weights = np.einsum("vk,vk->v", art.skin_weights, art.subtree[shoulder][art.skin_joints])
    pivot = skeleton.template_joints[shoulder]
    turned = x + weights[:, None] * ((x - pivot) @ Rotation.from_euler("z", 0.3).as_matrix().T + pivot - x)
    assert skeleton.bone_energy(turned) > 1e-5


def test_bone_gradient_matches_finite_differences(ghuml_artist, skeleton, rng):
    x = template(ghuml_artist) + 0.01 * rng.standard_normal((ghuml_artist.n_vertices, 3))
    g = skeleton.bone_gradient(x)
    eps = 1e-6
    for _ in range(5):
        d = rng.standard_normal(x.shape)
        fd = (skeleton.bone_energy(x + eps * d) - skeleton.bone_energy(x - eps * d)) / (2 * eps)
        assert np.isclose(fd, np.sum(g * d), rtol=1e-6, atol=1e-12)
    # single coordinates too (the joints' regressor vertices)
    for i in np.flatnonzero(np.abs(g).sum(1) > 0)[:8]:
        d = np.zeros_like(x)
        d[i, 1] = 1.0
        fd = (skeleton.bone_energy(x + eps * d) - skeleton.bone_energy(x - eps * d)) / (2 * eps)
        assert np.isclose(fd, g[i, 1], rtol=1e-5, atol=1e-12)


# -- hard constraints --------------------------------------------------------------------
def test_constraints_from_the_skeleton_mirror_table(ghuml_artist, skeleton):
    s = ghuml_artist.skeleton
    mirror = s.mirror
    pairs = int(np.sum(np.arange(s.n_joints) < mirror))
    midline = int(np.sum(np.arange(1, s.n_joints) == mirror[1:]))
    assert skeleton.constraint_matrix.shape == (3 + 3 * pairs + midline, 3 * ghuml_artist.n_vertices)
    x = template(ghuml_artist)
    assert np.abs(skeleton.constraint_residuals(x)).max() < 1e-12          # the template is symmetric, rooted
    h = skeleton.constraint_residuals(x + [0.01, 0.02, 0.0])
    assert np.allclose(h[:3], [0.01, 0.02, 0.0]) and np.abs(h[3:]).max() > 0    # shift: root and midline x
    v = skeleton.violation(x + [0.0, 0.02, 0.0])
    assert np.isclose(v["root_m"], 0.02) and v["symmetry_m"] < 1e-12          # a vertical shift stays symmetric
    c = skeleton.joints(x)
    assert np.allclose(c, c[mirror] * MIRROR)


def test_augmented_lagrangian_multipliers_and_convergence(rng):
    """min |x - y|^2 s.t. G x = h0: the AL loop (exact inner solves) reaches the KKT point;
    each update is lam + mu h(x), mu grows only while |h| falls by < 4x."""
    n, m = 8, 3
    G = rng.standard_normal((m, n))
    h0, y = rng.standard_normal(m), rng.standard_normal(n)
    kkt = np.linalg.solve(np.block([[2 * np.eye(n), G.T], [G, np.zeros((m, m))]]), np.concatenate([2 * y, h0]))
    x_star, lam_star = kkt[:n], kkt[n:]
    al = AugmentedLagrangian(G, h0, penalty=0.5)
    x = y.copy()
    norms = []
    for _ in range(12):
        H = 2 * np.eye(n) + al.hessian().toarray()
        g = 2 * (x - y) + al.gradient(x)
        x = x - np.linalg.solve(H, g)
        before, mu = al.multipliers.copy(), al.penalty
        norms.append(al.update(x))
        assert np.allclose(al.multipliers, before + mu * (G @ x - h0))
        al.adapt(norms[-1])
    assert norms[-1] < 1e-10 and norms[0] > 1e-2
    assert np.allclose(x, x_star, atol=1e-9) and np.allclose(al.multipliers, lam_star, atol=1e-7)
    assert al.penalty > 0.5      # it had to grow at least once from the small start


# -- the fused energy ---------------------------------------------------------------------
def posed_scan(model, rest, theta, translation, mask, n, noise, seed):
    art = Articulation(model)
    faces = np.asarray(model.faces)
    v = art.pose(rest, theta, translation).vertices
    mesh = trimesh.Trimesh(v, faces[mask[faces].all(1)], process=False)
    points, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    normals = mesh.face_normals[face]
    points = points + normals * np.random.default_rng(seed).normal(scale=noise, size=(n, 1))
    return Scan(points, normals), v


def test_data_block_is_the_posed_icp_residual_and_fused_gradient_matches_fd(ghuml_artist, skeleton, rng):
    x0 = template(ghuml_artist)
    theta = np.zeros(ghuml_artist.skeleton.n_dofs)
    theta[ghuml_artist.skeleton.dof_index("elbow_l", "x")] = -0.4
    scan, _ = posed_scan(ghuml_artist, x0 + 0.003, theta, np.array([0, 0.9, 0]), np.ones(ghuml_artist.n_vertices, bool), 800, 0, 0)
    prob = _Problem(ghuml_artist, scan, "body", None, RegisterConfig())
    posed = prob.art.pose(x0, theta, np.array([0, 0.9, 0]))
    rows = prob.icp_rows(posed, np.arange(len(scan.points)), 0.05, True)
    J, k, W = data_block(prob, posed, rows, 1.0)
    assert np.allclose(J @ x0.ravel() + k, prob.icp_residuals(posed.vertices, rows), atol=1e-12)
    acap = ACAP(x0, mesh_edges(ghuml_artist.quads), weights=(1e-4, 1.0, 1e-4))
    al = AugmentedLagrangian(skeleton.constraint_matrix, skeleton.constraint_target, penalty=3.0)
    al.multipliers = rng.standard_normal(len(al.multipliers)) * 1e-3
    system = ShapeSystem(acap, skeleton, [(J, k, W)], stiffness=0.05, bone_weight=0.1, constraints=al)
    z = ACAP.identity(x0) + 1e-3 * rng.standard_normal(12 * ghuml_artist.n_vertices)
    g = system.gradient(z)
    eps = 1e-6
    for _ in range(4):
        d = rng.standard_normal(len(z))
        fd = (system.lagrangian(z + eps * d) - system.lagrangian(z - eps * d)) / (2 * eps)
        assert np.isclose(fd, g @ d, rtol=1e-5), (fd, g @ d)
    # a Gauss-Newton step by two-level conjugate gradients is the direct solve's
    direct = z - spla.spsolve(system.hessian(z).tocsc(), g)
    system.coarse_basis = bone_affine_basis(prob.art.skin_joints, prob.art.skin_weights, x0)
    np.testing.assert_allclose(system.solve(z, 1)[9 * len(x0):], direct[9 * len(x0):], atol=1e-7)


def test_bad_input(ghuml_artist):
    scan = Scan(np.zeros((10, 3)), np.tile([0, 0, 1.0], (10, 1)))
    with pytest.raises(FusionError, match="needs a neutral body scan"):
        fuse_rest_shape([SubjectScan(scan, "head")], ghuml_artist)
    with pytest.raises(FusionError, match="unknown kind"):
        fuse_rest_shape([SubjectScan(scan, "foot")], ghuml_artist)
    with pytest.raises(FusionError, match="SubjectScan"):
        fuse_rest_shape([scan], ghuml_artist)
    with pytest.raises(FusionError, match="acap_reference 'template'"):
        fuse_rest_shape([SubjectScan(scan, "body")], ghuml_artist, FusionConfig(acap_reference="template"))


# -- recovery on a synthetic subject -------------------------------------------------------
@pytest.fixture(scope="module")
def subject(ghuml_artist):
    """A GHUML subject with free-form detail (outside the shape space) on head and hands,
    symmetric; a sparse noisy neutral body scan, dense head and hand close-ups, each with its
    own translation (and the head turned)."""
    m, rng = ghuml_artist, np.random.default_rng(0)
    basis = np.asarray(m.arrays["shape_basis"], float).reshape(m.n_shape, -1, 3)
    rest = template(m) + np.tensordot(rng.normal(size=m.n_shape) * np.asarray(m.arrays["shape_std"]) * 0.8,
                                      basis, axes=1)
    masks = region_masks(m)
    normals = trimesh.Trimesh(rest, m.faces, process=False).vertex_normals
    pattern = np.cos(150 * rest[:, 0]) * np.sin(150 * rest[:, 1]) * np.cos(150 * rest[:, 2])   # even in x
    rest = rest + 0.004 * (pattern * (masks["head"] | masks["hands"]))[:, None] * normals
    rest = 0.5 * (rest + rest[np.asarray(m.arrays["mirror"])] * MIRROR)
    s, zero = m.skeleton, np.zeros(m.skeleton.n_dofs)
    head_theta = zero.copy()
    for j in ("neck_upper", "head"):
        for a in s.joints[s.index(j)].axes:
            head_theta[s.dof_index(j, a)] = rng.normal(scale=0.08)
    everything = np.ones(m.n_vertices, bool)
    scans = [SubjectScan(posed_scan(m, rest, zero, np.array([0.02, 0.9, -0.03]), everything, 3000, 1e-3, 1)[0],
                         "body", name="body"),
             SubjectScan(posed_scan(m, rest, head_theta, np.array([-0.03, 0.92, 0.02]), masks["head"], 3000, 3e-4, 2)[0],
                         "head", name="head"),
             SubjectScan(posed_scan(m, rest, zero, np.array([0.05, 0.88, 0.0]), masks["hand_l"], 2000, 3e-4, 3)[0],
                         "hand_l", name="hand_l"),
             SubjectScan(posed_scan(m, rest, zero, np.array([-0.04, 0.9, 0.01]), masks["hand_r"], 2000, 3e-4, 4)[0],
                         "hand_r", name="hand_r")]
    config = FusionConfig(rounds=2, register=RegisterConfig(sample_points=3000, param_iterations=8, acap_rounds=3))
    alone = register_scan(scans[0].scan, m, config=config.register)
    fused = fuse_rest_shape(scans, m, config, body_registration=alone)
    return {"rest": rest, "scans": scans, "alone": alone, "fused": fused, "config": config, "masks": masks}


def _eyeballs(model):
    return detached_vertices(np.asarray(model.faces), model.n_vertices)


def rest_error_mm(x, truth, mask):
    d = x - truth
    d = d - d.mean(0)
    return 1000 * np.linalg.norm(d, axis=1)[mask].mean()


@pytest.mark.slow
def test_fusion_recovers_head_and_hand_detail_and_meets_the_constraints(ghuml_artist, subject, skeleton, tmp_path):
    rest, masks, fused = subject["rest"], subject["masks"], subject["fused"]
    eyeballs = _eyeballs(ghuml_artist)
    regions = {"head": masks["head"] & ~eyeballs, "eyeballs": eyeballs, "hands": masks["hands"], "body": masks["body"]}
    err = {k: (rest_error_mm(subject["alone"].rest_vertices, rest, mask), rest_error_mm(fused.vertices, rest, mask))
           for k, mask in regions.items()}
    # measured (session 15, eyeballs tethered to the head, ACAP from the body's registered rest
    # shape): head without the eyeballs 1.56 -> 1.52 mm, eyeballs 1.48 -> 1.42 (untethered in
    # session 14: 5.9 -> 4.6), hands 2.54 -> 2.41, body 0.75 -> 0.70. The eyeballs are measured
    # apart: separate mesh components, held to the head by tethers only (acap.tether_edges).
    assert err["head"][1] < 0.985 * err["head"][0] and err["eyeballs"][1] < err["eyeballs"][0], err
    assert err["hands"][1] < 1.05 * err["hands"][0] and err["body"][1] < 1.05 * err["body"][0], err
    assert fused.report["violation"]["root_m"] < 1e-6 and fused.report["violation"]["symmetry_m"] < 1e-5
    assert skeleton.violation(fused.vertices) == pytest.approx(fused.report["violation"])
    shapes = [h for h in fused.history if h["stage"] == "shape"]
    assert shapes[-1]["symmetry_m"] < 2e-2 * fused.history[0]["symmetry_m"]   # 0.27 mm -> 2.9 um (session 15)
    assert set(fused.poses) == {"body", "head", "hand_l", "hand_r"}
    fused.save(tmp_path / "rest_shape.npz")
    back = RestShape.load(tmp_path / "rest_shape.npz")
    assert np.allclose(back.vertices, fused.vertices) and np.allclose(back.poses["head"]["theta"],
                                                                       fused.poses["head"]["theta"])


@pytest.mark.slow
def test_posed_registration_with_rest_prior_beats_without(ghuml_artist, subject):
    """A partial posed scan (front-facing surface only, as from one side): the pull to the
    fused rest shape keeps the unseen back the subject's, and costs the seen head nothing."""
    m, rest, masks = ghuml_artist, subject["rest"], subject["masks"]
    rng = np.random.default_rng(7)
    s = m.skeleton
    theta = np.zeros(s.n_dofs)
    body = s.group_dofs("body")
    moving = body[s.dof_joint[body] != 0]
    theta[moving] = np.clip(0.1 * rng.standard_normal(len(moving)), *(lim[moving] for lim in m.joint_limits))
    translation = np.array([0.0, 0.95, 0.02])
    posed = Articulation(m).pose(rest, theta, translation).vertices
    front = trimesh.Trimesh(posed, m.faces, process=False).vertex_normals[:, 2] > 0.2
    scan, truth = posed_scan(m, rest, theta, translation, front, 3000, 1e-3, 9)
    # stage 2 needs more than the fixture's 8 LM iterations here: with a fixed rest shape and
    # only the front scanned, the head's twist converges slowly (session 15, fused rest shape
    # with eyeball tethers: 15.9 deg off after 8 iterations, 13.1 after 12, 3.5 after 20).
    # At 8 the plain registration was unconverged too (session 14: all 4.83, hands 16.1 mm),
    # which is what the old factors (0.5 / 0.7 / 1.04 / 0.5) measured.
    config = dataclasses.replace(subject["config"],
                                 register=dataclasses.replace(subject["config"].register, param_iterations=20))
    plain = register_scan(scan, m, config=config.register)
    prior = register_posed(scan, m, subject["fused"], config=config)
    regions = dict(masks, head=masks["head"] & ~_eyeballs(m), all=np.ones(m.n_vertices, bool))
    err = lambda r, k: 1000 * np.linalg.norm(r.vertices - truth, axis=1)[regions[k]].mean()  # noqa: E731
    # measured (session 15, mm, without -> with the prior): all 1.78 -> 1.58, body (its back
    # unseen) 0.94 -> 0.75, hands 3.48 -> 3.11; the head (eyeballs apart) 1.65 -> 1.66: its
    # front is scanned and the unseen back keeps the shape-space fit either way
    for region, factor in (("all", 0.95), ("body", 0.85), ("head", 1.04), ("hands", 1.0)):
        assert err(prior, region) < factor * err(plain, region), (region, err(plain, region), err(prior, region))
    with pytest.raises(FusionError, match="rest shape is for"):
        register_posed(scan, m, dataclasses.replace(subject["fused"], model="ghum"), config=config)


def test_neutral_scans_register_and_fuse_with_the_neutral_pose_prior(ghuml_artist, monkeypatch):
    """The neutral body scan is registered, and its pose updated in the fusion, with
    ``FusionConfig.neutral_pose_prior``, close-ups with ``closeup_pose_prior``."""
    from ghum_dr.register import fusion

    seen = {}

    def fake_register(scan, model, kind, landmarks, config):
        seen["register"] = config.pose_prior
        raise StopIteration

    monkeypatch.setattr(fusion, "register_scan", fake_register)
    config = FusionConfig(neutral_pose_prior=3e-5, closeup_pose_prior=2e-6)
    rest = np.asarray(ghuml_artist.rest_vertices, np.float64)
    scan = Scan(rest + [0, 0.9, 0], trimesh.Trimesh(rest, ghuml_artist.faces, process=False).vertex_normals)
    with pytest.raises(StopIteration):
        fuse_rest_shape([SubjectScan(scan, "body")], ghuml_artist, config)
    assert seen["register"] == 3e-5 and config.register.pose_prior == RegisterConfig().pose_prior

    problems = []

    def spy(model, clean, kind, landmarks, cfg):
        problems.append((kind, cfg.pose_prior))
        raise StopIteration

    monkeypatch.setattr(fusion, "_Problem", spy)
    n = ghuml_artist.n_vertices
    body = Registration(rest, rest, np.zeros(ghuml_artist.skeleton.n_dofs), np.zeros(3), np.zeros(ghuml_artist.n_shape),
                        np.tile(np.eye(3), (n, 1, 1)), "ghuml", [], {})
    with pytest.raises(StopIteration):
        fuse_rest_shape([SubjectScan(scan, "body")], ghuml_artist, config, body_registration=body)
    assert problems == [("body", 3e-5)]


def test_cli_subject_fusion_flags():
    import argparse

    from ghum_dr.register.cli import add_register_command

    parser = argparse.ArgumentParser()
    add_register_command(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["register", "--world", "w", "--subject-fusion", "--fusion-closeups", "neutral",
                              "gesture", "--out", "o"])
    assert args.subject_fusion and args.fusion_closeups == ["neutral", "gesture"]
    assert not parser.parse_args(["register", "--world", "w", "--out", "o"]).subject_fusion


@pytest.mark.slow
def test_register_subject_plumbing_and_resume(ghuml_artist, subject, tmp_path, monkeypatch):
    """register_subject on a stand-in world: the neutral body and the close-ups of the chosen
    pose kinds go to the fusion, the other scan is registered with the rest prior and saved;
    a second call reuses both (fusion stubbed with the fixture's result to keep this fast)."""
    import ghum_dr.register.fusion as fusion

    body_scan = subject["scans"][0].scan

    class Item:
        def __init__(self, id, kind, pose_kind, scan):
            self.id, self.subject, self.kind, self.pose_kind, self._scan = id, 0, kind, pose_kind, scan

        def load_scan(self):
            return self._scan

        def load_truth(self):
            return type("Truth", (), {"ghuml_vertices": Articulation(ghuml_artist).pose(
                subject["rest"], np.zeros(ghuml_artist.skeleton.n_dofs), np.array([0.02, 0.9, -0.03])).vertices})()

    world = type("World", (), {"items": [Item("s0_body", "body", "neutral", body_scan),
                                         Item("s0_head", "head", "neutral", subject["scans"][1].scan),
                                         Item("s0_hand", "hand_l", "gesture", subject["scans"][2].scan),
                                         Item("s0_again", "body", "random", body_scan)]})()
    fused_from = []
    monkeypatch.setattr(fusion, "fuse_rest_shape", lambda scans, model, config: fused_from.append(
        [(s.name, s.kind) for s in scans]) or subject["fused"])
    monkeypatch.setattr(fusion, "register_posed", lambda scan, model, rest, kind, landmarks, config: register_posed(
        scan, model, rest, kind=kind, landmarks=landmarks, config=dataclasses.replace(config, register=subject["config"].register)))
    first = fusion.register_subject(world, 0, ghuml_artist, closeup_pose_kinds=("neutral", "gesture"), out=tmp_path)
    assert fused_from == [[("s0_body", "body"), ("s0_head", "head"), ("s0_hand", "hand_l")]]
    assert set(first["registrations"]) == {"s0_again"}
    assert (tmp_path / "s000_rest_shape.npz").is_file() and (tmp_path / "s0_again" / "metrics.json").is_file()
    again = fusion.register_subject(world, 0, ghuml_artist, closeup_pose_kinds=("neutral", "gesture"), out=tmp_path)
    assert len(fused_from) == 1 and all(r is None for r in again["registrations"].values())
    with pytest.raises(FusionError, match="no items"):
        fusion.register_subject(world, 5, ghuml_artist)
