"""The Dr.Jit forward model: correctness against the numpy reference, gradients, symmetry,
locality of every DOF, skinning validity and bad-input errors.

Tests of properties every model has run on ``any_model`` (artist and trained, named
explicitly) or on the default ``ghum`` / ``model`` fixtures (whatever ``load("ghum")`` is);
artist-only properties (a symmetric template, no pose-space deformation) on
``artist_model``."""
import numpy as np
import pytest

import drjit as dr
from drjit.llvm.ad import TensorXf

import ghum_dr
from ghum_dr.kinematics import forward_kinematics, local_rotations, skin
from ghum_dr.model_drjit import PSD_GROUPS
from conftest import rest_params

FIELDS = ("theta", "translation", "beta_b", "beta_f")


def _decode(a, prefix, beta):
    """A VAE decoder's hidden layers g(beta) (PReLU MLP) from the asset arrays; identity
    for a linear space."""
    x = beta
    for l in range(sum(k.startswith(f"{prefix}_w") for k in a)):
        x = x @ a[f"{prefix}_w{l}"].astype(float) + a[f"{prefix}_b{l}"].astype(float)
        x = np.maximum(x, 0) + a[f"{prefix}_a{l}"].astype(float) * np.minimum(x, 0)
    return x


def _psd_offsets(model, theta):
    """Pose-space deformation (B, V, 3) from the asset arrays (zero without a PSD): features
    R_j - I, 4 group-masked ReLU layers summed minus the rest response, (projection), output."""
    a = model.arrays
    if "psd_hidden_weight" not in a:
        return 0.0
    s = model.skeleton
    features = (local_rotations(s, theta) - np.eye(3)).reshape(len(theta), -1)
    groups = np.repeat([j.group for j in s.joints], 9)
    weight, bias = a["psd_hidden_weight"].astype(float), a["psd_hidden_bias"].astype(float)
    hidden = sum(np.maximum((features * (groups == g)) @ weight + bias, 0) for g in PSD_GROUPS)
    hidden = hidden - len(PSD_GROUPS) * np.maximum(bias, 0)
    if "psd_projection" in a:
        hidden = hidden @ a["psd_projection"].astype(float)
    return (hidden @ a["psd_output_weight"].astype(float)).reshape(len(theta), -1, 3)


def numpy_reference(model, p):
    """Eqs. (1)-(3) in float64 numpy from the model's asset arrays, with a trained model's
    VAE decoders (in front of the linear bases) and PSD (added to the rest shape after the
    joint centres are regressed, before skinning)."""
    a = model.arrays
    beta_b, beta_f = _decode(a, "shape_decoder", p.beta_b), _decode(a, "expression_decoder", p.beta_f)
    exp = np.zeros((model.n_expression, model.n_vertices, 3))
    exp[:, a["expression_vertices"]] = a["expression_basis"].reshape(model.n_expression, -1, 3)
    rest = (a["vertices"].astype(float)[None] + (beta_b @ a["shape_basis"]).reshape(len(p.theta), -1, 3)
            + np.einsum("bk,kvc->bvc", beta_f, exp))
    reg = np.zeros((model.skeleton.n_joints, model.n_vertices))
    np.add.at(reg, (a["regressor_rows"], a["regressor_cols"]), a["regressor_values"])
    centres = np.einsum("jv,bvc->bjc", reg, rest)
    rot, pos = forward_kinematics(model.skeleton, p.theta, p.translation, centres, a["joint_frames"].astype(float))
    rest = rest + _psd_offsets(model, p.theta)
    return skin(rot, pos, centres, rest, a["skin_joints"], a["skin_weights"].astype(float)), pos


@pytest.mark.parametrize("batch", [3, 9])  # per-vertex gathers / GEMM rest shape
def test_matches_numpy_reference(any_model, batch):
    model = any_model
    p = model.sample(batch=batch, seed=7, pose_scale=0.3)
    p.translation[:] = [[0.1, -0.2, 0.3]] * batch
    out = model(p)
    verts, joints = numpy_reference(model, p)
    assert np.abs(out.vertices.numpy() - verts).max() < 2e-5
    assert np.abs(out.joints.numpy() - joints).max() < 2e-5
    if model.pose_correctives is not None:  # the reference's PSD term is not vacuous
        assert np.abs(_psd_offsets(model, p.theta)).max() > 1e-4


def test_output_shapes_and_batch_consistency(any_model):
    """Outputs are (B, V, 3) / (B, J, 3), and a row does not depend on the batch it is in
    (batch 1 reads the rest shape per vertex, batch >= 8 by GEMMs)."""
    model = any_model
    p = model.sample(batch=9, seed=13, pose_scale=0.3)
    p.translation[:] = np.linspace(-0.2, 0.2, 27).reshape(9, 3)
    out = model(p)
    assert tuple(out.vertices.shape) == (9, model.n_vertices, 3)
    assert tuple(out.joints.shape) == (9, model.skeleton.n_joints, 3)
    assert tuple(p.beta_b.shape) == (9, model.n_shape) and tuple(p.beta_f.shape) == (9, model.n_expression)
    for rows in ([4], [0, 5, 8]):
        part = model(ghum_dr.Params(*(getattr(p, f)[rows] for f in FIELDS)))
        assert np.abs(part.vertices.numpy() - out.vertices.numpy()[rows]).max() < 2e-6
        assert np.abs(part.joints.numpy() - out.joints.numpy()[rows]).max() < 2e-6


def test_unfrozen_path_agrees(any_model):
    p = any_model.sample(batch=2, seed=3)
    assert np.abs(any_model(p).vertices.numpy() - any_model(p, frozen=False).vertices.numpy()).max() < 1e-6


def test_zero_pose_reproduces_rest_mesh(model):
    out = model(rest_params(model))
    assert np.abs(out.vertices.numpy()[0] - model.rest_vertices).max() < 1e-6
    assert np.abs(out.joints.numpy()[0] - model.rest_joints()).max() < 1e-6


def test_translation_moves_everything(model):
    p = rest_params(model)
    p.translation[0] = [0.5, -1.0, 2.0]
    out = model(p)
    assert np.allclose(out.vertices.numpy()[0], model.rest_vertices + [0.5, -1.0, 2.0], atol=1e-5)


def _dr_params(p, grad=True):
    return p.to_drjit(requires_grad=grad)


def _loss_numpy(model, p, w_v, w_j):
    out = model(p)
    return float((out.vertices.numpy().astype(np.float64) * w_v).sum() + (out.joints.numpy() * w_j).sum())


@pytest.mark.parametrize("batch", [2, 8])
@pytest.mark.parametrize("field", FIELDS)
def test_gradients_match_finite_differences(model, field, batch, rng):
    p = model.sample(batch=batch, seed=11, pose_scale=0.3)
    w_v = rng.normal(size=(batch, model.n_vertices, 3))
    w_j = rng.normal(size=(batch, model.skeleton.n_joints, 3))
    q = _dr_params(p)
    out = model(q)
    dr.backward(dr.sum(out.vertices.array * TensorXf(w_v.astype(np.float32)).array)
                + dr.sum(out.joints.array * TensorXf(w_j.astype(np.float32)).array))
    grad = dr.grad(getattr(q, field)).numpy()
    value = getattr(p, field)
    picks = [tuple(rng.integers(0, n) for n in value.shape) for _ in range(6)]
    if field == "theta":  # include hand, face and deep-chain DOFs
        s = model.skeleton
        picks += [(1, s.dof_index("index_2_l", "x")), (0, s.dof_index("jaw", "x")),
                  (1, s.dof_index("pelvis", "z")), (0, s.dof_index("eye_r", "y"))]
    eps = 1e-3
    for idx in picks:
        plus, minus = p.numpy(), p.numpy()
        getattr(plus, field)[idx] += eps
        getattr(minus, field)[idx] -= eps
        fd = (_loss_numpy(model, plus, w_v, w_j) - _loss_numpy(model, minus, w_v, w_j)) / (2 * eps)
        assert grad[idx] == pytest.approx(fd, rel=2e-2, abs=2e-2 * (1 + np.abs(grad).mean())), (field, idx)


@pytest.mark.parametrize("name", ["shape_basis", "skin_weights", "regressor_values"])
def test_gradients_wrt_model_parameters(ghum, name, rng):
    """The model's own arrays are differentiable (for training): compare with FD."""
    p = ghum.sample(batch=1, seed=5, pose_scale=0.3)
    w_v = rng.normal(size=(1, ghum.n_vertices, 3)).astype(np.float32)
    array = ghum.trainable[name]
    original = dr.detach(array)
    try:
        dr.enable_grad(array)
        out = ghum(_dr_params(p, grad=False))
        dr.backward(dr.sum(out.vertices.array * TensorXf(w_v).array))
        grad = dr.grad(array).numpy()
        dr.disable_grad(array)
        base = original.numpy().copy()
        k = int(np.argmax(np.abs(grad)))
        values = []
        for sign in (1, -1):
            changed = base.copy()
            changed[k] += sign * 1e-2
            ghum.trainable[name] = type(original)(changed)
            values.append(float((ghum(p).vertices.numpy() * w_v).sum()))
        assert grad[k] == pytest.approx((values[0] - values[1]) / 2e-2, rel=3e-2)
    finally:
        ghum.trainable[name] = original


def test_mirrored_pose_gives_mirrored_mesh(artist_model):
    """Artist only: the template is symmetric; a trained mean body and PSD are not exactly
    (measured: the trained GHUM's mean body is asymmetric by 1.5 mm)."""
    model = artist_model
    s = model.skeleton
    p = model.sample(seed=21, pose_scale=0.4)
    p.theta[0, s.dof_joint == 0] = [0.1, 0.3, -0.2]  # root rotation too
    p.translation[0] = [0.2, 0.1, -0.3]
    p.beta_b[:] = 0.0  # the shape space holds antisymmetric components; keep the body symmetric
    p.beta_f[:] = 0.0
    mirrored = p.numpy()
    mirrored.theta = s.mirror_theta(p.theta)
    mirrored.translation = p.translation * [-1, 1, 1]
    a = model(p).vertices.numpy()[0]
    b = model(mirrored).vertices.numpy()[0]
    assert np.abs(b[model.mirror] * [-1, 1, 1] - a).max() < 1e-5


def _subtrees(s):
    """(J, J) bool: subtree[j, k] = k is j or a descendant of j."""
    subtree = np.eye(s.n_joints, dtype=bool)
    for j in range(s.n_joints):
        k = s.parents[j]
        while k >= 0:
            subtree[k, j] = True
            k = s.parents[k]
    return subtree


def test_every_dof_moves_only_its_subtree(artist_model):
    """Each DOF moves some vertices, and only vertices skinned to its joint or descendants
    (artist only: a trained PSD lets a joint's rotation deform vertices elsewhere)."""
    model = artist_model
    s = model.skeleton
    a = model.arrays
    subtree = _subtrees(s)
    batch = 32
    base = model(rest_params(model)).vertices.numpy()[0]
    influenced = (a["skin_weights"] > 0)
    for start in range(0, s.n_dofs, batch):
        dofs = np.arange(start, min(start + batch, s.n_dofs))
        p = rest_params(model, batch=len(dofs))
        p.theta[np.arange(len(dofs)), dofs] = 0.2
        moved = np.linalg.norm(model(p).vertices.numpy() - base, axis=-1) > 1e-6
        for row, dof in enumerate(dofs):
            j = s.dof_joint[dof]
            allowed = (influenced & subtree[j][a["skin_joints"]]).any(axis=1)
            name = f"{s.names[j]}.{'xyz'[s.dof_axis[dof]]}"
            assert moved[row].any(), f"{name} moves no vertex"
            assert not (moved[row] & ~allowed).any(), f"{name} moves vertices outside its subtree"


def test_every_dof_moves_the_mesh_and_only_its_subtree_joints(any_model):
    """Every model, trained ones included (the PSD does not move joint centres): each DOF
    moves some vertices, and no joint outside its subtree."""
    model = any_model
    s = model.skeleton
    subtree = _subtrees(s)
    base = model(rest_params(model))
    for start in range(0, s.n_dofs, 64):
        dofs = np.arange(start, min(start + 64, s.n_dofs))
        p = rest_params(model, batch=len(dofs))
        p.theta[np.arange(len(dofs)), dofs] = 0.2
        out = model(p)
        moved_joints = np.linalg.norm(out.joints.numpy() - base.joints.numpy(), axis=-1) > 1e-6
        moved_vertices = np.linalg.norm(out.vertices.numpy() - base.vertices.numpy(), axis=-1) > 1e-6
        for row, dof in enumerate(dofs):
            j = s.dof_joint[dof]
            name = f"{s.names[j]}.{'xyz'[s.dof_axis[dof]]}"
            assert moved_vertices[row].any(), f"{name} moves no vertex"
            assert not (moved_joints[row] & ~subtree[j]).any(), f"{name} moves joints outside its subtree"


def test_skinning_weights_valid(any_model):
    model = any_model
    w = model.arrays["skin_weights"]
    assert w.shape == (model.n_vertices, 4)
    assert (w >= 0).all() and np.allclose(w.sum(axis=1), 1, atol=1e-5)
    assert model.arrays["skin_joints"].max() < model.skeleton.n_joints


def test_anatomical_sign_conventions(ghum):
    """Positive/negative angles mean what the skeleton table says they mean."""
    s = ghum.skeleton

    def joint_motion(joint, axis, degrees, target):
        p = rest_params(ghum)
        base = ghum(p).joints.numpy()[0, s.index(target)]
        p.theta[0, s.dof_index(joint, axis)] = np.radians(degrees)
        return ghum(p).joints.numpy()[0, s.index(target)] - base

    assert joint_motion("knee_l", "x", 60, "ankle_l")[2] < -0.2       # knee flexion: shin back
    assert joint_motion("hip_l", "x", -60, "knee_l")[2] > 0.2         # hip flexion: thigh forward
    assert joint_motion("hip_l", "y", 30, "knee_l")[0] > 0.1          # abduction: left leg out (+X)
    assert joint_motion("hip_r", "y", -30, "knee_r")[0] < -0.1        # mirrored frames: right y negated
    assert joint_motion("shoulder_l", "x", -60, "elbow_l")[2] > 0.1   # shoulder flexion: arm forward
    assert joint_motion("elbow_l", "x", -60, "wrist_l")[2] > 0.03     # elbow flexion: forearm forward/up
    assert joint_motion("spine_lumbar", "x", 20, "head")[2] > 0.1     # spine flexion: bend forward
    assert joint_motion("ankle_l", "x", 30, "toes_l")[1] < -0.02      # plantarflexion: toes down
    assert joint_motion("clavicle_l", "x", 20, "shoulder_l")[1] > 0.03  # shoulder shrug up


def test_limits_and_clamp(ghum):
    lower, upper = ghum.joint_limits
    assert lower.shape == upper.shape == (ghum.skeleton.n_dofs,) and (lower < upper).all()
    p = ghum.sample(seed=0)
    p.theta[0, ghum.skeleton.dof_index("knee_l", "x")] = np.radians(200)
    violations = ghum.limit_violations(p)
    assert [(b, j, ax) for b, j, ax, _ in violations] == [(0, "knee_l", "x")]
    assert violations[0][3] == pytest.approx(50, abs=1e-3)
    assert ghum.limit_violations(ghum.clamp(p)) == []


def test_samples_deterministic_and_within_limits(ghum):
    a, b = ghum.sample(batch=4, seed=9), ghum.sample(batch=4, seed=9)
    assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in FIELDS)
    assert not np.array_equal(a.theta, ghum.sample(batch=4, seed=10).theta)
    lower, upper = ghum.joint_limits
    assert ((a.theta >= lower - 1e-9) & (a.theta <= upper + 1e-9)).all()


@pytest.mark.parametrize("field,shape", [("theta", (1, 120)), ("translation", (1, 2)), ("beta_b", (2, 16)),
                                         ("beta_f", (1, 19))])
def test_wrong_shapes_are_rejected(ghum, field, shape):
    p = ghum.sample(seed=0)
    setattr(p, field, np.zeros(shape))
    with pytest.raises(ghum_dr.ParamsError, match=field):
        ghum(p)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_inputs_are_rejected(ghum, bad):
    p = ghum.sample(seed=0)
    p.beta_b[0, 3] = bad
    with pytest.raises(ghum_dr.ParamsError, match="beta_b contains NaN"):
        ghum(p)


def test_not_params_rejected(ghum):
    with pytest.raises(ghum_dr.ParamsError, match="Params"):
        ghum({"theta": np.zeros((1, 121))})


def test_unknown_model_name():
    with pytest.raises(ValueError, match="Unknown model 'smpl'.*ghum"):
        ghum_dr.load("smpl")


def test_missing_and_corrupt_assets(monkeypatch, tmp_path):
    from ghum_dr import model_drjit

    monkeypatch.setattr(model_drjit, "asset_path", lambda name: tmp_path / f"{name}.npz")
    with pytest.raises(FileNotFoundError, match="ghum_dr.template.build"):
        ghum_dr.load("ghum")
    (tmp_path / "ghum.npz").write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="corrupt"):
        ghum_dr.load("ghum")


def test_export_round_trip(ghum, tmp_path):
    import trimesh

    out = ghum(ghum.sample(seed=2))
    for name, quads in (("body.ply", False), ("body.obj", True)):
        path = ghum.export(tmp_path / name, out, quads=quads)
        mesh = trimesh.load(path, process=False)
        assert np.allclose(mesh.vertices, out.vertices.numpy()[0], atol=1e-5)


def test_params_save_load_round_trip(ghum, tmp_path):
    p = ghum.sample(batch=3, seed=4)
    path = p.save(tmp_path / "params.npz", model="ghum")
    q = ghum_dr.Params.load(path)
    assert all(np.array_equal(getattr(p, f), getattr(q, f)) for f in FIELDS)
    again = p.save(tmp_path / "again.npz", model="ghum")   # same params, same bytes (no timestamps)
    assert open(again, "rb").read() == open(path, "rb").read()
    with np.load(path) as data:
        assert str(data["model"]) == "ghum" and str(data["format"]) == "ghum_dr.params/1"
    with pytest.raises(ValueError, match="not a ghum_dr parameter file"):
        (tmp_path / "other.npz").write_bytes(b"junk")
        ghum_dr.Params.load(tmp_path / "other.npz")


def test_helpers(ghum):
    p = ghum.set_angle(ghum.zero_params(2), "knee_l", "x", 30, rows=1)
    assert p.theta[1, ghum.skeleton.dof_index("knee_l", "x")] == pytest.approx(np.radians(30))
    assert not p.theta[0].any()
    assert ghum.skeleton.index("knee_l") in ghum.arrays["skin_joints"][ghum.vertices_of("knee_l")]
    marks = ghum.landmark_positions(ghum(p))
    assert marks["nose_tip"].shape == (2, 3)
    assert "ghum" in ghum_dr.available_models()
    q = ghum.zero_params(1, requires_grad=True)
    assert dr.grad_enabled(q.theta)
