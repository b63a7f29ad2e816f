"""Training a VAE (Adam, reparameterisation, KL to N(0, I)) and measuring it against PCA."""
from __future__ import annotations

import numpy as np
from tqdm import tqdm

import drjit as dr
from ghum_dr.model_drjit import TensorXf
from ghum_dr.train.optim import Adam
from ghum_dr.train.vae import VAE, pca


def relative_lr(params: list) -> list:
    """Per-tensor learning-rate scale: the tensor's RMS (1 for all-zero tensors), so a
    step moves every layer by a similar relative amount (bases are ~1e-3 m, slopes ~1)."""
    out = []
    for p in params:
        rms = float(np.sqrt(np.mean(p.numpy().astype(np.float64) ** 2)))
        out.append(min(rms, 1.0) if rms > 0 else 1.0)
    return out


def fit_vae(vae: VAE, data: np.ndarray, epochs: int, batch: int, lr: float, kl_weight: float,
            seed: int, train_mean: bool = True, desc: str = "vae", progress: bool = True) -> list:
    """Train ``vae`` in place on rows of ``data`` (M, 3N); returns per-epoch (recon m, KL)."""
    rng = np.random.default_rng(seed)
    params = vae.parameters
    for p in params:
        dr.enable_grad(p)
    scale = relative_lr(params)
    if not train_mean:
        scale[0] = 0.0
    opt = Adam(params, lr)
    history = []
    for _ in tqdm(range(epochs), desc=desc, disable=not progress, leave=False):
        order = rng.permutation(len(data))
        totals = np.zeros(2)
        for start in range(0, len(data), batch):
            idx = order[start:start + batch]
            x = TensorXf(np.ascontiguousarray(data[idx], np.float32))
            noise = TensorXf(rng.normal(size=(len(idx), vae.latent)).astype(np.float32))
            recon, kl = vae.loss(x, noise, kl_weight)
            dr.backward(recon + kl)
            opt.step(scale)
            vae.set_parameters(opt.params)
            totals += [float(recon.numpy()[0]) * len(idx), float(kl.numpy()[0]) * len(idx)]
        history.append((totals / len(data)).tolist())
    for p in vae.parameters:
        dr.disable_grad(p)
    return history


def reconstruction_error(vae_or_pca, data: np.ndarray) -> float:
    """Mean per-vertex Euclidean error (m) of reconstructing ``data`` (M, 3N)."""
    if isinstance(vae_or_pca, VAE):
        rec = vae_or_pca.reconstruct(TensorXf(np.ascontiguousarray(data, np.float32))).numpy()
    else:
        mean, basis = vae_or_pca
        coeff = np.linalg.lstsq(basis.T, (data - mean).T, rcond=None)[0].T
        rec = mean + coeff @ basis
    return float(np.linalg.norm((rec - data).reshape(len(data), -1, 3), axis=-1).mean())


def vae_and_pca(train: np.ndarray, test: np.ndarray, latent: int, cfg: dict, seed: int,
                centred: bool, desc: str, progress: bool = True):
    """Train a PCA-initialised VAE; returns (vae, (mean, basis) PCA, metrics dict)."""
    mean, basis, _ = pca(train, latent, centred)
    vae = VAE.from_pca(train, latent, centred)
    history = fit_vae(vae, train, cfg["epochs"], cfg["batch"], cfg["lr"], cfg["kl_weight"], seed,
                      train_mean=centred, desc=desc, progress=progress)
    metrics = {"latent": latent,
               "pca_test_mm": 1e3 * reconstruction_error((mean, basis), test),
               "vae_test_mm": 1e3 * reconstruction_error(vae, test),
               "pca_train_mm": 1e3 * reconstruction_error((mean, basis), train),
               "vae_train_mm": 1e3 * reconstruction_error(vae, train),
               "history": history}
    return vae, (mean, basis), metrics
