"""Skinning weights on the artist's support (eq. 11), kept non-negative and normalised.

Parameterisation: per vertex, a softmax of logits over the slots of the artist's support
(slots with artist weight > 0; at most 4 joints): w_ik = m_ik exp(z_ik) / sum_k m_ik exp(z_ik).
Weights are >= 0 and sum to 1 for any logits, and z = log(artist weight) reproduces the
artist weights exactly. Slots outside the support stay exactly 0.
"""
from __future__ import annotations

import numpy as np

import drjit as dr
from ghum_dr.model_drjit import Float, TensorXf, UInt32

DIRECT = dr.ReduceMode.Direct


class SkinningWeights:
    """Trainable skinning weights of a (V, I) artist layout (``skin_joints`` fixed)."""

    def __init__(self, skin_joints: np.ndarray, artist_weights: np.ndarray):
        artist = np.asarray(artist_weights, np.float64)
        self.n_vertices, self.influences = artist.shape
        self.support = artist > 0
        if not self.support.any(axis=1).all():
            raise ValueError("every vertex needs at least one positive artist skinning weight.")
        self.skin_joints = np.asarray(skin_joints)
        self.artist = artist
        self.mask = Float(self.support.ravel().astype(np.float32))
        logits = np.where(self.support, np.log(np.where(self.support, artist, 1.0)), 0.0)
        self.logits = TensorXf(logits.astype(np.float32).ravel())

    @property
    def parameters(self) -> list:
        return [self.logits]

    def weights(self, logits: TensorXf | None = None) -> Float:
        """Flat (V*I) weights of ``logits`` (default: the current ones)."""
        z = (self.logits if logits is None else logits).array
        i = dr.arange(UInt32, dr.width(z))
        v = i // self.influences
        row_max = dr.zeros(Float, self.n_vertices)  # stabilised softmax: subtract a row max
        dr.scatter_reduce(dr.ReduceOp.Max, row_max, dr.detach(z), v)
        e = self.mask * dr.exp(z - dr.gather(Float, row_max, v))
        total = dr.zeros(Float, self.n_vertices)
        dr.scatter_reduce(dr.ReduceOp.Add, total, e, v)
        return e / dr.gather(Float, total, v, mode=DIRECT)

    def prior(self, weights: Float) -> Float:
        """Eq. (11) L^i: sum |w - w_artist|^2 / V."""
        d = weights - Float(self.artist.ravel().astype(np.float32))
        return dr.sum(d * d) / self.n_vertices


class SkinSmoothness:
    """Eq. (11) L^s: sum over edges and joints of |l_ij (w_i(joint) - w_j(joint))|^2 / V.

    Slots of neighbouring vertices may hold different joints, so each edge term compares
    the weight a joint has at i with the weight the *same* joint has at j (0 if j lacks it).
    """

    def __init__(self, skin_joints: np.ndarray, support: np.ndarray, edges_i, edges_j, edge_weights):
        joints = np.where(support, skin_joints, -1)
        n, slots = joints.shape
        a, b, w = [], [], []
        for src, dst in ((edges_i, edges_j), (edges_j, edges_i)):
            for k in range(slots):
                joint = joints[src, k]
                match = np.full(len(src), -1)
                for k2 in range(slots):
                    match = np.where((match < 0) & (joints[dst, k2] == joint) & (joint >= 0), dst * slots + k2, match)
                keep = joint >= 0
                # count each shared joint once (from the i side); j-only joints from the j side
                if src is edges_j:
                    keep &= match < 0
                a.append(src[keep] * slots + k), b.append(match[keep]), w.append(edge_weights[keep])
        a, b, w = np.concatenate(a), np.concatenate(b), np.concatenate(w)
        self.a = UInt32(a.astype(np.uint32))
        self.b = UInt32(np.maximum(b, 0).astype(np.uint32))
        self.has_b = Float((b >= 0).astype(np.float32))
        self.w2 = Float((w * w).astype(np.float32))
        self.n_vertices = n

    def __call__(self, weights: Float) -> Float:
        d = dr.gather(Float, weights, self.a, mode=DIRECT) - self.has_b * dr.gather(Float, weights, self.b, mode=DIRECT)
        return dr.sum(self.w2 * d * d) / self.n_vertices
