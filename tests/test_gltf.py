"""Rigged glTF export: read back (pygltflib, trimesh), glTF's skinning of the file
reproduces the model's posed vertices, for the nodes' pose and every animation frame."""
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

import ghum_dr
from ghum_dr.export import export_gltf, skin_gltf


@pytest.fixture(scope="module")
def poses(ghum):
    params = ghum.sample(3, seed=5, pose_scale=0.3)
    params.beta_b[:] = params.beta_b[0]
    params.beta_f[:] = params.beta_f[0]
    params.theta[:, :3] = [[0.0, 0.0, 0.0], [0.3, -0.8, 0.2], [-1.2, 0.4, 0.0]]  # root turns
    params.translation[:] = [[0.0, 0.0, 0.0], [0.1, 0.2, -0.3], [0.0, 1.0, 0.5]]
    return params


def test_static_export_skins_to_the_model(ghum, poses, tmp_path):
    path = export_gltf(tmp_path / "body.glb", ghum, poses, index=1)
    data = skin_gltf(path)
    out = ghum(poses)
    np.testing.assert_allclose(data["vertices"], out.vertices.numpy()[1], atol=2e-6)
    np.testing.assert_allclose(data["joints"], out.joints.numpy()[1], atol=2e-6)
    assert data["joint_names"] == ghum.skeleton.names
    np.testing.assert_array_equal(data["faces"], ghum.faces)
    rest = ghum(ghum_dr.Params(np.zeros((1, 121)), np.zeros((1, 3)), poses.beta_b[:1], poses.beta_f[:1]))
    np.testing.assert_allclose(data["bind_vertices"], rest.vertices.numpy()[0], atol=1e-6)
    scene = trimesh.load(path)  # a second reader parses the same mesh
    mesh = next(iter(scene.geometry.values()))
    assert len(mesh.vertices) == ghum.n_vertices and len(mesh.faces) == len(ghum.faces)


def test_animation_frames_skin_to_the_model(ghum, poses, tmp_path):
    path = export_gltf(tmp_path / "walk.gltf", ghum, poses, animate=True, fps=10)
    doc = json.loads(Path(path).read_text())
    assert doc["asset"]["version"] == "2.0" and len(doc["skins"][0]["joints"]) == 63
    assert len(doc["animations"][0]["channels"]) == 63 + 1
    out = ghum(poses).vertices.numpy()
    for frame in range(3):
        np.testing.assert_allclose(skin_gltf(path, frame=frame)["vertices"], out[frame], atol=2e-6)


def test_export_errors(ghum, poses, tmp_path):
    with pytest.raises(ValueError, match=".glb or .gltf"):
        export_gltf(tmp_path / "body.fbx", ghum, poses)
    mixed = poses.numpy()
    mixed.beta_b[2] += 0.5
    with pytest.raises(ValueError, match="share beta_b and beta_f"):
        export_gltf(tmp_path / "a.glb", ghum, mixed, animate=True)
    with pytest.raises(ValueError, match="outside the 3 rows"):
        export_gltf(tmp_path / "a.glb", ghum, poses, index=3)


def test_export_command(ghum, poses, tmp_path, capsys):
    from ghum_dr import cli

    params = poses.save(tmp_path / "p.npz", model="ghum")
    assert cli.main(["export", params, "--out", str(tmp_path / "b.glb"), "--animate"]) == 0
    np.testing.assert_allclose(skin_gltf(tmp_path / "b.glb", frame=2)["vertices"],
                               ghum(poses).vertices.numpy()[2], atol=2e-6)
    (tmp_path / "junk.npz").write_bytes(b"nope")
    assert cli.main(["export", str(tmp_path / "junk.npz"), "--out", str(tmp_path / "c.glb")]) == 2
    assert "not a ghum_dr parameter file" in capsys.readouterr().err
