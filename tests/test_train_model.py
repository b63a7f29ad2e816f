"""The learned components inside the forward model: trained assets built from
initial (untrained) components reproduce the artist model exactly, gradients flow for any
combination of inputs, and the model names resolve."""
import numpy as np
import pytest

import drjit as dr
import ghum_dr
from ghum_dr.model_drjit import GhumModel, TensorXf
from ghum_dr.train.assemble import model_arrays
from ghum_dr.train.psd import initial_psd
from ghum_dr.train.regressor import JointCorrection
from ghum_dr.train.vae import VAE


def test_initial_components_reproduce_the_artist_model(ghuml):
    a = ghuml.arrays
    rng = np.random.default_rng(0)
    # a VAE whose PCA *is* the artist space: mean and basis of the artist, identity layers
    shape = VAE._assemble(a["vertices"].ravel(), a["shape_basis"].astype(np.float64),
                          np.zeros((a["shape_basis"].shape[1], ghuml.n_shape)), ghuml.n_shape, (128, 128))
    expression = VAE._assemble(np.zeros(a["expression_basis"].shape[1]), a["expression_basis"].astype(np.float64),
                               np.zeros((a["expression_basis"].shape[1], ghuml.n_expression)), ghuml.n_expression, (128, 128))
    corr = JointCorrection(a["regressor_rows"], a["regressor_cols"], a["regressor_values"], a["skin_joints"],
                           a["skin_weights"] > 0, ghuml.skeleton.n_joints)
    rows, cols, values = corr.merged()
    arrays = model_arrays(a, shape=shape, expression=expression, regressor=(rows, cols, values.numpy()),
                          psd=initial_psd(ghuml.skeleton, ghuml.n_vertices, seed=1))
    trained = GhumModel("ghuml", arrays, ghuml.skeleton)
    assert trained.shape_decoder is not None and trained.pose_correctives is not None
    p = ghuml.sample(3, seed=4, pose_scale=0.4)
    out, ref = trained(p), ghuml(p)
    assert np.abs(out.vertices.numpy() - ref.vertices.numpy()).max() < 1e-5
    assert np.abs(out.joints.numpy() - ref.joints.numpy()).max() < 1e-5


@pytest.mark.parametrize("fields", [("theta",), ("theta", "beta_f"), ("beta_b",), ("theta", "translation", "beta_b")])
def test_gradients_for_any_combination_of_inputs(ghuml, fields):
    """One frozen VJP per gradient-flag combination (a replay with other flags once
    returned the wrong number of gradients); compare each with the all-inputs gradient."""
    p = ghuml.sample(2, seed=8, pose_scale=0.3)
    probe = TensorXf(np.random.default_rng(1).normal(size=(2, ghuml.n_vertices, 3)).astype(np.float32))

    def grads(names):
        q = p.to_drjit()
        for f in names:
            dr.enable_grad(getattr(q, f))
        dr.backward(dr.sum((ghuml(q).vertices * probe).array))
        return {f: dr.grad(getattr(q, f)).numpy() for f in names}

    everything = grads(("theta", "translation", "beta_b", "beta_f"))
    for f, g in grads(fields).items():
        assert np.allclose(g, everything[f], rtol=1e-4, atol=1e-4 * np.abs(everything[f]).max()), f


def test_model_names():
    assert "ghum-artist" in ghum_dr.available_models()
    assert ghum_dr.load("ghum-artist").n_vertices == ghum_dr.load("ghum").n_vertices
    if not ghum_dr.model_drjit.asset_path("ghuml-trained-pca").is_file():
        with pytest.raises(FileNotFoundError, match="ghum-dr train"):
            ghum_dr.load("ghuml-trained-pca")


def test_model_arrays_replace_only_what_is_given(ghuml):
    psd = initial_psd(ghuml.skeleton, ghuml.n_vertices, seed=0)
    vae = VAE.from_pca(np.random.default_rng(0).normal(size=(20, 3 * ghuml.n_vertices)), 4)
    arrays = model_arrays(ghuml.arrays, shape=vae, psd=psd)
    assert "psd_output_weight" in arrays and "shape_decoder_w0" in arrays
    pca = model_arrays(arrays, shape=(np.zeros(3 * ghuml.n_vertices), np.eye(4, 3 * ghuml.n_vertices)))
    assert "psd_output_weight" in pca and "shape_decoder_w0" not in pca  # linear variant keeps the PSD
    skin = model_arrays(arrays, skin_weights=ghuml.arrays["skin_weights"])
    assert "psd_output_weight" in skin and "shape_decoder_w0" in skin


def test_zero_latents_give_rest_vertices_for_a_trained_vae(ghuml):
    """After training g(0) != 0; the model folds it into the mean, so zero params are still
    ``rest_vertices`` and the rest joints match, and the posed output is unchanged."""
    rng = np.random.default_rng(3)
    vae = VAE.from_pca(ghuml.arrays["vertices"].ravel() + rng.normal(size=(30, 3 * ghuml.n_vertices)) * 1e-3, 4)
    vae.decoder.biases = [b + TensorXf(rng.normal(size=b.shape).astype(np.float32) * 0.3) for b in vae.decoder.biases]
    model = GhumModel("ghuml", model_arrays(ghuml.arrays, shape=vae), ghuml.skeleton)
    out = model(model.zero_params(1))
    assert np.abs(out.vertices.numpy()[0] - model.rest_vertices).max() < 1e-5
    assert np.abs(out.joints.numpy()[0] - model.rest_joints()).max() < 1e-5
    beta = rng.normal(size=(1, 4)).astype(np.float32)
    expected = vae.decode(TensorXf(beta)).numpy().reshape(-1, 3)  # rest shape of beta
    p = model.zero_params(1)
    p.beta_b[:] = beta
    assert np.abs(model(p).vertices.numpy()[0] - expected).max() < 1e-5
