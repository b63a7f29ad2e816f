"""Synthetic datasets: labels agree with each other and with the mesh, runs are reproducible
byte for byte (1 or 2 processes, Ray), resume after a kill, and bad input is refused."""
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import ghum_dr
from ghum_dr.synth import ConfigError, DatasetError, SynthConfig, generate
from ghum_dr.synth import writer
from ghum_dr.synth.sample import draw_sample

ROOT = Path(__file__).resolve().parents[1]
N, SEED, SIZE = 3, 7, 64
# The model is named (not the default "ghum"), so datasets and the checks that re-pose
# their params use the same one whichever model is the default: the trained GHUM (VAE
# decoders and PSD), the kind users get from synth.
CONFIG = {"image_size": SIZE, "spp": 4, "model": "ghum-trained"}


@pytest.fixture(scope="module")
def body_model(request):
    """The model the datasets are made with (CONFIG["model"])."""
    from conftest import load_named

    return load_named(request, CONFIG["model"])


def digests(root) -> dict:
    """Relative path -> SHA-256 of every dataset file (summary.json is run-specific)."""
    root = Path(root)
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "summary.json"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, body_model):
    out = tmp_path_factory.mktemp("synth") / "ds"
    summary = generate(out, N, seed=SEED, config=CONFIG, workers=1, progress=False)
    assert summary.rendered == N and summary.skipped == 0
    return out


def _read_png(path):
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def _indexed(path):
    from PIL import Image

    with Image.open(path) as image:
        assert image.mode == "P"
        return np.array(image)


# ---------------------------------------------------------------------------- contents
def test_layout_and_manifest(dataset):
    manifest = json.loads((dataset / "manifest.json").read_text())
    assert manifest["format"] == writer.FORMAT and manifest["seed"] == SEED
    assert manifest["ghum_dr_version"] == ghum_dr.__version__
    assert SynthConfig.from_dict(manifest["config"]).to_dict() == manifest["config"]
    assert manifest["config"]["image_size"] == [SIZE, SIZE]
    assert manifest["config"]["model"] == CONFIG["model"]
    with np.load(dataset / writer.sample_files(0)["params"]) as params:  # read by `ghum-dr export`
        assert str(params["model"]) == CONFIG["model"]
    for i in range(N):
        for rel in writer.sample_files(i).values():
            assert (dataset / rel).is_file(), rel
        assert writer.is_complete(dataset, i)
        meta = json.loads((dataset / writer.sample_files(i)["meta"]).read_text())
        for rel, entry in meta["files"].items():
            assert hashlib.sha256((dataset / rel).read_bytes()).hexdigest() == entry["sha256"]
    rgb = _read_png(dataset / "rgb/000000.png")
    assert rgb.shape == (SIZE, SIZE, 3) and rgb.std() > 5


def test_mask_is_union_of_parts(dataset, body_model):
    seen = set()
    for i in range(N):
        mask = _read_png(dataset / f"mask/{i:06d}.png")
        parts = _indexed(dataset / f"parts/{i:06d}.png")
        assert set(np.unique(mask)) <= {0, 255}
        assert mask.any(), "the body is in view"
        np.testing.assert_array_equal(mask == 255, parts > 0)
        assert parts.max() <= len(body_model.part_names)
        seen |= set(np.unique(parts[parts > 0]) - 1)
    assert len(seen) >= 8  # most parts appear in 3 random views


def test_params_keypoints_and_camera_agree(dataset, body_model):
    from ghum_dr.fit.inputs import load_cameras, load_keypoints
    from ghum_dr.keypoints import keypoints_numpy
    from ghum_dr.synth.writer import read_exr

    for i in range(N):
        params = ghum_dr.Params.load(dataset / f"params/{i:06d}.npz")
        out = body_model(params)
        camera = load_cameras(dataset / f"cameras/{i:06d}.json")["view0"]
        kp2d = load_keypoints(dataset / f"keypoints/{i:06d}.json")  # the fit's own reader
        kp3d = json.loads((dataset / f"keypoints3d/{i:06d}.json").read_text())
        assert kp2d.image_size == (SIZE, SIZE)
        for name, entry in kp3d["sets"].items():
            world = np.array(entry["world"])
            np.testing.assert_allclose(world, keypoints_numpy(body_model, out, name)[0], atol=1e-6)
            np.testing.assert_allclose(np.array(entry["camera"]), camera.to_camera(world), atol=1e-9)
            points, conf = kp2d[name]
            if name == "mediapipe_face":
                slots = np.array(entry["mediapipe_index"])
                points, conf = points[slots], conf[slots]
            uv = camera.project(world)
            inside = ((uv >= 0) & (uv <= SIZE)).all(axis=1) & (camera.to_camera(world)[:, 2] > 0)
            np.testing.assert_array_equal(conf, inside.astype(float))
            np.testing.assert_allclose(points[inside], uv[inside], atol=1e-9)
            # visible = inside the image and at most 2 cm (surface points) / 15 cm (joints)
            # behind the depth map at the point's pixel
            visible = np.array(entry["visible"])
            depth = read_exr(dataset / f"depth/{i:06d}.exr")["Z"]
            z = camera.to_camera(world)[:, 2]
            pix = np.clip(np.floor(uv).astype(int), 0, SIZE - 1)
            hit = depth[pix[:, 1], pix[:, 0]].astype(np.float64)
            tol = np.where(np.array(entry["kinds"]) == "surface", 0.02, 0.15)
            np.testing.assert_array_equal(visible, inside & ((hit == 0) | (z <= hit + tol)))
        visible_frac = np.mean(kp3d["sets"]["mediapipe_pose"]["visible"])
        assert 0.2 < visible_frac <= 1.0
        assert kp2d["coco17"][1].sum() >= 1


def test_keypoints_of_every_ghum_model_use_the_keypoint_table(body_model):
    """On a GHUM-topology model named by any of its names (artist or trained), surface
    keypoints are the table's triangles and barycentrics, as on ``load("ghum")`` (a check of
    the name "ghum" once sent "ghum-trained" to the closest-point mapping: 1.3 cm off)."""
    from ghum_dr import keypoints as K

    kset = K.keypoint_set("mediapipe_pose")
    weights = K.keypoint_weights(body_model, "mediapipe_pose")
    surface = np.flatnonzero(np.asarray(kset.kinds) == "surface")
    np.testing.assert_array_equal(weights.vertex_ids[surface],
                                  body_model.faces[np.asarray(kset.triangle)[surface]])
    np.testing.assert_allclose(weights.vertex_w[surface], np.asarray(kset.barycentric)[surface])


def _first_hits(vertices, faces, origin, directions):
    """Ray distances to a triangle mesh (Moeller-Trumbore over all triangles, numpy)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    e1, e2 = b - a, c - a
    out = []
    for d in directions:
        p = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, p)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = origin - a
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, e1)
        v = (q @ d) * inv
        t = np.einsum("ij,ij->i", e2, q) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
        out.append(t[hit].min() if hit.any() else np.inf)
    return np.array(out)


def test_depth_and_normals_match_the_mesh(dataset, body_model):
    from ghum_dr.fit.inputs import load_cameras
    from ghum_dr.synth.writer import read_exr

    i = 0
    camera = load_cameras(dataset / f"cameras/{i:06d}.json")["view0"]
    vertices = body_model(ghum_dr.Params.load(dataset / f"params/{i:06d}.npz")).vertices.numpy()[0]
    depth = read_exr(dataset / f"depth/{i:06d}.exr")["Z"]
    normals = read_exr(dataset / f"normals/{i:06d}.exr")["RGB"]
    mask = _read_png(dataset / f"mask/{i:06d}.png") == 255
    assert depth.dtype == np.float32 and depth.shape == (SIZE, SIZE)
    assert normals.dtype == np.float32 and normals.shape == (SIZE, SIZE, 3)
    rng = np.random.default_rng(0)
    fg, bg = np.argwhere(mask), np.argwhere(~mask)
    pixels = np.concatenate([fg[rng.choice(len(fg), 25, replace=False)],
                             bg[rng.choice(len(bg), 10, replace=False)]])
    uv1 = np.stack([pixels[:, 1] + 0.5, pixels[:, 0] + 0.5, np.ones(len(pixels))], axis=1)
    directions = np.linalg.solve(camera.K, uv1.T).T @ camera.R
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    t = _first_hits(vertices.astype(np.float64), body_model.faces, camera.center, directions)
    z = t * (directions @ camera.R[2])
    expected = np.where(np.isfinite(t), z, 0.0)
    np.testing.assert_allclose(depth[pixels[:, 0], pixels[:, 1]], expected, atol=2e-4)
    n = normals[mask]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
    assert np.all(normals[~mask] == 0) and np.all(depth[~mask] == 0)
    # outward normals of visible surfaces point back at the camera (view rays have z > 0)
    assert (n[:, 2] < 0).mean() > 0.9


def test_sample_depends_on_seed_and_index_only(body_model):
    config = SynthConfig.from_dict(CONFIG)
    later = draw_sample(body_model, config, SEED, 2)
    draw_sample(body_model, config, SEED, 0)
    again = draw_sample(body_model, config, SEED, 2)
    np.testing.assert_array_equal(later.params.theta, again.params.theta)
    np.testing.assert_array_equal(later.camera.R, again.camera.R)
    assert later.lighting == again.lighting and later.background == again.background
    other = draw_sample(body_model, config, SEED, 3)
    assert not np.array_equal(other.params.beta_b, later.params.beta_b)
    # changing the camera ranges keeps the bodies of a seed
    moved = draw_sample(body_model, SynthConfig.from_dict(CONFIG, camera={"distance": [5.0, 6.0]}), SEED, 2)
    np.testing.assert_array_equal(moved.params.theta, later.params.theta)
    assert np.linalg.norm(moved.camera.center - later.camera.center) > 0.5


# ---------------------------------------------------------------------------- determinism
@pytest.mark.slow
def test_two_processes_write_identical_bytes(dataset, tmp_path):
    summary = generate(tmp_path / "ds2", N, seed=SEED, config=CONFIG, workers=2, progress=False)
    assert summary.backend == "processes"
    assert digests(tmp_path / "ds2") == digests(dataset)


@pytest.mark.slow
def test_ray_writes_identical_bytes(dataset, tmp_path):
    pytest.importorskip("ray")
    summary = generate(tmp_path / "ds_ray", N, seed=SEED, config=CONFIG, workers=2, ray=True,
                       progress=False)
    assert summary.backend == "ray" and summary.rendered == N
    assert digests(tmp_path / "ds_ray") == digests(dataset)


@pytest.mark.slow
def test_resume_after_kill_loses_and_duplicates_nothing(dataset, tmp_path):
    out = tmp_path / "killed"
    n = 8
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    command = [sys.executable, "-m", "ghum_dr.cli", "synth", "--n", str(n), "--out", str(out),
               "--seed", str(SEED), "--size", str(SIZE), "--quiet"]
    config_file = tmp_path / "config.json"
    config_file.write_text(json.dumps({"spp": CONFIG["spp"], "model": CONFIG["model"]}))
    process = subprocess.Popen(command + ["--config", str(config_file)], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 240
    while time.time() < deadline and process.poll() is None:
        if len(list((out / "meta").glob("0*.json"))) >= 1:
            break
        time.sleep(0.02)
    assert process.poll() is None, process.stderr.read().decode()
    process.send_signal(signal.SIGKILL)
    process.wait()
    done_before = sum(writer.is_complete(out, i) for i in range(n))
    assert 1 <= done_before < n
    summary = generate(out, n, seed=SEED, config=CONFIG, resume=True, progress=False)
    assert summary.skipped == done_before and summary.rendered == n - done_before
    assert all(writer.is_complete(out, i) for i in range(n))
    for folder in writer.FOLDERS:  # exactly one file per sample, no temporaries left
        names = sorted(p.name for p in (out / folder).iterdir())
        assert names == [f"{i:06d}{writer.SUFFIX[folder]}" for i in range(n)], folder
    ours, reference = digests(out), digests(dataset)
    shared = {k: v for k, v in ours.items() if k in reference and k != "manifest.json"}
    assert len(shared) == N * len(writer.FOLDERS)
    assert shared == {k: reference[k] for k in shared}


# ---------------------------------------------------------------------------- bad input
def test_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="camera.distnce"):
        SynthConfig.from_dict({"camera": {"distnce": [1, 2]}})
    with pytest.raises(ConfigError, match="unknown config key.*colour"):
        SynthConfig.from_dict({"colour": 1})
    with pytest.raises(ConfigError, match="camera.fov_deg.*low 60.0 is above high 20.0"):
        SynthConfig.from_dict({"camera": {"fov_deg": [60, 20]}})
    with pytest.raises(ConfigError, match="camera.distance"):
        SynthConfig.from_dict({"camera": {"distance": [0, 2]}})
    with pytest.raises(ConfigError, match="image_size"):
        SynthConfig.from_dict({"image_size": 4})
    with pytest.raises(ConfigError, match="pose.source"):
        SynthConfig.from_dict({"pose": {"source": "dance"}})
    with pytest.raises(ConfigError, match="background.folder"):
        SynthConfig.from_dict({"background": {"kinds": {"images": 1.0}}})
    with pytest.raises(ConfigError, match="lighting.kinds.*unknown kind"):
        SynthConfig.from_dict({"lighting": {"kinds": {"sun": 1.0}}})
    with pytest.raises(ConfigError, match="spp must be a number"):
        SynthConfig.from_dict({"spp": "many"})
    bad = tmp_path / "bad.toml"
    bad.write_text('image_size = 128\n[camera]\nzoom = 2\n')
    with pytest.raises(ConfigError, match="camera.zoom"):
        SynthConfig.load(bad)
    good = tmp_path / "good.toml"
    good.write_text('image_size = 128\n[lighting]\nkinds = {area = 1.0}\n')
    config = SynthConfig.load(good)
    assert config.image_size == [128, 128] and config.lighting.kinds == {"area": 1.0}


def test_folder_checks(tmp_path):
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(DatasetError, match="cannot write to output folder|not a folder"):
        generate(blocker / "sub", 0, progress=False)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    for flags in ({}, {"overwrite": True}, {"resume": True}):
        with pytest.raises(DatasetError, match="not empty.*holds no ghum_dr synth dataset"):
            generate(foreign, 0, progress=False, **flags)
    assert (foreign / "notes.txt").read_text() == "mine"
    ds = tmp_path / "ds"
    generate(ds, 0, seed=1, config=CONFIG, progress=False)   # a dataset with no samples yet
    with pytest.raises(DatasetError, match="holds a dataset.*resume.*overwrite"):
        generate(ds, 0, seed=1, config=CONFIG, progress=False)
    with pytest.raises(DatasetError, match="seed 2"):
        generate(ds, 0, seed=2, config=CONFIG, resume=True, progress=False)
    with pytest.raises(DatasetError, match="another config.*image_size"):
        generate(ds, 0, seed=1, config={"image_size": 32}, resume=True, progress=False)
    generate(ds, 0, seed=1, config=CONFIG, resume=True, progress=False)
    generate(ds, 0, seed=2, config={"image_size": 32}, overwrite=True, progress=False)
    assert json.loads((ds / "manifest.json").read_text())["seed"] == 2


def test_cli_reports_errors(tmp_path, capsys):
    from ghum_dr import cli

    (tmp_path / "x.txt").write_text("x")
    assert cli.main(["synth", "--n", "1", "--out", str(tmp_path)]) == 2
    assert "holds no ghum_dr synth dataset" in capsys.readouterr().err
    config = tmp_path / "c.json"
    config.write_text('{"camera": {"fov_deg": [10, 5]}}')
    assert cli.main(["synth", "--n", "1", "--out", str(tmp_path / "new"), "--config", str(config)]) == 2
    assert "camera.fov_deg" in capsys.readouterr().err


def test_pose_sources(body_model, tmp_path):
    from ghum_dr.synth.poses import PoseSourceError, pose_source

    prior = pytest.importorskip("ghum_dr.prior")
    mocap = prior.load_mocap_poses()
    config = SynthConfig.from_dict(CONFIG, pose={"source": "mocap"})
    sample = draw_sample(body_model, config, SEED, 1, pose_source(config, body_model))
    body = np.setdiff1d(np.arange(body_model.skeleton.n_dofs), np.concatenate(
        [body_model.skeleton.group_dofs(g) for g in ("hand_l", "hand_r", "face")]))
    distance = np.abs(mocap[:, body] - sample.params.theta[0, body]).max(axis=1)
    assert distance.min() < 1e-9  # the body pose is a mocap frame
    assert np.abs(sample.params.theta[0, body_model.skeleton.group_dofs("hand_l")]).max() > 0.05
    flow = SynthConfig.from_dict(CONFIG, pose={"source": "flow"})
    try:
        draw = pose_source(flow, body_model)
    except PoseSourceError as error:  # the trained flows are not shipped in this checkout
        assert "flow pose prior is not available" in str(error)
        with pytest.raises(PoseSourceError):
            generate(tmp_path / "flow", 1, config=flow, progress=False)
    else:
        theta = draw_sample(body_model, flow, SEED, 0, draw).params.theta
        assert theta.shape == (1, body_model.skeleton.n_dofs) and np.abs(theta).max() > 0


def test_image_backgrounds(tmp_path):
    import cv2

    from ghum_dr.scenes import srgb_to_linear
    from ghum_dr.synth.render import background_image
    from ghum_dr.synth.sample import draw_background, sample_streams

    folder = tmp_path / "bg"
    (folder / "sub").mkdir(parents=True)
    colours = {"a.png": (200, 30, 10), "sub/b.jpg": (10, 120, 240)}   # RGB
    for name, rgb in colours.items():
        image = np.zeros((90, 160, 3), np.uint8)
        image[:] = rgb[::-1]                                            # BGR on disk
        cv2.imwrite(str(folder / name), image)
    config = SynthConfig.from_dict(CONFIG, background={"kinds": {"images": 1.0}, "folder": str(folder)})
    used = set()
    for index in range(6):
        spec = draw_background(config, sample_streams(SEED, index)["background"])
        assert spec["kind"] == "images" and spec["image"] in colours
        used.add(spec["image"])
        bg = background_image(spec, 48, 32, folder)
        assert bg.shape == (32, 48, 3) and bg.dtype == np.float32
        expected = srgb_to_linear(np.array(colours[spec["image"]]) / 255.0)
        np.testing.assert_allclose(bg, np.broadcast_to(expected, bg.shape), atol=2e-2)
    assert used == set(colours)
    with pytest.raises(ConfigError, match="holds no images"):
        SynthConfig.from_dict(background={"kinds": {"images": 1.0}, "folder": str(tmp_path / "none")})
