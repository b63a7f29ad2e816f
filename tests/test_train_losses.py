"""Training losses against hand-computed small cases, and finite-difference gradients of
the skinning parameterisation, the joint-regressor correction and the PSD network."""
import numpy as np
import pytest

import drjit as dr
from ghum_dr.model_drjit import Float, TensorXf
from ghum_dr.train import losses
from ghum_dr.train.psd import initial_psd
from ghum_dr.train.regressor import JointCorrection
from ghum_dr.train.skinning import SkinningWeights, SkinSmoothness


def _f(a):
    return Float(np.asarray(a, np.float32).ravel())


def test_vertex_error_with_filter():
    pred = np.zeros((2, 3))
    target = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0]])
    assert float(losses.vertex_error(_f(pred), _f(target)).numpy()[0]) == pytest.approx(3.0)
    assert float(losses.vertex_error(_f(pred), _f(target), _f([0, 1])).numpy()[0]) == pytest.approx(1.0)


def test_magnitude_and_filter_terms():
    d = np.array([[1.0, 2.0, 2.0], [0.0, 3.0, 0.0]])  # |d|^2 = 9 and 9
    assert float(losses.squared_magnitude(_f(d), 1, 2).numpy()[0]) == pytest.approx(9.0)
    # L_f counts only the vertex outside the filter (the second): 9 / (1 * 2)
    assert float(losses.outside_filter(_f(d), _f([1, 0]), 1, 2).numpy()[0]) == pytest.approx(4.5)
    assert float(losses.l1(_f([-1, 2, -3])).numpy()[0]) == pytest.approx(6.0)


def test_cotangent_weights_and_edge_smoothness():
    # right isoceles triangle: the hypotenuse faces the right angle (cot 90 = 0), legs face 45 deg (cot 1)
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    i, j, w = losses.cotangent_edges(v, np.array([[0, 1, 2]]))
    raw = {(0, 1): 0.5, (0, 2): 0.5, (1, 2): 0.0}
    mean = np.mean(list(raw.values()))
    for a, b, x in zip(i, j, w):
        assert x == pytest.approx(raw[(a, b)] / mean)
    smooth = losses.EdgeSmoothness(v, np.array([[0, 1, 2]]))
    y = np.array([[1.0, 0, 0], [0, 0, 0], [0, 0, 0]])  # only edges (0,1), (0,2) differ, |diff|^2 = 1
    expected = (1.5 ** 2 + 1.5 ** 2) / 3
    assert float(smooth(_f(y), 1).numpy()[0]) == pytest.approx(expected, rel=1e-5)


def _fd(loss_of, tensor, k, eps):
    values = []
    for sign in (1, -1):
        x = tensor.numpy().copy().ravel()
        x[k] += sign * eps
        values.append(float(loss_of(TensorXf(x.reshape(tensor.shape).astype(np.float32))).numpy()[0]))
    return (values[0] - values[1]) / (2 * eps)


def _check_gradient(loss_of, tensor, eps=1e-2, rel=3e-2):
    t = TensorXf(tensor.numpy())
    dr.enable_grad(t)
    dr.backward(loss_of(t))
    grad = dr.grad(t).numpy().ravel()
    for k in np.argsort(-np.abs(grad))[:3]:
        assert grad[k] == pytest.approx(_fd(loss_of, tensor, k, eps), rel=rel, abs=1e-6)


def test_skinning_parameterisation_is_normalised_and_reproduces_artist():
    joints = np.array([[0, 1, 0, 0], [1, 2, 3, 1]])
    artist = np.array([[0.7, 0.3, 0, 0], [0.5, 0.25, 0.25, 0]])
    skin = SkinningWeights(joints, artist)
    w = skin.weights().numpy().reshape(2, 4)
    assert np.allclose(w, artist, atol=1e-6)
    skin.logits = TensorXf(np.random.default_rng(0).normal(size=8).astype(np.float32))
    w = skin.weights().numpy().reshape(2, 4)
    assert np.allclose(w.sum(1), 1) and (w >= 0).all() and (w[artist == 0] == 0).all()
    target = Float(np.random.default_rng(1).random(8).astype(np.float32))
    _check_gradient(lambda z: dr.sum(skin.weights(z) * target), skin.logits)


def test_skin_smoothness_compares_the_same_joint():
    joints = np.array([[0, 1, 0, 0], [1, 2, 0, 0]])
    weights = np.array([[0.6, 0.4, 0, 0], [0.5, 0.5, 0, 0]])
    smooth = SkinSmoothness(joints, weights > 0, np.array([0]), np.array([1]), np.array([1.0]))
    # joint 0: 0.6 vs 0; joint 1: 0.4 vs 0.5; joint 2: 0 vs 0.5 -> (0.36 + 0.01 + 0.25) / 2 vertices
    assert float(smooth(_f(weights)).numpy()[0]) == pytest.approx(0.31, rel=1e-5)


def test_joint_correction_is_zero_sum_and_differentiable():
    joints = np.array([[0, 1], [0, 1], [1, 0]])
    support = np.array([[True, True], [True, False], [True, True]])
    corr = JointCorrection(np.array([0, 1]), np.array([0, 2]), np.array([1.0, 1.0]), joints, support, 2)
    corr.delta = TensorXf(np.array([0.3, -0.1, 0.5, 0.2, 0.4], np.float32))
    c = corr.correction().numpy()
    for j in (0, 1):
        assert c[corr.rows == j].sum() == pytest.approx(0.0, abs=1e-6)
    rest = np.random.default_rng(2).normal(size=(3, 3))
    moved = corr.centres(rest + [5.0, -2.0, 1.0], corr.correction()).numpy()
    assert np.allclose(moved, corr.centres(rest, corr.correction()).numpy(), atol=1e-5)  # translation-invariant
    w = Float(np.arange(6, dtype=np.float32))
    _check_gradient(lambda d: dr.sum(corr.centres(rest, corr.correction(d)) * w), corr.delta)


def test_psd_is_zero_at_rest_and_gradients_match_fd(ghuml):
    psd = initial_psd(ghuml.skeleton, ghuml.n_vertices, seed=0, scale=3.0)
    rng = np.random.default_rng(4)
    psd.output_weight = TensorXf((1e-2 * rng.normal(size=psd.output_weight.shape)).astype(np.float32))
    zero = TensorXf(np.zeros((2, ghuml.skeleton.n_dofs), np.float32))
    assert np.abs(psd(zero).numpy()).max() == 0.0
    theta = TensorXf(np.clip(ghuml.sample(2, seed=1, pose_scale=0.5).theta, -1, 1).astype(np.float32))
    probe = Float(rng.normal(size=2 * 3 * ghuml.n_vertices).astype(np.float32))

    def with_hidden(w):
        psd_w = psd.hidden_weight
        psd.hidden_weight = w
        out = dr.sum(psd(theta).array * probe)
        psd.hidden_weight = psd_w
        return out

    _check_gradient(with_hidden, psd.hidden_weight, eps=1e-2, rel=5e-2)
    _check_gradient(lambda t: dr.sum(psd(t).array * probe), theta, eps=1e-3, rel=5e-2)
