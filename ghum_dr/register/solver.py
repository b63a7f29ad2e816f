"""Conjugate gradients for the free-form stage's Gauss-Newton systems over the ACAP unknowns
``z = [A.ravel() (9V), X-bar.ravel() (3V)]`` (:mod:`ghum_dr.register.acap`).

Jacobi-preconditioned CG converges slowly on the smooth, whole-limb modes of these
systems: ACAP barely resists them (a single affine map costs nothing), and at the stiff
start of the annealing the GHUML system needed more than the 3000-iteration cap. A second,
coarse level handles them: the preconditioner adds Z E^-1 Z^T to Jacobi's, with Z the
per-bone affine maps of the rest shape blended by the skinning weights
(:func:`bone_affine_basis`) and E = Z^T H Z. From the truth of GHUML's noise-free s000_01
this took the first round from 3000 (capped) to 219 iterations.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla


def bone_affine_basis(skin_joints: np.ndarray, skin_weights: np.ndarray, x_ref: np.ndarray) -> sp.csr_matrix:
    """(12V, 12B) coarse basis Z over the ACAP unknowns: for each of the B bones that skin
    any vertex, 12 columns, an affine map (L (3, 3), t (3,)) of that bone alone, blended as
    linear blend skinning blends bones: column L_ij adds w_vb to A_v[i, j] and w_vb x_ref_v[j]
    to X-bar_v[i], column t_i adds w_vb to X-bar_v[i]. ``skin_joints`` / ``skin_weights``
    (V, I) as in :class:`~ghum_dr.register.articulation.Articulation`; ``x_ref`` (V, 3) the
    rest shape the maps act on (the ACAP reference), metres."""
    V, n_influence = skin_weights.shape
    vertex = np.repeat(np.arange(V), n_influence)
    bone, weight = skin_joints.ravel(), skin_weights.ravel()
    keep = weight > 0
    vertex, bone, weight = vertex[keep], bone[keep], weight[keep]
    rows, cols, values = [], [], []
    for i in range(3):
        for j in range(3):
            col = 12 * bone + 3 * i + j
            rows += [9 * vertex + 3 * i + j, 9 * V + 3 * vertex + i]
            cols += [col, col]
            values += [weight, weight * x_ref[vertex, j]]
        rows.append(9 * V + 3 * vertex + i)
        cols.append(12 * bone + 9 + i)
        values.append(weight)
    n_bones = int(skin_joints.max()) + 1
    Z = sp.csr_matrix((np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(12 * V, 12 * n_bones))
    used = np.flatnonzero(np.diff(Z.tocsc().indptr) > 0)
    return Z[:, used].tocsr()


def solve_spd(H, b: np.ndarray, rtol: float = 1e-4, maxiter: int = 3000,
              diagonal: np.ndarray | None = None, coarse: sp.spmatrix | None = None,
              coarse_matrix: np.ndarray | None = None) -> np.ndarray:
    """Solve the symmetric positive definite system ``H x = b`` (n, n; a sparse matrix, or a
    LinearOperator with its ``diagonal`` (n,)) by conjugate gradients to relative residual
    ``rtol``. The preconditioner is Jacobi, plus, with a ``coarse`` basis Z (n, m) sparse,
    the coarse-level correction Z E^-1 Z^T, E = Z^T H Z (m, m): ``coarse_matrix``, or
    computed here when H is a sparse matrix. On the GHUM ACAP system
    (162k unknowns, 3.6M non-zeros) SuperLU's direct solve takes ~40 s CPU. An inexact
    Gauss-Newton step is enough: the next round re-linearises (the closest points move
    anyway)."""
    d = H.diagonal() if diagonal is None else diagonal
    d = np.where(d > 0, d, 1.0)
    if coarse is None:
        M = spla.LinearOperator(H.shape, matvec=lambda v: v / d, dtype=np.float64)
    else:
        Z, E = coarse, coarse_matrix
        Zt = Z.T.tocsr()
        if E is None:
            E = (Zt @ (H @ Z)).toarray()
        # a tiny ridge keeps the factorisation alive for bones that skin only a few vertices
        identity = np.eye(len(E))
        E_inv = sla.cho_solve(sla.cho_factor(E + 1e-12 * np.abs(np.diag(E)).max() * identity), identity)
        M = spla.LinearOperator(H.shape, matvec=lambda v: v / d + Z @ (E_inv @ (Zt @ v)), dtype=np.float64)
    x, _ = spla.cg(H, b, rtol=rtol, maxiter=maxiter, M=M)
    return x
