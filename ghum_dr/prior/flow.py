"""RealNVP normalizing flows over joint angles, in Dr.Jit (supplementary section 2.2).

A flow maps joint angles theta (B, D), each inside its box limits [lo_d, hi_d], to a
latent z (B, D) with a standard normal density, through

1. a fixed squash: theta = mid + half * tanh(u) (mid, half: the limits' centre and half
   range), so every sample of the flow is inside the limits by construction;
2. a data-initialised affine normalisation u' = (u - mu) / sigma;
3. ``n_couplings`` affine coupling layers (Dinh et al., RealNVP): with a binary mask m,
   ``y = m x + (1 - m) (x exp(s) + t)``, ``(s, t) = net(m x)``, s bounded by 2 tanh.
   Each coupling network is the paper's FC-PReLU stack: a linear layer from the sine and
   cosine of the masked inputs' angles (2D features) to ``width``, three more
   ``width x width`` layers, and an output layer to (s, t) (2D); PReLU between layers.
   With width = 2D this is FC96-PReLU x5 for the body (D = 48: 46,560 weights and biases
   + 4 x 96 PReLU slopes per network) and FC50 for a hand (D = 25: 12,750 + 4 x 50). The "angle" a coupling
   encodes is the angle its input would be after step 1 (exact for the first coupling).

``log_prob(theta)`` = log N(z; 0, I) + log |det dz/dtheta|, nats, on Dr.Jit TensorXf
(B, D) with gradients, or numpy. ``decode(z)`` is theta = f(z), the latent
parameterisation fitting optimises in; ``encode(theta)`` its inverse. Parameters are a
dict of numpy arrays saved as one ``.npz`` (:meth:`Flow.save` / :meth:`Flow.load`).
"""
from __future__ import annotations

import json
import math
import os

import numpy as np

from ghum_dr import backend  # noqa: F401
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

FORMAT = "ghum_dr.realnvp/1"
#: Angles closer than this fraction of the half range to a limit are moved to it (the
#: squash maps the limits themselves to infinity).
EDGE = 1e-3
N_HIDDEN = 3  # width x width layers between the input and output layers


def _tensor(a) -> "mi.TensorXf":
    a = np.ascontiguousarray(np.asarray(a, np.float32))
    flat = mi.Float(a.ravel()) + dr.opaque(mi.Float, 0.0)  # Dr.Jit-owned (aligned) copy
    return mi.TensorXf(flat, a.shape)


def _masks(dim: int, n: int, seed: int) -> np.ndarray:
    """(n, dim) binary masks: alternating complementary random halves."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        if k % 2 == 0:
            m = np.zeros(dim)
            m[rng.permutation(dim)[: dim // 2]] = 1.0
        else:
            m = 1.0 - out[-1]
        out.append(m)
    return np.array(out, np.float32)


class Flow:
    """A RealNVP flow over D bounded angles (see the module docstring).

    lower, upper: (D,) limits in radians. names: (D,) labels of the angles (for reports).
    """

    def __init__(self, lower, upper, n_couplings: int = 4, width: int | None = None, seed: int = 0,
                 names=None):
        lower, upper = (np.asarray(v, np.float64) for v in (lower, upper))
        if lower.ndim != 1 or lower.shape != upper.shape or np.any(upper <= lower):
            raise ValueError("lower/upper must be (D,) arrays with upper > lower.")
        self.dim = len(lower)
        self.lower, self.upper = lower, upper
        self.mid, self.half = 0.5 * (lower + upper), 0.5 * (upper - lower)
        self.n_couplings = int(n_couplings)
        self.width = int(width or 2 * self.dim)
        self.names = list(names) if names is not None else [str(i) for i in range(self.dim)]
        self.masks = _masks(self.dim, self.n_couplings, seed)
        self.params = self._init_params(np.random.default_rng(seed))
        self._jit = None
        self._const_cache = None

    # -- parameters ------------------------------------------------------------------
    def _init_params(self, rng) -> dict:
        d, h = self.dim, self.width
        p = {"mu": np.zeros(d), "log_sigma": np.zeros(d)}
        for k in range(self.n_couplings):
            shapes = [(f"c{k}.w_sin", (d, h)), (f"c{k}.w_cos", (d, h))] + \
                     [(f"c{k}.w{i}", (h, h)) for i in range(1, N_HIDDEN + 1)]
            for name, shape in shapes:
                p[name] = rng.normal(size=shape) * math.sqrt(2.0 / (shape[0] * (2 if "w_" in name else 1)))
            for i in range(N_HIDDEN + 1):
                p[f"c{k}.b{i}"] = np.zeros((1, h))
                # per-channel PReLU slopes ((1, 1) tensors broadcast wrongly in Dr.Jit 1.5)
                p[f"c{k}.a{i}"] = np.full((1, h), 0.25)
            for out in ("s", "t"):   # zero output layer: the flow starts as the identity
                p[f"c{k}.w_{out}"] = np.zeros((h, d))
                p[f"c{k}.b_{out}"] = np.zeros((1, d))
        return {k: np.asarray(v, np.float32) for k, v in p.items()}

    @property
    def trainable(self) -> list[str]:
        return [k for k in self.params if k not in ("mu", "log_sigma")]

    def n_parameters(self, per_coupling: bool = False) -> int:
        n = sum(self.params[k].size for k in self.trainable)
        return n // self.n_couplings if per_coupling else n

    def jit_params(self, requires_grad: bool = False) -> dict:
        """Dr.Jit tensors of the parameters (cached; ``requires_grad`` gives fresh ones)."""
        if requires_grad:
            out = {k: _tensor(v) for k, v in self.params.items()}
            for k in self.trainable:
                dr.enable_grad(out[k])
            return out
        if self._jit is None:
            self._jit = {k: _tensor(v) for k, v in self.params.items()}
            self._jit.update(self._constants())
            dr.eval(self._jit)
        return self._jit

    def _constants(self) -> dict:
        return {"mask": [_tensor(m[None]) for m in self.masks],
                "mid": _tensor(self.mid[None]), "half": _tensor(self.half[None])}

    def set_params(self, params: dict) -> None:
        for k, v in params.items():
            if k not in self.params or np.shape(v) != self.params[k].shape:
                raise ValueError(f"parameter {k!r}: expected shape {self.params[k].shape}.")
            self.params[k] = np.asarray(v, np.float32)
        self._jit = None

    def init_normalisation(self, theta: np.ndarray) -> None:
        """Set mu, sigma from data angles (N, D) (before training)."""
        u = self._squash_inverse_np(theta)
        self.set_params({"mu": u.mean(0), "log_sigma": np.log(u.std(0) + 1e-3)})

    # -- pieces ----------------------------------------------------------------------
    def _squash_inverse_np(self, theta):
        r = np.clip((np.asarray(theta, np.float64) - self.mid) / self.half, -1 + EDGE, 1 - EDGE)
        return np.arctanh(r)

    def _net(self, p, k, x, mask, const):
        """(s, t) of coupling k for input x (B, D) TensorXf."""
        ang = const["mid"] + const["half"] * dr.tanh(x * dr.exp(p["log_sigma"]) + p["mu"])
        h = (dr.matmul(mask * dr.sin(ang), p[f"c{k}.w_sin"])
             + dr.matmul(mask * dr.cos(ang), p[f"c{k}.w_cos"]) + p[f"c{k}.b0"])
        for i in range(1, N_HIDDEN + 2):
            a = p[f"c{k}.a{i - 1}"]
            h = dr.maximum(h, 0.0) + a * dr.minimum(h, 0.0)
            if i <= N_HIDDEN:
                h = dr.matmul(h, p[f"c{k}.w{i}"]) + p[f"c{k}.b{i}"]
        s = 2.0 * dr.tanh(0.5 * (dr.matmul(h, p[f"c{k}.w_s"]) + p[f"c{k}.b_s"]))
        t = dr.matmul(h, p[f"c{k}.w_t"]) + p[f"c{k}.b_t"]
        return s, t

    def _forward(self, theta, p):
        """theta TensorXf (B, D) -> (z (B, D), log|det dz/dtheta| (B,))."""
        const = self._consts_for(p)
        r = (theta - const["mid"]) / const["half"]
        r = dr.clip(r, -1.0 + EDGE, 1.0 - EDGE)
        u = dr.atanh(r)
        logdet = -dr.log(const["half"] * (1.0 - r * r))
        x = (u - p["mu"]) * dr.exp(-p["log_sigma"])
        logdet = logdet - p["log_sigma"]
        for k, mask in enumerate(const["mask"]):
            s, t = self._net(p, k, mask * x, mask, const)
            inv = 1.0 - mask
            x = mask * x + inv * (x * dr.exp(s) + t)
            logdet = logdet + inv * s
        return x, dr.sum(logdet, axis=1)

    def _inverse(self, z, p):
        """z TensorXf (B, D) -> theta (B, D), inside the limits."""
        const = self._consts_for(p)
        x = z
        for k in reversed(range(self.n_couplings)):
            mask = const["mask"][k]
            s, t = self._net(p, k, mask * x, mask, const)
            x = mask * x + (1.0 - mask) * ((x - t) * dr.exp(-s))
        u = x * dr.exp(p["log_sigma"]) + p["mu"]
        return const["mid"] + const["half"] * dr.tanh(u)

    def _consts_for(self, p):
        if "mask" in p:
            return p
        if self._const_cache is None:
            self._const_cache = self._constants()
        return self._const_cache

    # -- public API --------------------------------------------------------------------
    def log_prob(self, theta, params=None):
        """log density (nats) of angles theta: TensorXf (B, D) -> TensorXf (B,) (differentiable),
        or numpy (B, D) / (D,) -> numpy (B,) / float."""
        if isinstance(theta, mi.TensorXf):
            z, logdet = self._forward(theta, params or self.jit_params())
            return logdet - 0.5 * dr.sum(z * z, axis=1) - 0.5 * self.dim * math.log(2 * math.pi)
        x = np.asarray(theta, np.float64)
        single = x.ndim == 1
        with dr.suspend_grad():
            out = self.log_prob(_tensor(np.atleast_2d(x))).numpy().astype(np.float64)
        return float(out[0]) if single else out

    def encode(self, theta):
        """z = f^-1(theta): TensorXf -> TensorXf, numpy -> numpy (float64)."""
        if isinstance(theta, mi.TensorXf):
            return self._forward(theta, self.jit_params())[0]
        with dr.suspend_grad():
            z = self._forward(_tensor(np.atleast_2d(theta)), self.jit_params())[0]
        return z.numpy().astype(np.float64).reshape(np.shape(theta))

    def decode(self, z):
        """theta = f(z) (inside the limits): TensorXf -> TensorXf (differentiable), numpy -> numpy."""
        if isinstance(z, mi.TensorXf):
            return self._inverse(z, self.jit_params())
        with dr.suspend_grad():
            theta = self._inverse(_tensor(np.atleast_2d(z)), self.jit_params())
        return theta.numpy().astype(np.float64).reshape(np.shape(z))

    def sample(self, n: int, seed: int = 0, temperature: float = 1.0) -> np.ndarray:
        """(n, D) angles: theta = f(temperature * z), z ~ N(0, I) from ``seed``."""
        z = np.random.default_rng(seed).normal(size=(int(n), self.dim)) * float(temperature)
        return self.decode(z)

    # -- files -------------------------------------------------------------------------
    def save(self, path, meta: dict | None = None) -> str:
        from ghum_dr.io import atomic_path, commit

        final, tmp = atomic_path(path)
        info = {"format": FORMAT, "n_couplings": self.n_couplings, "width": self.width,
                "names": self.names, **(meta or {})}
        with open(tmp, "wb") as fh:
            np.savez(fh, lower=self.lower, upper=self.upper, masks=self.masks,
                     meta=json.dumps(info), **{"p." + k: v for k, v in self.params.items()})
        return commit(tmp, final)

    @classmethod
    def load(cls, path) -> "Flow":
        source = path.open("rb") if hasattr(path, "open") and not isinstance(path, (str, os.PathLike)) else path
        with np.load(source, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if meta.get("format") != FORMAT:
                raise ValueError(f"{path}: not a {FORMAT} file.")
            flow = cls(z["lower"], z["upper"], meta["n_couplings"], meta["width"], names=meta["names"])
            flow.masks = z["masks"].astype(np.float32)
            flow._const_cache = None
            flow.set_params({k[2:]: z[k] for k in z.files if k.startswith("p.")})
        flow.meta = meta
        return flow
