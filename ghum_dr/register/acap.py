"""The as-conformal-as-possible (ACAP) shape prior (supplementary eqs. 4-6).

Each vertex i of the template (rest positions ``x0`` (V, 3)) carries a local affine map
(A_i, b_i) with the deformed rest vertex ``x_i = A_i x0_i + b_i``. The unknowns here are
``A`` (V, 3, 3) and the deformed positions ``x`` (V, 3) (b_i follows from them):

    E4 = sum_i sum_{j in N(i)} ||A_i - A_j||_F^2                              smooth maps
    E5 = sum_i sum_{j in N(i)} ||A_i (x0_i - x0_j) - (x_i - x_j)||^2           maps explain edges
    E6 = sum_i sum_{c=0..2} (A_ic . A_ik)^2 + (|A_ic|^2 - |A_ik|^2)^2,  k=(c+1)%3   conformal

(A_ic is column c of A_i.) E = w4 E4 + w5 E5 + w6 E6 is zero exactly for a similarity
transform of the whole template (x = s R x0 + b with A_i = s R) and positive otherwise.
Everything is written as residual vectors with sparse Jacobians for Gauss-Newton: the
unknown vector is ``[A.ravel() (9V, row-major), x.ravel() (3V)]``.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) unique undirected edges (i < j) of polygons (F, k), -1 padded quads allowed."""
    faces = np.asarray(faces)
    pairs = []
    for c in range(faces.shape[1]):
        a, b = faces[:, c], faces[:, (c + 1) % faces.shape[1]]
        if faces.shape[1] == 4 and c >= 2:  # padded triangles close on corner 2 -> 0
            b = np.where(b < 0, faces[:, 0], b)
        pairs.append(np.stack([a, b], 1))
    pairs = np.concatenate(pairs)
    pairs = pairs[(pairs >= 0).all(1) & (pairs[:, 0] != pairs[:, 1])]
    return np.unique(np.sort(pairs, axis=1), axis=0)


def detached_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(V,) bool: the vertices off the mesh's largest connected component (the templates'
    eyeballs)."""
    faces = np.asarray(faces)
    graph = sp.coo_matrix((np.ones(faces.size), (faces.ravel(), np.roll(faces, 1, 1).ravel())),
                          shape=(n_vertices, n_vertices))
    _, component = connected_components(graph, directed=False)
    return component != np.bincount(component).argmax()


def tether_edges(template: np.ndarray, faces: np.ndarray, k: int = 3) -> np.ndarray:
    """(E, 2) edges (i < j) joining each vertex off the main surface (an eyeball, see
    :func:`detached_vertices`) to its ``k`` nearest main-surface vertices in ``template``
    (V, 3). With them the ACAP energy carries the head's deformation into the eyeballs:
    over mesh edges alone an eyeball is a free rigid body, and a sphere slides along its
    own surface at no ICP cost (4-6 mm eyeball drift in world registrations, session 14)."""
    template = np.asarray(template, np.float64)
    detached = detached_vertices(faces, len(template))
    if not detached.any():
        return np.zeros((0, 2), np.int64)
    main = np.flatnonzero(~detached)
    _, nearest = cKDTree(template[main]).query(template[detached], k=k)
    pairs = np.stack([np.repeat(np.flatnonzero(detached), k), main[np.asarray(nearest).reshape(-1)]], 1)
    return np.unique(np.sort(pairs, axis=1), axis=0)


def template_edges(template: np.ndarray, faces: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """(E, 2) the ACAP graph of a template: its polygon edges (``quads``) and the tethers
    of its detached components (:func:`tether_edges`; ``faces`` the triangles)."""
    return np.unique(np.concatenate([mesh_edges(quads), tether_edges(template, faces)]), axis=0)


class ACAP:
    """ACAP energy on a template; ``weights`` = (w4, w5, w6).

    template: (V, 3) rest positions x0 (metres). edges: (E, 2) undirected edges; every edge
    counts in both directions (i -> j and j -> i), as in the sums over N(i).
    """

    def __init__(self, template: np.ndarray, edges: np.ndarray, weights=(1.0, 1.0, 1.0)):
        self.x0 = np.asarray(template, np.float64)
        edges = np.asarray(edges, np.int64)
        self.directed = np.concatenate([edges, edges[:, ::-1]])  # (2E, 2) i -> j
        self.weights = tuple(float(w) for w in weights)
        self.n_vertices = len(self.x0)
        self._linear = self._linear_jacobian()

    @property
    def n_unknowns(self) -> int:
        return 12 * self.n_vertices

    @staticmethod
    def identity(x: np.ndarray) -> np.ndarray:
        """Unknown vector with A_i = I at positions ``x`` (V, 3)."""
        V = len(x)
        return np.concatenate([np.tile(np.eye(3).ravel(), V), np.asarray(x, np.float64).ravel()])

    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unknown vector -> A (V, 3, 3), x (V, 3)."""
        V = self.n_vertices
        return z[:9 * V].reshape(V, 3, 3), z[9 * V:].reshape(V, 3)

    # -- residuals -----------------------------------------------------------------
    def residuals(self, z: np.ndarray) -> np.ndarray:
        """All residuals, weighted so that ``E = sum(residuals ** 2)``."""
        A, x = self.split(z)
        i, j = self.directed[:, 0], self.directed[:, 1]
        w4, w5, w6 = np.sqrt(self.weights)
        r4 = (A[i] - A[j]).reshape(-1)
        r5 = (np.einsum("eab,eb->ea", A[i], self.x0[i] - self.x0[j]) - (x[i] - x[j])).reshape(-1)
        return np.concatenate([w4 * r4, w5 * r5, w6 * self._conformal(A)])

    def energy(self, z: np.ndarray) -> float:
        return float(np.sum(self.residuals(z) ** 2))

    def jacobian(self, z: np.ndarray) -> sp.csr_matrix:
        """Sparse Jacobian of :meth:`residuals` w.r.t. the unknown vector (rows, 12V)."""
        A, _ = self.split(z)
        return sp.vstack([self._linear, np.sqrt(self.weights[2]) * self._conformal_jacobian(A)]).tocsr()

    def gradient(self, z: np.ndarray) -> np.ndarray:
        """dE/dz (12V,)."""
        return 2.0 * (self.jacobian(z).T @ self.residuals(z))

    # -- pieces --------------------------------------------------------------------
    @staticmethod
    def _conformal(A: np.ndarray) -> np.ndarray:
        cols = np.swapaxes(A, 1, 2)                     # (V, 3 columns, 3)
        nxt = cols[:, [1, 2, 0]]
        dot = np.einsum("vca,vca->vc", cols, nxt)
        diff = np.einsum("vca,vca->vc", cols, cols) - np.einsum("vca,vca->vc", nxt, nxt)
        return np.concatenate([dot.ravel(), diff.ravel()])

    def _conformal_jacobian(self, A: np.ndarray) -> sp.csr_matrix:
        V = self.n_vertices
        v = np.arange(V)[:, None, None]
        c = np.arange(3)[None, :, None]
        k = (c + 1) % 3
        r = np.arange(3)[None, None, :]
        col_c = v * 9 + r * 3 + c                       # index of A[v, r, c]
        col_k = v * 9 + r * 3 + k
        Ac = np.swapaxes(A, 1, 2)                       # Ac[v, c, r] = A[v, r, c]
        Ak = Ac[:, [1, 2, 0]]
        row_dot = np.broadcast_to(v * 3 + c, col_c.shape)
        row_diff = row_dot + 3 * V
        rows = np.concatenate([row_dot, row_dot, row_diff, row_diff], axis=None)
        cols = np.concatenate([col_c, col_k, col_c, col_k], axis=None)
        vals = np.concatenate([Ak, Ac, 2 * Ac, -2 * Ak], axis=None)
        return sp.csr_matrix((vals, (rows, cols)), shape=(6 * V, 12 * V))

    def _linear_jacobian(self) -> sp.csr_matrix:
        """Jacobian of the (constant-Jacobian) E4 and E5 residuals."""
        V, (i, j) = self.n_vertices, self.directed.T
        n = len(i)
        w4, w5 = np.sqrt(self.weights[:2])
        e = np.arange(n)
        # E4: rows (edge, 9 entries): +1 at A_i, -1 at A_j
        m = np.arange(9)
        rows4 = (e[:, None] * 9 + m).ravel()
        J4 = sp.csr_matrix((np.concatenate([np.full(9 * n, w4), np.full(9 * n, -w4)]),
                            (np.concatenate([rows4, rows4]),
                             np.concatenate([(i[:, None] * 9 + m).ravel(), (j[:, None] * 9 + m).ravel()]))),
                           shape=(9 * n, 12 * V))
        # E5: row (edge, a) = sum_b A_i[a, b] d_b - x_i[a] + x_j[a]
        d = self.x0[i] - self.x0[j]
        a = np.arange(3)
        rows_ab = np.broadcast_to((e[:, None, None] * 3 + a[None, :, None]), (n, 3, 3))
        cols_ab = i[:, None, None] * 9 + a[None, :, None] * 3 + a[None, None, :]
        vals_ab = np.broadcast_to(d[:, None, :], (n, 3, 3))
        rows_x = (e[:, None] * 3 + a).ravel()
        J5 = sp.csr_matrix((np.concatenate([w5 * vals_ab.ravel(), np.full(3 * n, -w5), np.full(3 * n, w5)]),
                            (np.concatenate([rows_ab.ravel(), rows_x, rows_x]),
                             np.concatenate([cols_ab.ravel(), 9 * V + (i[:, None] * 3 + a).ravel(),
                                             9 * V + (j[:, None] * 3 + a).ravel()]))),
                           shape=(3 * n, 12 * V))
        return sp.vstack([J4, J5]).tocsr()
