"""Training losses of sec. 3 (eqs. 4, 8-12) on Dr.Jit tensors.

Meshes are TensorXf (B, 3N) (or flat Float) in metres, vertex-major (x, y, z per vertex).
Normalisations (so weights in the configs are scale-free): eq. 4 is the mean over the
vertices the data filter keeps; eqs. 8-10 and 12 are sums over vertices / edges divided
by the batch size and vertex count; eq. 11 by the vertex count.
"""
from __future__ import annotations

import numpy as np

import drjit as dr
from ghum_dr.model_drjit import Array3f, Float, TensorXf, UInt32

EPS = 1e-12  # inside sqrt: keeps the gradient of |d| finite at d = 0
DIRECT = dr.ReduceMode.Direct


def _flat(x) -> Float:
    return x.array if isinstance(x, TensorXf) else x


def _vertex_norms(diff: Float) -> Float:
    n = dr.width(diff) // 3
    i = dr.arange(UInt32, n)
    d = dr.gather(Array3f, diff, i, mode=DIRECT)
    return dr.sqrt(dr.squared_norm(d) + EPS)


def vertex_error(pred, target, mask=None) -> Float:
    """Eq. (4): mean per-vertex Euclidean distance |F_i (x_i - x*_i)| (metres).

    mask: (B*N,) Float of 0/1 filter values (None = all vertices); the mean is over the
    kept vertices of the whole batch.
    """
    norms = _vertex_norms(_flat(pred) - _flat(target))
    if mask is None:
        return dr.sum(norms) / dr.width(norms)
    return dr.sum(norms * mask) / dr.maximum(dr.sum(mask), 1.0)


def squared_magnitude(offsets, batch: int, n_vertices: int) -> Float:
    """Eq. (8) L_p: sum |D|^2 / (B N)."""
    x = _flat(offsets)
    return dr.sum(x * x) / (batch * n_vertices)


def outside_filter(offsets, mask, batch: int, n_vertices: int) -> Float:
    """Eq. (10) L_f: |F D - D|^2 / (B N) -- correctives outside the data's region."""
    x = _flat(offsets)
    n = dr.width(x) // 3
    i = dr.arange(UInt32, dr.width(x))
    keep = dr.gather(Float, mask, i // 3) if dr.width(mask) == n else mask
    r = (1.0 - keep) * x
    return dr.sum(r * r) / (batch * n_vertices)


class EdgeSmoothness:
    """sum_i sum_{j in N(i)} |l_ij (y_i - y_j)|^2 for per-vertex vectors y (eqs. 9, 12).

    Edges and cotangent weights come from the rest mesh; weights are normalised to mean
    |l| = 1, and each undirected edge appears once (the paper's double sum counts it twice;
    the factor 2 is absorbed in the loss weight).
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray):
        i, j, w = cotangent_edges(vertices, triangles)
        self.n_vertices = len(vertices)
        self.i, self.j = UInt32(i.astype(np.uint32)), UInt32(j.astype(np.uint32))
        self.w2 = Float((w * w).astype(np.float32))
        self.n_edges = len(i)

    def __call__(self, values, batch: int) -> Float:
        """values: (B, 3N) tensor or flat; returns the sum divided by (B N)."""
        x = _flat(values)
        e = dr.arange(UInt32, batch * self.n_edges)
        b, k = e // self.n_edges, e % self.n_edges
        a = dr.gather(Array3f, x, b * self.n_vertices + dr.gather(UInt32, self.i, k), mode=DIRECT)
        c = dr.gather(Array3f, x, b * self.n_vertices + dr.gather(UInt32, self.j, k), mode=DIRECT)
        return dr.sum(dr.gather(Float, self.w2, k) * dr.squared_norm(a - c)) / (batch * self.n_vertices)


def cotangent_edges(vertices: np.ndarray, triangles: np.ndarray):
    """Undirected edges (i, j) with i < j and |cotangent Laplacian weight|
    (cot alpha + cot beta) / 2, normalised to mean 1. Degenerate angles are clipped."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64)
    rows, cols, vals = [], [], []
    for k in range(3):
        a, b, c = t[:, k], t[:, (k + 1) % 3], t[:, (k + 2) % 3]
        u, w = v[b] - v[a], v[c] - v[a]
        cot = np.einsum("ij,ij->i", u, w) / np.maximum(np.linalg.norm(np.cross(u, w), axis=1), 1e-12)
        rows.append(np.minimum(b, c)), cols.append(np.maximum(b, c)), vals.append(0.5 * np.clip(cot, -10, 10))
    rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    key = rows * len(v) + cols
    unique, inverse = np.unique(key, return_inverse=True)
    weight = np.zeros(len(unique))
    np.add.at(weight, inverse, vals)
    weight = np.abs(weight)
    weight /= max(weight.mean(), 1e-12)
    return unique // len(v), unique % len(v), weight


def l1(x) -> Float:
    """sum |x| (sparsity, e.g. the PSD output layer and the joint-regressor correction)."""
    return dr.sum(dr.abs(_flat(x)))
