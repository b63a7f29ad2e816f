"""Un-posing head examples into expression residuals (ghum_dr.train.expressions)."""
import numpy as np
import pytest

import ghum_dr
from ghum_dr.train import expressions as ex
from ghum_dr.train.data import DataError, region_mask


@pytest.fixture(scope="module")
def model():
    return ghum_dr.load("ghuml-artist")


def planted(model, offsets_mm: float, seed: int = 0, n: int = 2):
    """Model-generated heads: the mean rest shape plus a planted face-region offset (random
    per vertex, mean length ``offsets_mm``, where no articulation moves the vertex: nothing
    a head pose can explain), posed with random neck/head/jaw/eye/eyelid angles; returns
    (items, planted theta, offsets)."""
    rng = np.random.default_rng(seed)
    sk = model.skeleton
    dofs = ex.head_dofs(sk)
    theta = np.zeros((n, sk.n_dofs))
    theta[:, dofs] = rng.uniform(sk.lower[dofs], sk.upper[dofs], (n, len(dofs))) * 0.5
    offsets = np.zeros((n, model.n_vertices, 3))
    face = model.arrays["expression_vertices"]
    offsets[:, face] = rng.normal(size=(n, len(face), 3))
    offsets[:, free_of_regressor(model) == 0] = 0.0  # keep the joint centres where they are
    offsets[:, articulated(model)] = 0.0  # and what articulation cannot produce
    offsets *= 1e-3 * offsets_mm / max(np.linalg.norm(offsets[:, face], axis=-1).mean(), 1e-12)
    rest = model.rest_vertices
    targets = np.stack([ex.subject_model(model, rest + offsets[i])(
        _params(model, theta[i:i + 1])).vertices.numpy()[0] for i in range(n)])
    items = ex.ExpressionItems(targets, {0: rest}, np.zeros(n, int), np.array(["train"] * n),
                               np.zeros_like(theta), np.zeros((n, 3)), offsets, [f"t{i}" for i in range(n)])
    return items, theta, offsets


def free_of_regressor(model):
    """(V,) 1 where no joint centre depends on the vertex (offsets there keep the skeleton)."""
    out = np.ones(model.n_vertices)
    out[model.arrays["regressor_cols"]] = 0
    return out


def articulated(model):
    """(V,) bool: vertices skinned to the jaw, eyes or eyelids."""
    names = ("jaw", "eyelid_l", "eyelid_r", "eye_l", "eye_r")
    joints = [model.skeleton.index(n) for n in names]
    w = model.arrays["skin_weights"] * np.isin(model.arrays["skin_joints"], joints)
    return w.sum(axis=1) > 0


def _params(model, theta):
    p = model.zero_params(len(theta)).numpy()
    p.theta = theta
    return p.to_drjit()


def test_head_dofs_are_the_face_and_neck_joints(model):
    names = {model.skeleton.names[j] for j in model.skeleton.dof_joint[ex.head_dofs(model.skeleton)]}
    assert names == set(ex.HEAD_JOINTS)
    assert set(model.skeleton.group_dofs("face")) <= set(ex.head_dofs(model.skeleton))


def test_purely_articulated_expression_has_zero_residual(model):
    items, theta, _ = planted(model, 0.0)
    u = ex.unpose_expressions(model, items, iterations=20, progress=False)
    assert 1e3 * u.error_before.mean() > 3.0            # the head moved
    assert 1e3 * u.error_articulated.max() < 0.05       # articulation explains it all
    assert 1e3 * np.linalg.norm(u.residuals, axis=-1).mean() < 0.05
    assert np.degrees(np.abs(u.theta - theta)).max() < 1.0
    others = np.setdiff1d(np.arange(model.skeleton.n_dofs), ex.head_dofs(model.skeleton))
    assert np.array_equal(u.theta[:, others], items.theta[:, others])  # pinned by theta_free


def test_unposing_recovers_planted_rotation_and_residual(model):
    items, theta, offsets = planted(model, 2.0, seed=1)
    u = ex.unpose_expressions(model, items, iterations=20, progress=False)
    face = model.arrays["expression_vertices"]
    jaw = [model.skeleton.dof_index("jaw", "x"), model.skeleton.dof_index("eye_l", "x"),
           model.skeleton.dof_index("eye_r", "y")]
    assert np.degrees(np.abs(u.theta[:, jaw] - theta[:, jaw])).max() < 2.0
    err = np.linalg.norm(u.residuals - offsets[:, face], axis=-1).mean()
    size = np.linalg.norm(offsets[:, face], axis=-1).mean()
    assert err < 0.1 * size, (err, size)
    assert 1e3 * np.abs(u.face_articulated - np.linalg.norm(offsets[:, face], axis=-1).mean(1)).max() < 0.3


def test_inverse_skinning_is_exact_for_lbs(model):
    rng = np.random.default_rng(3)
    theta = np.zeros((1, model.skeleton.n_dofs))
    dofs = ex.head_dofs(model.skeleton)
    theta[0, dofs] = rng.uniform(model.skeleton.lower[dofs], model.skeleton.upper[dofs]) * 0.7
    r = 1e-3 * rng.normal(size=(1, model.n_vertices, 3)) * free_of_regressor(model)[None, :, None]
    rest = model.rest_vertices
    a = model(_params(model, theta)).vertices.numpy().astype(np.float64)
    b = ex.subject_model(model, rest + r[0])(_params(model, theta)).vertices.numpy().astype(np.float64)
    back = ex.inverse_skin(model, theta, b - a)
    assert np.abs(back - r).max() < 2e-5  # float32 model vs float64 inverse


def test_head_dof_gradients_match_finite_differences(model):
    """Gradient of the un-posing objective (mean head-region distance) in the head DOFs."""
    import drjit as dr
    from ghum_dr.model_drjit import Params, TensorXf

    items, theta, _ = planted(model, 1.0, seed=4, n=1)
    head = region_mask(model, "head")
    target = items.targets[0][head]
    dofs = ex.head_dofs(model.skeleton)
    x0 = theta[0] * 0.5

    def loss(th):
        return np.linalg.norm(model(_params(model, th[None])).vertices.numpy()[0][head] - target, axis=-1).mean()

    t = TensorXf(x0[None].astype(np.float32))
    dr.enable_grad(t)
    p = model.zero_params(1)
    out = model(Params(t, p.translation, p.beta_b, p.beta_f)).vertices
    d = out - TensorXf(items.targets.astype(np.float32))
    norms = dr.sqrt(dr.sum(dr.square(d), axis=2) + 1e-18)
    w = TensorXf((head / head.sum()).astype(np.float32)[None])
    value = dr.sum(norms * w, axis=None)
    dr.backward(value)
    grad = dr.grad(t).numpy()[0].astype(np.float64)
    for k in dofs[[0, 6, 9, 13]]:  # neck_upper x, jaw x, eyelid_l x, eye_l x
        h = np.zeros_like(x0)
        h[k] = 1e-3
        fd = (loss(x0 + h) - loss(x0 - h)) / 2e-3
        assert abs(grad[k] - fd) <= 0.05 * abs(fd) + 1e-5, (k, grad[k], fd)


def test_bad_input_errors(model):
    items, _, _ = planted(model, 0.0, n=1)
    wrong = ex.ExpressionItems(np.zeros((1, model.n_vertices + 5, 3)), items.rest, items.subjects, items.splits,
                               items.theta, items.translation, items.true_offsets, items.ids)
    with pytest.raises(DataError, match="wrong topology"):
        ex.unpose_expressions(model, wrong, progress=False)
    nan = items.targets.copy()
    nan[0, 7] = np.nan
    with pytest.raises(DataError, match="NaN"):
        ex.unpose_expressions(model, ex.ExpressionItems(nan, items.rest, items.subjects, items.splits, items.theta,
                                                        items.translation, items.true_offsets, items.ids),
                              progress=False)
    with pytest.raises(DataError, match="rest shape"):
        ex.subject_model(model, np.full((model.n_vertices, 3), np.nan))
    with pytest.raises(DataError, match="no rest shape"):
        ex.unpose_expressions(model, ex.ExpressionItems(items.targets, {}, items.subjects, items.splits, items.theta,
                                                        items.translation, items.true_offsets, items.ids),
                              progress=False)
