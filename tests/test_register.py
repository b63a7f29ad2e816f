"""Scan registration: articulation Jacobians, closest points, scan validation, metrics, recovery."""
import json
import warnings

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from ghum_dr.register import (RegisterConfig, RegistrationWarning, Scan, ScanError, load_scan, prepare_scan,
                              register_scan, registration_metrics, save_registration)
from ghum_dr.register.articulation import Articulation
from ghum_dr.register.cli import NotAPersonError, check_person, load_landmarks
from ghum_dr.register.closest import MeshIndex
from ghum_dr.template.mesh import closest_surface_points


def posed_truth(model, seed=5, pose_scale=0.1):
    p = model.sample(seed=seed, pose_scale=pose_scale)
    p.beta_f[:] = 0
    p.translation[:] = [0.03, 0.9, -0.05]
    return p, model(p).vertices.numpy()[0].astype(np.float64)


def surface_scan(model, vertices, n, seed=0, noise=0.0):
    """A scan in a different topology: random surface samples (+ noise along the normal)."""
    mesh = trimesh.Trimesh(vertices, model.faces, process=False)
    points, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    normals = mesh.face_normals[face]
    points = points + normals * np.random.default_rng(seed).normal(scale=noise, size=(n, 1))
    return Scan(points, normals)


def smooth_scan(model, n=12000):
    """The posed mesh Loop-subdivided twice (a surface the template can only approximate by
    flat triangles), sampled at n points: (template-topology truth (V, 3), points, Scan)."""
    _, vertices = posed_truth(model, pose_scale=0.1)
    smooth = trimesh.Trimesh(*trimesh.remesh.subdivide_loop(vertices, np.asarray(model.faces), iterations=2),
                             process=False)
    points, face = trimesh.sample.sample_surface(smooth, n, seed=0)
    return vertices, points, Scan(points, smooth.face_normals[face])


def test_articulation_matches_model_and_finite_differences(ghuml_artist):
    p, vertices = posed_truth(ghuml_artist, pose_scale=0.3)
    basis = ghuml_artist.arrays["shape_basis"].reshape(ghuml_artist.n_shape, -1, 3)
    rest = ghuml_artist.rest_vertices + np.tensordot(p.beta_b[0], basis, axes=1)
    art = Articulation(ghuml_artist)
    posed = art.pose(rest, p.theta[0], p.translation[0])
    assert np.abs(posed.vertices - vertices).max() < 1e-5
    J, Jj = art.jacobian(posed, rest), art.joint_jacobian(posed)
    h = 1e-6
    for k in [0, 1, 5, 20, 47, 60, 90, 120, 121, 123]:
        d = np.zeros(124)
        d[k] = h
        a = art.pose(rest, p.theta[0] + d[:121], p.translation[0] + d[121:])
        b = art.pose(rest, p.theta[0] - d[:121], p.translation[0] - d[121:])
        np.testing.assert_allclose(J[:, :, k], (a.vertices - b.vertices) / (2 * h), atol=2e-7)
        np.testing.assert_allclose(Jj[:, :, k], (a.joints - b.joints) / (2 * h), atol=2e-7)
    M, o = art.linear_map(posed)
    np.testing.assert_allclose(np.einsum("vab,vb->va", M, rest) + o, posed.vertices, atol=1e-12)


def test_rest_jacobian_moves_the_joint_centres_with_the_rest_shape(ghuml_artist, rng):
    """Posing is affine in the rest vertices, joint centres included (c = C X-bar): the ACAP
    step's Jacobian Jd + Jt G P matches central differences of re-posed residual rows, for
    vertices the regressor reads and vertices it does not; Jd alone (centres held) does not."""
    from ghum_dr.register.register import _centre_regressor, _rest_jacobian

    art = Articulation(ghuml_artist)
    V = ghuml_artist.n_vertices
    theta = np.clip(rng.normal(scale=0.4, size=ghuml_artist.skeleton.n_dofs), *ghuml_artist.joint_limits)
    rest = np.asarray(ghuml_artist.rest_vertices, float) + rng.normal(scale=0.003, size=(V, 3))
    translation = np.array([0.1, 0.9, -0.2])
    vid = np.asarray(ghuml_artist.faces)[rng.integers(0, len(ghuml_artist.faces), 60)]
    bary, normal = rng.dirichlet(np.ones(3), 60), rng.normal(size=(60, 3))
    Jd, Jt, G = _rest_jacobian(art, art.pose(rest, theta, translation), vid, bary, normal)
    full = (Jd + Jt @ sp.csr_matrix(G) @ _centre_regressor(art))[:, 9 * V:].toarray()

    def rows(x):
        return np.einsum("rc,rd,rcd->r", bary, normal, art.pose(x, theta, translation).vertices[vid])

    read = 3 * np.unique(art.regressor.indices)
    columns = np.concatenate([rng.choice(3 * V, 20, replace=False), read[rng.choice(len(read), 20)] + 1])
    h = 1e-6
    for col in columns:
        step = np.zeros(3 * V)
        step[col] = h
        fd = (rows(rest + step.reshape(V, 3)) - rows(rest - step.reshape(V, 3))) / (2 * h)
        np.testing.assert_allclose(full[:, col], fd, atol=1e-8)
    held = Jd[:, 9 * V:].toarray()[:, read]
    assert np.abs(held - full[:, read]).max() > 1e-2


def test_the_exact_step_holds_the_eyeball_joints(ghuml_artist):
    """The joints regressed from the unattached eyeballs are exactly the eye and eyelid
    joints; their rows of the held regressor are zero, every other row is unchanged."""
    from ghum_dr.register.register import _centre_regressor, detached_joints

    art = Articulation(ghuml_artist)
    held = detached_joints(art, np.asarray(ghuml_artist.faces))
    names = {ghuml_artist.skeleton.joints[j].name for j in np.flatnonzero(held)}
    assert names == {"eye_l", "eye_r", "eyelid_l", "eyelid_r"}
    full, partial = _centre_regressor(art).toarray(), _centre_regressor(art, held).toarray()
    rows = np.repeat(held, 3)
    assert np.abs(partial[rows]).max() == 0 and np.array_equal(partial[~rows], full[~rows])


def test_centre_terms_complete_the_explicit_system(rng):
    """The factored operator of :func:`_with_centre_terms` equals the explicit normal matrix
    of J = Jd + Jt G P (and its diagonal, its gradient and its coarse projection Z^T H Z),
    on a small random system."""
    from ghum_dr.register.register import _with_centre_terms

    R, n, k = 40, 30, 6
    Jd = sp.random(R, n, density=0.2, random_state=2, format="csr")
    Jt = sp.random(R, k, density=0.5, random_state=3, format="csr")
    G = rng.normal(size=(k, k))
    P = sp.random(k, n, density=0.3, random_state=4, format="csr")
    w, r = rng.uniform(0.5, 2, R), rng.normal(size=R)
    H = (Jd.T @ sp.diags(w) @ Jd + sp.eye(n)).tocsr()
    g = Jd.T @ (w * r)
    Z = sp.random(n, 5, density=0.4, random_state=5, format="csr")
    operator, diagonal, gradient, coarse = _with_centre_terms(H, g, Jd, Jt, G, w, r, P, Z)
    J = Jd.toarray() + Jt.toarray() @ G @ P.toarray()
    explicit = J.T @ np.diag(w) @ J + np.eye(n)
    np.testing.assert_allclose(operator @ np.eye(n), explicit, atol=1e-12)
    np.testing.assert_allclose(diagonal, np.diag(explicit), atol=1e-12)
    np.testing.assert_allclose(gradient, J.T @ (w * r), atol=1e-12)
    np.testing.assert_allclose(coarse, Z.toarray().T @ explicit @ Z.toarray(), atol=1e-12)


def test_closest_points_match_brute_force(ghuml_artist, rng):
    V = ghuml_artist.rest_vertices
    points = V[rng.choice(len(V), 400)] + rng.normal(scale=0.01, size=(400, 3))
    hits = MeshIndex(ghuml_artist.faces, len(V)).query(points, V)
    tri, bary = closest_surface_points(points, V, ghuml_artist.faces)
    exact = np.linalg.norm(np.einsum("nk,nkd->nd", bary, V[ghuml_artist.faces[tri]]) - points, axis=1)
    assert np.abs(hits.distance - exact).max() < 1e-9
    np.testing.assert_allclose(np.linalg.norm(hits.normals, axis=1), 1.0)


def test_prepare_scan_validation(rng):
    pts = rng.normal(size=(500, 3)) * [0.2, 0.5, 0.1] + [0, 0.9, 0]
    pts[:, 1] = np.linspace(0, 1.7, 500)
    with pytest.raises(ScanError, match="at least 100"):
        prepare_scan(Scan(np.zeros((0, 3))))
    with pytest.raises(ScanError, match=r"\(N, 3\)"):
        prepare_scan(Scan(np.zeros((10, 2))))
    bad = pts.copy()
    bad[:7] = np.nan
    clean, report = prepare_scan(Scan(bad))
    assert report["n_nonfinite_dropped"] == 7 and len(clean) == 493 and report["normals"] == "estimated"
    with pytest.raises(ScanError, match="looks like mm"):
        prepare_scan(Scan(pts * 1000))
    with pytest.raises(ScanError, match="looks like cm"):
        prepare_scan(Scan(pts * 100))
    clean, report = prepare_scan(Scan(pts * 100), units="auto")
    assert report["unit_scale"] == 0.01 and np.allclose(clean.points, pts)
    with pytest.raises(ScanError, match="Cannot detect"):
        prepare_scan(Scan(pts * 30), units="auto")
    with pytest.raises(ScanError, match="Unknown scan kind"):
        prepare_scan(Scan(pts), kind="foot")


def test_load_scan_errors(tmp_path):
    with pytest.raises(ScanError, match="does not exist"):
        load_scan(tmp_path / "missing.ply")
    (tmp_path / "corrupt.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\ngarbage")
    with pytest.raises(ScanError, match="Could not read|no geometry|at least"):
        prepare_scan(load_scan(tmp_path / "corrupt.ply"))


def test_load_scan_colours_of_point_clouds_and_meshes(tmp_path, rng):
    """A point cloud without colours loads with ``colors`` None (trimesh gives it an empty
    colour array); coloured clouds and vertex- or face-coloured meshes keep theirs."""
    points = rng.uniform(0, 1, (50, 3))
    trimesh.PointCloud(points).export(tmp_path / "plain.ply")
    plain = load_scan(tmp_path / "plain.ply")
    assert plain.colors is None and plain.faces is None
    np.testing.assert_allclose(plain.points, points, atol=1e-6)
    rgba = np.tile([255, 0, 0, 255], (50, 1))
    trimesh.PointCloud(points, colors=rgba).export(tmp_path / "red.ply")
    np.testing.assert_allclose(load_scan(tmp_path / "red.ply").colors, np.tile([1.0, 0, 0], (50, 1)))
    box = trimesh.creation.box()
    box.export(tmp_path / "box.ply")
    assert load_scan(tmp_path / "box.ply").colors is None
    box.visual.face_colors = [0, 255, 0, 255]
    box.export(tmp_path / "green.ply")
    np.testing.assert_allclose(load_scan(tmp_path / "green.ply").colors, np.tile([0, 1.0, 0], (8, 1)))


def test_metrics_zero_for_exact_registration(ghuml_artist):
    _, vertices = posed_truth(ghuml_artist)
    scan = surface_scan(ghuml_artist, vertices, 3000)
    m = registration_metrics(ghuml_artist, vertices, scan.points, vertices)
    for region in ("all", "body", "head", "hands"):
        assert m[region]["icp_mm"] < 1e-6 and m[region]["vertex_mm"] == 0.0
        assert m[region]["chamfer_mm"] < 15  # vertex -> sample distances of a 3k-point scan
    shifted = registration_metrics(ghuml_artist, vertices + [0, 0, 0.002], scan.points, vertices)
    assert shifted["all"]["vertex_mm"] == pytest.approx(2.0)
    assert 0.5 < shifted["all"]["icp_mm"] < 2.0


def test_not_a_person_check():
    check_person({"all": {"chamfer_mm": 3.0}, "outlier_fraction": 0.01}, "x")
    with pytest.raises(NotAPersonError, match="does not match"):
        check_person({"all": {"chamfer_mm": 80.0}, "outlier_fraction": 0.5}, "x")
    # the DancingGirl statue's drapery and pedestal: a person the detector saw, half the scan uncovered
    statue = {"all": {"chamfer_mm": 10.3}, "outlier_fraction": 0.48}
    check_person(statue, "x", person_seen=True)
    with pytest.raises(NotAPersonError, match="48% of scan points"):
        check_person(statue, "x")
    with pytest.raises(NotAPersonError):
        check_person({"all": {"chamfer_mm": 30.0}, "outlier_fraction": 0.0}, "x", person_seen=True)


def test_landmarks_json(ghuml_artist, tmp_path):
    name = sorted(ghuml_artist.landmarks)[0]
    path = tmp_path / "l.json"
    path.write_text(json.dumps({"joints": {"wrist_l": [0, 1, 0]}, "surface": {name: [0, 1.5, 0.1]}}))
    lm = load_landmarks(path, ghuml_artist)
    assert len(lm) == 2 and lm.joints[0][0] == ghuml_artist.skeleton.index("wrist_l")
    path.write_text(json.dumps({"surface": {"nose_tip_typo": [0, 0, 0]}}))
    with pytest.raises(ScanError, match="unknown surface landmark"):
        load_landmarks(path, ghuml_artist)


@pytest.mark.slow
@pytest.mark.parametrize("exact_joint_centres", [False, True])
def test_registration_recovers_synthetic_scan(ghuml_artist, tmp_path, exact_joint_centres):
    """Posed, reshaped GHUML body with a free-form bump outside the shape space, scanned as
    random surface samples with 0.5 mm noise: registration recovers the vertices (with the
    ACAP steps holding the joint centres, and with them moving with X-bar)."""
    p, vertices = posed_truth(ghuml_artist, pose_scale=0.1)
    belly = np.flatnonzero(np.array(ghuml_artist.part_names)[ghuml_artist.part_labels] == "abdomen")
    centre = vertices[belly[np.argmax(vertices[belly, 2])]]
    bump = np.exp(-((vertices - centre) ** 2).sum(1) / 0.05 ** 2)
    normals = trimesh.Trimesh(vertices, ghuml_artist.faces, process=False).vertex_normals
    truth = vertices + 0.01 * bump[:, None] * normals          # 1 cm bump on the belly
    scan = surface_scan(ghuml_artist, truth, 12000, noise=0.0005)
    config = RegisterConfig(sample_points=5000, param_iterations=10, acap_rounds=3,
                            exact_joint_centres=exact_joint_centres)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RegistrationWarning)      # a converged registration covers its scan
        reg = register_scan(scan, ghuml_artist, config=config)
    m = save_registration(tmp_path / "reg", reg, ghuml_artist, scan.points, truth)
    assert reg.report["uncovered_fraction"] == m["outlier_fraction"] < config.max_uncovered
    assert m["body"]["vertex_mm"] < 4.0, m
    assert m["all"]["icp_mm"] < 1.0, m
    bumped = bump > 0.5
    # the 10 mm bump is mostly recovered (measured ~5 mm left on its vertices; see docs)
    assert np.linalg.norm(reg.vertices[bumped] - truth[bumped], axis=1).mean() < 6.5e-3, m
    for f in ("registration.npz", "metrics.json", "heatmap.png", "registered.ply"):
        assert (tmp_path / "reg" / f).is_file()
    saved = np.load(tmp_path / "reg" / "registration.npz")
    assert saved["vertices"].shape == (ghuml_artist.n_vertices, 3) and saved["theta"].shape == (121,)
    assert str(saved["model"]) == "ghuml" and saved["rest_vertices"].shape == (ghuml_artist.n_vertices, 3)


def test_a_scan_the_registration_leaves_uncovered_is_reported(ghuml_artist):
    """A scan with a second object beside the body (here 6 % of its points, 1 m to the
    side): the registration cannot cover it, and says so (RegistrationWarning, with the
    uncovered fraction in the report) instead of returning the result silently."""
    _, vertices = posed_truth(ghuml_artist, pose_scale=0.05)
    body = surface_scan(ghuml_artist, vertices, 6000)
    box = np.random.default_rng(3).uniform(-0.1, 0.1, (400, 3)) + vertices.mean(0) + [1.0, 0.0, 0.0]
    normals = np.tile([1.0, 0.0, 0.0], (400, 1))
    scan = Scan(np.vstack([body.points, box]), np.vstack([body.normals, normals]))
    config = RegisterConfig(sample_points=3000, param_iterations=4, acap_rounds=1, hand_restart_iterations=0)
    with pytest.warns(RegistrationWarning, match=r"6\.\d% of the body scan's points .* without landmarks"):
        reg = register_scan(scan, ghuml_artist, config=config)
    assert 400 / len(scan.points) <= reg.report["uncovered_fraction"] < 0.08


def test_spiral_cameras_and_colourless_scan():
    from ghum_dr.register.landmarks import NoLandmarksError, scan_mesh, spiral_cameras

    centre = np.array([0.0, 0.9, 0.0])
    cams = spiral_cameras(centre, 1.8, views_per_radius=5, radii=(1.0, 0.6, 0.4))
    assert len(cams) == 15
    dist = np.array([np.linalg.norm(c.center - centre) for c in cams])
    assert len(np.unique(dist.round(6))) == 3                      # three sphere radii
    for c in cams:                                                 # every camera looks at the centre
        np.testing.assert_allclose(c.project(centre[None])[0], [c.cx, c.cy], atol=1e-6)
    heights = np.array([c.center[1] for c in cams[:5]])
    assert (np.diff(heights) > 0).all()                            # the spiral climbs
    with pytest.raises(NoLandmarksError, match="no colours"):
        scan_mesh(Scan(np.zeros((200, 3))))


def test_a_colourless_scan_is_detected_on_grey_renders(ghuml_artist):
    """capture_landmarks renders a scan without colours grey, says so, and reaches the
    detector; with the fallback off it refuses the scan before rendering."""
    from ghum_dr.fit.detect import NoPersonError
    from ghum_dr.register.landmarks import NoLandmarksError, capture_landmarks

    vertices = ghuml_artist(ghuml_artist.zero_params()).vertices.numpy()[0].astype(np.float64)
    scan = Scan(vertices, faces=np.asarray(ghuml_artist.faces))
    seen = []

    def no_person(image, name):
        seen.append(image)
        raise NoPersonError(name)

    with pytest.warns(UserWarning, match="no colours; detecting on uniformly grey"):
        with pytest.raises(NoLandmarksError, match="found a person in 0 of 3 renders"):
            capture_landmarks(scan, views_per_radius=1, size=48, detector=no_person)
    assert len(seen) == 3
    person = np.concatenate([im[im.min(-1) < 255] for im in seen])   # the body on the white background
    assert len(person) > 100 and np.ptp(person.astype(int), axis=1).max() <= 2    # grey ...
    assert len(np.unique(person[:, 0])) > 10                                     # ... and shaded
    with pytest.raises(NoLandmarksError, match="no colours"):
        capture_landmarks(scan, views_per_radius=1, size=48, detector=no_person, grey_if_uncoloured=False)
    assert len(seen) == 3


def test_registration_refuses_a_model_with_learned_layers(ghum_trained):
    with pytest.raises(ValueError, match="ghum-artist"):
        register_scan(None, ghum_trained)


@pytest.mark.slow
def test_final_rounds_fit_the_surface_between_the_vertices(ghuml_artist):
    """A smooth scan (the posed GHUML mesh Loop-subdivided twice) that the coarse template
    can only approximate by flat triangles: with the template-to-scan term weakened in the
    rounds at the last stiffness (``final_reverse_weight``), the triangles fit the surface
    between the vertices instead of each vertex sitting on it (measured 0.498 -> 0.476 mm
    ICP, 1.57 -> 1.49 mm vertex error)."""
    vertices, points, scan = smooth_scan(ghuml_artist)
    icp = {}
    for weight in (0.5, 0.1):
        config = RegisterConfig(sample_points=5000, param_iterations=10, acap_rounds=4,
                                acap_stiffness=(1.0, 1e-2, 1e-4), final_reverse_weight=weight)
        reg = register_scan(scan, ghuml_artist, config=config)
        icp[weight] = registration_metrics(ghuml_artist, reg.vertices, points, vertices)["all"]["icp_mm"]
    assert icp[0.1] < 0.97 * icp[0.5], icp


def test_tangent_lock_terms_match_finite_differences(rng):
    """The lock's Gauss-Newton terms are the gradient and Hessian of
    0.5 w |(I - n n^T)(x - x_anchor)|^2 summed over the locked vertices (zero normal: free)."""
    import scipy.sparse as sp

    from ghum_dr.register.register import _add_tangent_lock

    V, w = 5, 0.7
    x_anchor, x = rng.normal(size=(V, 3)), rng.normal(size=(V, 3))
    n = rng.normal(size=(V, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n[2] = 0.0

    def energy(flat):
        d = flat.reshape(V, 3) - x_anchor
        d = d - (d * n).sum(1, keepdims=True) * n
        d[2] = 0.0
        return 0.5 * w * np.sum(d ** 2)

    H, g = _add_tangent_lock(sp.csr_matrix((12 * V, 12 * V)), np.zeros(12 * V), x, (x_anchor, n), w)
    assert not H[:9 * V].nnz and not np.any(g[:9 * V])             # the affine maps A_i are not locked
    eps = 1e-6
    fd = np.array([(energy(x.ravel() + eps * e) - energy(x.ravel() - eps * e)) / (2 * eps) for e in np.eye(3 * V)])
    np.testing.assert_allclose(g[9 * V:], fd, atol=1e-8)
    fd_H = np.array([(_add_tangent_lock(sp.csr_matrix((12 * V, 12 * V)), np.zeros(12 * V),
                                        (x.ravel() + eps * e).reshape(V, 3), (x_anchor, n), w)[1][9 * V:] - g[9 * V:])
                     / eps for e in np.eye(3 * V)])
    np.testing.assert_allclose(H[9 * V:, 9 * V:].toarray(), fd_H, atol=1e-6)
    free = slice(9 * V + 6, 9 * V + 9)                                # vertex 2 has no normal
    assert not np.any(g[free]) and not H[free].nnz
    along = x_anchor + 0.01 * n                                       # moving along the normal costs nothing
    np.testing.assert_allclose(_add_tangent_lock(sp.csr_matrix((12 * V, 12 * V)), np.zeros(12 * V), along,
                                                 (x_anchor, n), w)[1], 0.0, atol=1e-15)


def test_tangent_lock_keeps_the_vertices_from_sliding(ghuml_artist):
    """The smooth scan of the test above, with the last rounds at a low stiffness: locking
    each vertex's motion along the surface in those rounds (``tangent_lock``) keeps the
    correspondence the stiffer rounds found (lower vertex error) at about the same ICP."""
    vertices, points, scan = smooth_scan(ghuml_artist)
    m = {}
    for lock in (0.0, 1.0):
        config = RegisterConfig(sample_points=5000, param_iterations=10, acap_rounds=5,
                                acap_stiffness=(1.0, 1e-2, 1e-4, 1e-6), tangent_lock=lock)
        reg = register_scan(scan, ghuml_artist, config=config)
        m[lock] = registration_metrics(ghuml_artist, reg.vertices, points, vertices)["all"]
    assert m[1.0]["vertex_mm"] < 0.9 * m[0.0]["vertex_mm"], m
    assert m[1.0]["icp_mm"] < 1.05 * m[0.0]["icp_mm"], m


def test_bench_register_config_overrides(monkeypatch, tmp_path):
    """``bench_register.py --config FIELD=VALUE`` builds the ablation's RegisterConfig,
    names what is wrong with a bad override, and will not mix two configs in one file."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_register import main, register_config

    config = register_config(["tangent_lock=0", "acap_stiffness=(1.0, 0.1)"])
    assert config.tangent_lock == 0 and config.acap_stiffness == (1.0, 0.1)
    assert register_config([]) == RegisterConfig()
    with pytest.raises(SystemExit, match="FIELD one of"):
        register_config(["stiffness=1"])
    with pytest.raises(SystemExit, match="not a Python literal"):
        register_config(["tangent_lock=strong"])
    (tmp_path / "register_t.json").write_text(json.dumps({"world": {"ghuml/s000_01": {}}, "real": {}}))
    with pytest.raises(SystemExit, match="pass another --tag"):
        main(["--out", str(tmp_path), "--tag", "t", "--config", "tangent_lock=0"])
