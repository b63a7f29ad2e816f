"""Closest points between a scan and a triangle mesh, from spatial indices.

``closest_on_mesh`` finds, for many query points, the closest point on a triangle mesh:
the candidates are the triangles around the nearest vertex (cKDTree over the vertices)
and the ``k`` triangles with the nearest centroids (cKDTree over the centroids), and :func:`ghum_dr.template.mesh.closest_on_triangles` gives the
exact closest point on each candidate. On meshes with well-shaped triangles (the templates)
the true closest triangle is among them unless the query is far from the surface compared
to the edge length, where the error is second order.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from ghum_dr.template.mesh import closest_on_triangles


@dataclasses.dataclass
class SurfaceHits:
    """Closest points on a mesh: triangles (N,) ids, bary (N, 3), points (N, 3), normals
    (N, 3) unit interpolated vertex normals, distance (N,) metres."""

    triangles: np.ndarray
    bary: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    distance: np.ndarray


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals of a triangle mesh (zero for lone vertices)."""
    tri = vertices[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(vertices)
    for c in range(3):
        np.add.at(n, faces[:, c], face_n)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(norm > 0, norm, 1)


def vertex_triangles(faces: np.ndarray, n_vertices: int, max_degree: int = 8) -> np.ndarray:
    """(V, max_degree) triangles around each vertex, padded with the vertex's first triangle."""
    order = np.argsort(faces.ravel(), kind="stable")
    vert = faces.ravel()[order]
    tri = order // 3
    start = np.searchsorted(vert, np.arange(n_vertices))
    count = np.bincount(vert, minlength=n_vertices)
    slot = np.arange(len(vert)) - start[vert]
    table = np.full((n_vertices, max_degree), -1)
    keep = slot < max_degree
    table[vert[keep], slot[keep]] = tri[keep]
    first = np.where(count > 0, table[:, 0], 0)
    return np.where(table < 0, first[:, None], table)


class MeshIndex:
    """Closest-point queries against one mesh topology whose vertices move between queries."""

    def __init__(self, faces: np.ndarray, n_vertices: int, k: int = 6):
        self.faces = np.asarray(faces, np.int64)
        self.around = vertex_triangles(self.faces, n_vertices)
        self.k = k

    def query(self, points: np.ndarray, vertices: np.ndarray, chunk: int = 20000) -> SurfaceHits:
        """Closest points on the mesh with ``vertices`` (V, 3) to ``points`` (N, 3)."""
        tree = cKDTree(vertices)
        centroids = cKDTree(vertices[self.faces].mean(1))
        normals = vertex_normals(vertices, self.faces)
        out = [self._query_chunk(points[s:s + chunk], vertices, normals, tree, centroids)
               for s in range(0, len(points), chunk)]
        return SurfaceHits(*(np.concatenate([o[i] for o in out]) for i in range(5)))

    def _query_chunk(self, p, vertices, normals, tree, centroids):
        _, near = tree.query(p, k=1)
        _, near_tri = centroids.query(p, k=self.k)
        cand = np.concatenate([self.around[near], near_tri.reshape(len(p), -1)], axis=1)
        corners = vertices[self.faces[cand]]                               # (n, c, 3, 3)
        bary = closest_on_triangles(p[:, None], corners[..., 0, :], corners[..., 1, :], corners[..., 2, :])
        closest = np.einsum("nck,nckd->ncd", bary, corners)
        d2 = ((closest - p[:, None]) ** 2).sum(-1)
        best = np.argmin(d2, axis=1)
        rows = np.arange(len(p))
        tri, b = cand[rows, best], bary[rows, best]
        n = np.einsum("nk,nkd->nd", b, normals[self.faces[tri]])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return tri, b, closest[rows, best], n, np.sqrt(d2[rows, best])
