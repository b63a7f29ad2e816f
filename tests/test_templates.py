"""Shipped template assets: counts, symmetry, mesh quality, rigging, labels, landmarks,
and that the builder reproduces them from the MakeHuman files."""
import json

import numpy as np
import pytest
import trimesh

import ghum_dr


def test_ghum_counts(ghum_artist):
    assert ghum_artist.n_vertices == 13524  # hm08 body 13,380 + two 72-vertex eyeballs
    assert len(ghum_artist.quads) == 13518 and (ghum_artist.quads >= 0).all()  # all quads
    assert ghum_artist.n_shape == 16 and ghum_artist.n_expression == 20


def test_ghuml_counts(ghuml_artist):
    assert 3000 <= ghuml_artist.n_vertices <= 3400
    quads = (ghuml_artist.quads[:, 3] >= 0).mean()
    assert quads > 0.85


def test_left_right_symmetric(artist_model):
    model = artist_model  # the trained mean body is not exactly symmetric
    v, mirror = model.rest_vertices, model.mirror
    assert (mirror[mirror] == np.arange(len(v))).all()
    assert np.abs(v[mirror] * [-1, 1, 1] - v).max() < 1e-6
    joints = model.rest_joints()
    assert np.abs(joints[model.skeleton.mirror] * [-1, 1, 1] - joints).max() < 1e-6


def test_mesh_quality(model):
    mesh = trimesh.Trimesh(model.rest_vertices, model.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0.03
    assert trimesh.triangles.area(model.rest_vertices[model.faces]).min() > 1e-8
    assert len(np.unique(np.sort(model.faces, axis=1), axis=0)) == len(model.faces)
    assert len(mesh.split(only_watertight=False)) == 3  # body and two eyeballs


def test_rest_frames_orthonormal(model):
    f = model.joint_frames
    assert np.allclose(np.einsum("jik,jil->jkl", f, f), np.eye(3), atol=1e-5)
    assert np.allclose(np.linalg.det(f), 1, atol=1e-5)


def test_regressor_is_affine_and_sparse(artist_model):
    a = artist_model.arrays
    sums = np.bincount(a["regressor_rows"], weights=a["regressor_values"], minlength=63)
    assert np.allclose(sums, 1, atol=1e-5)  # translation-equivariant joint centres
    assert len(a["regressor_values"]) < 60 * 63


def test_joint_centres_follow_body_shape(model):
    """A taller body (first shape component) moves the head joint with the head vertices."""
    p = model.sample(seed=0)
    p.theta[:] = 0
    p.beta_f[:] = 0
    heights = []
    for value in (-2.0, 2.0):
        p.beta_b[:] = 0
        p.beta_b[0, 0] = value
        out = model(p)
        v, j = out.vertices.numpy()[0], out.joints.numpy()[0]
        heights.append((v[:, 1].max() - v[:, 1].min(), j[model.skeleton.index("head"), 1] - j[0, 1]))
    body_ratio = heights[1][0] / heights[0][0]
    joint_ratio = heights[1][1] / heights[0][1]
    assert abs(body_ratio - 1) > 0.05 and abs(joint_ratio - body_ratio) < 0.1 * abs(body_ratio - 1) + 0.02


def test_part_labels(model):
    names = model.part_names
    assert len(names) == 17 and set(np.unique(model.part_labels)) == set(range(17))
    swap = np.array([names.index(n[:-2] + {"_l": "_r", "_r": "_l"}[n[-2:]]) if n[-2:] in ("_l", "_r")
                     else i for i, n in enumerate(names)])
    assert (model.part_labels[model.mirror] == swap[model.part_labels]).all()
    head = model.part_labels == names.index("head")
    assert model.rest_vertices[head, 1].min() > model.rest_joints()[model.skeleton.index("neck_lower"), 1]


def test_region_masks(model):
    face = model.face_mask
    assert (face[model.mirror] == face).all() and 0.04 < face.mean() < 0.35
    assert (model.hand_l_mask[model.mirror] == model.hand_r_mask).all()
    assert model.rest_vertices[model.hand_l_mask, 0].min() > 0.3  # left hand at +X
    expression_vertices = model.arrays["expression_vertices"]
    assert face[expression_vertices].all()


def test_landmarks_on_surface_and_symmetric(model):
    points = {}
    for name, (tri, bary) in model.landmarks.items():
        assert 0 <= tri < len(model.faces) and np.isclose(bary.sum(), 1) and (bary >= -1e-6).all()
        points[name] = bary @ model.rest_vertices[model.faces[tri]]
    assert {"nose_tip", "chin", "head_top", "index_tip_l", "heel_r"} <= set(points)
    for name, p in points.items():
        if name.endswith("_l"):
            assert np.abs(points[name[:-2] + "_r"] * [-1, 1, 1] - p).max() < 0.01
    assert points["nose_tip"][2] > points["chin"][2] - 0.03 and points["head_top"][1] > points["nose_tip"][1]


def test_assets_have_provenance_and_licence(model):
    assert "CC0" in str(model.arrays["provenance"])


def _assert_json_close(a, b, path="keypoints"):
    """Same structure, keys and strings; numbers equal to 1e-6."""
    assert type(a) is type(b) or {type(a), type(b)} <= {int, float}, f"{path}: {a!r} vs {b!r}"
    if isinstance(a, dict):
        assert sorted(a) == sorted(b), path
        for key in a:
            _assert_json_close(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_json_close(x, y, f"{path}[{i}]")
    elif isinstance(a, (int, float)) and not isinstance(a, bool):
        assert abs(a - b) <= 1e-6, f"{path}: {a} vs {b}"
    else:
        assert a == b, f"{path}: {a!r} vs {b!r}"


def _landmark_points(arrays) -> np.ndarray:
    corners = arrays["vertices"][arrays["triangles"][arrays["landmark_triangles"]]]
    return np.einsum("lc,lcd->ld", arrays["landmark_barycentric"], corners)


@pytest.mark.slow
def test_builder_reproduces_shipped_assets(tmp_path):
    """Rebuild from the MakeHuman files and compare with the package data (GHUML keeps the
    shipped topology, as the builder does by default, since the remesh can differ on
    another CPU: :func:`ghum_dr.template.ghuml.shipped_topology`)."""
    from ghum_dr.template import build

    models = ("ghum", "ghuml") if ghum_dr.model_drjit.asset_path("ghuml-artist").is_file() else ("ghum",)
    build.build_all(tmp_path, models)
    shipped_keypoints = ghum_dr.model_drjit.asset_path("ghum").parent / "keypoints.json"
    # numbers to 1e-6: the 7th printed digit of a float32 can differ between CPUs
    _assert_json_close(json.loads((tmp_path / "keypoints.json").read_text()), json.loads(shipped_keypoints.read_text()))
    for name in models:
        shipped = np.load(ghum_dr.model_drjit.asset_path(f"{name}-artist"))
        rebuilt = np.load(tmp_path / f"{name}.npz")
        assert sorted(shipped.files) == sorted(rebuilt.files)
        # a landmark on an edge lies on both its triangles: compare the points
        np.testing.assert_allclose(_landmark_points(shipped), _landmark_points(rebuilt), atol=1e-6,
                                   err_msg=f"{name}: landmark points")
        for key in set(shipped.files) - {"landmark_triangles", "landmark_barycentric"}:
            a, b = shipped[key], rebuilt[key]
            if a.dtype.kind == "f":
                np.testing.assert_allclose(a, b, atol=1e-5, err_msg=f"{name}:{key}")
            else:
                assert np.array_equal(a, b), f"{name}:{key}"
