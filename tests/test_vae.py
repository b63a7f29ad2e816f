"""Body/face VAEs: the PCA initialisation reproduces PCA exactly, gradients match finite
differences, training lowers the loss, and the model evaluates a VAE decoder."""
import numpy as np
import pytest

import drjit as dr
from ghum_dr.model_drjit import LatentMLP, TensorXf
from ghum_dr.train.vae import VAE, pca
from ghum_dr.train.vae_training import fit_vae, reconstruction_error


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    latent = rng.normal(size=(60, 5))
    mixing = rng.normal(size=(5, 30)) * 1e-2
    x = np.tanh(latent) @ mixing + 0.05 * (latent[:, :1] ** 2) * mixing[1] + 1.0
    return x


def test_pca_initialisation_reproduces_pca_exactly(data):
    mean, basis, std = pca(data, 4)
    vae = VAE.from_pca(data, 4)
    x = TensorXf(data.astype(np.float32))
    mu, log_var = vae.encode(x)
    coeff = (data - mean) @ basis.T / std ** 2  # PCA coefficients in unit-variance units
    assert np.abs(mu.numpy() - coeff).max() < 1e-3
    assert np.abs(vae.reconstruct(x).numpy() - (mean + coeff @ basis)).max() < 1e-5
    assert np.all(log_var.numpy() < -10)  # sampling noise ~ e^-6: z == mu at init
    z = np.random.default_rng(1).normal(size=(3, 4))
    assert np.abs(vae.decode(TensorXf(z.astype(np.float32))).numpy() - (mean + z @ basis)).max() < 1e-5


def test_latent_mlp_identity_and_asset_round_trip():
    mlp = LatentMLP.identity(6)
    z = TensorXf(np.random.default_rng(2).normal(size=(4, 6)).astype(np.float32))
    assert np.array_equal(mlp(z).numpy(), z.numpy())
    again = LatentMLP.from_arrays(mlp.arrays("shape_decoder"), "shape_decoder")
    assert np.array_equal(again(z).numpy(), z.numpy())
    assert LatentMLP.from_arrays({}, "shape_decoder") is None


def test_vae_gradient_matches_finite_differences(data):
    vae = VAE.from_pca(data, 3)
    rng = np.random.default_rng(3)
    # move off the identity so PReLU negative slopes and all layers matter
    vae.set_parameters([TensorXf((p.numpy() + 0.05 * rng.normal(size=p.shape)).astype(np.float32))
                        if i >= 2 else p for i, p in enumerate(vae.parameters)])
    x = TensorXf(data[:8].astype(np.float32))
    noise = TensorXf(rng.normal(size=(8, 3)).astype(np.float32))
    for index in (4, 8, len(vae.parameters) - 2):  # a decoder weight, a slope, the log-var head
        params = vae.parameters
        p = params[index]
        dr.enable_grad(p)
        recon, kl = vae.loss(x, noise, 1e-2)
        dr.backward(recon + kl)
        grad = dr.grad(p).numpy().ravel()
        k = int(np.argmax(np.abs(grad)))
        values = []
        for sign in (1, -1):
            changed = p.numpy().copy().ravel()
            changed[k] += sign * 1e-2
            trial = list(params)
            trial[index] = TensorXf(changed.reshape(p.shape).astype(np.float32))
            vae.set_parameters(trial)
            r, q = vae.loss(x, noise, 1e-2)
            values.append(float((r + q).numpy()[0]))
        vae.set_parameters(params)
        dr.disable_grad(p)
        assert grad[k] == pytest.approx((values[0] - values[1]) / 2e-2, rel=5e-2), index


def test_training_lowers_the_loss_and_beats_pca_on_nonlinear_data(data):
    vae = VAE.from_pca(data, 2)
    before = reconstruction_error(vae, data)
    history = fit_vae(vae, data, epochs=150, batch=32, lr=3e-3, kl_weight=1e-6, seed=0, progress=False)
    assert history[-1][0] < history[0][0]
    assert reconstruction_error(vae, data) < before
