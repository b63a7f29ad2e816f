"""Adam on lists of Dr.Jit tensors, with a numpy state for checkpoints."""
from __future__ import annotations

import numpy as np

from ghum_dr.model_drjit import TensorXf
import drjit as dr


class Adam:
    """Adam (Kingma & Ba) over ``params`` (list of grad-enabled TensorXf), updated in place.

    ``step()`` reads ``dr.grad`` of every parameter, updates it and clears its gradient.
    The parameters are replaced by new leaf tensors (same shapes), so ``params[i]`` must
    be re-read after a step (the owner keeps the list).
    """

    def __init__(self, params: list, lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params, self.lr, self.betas, self.eps = params, float(lr), betas, eps
        self.m = [np.zeros(p.shape, np.float32) for p in params]
        self.v = [np.zeros(p.shape, np.float32) for p in params]
        self.t = 0

    def step(self, lr_scale=None) -> None:
        """One update; ``lr_scale`` (list, one per parameter) scales the learning rate."""
        self.t += 1
        b1, b2 = self.betas
        for i, p in enumerate(self.params):
            g = np.nan_to_num(dr.grad(p).numpy()) if dr.grad_enabled(p) else np.zeros(p.shape, np.float32)
            self.m[i] = b1 * self.m[i] + (1 - b1) * g
            self.v[i] = b2 * self.v[i] + (1 - b2) * g * g
            m_hat = self.m[i] / (1 - b1 ** self.t)
            v_hat = self.v[i] / (1 - b2 ** self.t)
            scale = 1.0 if lr_scale is None else lr_scale[i]
            value = p.numpy() - self.lr * scale * m_hat / (np.sqrt(v_hat) + self.eps)
            new = TensorXf(np.ascontiguousarray(value, np.float32))
            dr.enable_grad(new)
            self.params[i] = new

    def state(self) -> dict:
        out = {"adam_t": np.array(self.t)}
        for i, (m, v) in enumerate(zip(self.m, self.v)):
            out[f"adam_m{i}"], out[f"adam_v{i}"] = m, v
        return out

    def load_state(self, state: dict) -> None:
        self.t = int(state["adam_t"])
        self.m = [np.array(state[f"adam_m{i}"]) for i in range(len(self.params))]
        self.v = [np.array(state[f"adam_v{i}"]) for i in range(len(self.params))]
