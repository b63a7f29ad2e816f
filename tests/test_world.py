"""The scan world: contract API, ground truth vs scans, holes, determinism, resume, bad input."""
import dataclasses
import json
import shutil

import numpy as np
import pytest

import ghum_dr
from ghum_dr.scenes.camera import Camera
from ghum_dr.template.mesh import closest_surface_points, ghum_mesh
from ghum_dr.world import World, WorldConfig, WorldError, generate_world
from ghum_dr.world import generate, scanner
from ghum_dr.world.dataset import read_ply, write_ply

# the scanner once cast Mitsuba's uninitialised barycentrics of missed rays (numpy warned)
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

# coarse scanners keep the tests fast; the code paths are those of the default densities
FAST = dict(body_spacing=0.012, head_spacing=0.004, hand_spacing=0.003)
TINY = dict(subjects=1, poses=0, heads=0, hands=1, seed=5, **FAST)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """One subject: neutral body, two posed bodies (mocap + random when ghum_dr.prior ships
    mocap poses, else two random), one head and one hand close-up."""
    out = tmp_path_factory.mktemp("world")
    return generate_world(out, subjects=1, poses=2, heads=1, hands=1, seed=0, progress=False, **FAST)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("reference")
    return generate_world(out, progress=False, contact_sheets=False, **TINY)


def _files(world):
    return {p.relative_to(world.root).as_posix(): p.read_bytes()
            for sub in ("scans", "truth", "meta") for p in sorted((world.root / sub).iterdir())}


# --------------------------------------------------------------------------- API

@pytest.mark.slow  # generates a (tiny) world
def test_contract_api_and_formats(world):
    mocap = "mocap" if world.manifest["pose_sources"]["mocap"] else "random"
    assert [i.kind for i in world.items] == ["body", "body", "body", "head", "hand_l"]
    assert [i.pose_kind for i in world.items] == ["neutral", mocap, "random", "expression", "gesture"]
    assert world.items_in(kind="head")[0].id == "s000_03_head_expression"
    assert len(world.items_in(split="train", kind="body", pose_kind="random")) == 3 - len(
        world.items_in(kind="body", pose_kind="neutral")) - len(world.items_in(pose_kind="mocap"))
    assert world.items_in(split="test") == []
    with pytest.raises(WorldError, match="kind must be one of"):
        world.items_in(kind="foot")
    ghuml_arrays, ghum_faces = ghum_dr.load("ghuml-artist").arrays, np.asarray(ghum_dr.load("ghum-artist").faces)
    for item in world.items:
        scan, truth = item.load_scan(), item.load_truth()
        n = len(scan.points)
        assert n > 1000 and scan.points.dtype == np.float64
        assert scan.normals.shape == scan.colors.shape == (n, 3)
        np.testing.assert_allclose(np.linalg.norm(scan.normals, axis=1), 1.0, atol=1e-5)
        assert scan.colors.min() >= 0.0 and scan.colors.max() <= 1.0
        assert scan.faces.shape[1] == 3 and 0 <= scan.faces.min() and scan.faces.max() < n
        assert truth.ghum_vertices.shape == truth.rest_ghum_vertices.shape == (13524, 3)
        assert truth.ghuml_vertices.shape == (3182, 3) and truth.joints.shape == (63, 3)
        # in the shipped GHUML's topology, each vertex at its place on the GHUM truth
        on_ghum = np.einsum("vk,vkd->vd", ghuml_arrays["correspondence_barycentric"],
                            truth.ghum_vertices[ghum_faces[ghuml_arrays["correspondence_triangle"]]])
        np.testing.assert_allclose(truth.ghuml_vertices, on_ghum, atol=1e-9)
        assert len(truth.params["theta"]) == 121 and truth.params["id"] == item.id
        assert truth.arrays["scan_triangle"].shape == (n,)
        json.dumps(truth.params)
    assert (world.root / "contact" / "s000.png").stat().st_size > 10_000
    with pytest.raises(WorldError, match="no world.json"):
        World.open(world.root / "scans")


def test_ply_round_trip_and_readable_by_trimesh(tmp_path):
    import trimesh

    rng = np.random.default_rng(0)
    points, colors = rng.normal(size=(50, 3)), rng.uniform(size=(50, 3))
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    faces = rng.integers(0, 50, size=(30, 3))
    write_ply(tmp_path / "a.ply", points, normals, colors, faces)
    scan = read_ply(tmp_path / "a.ply")
    np.testing.assert_allclose(scan.points, points, atol=1e-6)
    np.testing.assert_allclose(scan.colors, colors, atol=1e-7)
    np.testing.assert_array_equal(scan.faces, faces)
    mesh = trimesh.load(tmp_path / "a.ply", process=False)
    np.testing.assert_allclose(mesh.vertices, points, atol=1e-6)


# ------------------------------------------------------------------ ground truth

@pytest.mark.slow  # generates a (tiny) world
def test_truth_lies_on_the_scan_surface(world):
    """Scan points sit on the true surface up to the sensor noise; outliers are off it."""
    item = world.items_in(kind="body", pose_kind="random")[0]
    scan, truth = item.load_scan(), item.load_truth()
    sigma = truth.params["scanner"]["noise_sigma"]
    outlier = truth.arrays["scan_outlier"]
    assert 0 < outlier.sum() <= 0.002 * len(outlier) + 1
    mesh = ghum_mesh()
    rng = np.random.default_rng(0)
    pick = rng.choice(np.flatnonzero(~outlier), 60, replace=False)
    tri, bary = closest_surface_points(scan.points[pick], truth.ghum_vertices, mesh.triangles)
    nearest = np.einsum("nk,nkc->nc", bary, truth.ghum_vertices[mesh.triangles[tri]])
    distance = np.linalg.norm(scan.points[pick] - nearest, axis=1)
    assert np.sqrt(np.mean(distance ** 2)) < 1.2 * sigma   # depth noise seen along the normal
    assert np.sqrt(np.mean(distance ** 2)) > 0.3 * sigma   # ... and it is there
    # the stored correspondence names the surface point each scan point was sampled from
    corners = truth.ghum_vertices[mesh.triangles[truth.arrays["scan_triangle"]]]
    source = np.einsum("nk,nkc->nc", truth.arrays["scan_barycentric"], corners)
    along = np.linalg.norm(scan.points - source, axis=1)
    assert np.sqrt(np.mean(along[~outlier] ** 2)) == pytest.approx(sigma, rel=0.1)
    assert np.median(along[outlier]) > 0.02


@pytest.mark.slow  # generates a (tiny) world
def test_joints_are_ghum_forward_kinematics_of_the_stored_pose(world):
    from ghum_dr.kinematics import forward_kinematics, load_skeleton

    truth = world.items_in(pose_kind="random")[0].load_truth()
    _, joints = forward_kinematics(load_skeleton(), truth.arrays["theta"][None],
                                   truth.arrays["translation"][None], truth.arrays["rest_joints"],
                                   generate.model_frames())
    np.testing.assert_allclose(truth.joints, joints[0], atol=1e-9)
    assert truth.ghum_vertices[:, 1].min() == pytest.approx(0.0, abs=1e-12)  # on the floor


@pytest.mark.slow  # generates a (tiny) world
def test_holes_only_where_no_scanner_camera_sees(world):
    """Every template triangle some scanner camera sees (head-on enough) is covered by scan
    points; the scan's points come only from triangles some camera ray reached."""
    from ghum_dr.scenes.parts import cast_rays

    item = world.items_in(kind="body", pose_kind="neutral")[0]
    scan, truth = item.load_scan(), item.load_truth()
    spec = truth.params["scanner"]
    mesh = ghum_mesh()
    V, F = truth.ghum_vertices, mesh.triangles
    centroid = V[F].mean(1)
    normal = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    cameras = [Camera(np.array(c["K"]), np.array(c["R"]), np.array(c["t"]), c["width"], c["height"])
               for c in spec["cameras"]]
    origins = np.concatenate([np.broadcast_to(cam.center, centroid.shape) for cam in cameras])
    rays = np.concatenate([centroid - cam.center for cam in cameras])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    hit, _, _ = cast_rays(V, F, origins, rays)           # one scene, every camera at once
    seen = np.zeros(len(F), bool)
    for k, cam in enumerate(cameras):
        uv = cam.project(centroid)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        ray, tri = rays[k * len(F):(k + 1) * len(F)], hit[k * len(F):(k + 1) * len(F)]
        cos = -np.einsum("ij,ij->i", normal, ray)
        seen |= inside & (tri == np.arange(len(F))) & (cos >= spec["min_cos"] + 0.05)
    clean = ~truth.arrays["scan_outlier"]
    from scipy.spatial import cKDTree

    gap, _ = cKDTree(scan.points[clean]).query(centroid[seen])
    reach = 2.0 * spec["spacing"] + 4.0 * spec["noise_sigma"]
    assert np.quantile(gap, 0.995) < reach            # seen => scanned
    unseen = ~seen
    assert unseen.sum() > 50                          # there are holes (soles, armpits, ...)
    sampled = np.zeros(len(F), bool)
    sampled[truth.arrays["scan_triangle"]] = True
    assert (sampled & unseen).sum() < 0.35 * unseen.sum()  # only partly seen ones at hole rims


# ----------------------------------------------------------- determinism, resume

@pytest.mark.slow  # generates a (tiny) world
def test_same_seed_same_world_other_seed_other_world(reference, tmp_path):
    again = generate_world(tmp_path / "again", progress=False, contact_sheets=False, **TINY)
    assert _files(again) == _files(reference)
    other = generate_world(tmp_path / "other", progress=False, contact_sheets=False,
                           **(TINY | {"seed": 6}))
    a = reference.items[0].load_truth().rest_ghum_vertices
    b = other.items[0].load_truth().rest_ghum_vertices
    assert np.abs(a - b).max() > 0.01


@pytest.mark.slow  # generates a (tiny) world
def test_interrupted_run_resumes_without_loss(reference, tmp_path, monkeypatch):
    out = tmp_path / "interrupted"
    calls = {"n": 0}
    original = generate.write_item

    def crash_on_second(item, *args):
        calls["n"] += 1
        if calls["n"] == 2:
            original.__globals__["write_ply"](item.scan_path, *[args[0][k] for k in
                                                                  ("points", "normals", "colors", "faces")])
            raise KeyboardInterrupt("simulated kill after the scan was written")
        return original(item, *args)

    monkeypatch.setattr(generate, "write_item", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        generate_world(out, progress=False, contact_sheets=False, **TINY)
    partial = World.open(out)
    assert len(partial.items) == 1 and len(partial.planned) == 2
    assert partial.planned[1].scan_path.exists() and not partial.planned[1].complete
    monkeypatch.setattr(generate, "write_item", original)
    resumed = generate_world(out, progress=False, contact_sheets=False, **TINY)
    assert _files(resumed) == _files(reference)
    assert not list(out.rglob(".*.ply")) and not list(out.rglob(".*.npz"))  # no temp files left
    # a finished world resumes as a no-op
    before = {p: p.stat().st_mtime_ns for p in (out / "scans").iterdir()}
    generate_world(out, progress=False, contact_sheets=False, **TINY)
    assert before == {p: p.stat().st_mtime_ns for p in (out / "scans").iterdir()}


# --------------------------------------------------------------------- bad input

@pytest.mark.parametrize("kwargs, message", [
    (dict(subjects=0), "subjects must be >= 1"),
    (dict(subjects=2, poses=-1), "poses must be >= 0"),
    (dict(subjects=2, seed=-1), "seed must be >= 0"),
    (dict(subjects=2, hands=1.5), "hands must be an integer"),
    (dict(subjects=3, val_subjects=2, test_subjects=1), "leaves no training subject"),
    (dict(subjects=2, noise_sigma=-0.001), "noise_sigma must be in"),
    (dict(subjects=2, body_spacing=0.0), "body_spacing must be in"),
])
def test_impossible_counts_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        WorldConfig(**kwargs)


def test_cli_reports_bad_input(tmp_path, capsys):
    from ghum_dr.cli import main

    assert main(["world", "--subjects", "0", "--out", str(tmp_path / "w")]) == 2
    assert "subjects must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


@pytest.mark.slow  # generates a one-scan world
def test_cli_generates_resumes_and_refuses(tmp_path, capsys):
    from ghum_dr.cli import main

    args = ["world", "--subjects", "1", "--poses", "0", "--heads", "0", "--hands", "0",
            "--out", str(tmp_path / "w"), "--no-contact-sheets"]
    assert main(args) == 0
    assert "1/1 items complete" in capsys.readouterr().out
    assert [i.id for i in World.open(tmp_path / "w").items] == ["s000_00_body_neutral"]
    assert main(args) == 0                                   # resume: nothing left to do
    assert main(args + ["--seed", "3"]) == 2
    assert "holds a different scan world" in capsys.readouterr().err


@pytest.mark.slow  # generates a (tiny) world
def test_foreign_or_different_folders_are_refused(reference, tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("someone else's data")
    with pytest.raises(WorldError, match="not empty and holds no scan world"):
        generate_world(foreign, progress=False, **TINY)
    different = tmp_path / "different"
    shutil.copytree(reference.root, different)
    with pytest.raises(WorldError, match="holds a different scan world"):
        generate_world(different, progress=False, **(TINY | {"seed": 9}))
    assert _files(World.open(different)) == _files(reference)  # untouched


@pytest.mark.slow  # generates a (tiny) world
def test_overwrite_replaces_only_the_world(reference, tmp_path):
    out = tmp_path / "mixed"
    shutil.copytree(reference.root, out)
    (out / "notes.txt").write_text("kept")
    world = generate_world(out, overwrite=True, progress=False, contact_sheets=False,
                           **(TINY | {"hands": 0}))
    assert len(world.items) == 1 and (out / "notes.txt").read_text() == "kept"
    assert not (out / "scans" / f"{reference.items[1].id}.ply").exists()


def test_splits_are_by_subject_like_the_paper():
    items, splits = generate.plan_items(WorldConfig(subjects=12, poses=2), have_mocap=False)
    assert sorted(splits.count(s) for s in ("train", "val", "test")) == [4, 4, 4]
    assert all(item["split"] == splits[item["subject"]] for item in items)
    assert generate.plan_items(WorldConfig(subjects=12, poses=2), False) == (items, splits)
    assert len(items) == 12 * (1 + 2 + 1 + 2)
    with_mocap, _ = generate.plan_items(WorldConfig(subjects=1, poses=3), have_mocap=True)
    assert [i["pose_kind"] for i in with_mocap][:4] == ["neutral", "mocap", "random", "mocap"]


def test_scanner_cameras_cover_the_target():
    region = np.random.default_rng(0).uniform(-0.1, 0.1, (100, 3))
    cameras = scanner.scanner_cameras(scanner.HEAD_SCANNER, np.zeros(3), region)
    assert len(cameras) == len(scanner.HEAD_SCANNER.directions())
    for cam in cameras:
        uv = cam.project(region)
        assert (uv >= 0).all() and (uv[:, 0] < cam.width).all() and (uv[:, 1] < cam.height).all()


@pytest.mark.slow  # generates a (tiny) world
def test_subject_height_and_bmi_within_the_documented_ranges(world):
    """docs/world.md: heights 1.40-1.98 m, BMI 16-40 (paper: 1.48-1.92 m, BMI 17.5-39.2)."""
    from ghum_dr.template import population as pop

    params = pop.sample_population(30, seed=generate.population_seed(0),
                                   local_sigma=WorldConfig(subjects=1).local_sigma)
    stats = [pop.anthropometrics(v) for v in pop.population_vertices(params)]
    height = np.array([s["height_m"] for s in stats])
    bmi = np.array([s["bmi"] for s in stats])
    assert 1.40 <= height.min() and height.max() <= 1.98
    assert 16.0 <= bmi.min() and bmi.max() <= 40.0
    assert height.min() < 1.60 and height.max() > 1.80   # spread, not one body type
    assert bmi.min() < 21.0 and bmi.max() > 30.0
    record = world.subjects[0]                           # the manifest states them per subject
    assert record["height_m"] == pytest.approx(
        pop.anthropometrics(pop.body_vertices(params[0]))["height_m"])


def test_world_subjects_are_not_the_template_population():
    """The template's shape space is built from sample_population(400, 0) and training
    draws seeds + 11 / + 12: world subjects (held-out test bodies) must be other bodies."""
    from ghum_dr.template import population as pop

    def key(p):
        return tuple(round(float(v), 9) for v in dataclasses.astuple(p) if isinstance(v, float))

    seen = {key(p) for seed in (0, 11, 12) for p in pop.sample_population(400, seed=seed)}
    world = pop.sample_population(12, seed=generate.population_seed(0))
    assert not seen & {key(p) for p in world}
