"""Rigged glTF export: read back (pygltflib, trimesh), glTF's skinning of the file
reproduces the model's posed vertices, for the nodes' pose and every animation frame --
for the artist model (skinning only) and a trained one (its rank-8 pose-space deformation
as morph targets). Models are named explicitly, so the tests hold whichever is the default."""
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

import ghum_dr
from ghum_dr.export import export_gltf, skin_gltf
from ghum_dr.model_drjit import TensorXf
from conftest import load_named

TOLERANCE = 2e-6  # metres: float32 rounding of the file (measured: <= 5e-7 for both models)


def make_poses(model):
    """3 rows sharing one shape; non-rest poses with root turns and translations."""
    params = model.sample(3, seed=5, pose_scale=0.3)
    params.beta_b[:] = params.beta_b[0]
    params.beta_f[:] = params.beta_f[0]
    params.theta[:, :3] = [[0.0, 0.0, 0.0], [0.3, -0.8, 0.2], [-1.2, 0.4, 0.0]]  # root turns
    params.translation[:] = [[0.0, 0.0, 0.0], [0.1, 0.2, -0.3], [0.0, 1.0, 0.5]]
    return params


@pytest.fixture(params=["ghum-artist", "ghum-trained"], scope="module")
def body(request):
    """(model, poses) for the artist GHUM and the trained GHUM."""
    model = load_named(request, request.param)
    return model, make_poses(model)


def psd_latents(model, theta):
    """(T, r) latents h(theta) of the model's PSD (the expected morph weights)."""
    return model.pose_correctives.latents(TensorXf(theta.astype(np.float32))).numpy()


def check_morphs(model, data, theta):
    """The file's morph weights are the PSD latents of the pose, and the PSD matters there
    (its offsets are far above the tolerance, so skinning without them would fail)."""
    if model.pose_correctives is None:
        assert data["morph_weights"].size == 0
        return
    np.testing.assert_allclose(data["morph_weights"], psd_latents(model, theta[None])[0], atol=1e-7)
    offsets = model.pose_correctives(TensorXf(theta[None].astype(np.float32))).numpy()
    assert np.abs(offsets).max() > 50 * TOLERANCE


def test_static_export_skins_to_the_model(body, tmp_path):
    model, poses = body
    path = export_gltf(tmp_path / "body.glb", model, poses, index=1)
    data = skin_gltf(path)
    out = model(poses)
    np.testing.assert_allclose(data["vertices"], out.vertices.numpy()[1], atol=TOLERANCE)
    np.testing.assert_allclose(data["joints"], out.joints.numpy()[1], atol=TOLERANCE)
    check_morphs(model, data, poses.theta[1])
    assert data["joint_names"] == model.skeleton.names
    np.testing.assert_array_equal(data["faces"], model.faces)
    rest = model(ghum_dr.Params(np.zeros((1, 121)), np.zeros((1, 3)), poses.beta_b[:1], poses.beta_f[:1]))
    np.testing.assert_allclose(data["bind_vertices"], rest.vertices.numpy()[0], atol=1e-6)
    scene = trimesh.load(path)  # a second reader parses the same mesh
    mesh = next(iter(scene.geometry.values()))
    assert len(mesh.vertices) == model.n_vertices and len(mesh.faces) == len(model.faces)


def test_morph_targets_are_the_psd_basis(ghum_trained, tmp_path):
    """A trained model's file holds one POSITION morph target per PSD latent (rank 8), each
    its output-layer row in the bind frame, named, with min/max as glTF requires."""
    import pygltflib

    poses = make_poses(ghum_trained)
    path = export_gltf(tmp_path / "body.glb", ghum_trained, poses, index=2)
    gltf = pygltflib.GLTF2().load(str(path))
    mesh = gltf.meshes[0]
    targets = mesh.primitives[0].targets
    basis = ghum_trained.pose_correctives.output_weight.numpy().reshape(-1, ghum_trained.n_vertices, 3)
    assert len(targets) == len(mesh.weights) == len(basis) == 8
    assert mesh.extras["targetNames"] == [f"psd_{k}" for k in range(8)]
    blob = gltf.binary_blob()
    for k, target in enumerate(targets):
        accessor = gltf.accessors[target["POSITION"]]
        view = gltf.bufferViews[accessor.bufferView]
        delta = np.frombuffer(blob, np.float32, accessor.count * 3, view.byteOffset or 0).reshape(-1, 3)
        np.testing.assert_array_equal(delta, basis[k].astype(np.float32))
        np.testing.assert_allclose([accessor.min, accessor.max], [delta.min(0), delta.max(0)])
    np.testing.assert_allclose(mesh.weights, psd_latents(ghum_trained, poses.theta[2:3])[0], atol=1e-7)


def test_animation_frames_skin_to_the_model(body, tmp_path):
    model, poses = body
    path = export_gltf(tmp_path / "walk.gltf", model, poses, animate=True, fps=10)
    doc = json.loads(Path(path).read_text())
    assert doc["asset"]["version"] == "2.0" and len(doc["skins"][0]["joints"]) == 63
    morphs = model.pose_correctives is not None
    assert len(doc["animations"][0]["channels"]) == 63 + 1 + morphs  # + the mesh's weights
    out = model(poses).vertices.numpy()
    weights = []
    for frame in range(3):
        data = skin_gltf(path, frame=frame)
        np.testing.assert_allclose(data["vertices"], out[frame], atol=TOLERANCE)
        check_morphs(model, data, poses.theta[frame])
        weights.append(data["morph_weights"])
    if morphs:  # the weights are animated, not the static pose's
        assert np.abs(weights[2] - weights[1]).max() > 1e-4
    mesh = next(iter(trimesh.load(path).geometry.values()))  # trimesh reads the animated file too
    assert len(mesh.vertices) == model.n_vertices


def test_export_errors(ghum_artist, tmp_path):
    poses = make_poses(ghum_artist)
    with pytest.raises(ValueError, match=".glb or .gltf"):
        export_gltf(tmp_path / "body.fbx", ghum_artist, poses)
    mixed = poses.numpy()
    mixed.beta_b[2] += 0.5
    with pytest.raises(ValueError, match="share beta_b and beta_f"):
        export_gltf(tmp_path / "a.glb", ghum_artist, mixed, animate=True)
    with pytest.raises(ValueError, match="outside the 3 rows"):
        export_gltf(tmp_path / "a.glb", ghum_artist, poses, index=3)


def test_other_pose_correctives_warn(tmp_path):
    """A ``pose_correctives`` callable that is not a PoseSpaceDeformation has no morph-target
    form: the export warns, and the bind mesh is the rest pose's (its offsets at theta = 0)."""
    import drjit as dr

    model = ghum_dr.load("ghuml-artist")  # a private instance: its correctives are replaced
    offset = 0.01
    model.pose_correctives = lambda theta: dr.full(TensorXf, offset, (theta.shape[0], 3 * model.n_vertices))
    poses = make_poses(model)
    with pytest.warns(UserWarning, match="not a PoseSpaceDeformation"):
        path = export_gltf(tmp_path / "body.glb", model, poses, index=1)
    data = skin_gltf(path)
    assert data["morph_weights"].size == 0
    rest = model(ghum_dr.Params(np.zeros((1, 121)), np.zeros((1, 3)), poses.beta_b[:1], poses.beta_f[:1]))
    np.testing.assert_allclose(data["bind_vertices"], rest.vertices.numpy()[0], atol=1e-6)


def test_export_command(ghum_artist, ghum_trained, tmp_path, capsys):
    """`ghum-dr export` uses the model the parameter file names (fit and synth record it),
    unless --model says otherwise."""
    from ghum_dr import cli

    poses = make_poses(ghum_artist)
    params = poses.save(tmp_path / "p.npz", model="ghum-trained")
    assert cli.main(["export", params, "--out", str(tmp_path / "b.glb"), "--animate"]) == 0
    np.testing.assert_allclose(skin_gltf(tmp_path / "b.glb", frame=2)["vertices"],
                               ghum_trained(poses).vertices.numpy()[2], atol=TOLERANCE)
    assert cli.main(["export", params, "--out", str(tmp_path / "c.glb"), "--model", "ghum-artist",
                     "--index", "1"]) == 0
    np.testing.assert_allclose(skin_gltf(tmp_path / "c.glb")["vertices"],
                               ghum_artist(poses).vertices.numpy()[1], atol=TOLERANCE)
    (tmp_path / "junk.npz").write_bytes(b"nope")
    assert cli.main(["export", str(tmp_path / "junk.npz"), "--out", str(tmp_path / "d.glb")]) == 2
    assert "not a ghum_dr parameter file" in capsys.readouterr().err
