"""Variational autoencoders for body shape (sec. 3.1, eqs. 5-6) and facial expression (3.2).

Layout (all Dr.Jit ``TensorXf``, rows = samples, flat (B, 3N) meshes in metres):

    encoder:  x - mean -> PReLU(. W_in)  (3N -> L, initialised to the PCA projection)
                       -> PReLU layers L -> 128 -> 128            (identity at init)
                       -> mu = . W_mu + b_mu,  log var = . W_lv + b_lv  (128 -> L;
                          W_mu identity, W_lv = 0 and b_lv = LOGVAR_INIT at init)
    decoder:  beta -> g(beta) = PReLU layers L -> 128 -> 128 -> L  (identity at init)
                   -> mean + g(beta) basis                       (basis (L, 3N) = PCA)

so before training the VAE *is* the PCA model (``decode(encode(x).mu)`` is the PCA
reconstruction). The decoder's linear last layer is the body model's ``shape_basis``
(``expression_basis``) and g is :class:`ghum_dr.model_drjit.LatentMLP`, which the model
applies in front of its linear kernels. Latents follow the model's convention
beta ~ N(0, I): the PCA basis rows are scaled by the component standard deviations.
"""
from __future__ import annotations

import dataclasses

import numpy as np

import drjit as dr
from ghum_dr.model_drjit import LatentMLP, TensorXf, _prelu

LOGVAR_INIT = -12.0  # "a sufficiently large negative" log-variance bias: z ~= mu at init
HIDDEN = (128, 128)


def pca(data: np.ndarray, latent: int, centred: bool = True):
    """(mean (3N,), basis (L, 3N), std (L,)) of rows ``data`` (M, 3N).

    Basis rows are the principal directions scaled by their standard deviation (so
    latents are unit-variance); ``centred=False`` takes second moments about zero
    (expressions: the neutral face is zero).
    """
    if latent > min(data.shape):
        raise ValueError(f"latent size {latent} exceeds the data rank bound {min(data.shape)}.")
    mean = data.mean(axis=0) if centred else np.zeros(data.shape[1])
    _, singular, vt = np.linalg.svd(data - mean, full_matrices=False)
    std = singular[:latent] / np.sqrt(max(len(data) - 1, 1))
    return mean, vt[:latent] * std[:, None], std


def _t(a) -> TensorXf:
    a = np.asarray(a, np.float32)
    return TensorXf(np.ascontiguousarray(a.reshape(1, -1) if a.ndim == 1 else a))


@dataclasses.dataclass
class VAE:
    """Encoder/decoder tensors; see the module docstring. ``mean`` (1, 3N), ``basis`` (L, 3N)."""

    mean: TensorXf
    basis: TensorXf
    decoder: LatentMLP
    encoder_in: list      # [W (3N, L), b (1, L), slope (1, L)]
    encoder: LatentMLP    # L -> 128 -> 128
    heads: list           # [W_mu, b_mu, W_lv, b_lv]

    @classmethod
    def from_pca(cls, data: np.ndarray, latent: int, centred: bool = True, hidden=HIDDEN):
        """The PCA-initialised VAE of ``data`` (M, 3N)."""
        mean, basis, std = pca(data, latent, centred)
        projection = basis.T / (std ** 2)[None]  # pseudo-inverse of the scaled basis
        return cls._assemble(mean, basis, projection, latent, hidden)

    @classmethod
    def _assemble(cls, mean, basis, projection, latent, hidden):
        sizes = (latent, *hidden)
        enc = LatentMLP([_t(np.eye(a, b)) for a, b in zip(sizes[:-1], sizes[1:])],
                        [_t(np.zeros(n)) for n in sizes[1:]], [_t(np.ones(n)) for n in sizes[1:]])
        return cls(mean=_t(mean), basis=_t(basis), decoder=LatentMLP.identity(latent, hidden),
                   encoder_in=[_t(projection), _t(np.zeros(latent)), _t(np.ones(latent))],
                   encoder=enc,
                   heads=[_t(np.eye(hidden[-1], latent)), _t(np.zeros(latent)),
                          _t(np.zeros((hidden[-1], latent))), _t(np.full(latent, LOGVAR_INIT))])

    @property
    def latent(self) -> int:
        return self.basis.shape[0]

    @property
    def parameters(self) -> list:
        """Every trainable tensor (decoder basis and mean included), in a fixed order."""
        return [self.mean, self.basis, *self.decoder.parameters, *self.encoder_in,
                *self.encoder.parameters, *self.heads]

    def set_parameters(self, values: list) -> None:
        it = iter(values)
        self.mean, self.basis = next(it), next(it)
        n = len(self.decoder.weights)
        self.decoder = LatentMLP([next(it) for _ in range(n)], [next(it) for _ in range(n)],
                                 [next(it) for _ in range(n)])
        self.encoder_in = [next(it) for _ in range(3)]
        n = len(self.encoder.weights)
        self.encoder = LatentMLP([next(it) for _ in range(n)], [next(it) for _ in range(n)],
                                 [next(it) for _ in range(n)])
        self.heads = [next(it) for _ in range(4)]

    def encode(self, x: TensorXf):
        """(mu, log variance), each (B, L), of meshes x (B, 3N)."""
        w, b, a = self.encoder_in
        h = self.encoder(_prelu(dr.matmul(x - self.mean, w) + b, a))
        w_mu, b_mu, w_lv, b_lv = self.heads
        return dr.matmul(h, w_mu) + b_mu, dr.matmul(h, w_lv) + b_lv

    def decode(self, beta: TensorXf) -> TensorXf:
        """Meshes (B, 3N) of latents beta (B, L)."""
        return dr.matmul(self.decoder(beta), self.basis) + self.mean

    def reconstruct(self, x: TensorXf) -> TensorXf:
        """decode(mu(x)): the deterministic reconstruction used for evaluation."""
        return self.decode(self.encode(x)[0])

    def loss(self, x: TensorXf, noise: TensorXf, kl_weight: float):
        """(reconstruction, KL) for a batch x (B, 3N) with standard-normal ``noise`` (B, L):
        mean per-vertex Euclidean error (eq. 4, metres) and KL(q || N(0, I)) per sample."""
        from ghum_dr.train.losses import vertex_error

        mu, log_var = self.encode(x)
        z = mu + dr.exp(0.5 * log_var) * noise
        recon = vertex_error(self.decode(z), x)
        kl = 0.5 * dr.sum((mu * mu + dr.exp(log_var) - log_var - 1.0).array) / x.shape[0]
        return recon, kl * kl_weight

    def arrays(self, prefix: str) -> dict:
        """numpy arrays of every tensor (for checkpoints and model assets)."""
        return {f"{prefix}_p{i}": p.numpy() for i, p in enumerate(self.parameters)}

    def load_arrays(self, arrays: dict, prefix: str) -> None:
        self.set_parameters([_t(arrays[f"{prefix}_p{i}"]) for i in range(len(self.parameters))])
