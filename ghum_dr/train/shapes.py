"""Training data for the shape and expression VAEs, in a model's topology (flat (M, 3N), m).

- Body: rest shapes (A-pose) of MakeHuman bodies from
  :func:`ghum_dr.template.population.sample_population` (train and test draws use
  different seeds), and their mirror images.
- Face: random sparse combinations of MakeHuman's face units (as the template's expression
  basis uses), on the model's face region.
GHUML meshes are carried from GHUM through the asset's surface correspondence.
"""
from __future__ import annotations

import functools

import numpy as np

from ghum_dr.template import bases, makehuman as mh, population
from ghum_dr.template.mesh import ghum_mesh


def to_model_topology(model, ghum_meshes: np.ndarray) -> np.ndarray:
    """(M, 13524, 3) GHUM-topology meshes -> (M, V, 3) in ``model``'s topology."""
    if model.family != "ghuml":
        return ghum_meshes
    a = model.arrays
    triangles = _ghum_triangles()
    corners = triangles[a["correspondence_triangle"]]
    return np.einsum("vk,mvkc->mvc", a["correspondence_barycentric"], ghum_meshes[:, corners])


@functools.lru_cache(maxsize=1)
def _ghum_triangles() -> np.ndarray:
    from ghum_dr.model_drjit import load
    return load("ghum-artist").faces


def body_shapes(model, n: int, seed: int, mirror: bool = True) -> np.ndarray:
    """(M, 3V) rest shapes of ``n`` sampled bodies (2n with mirror images), metres."""
    mesh = ghum_mesh()
    bodies = population.population_vertices(population.sample_population(n, seed=seed))[:, mesh.source]
    if mirror:
        bodies = bases.mirror_population(bodies, mesh.mirror)
    return to_model_topology(model, bodies).reshape(len(bodies), -1)


def face_units(model) -> np.ndarray:
    """(U, 3Vf) face-unit offsets on ``model``'s face region (``expression_vertices``), m."""
    mesh = ghum_mesh()
    names = [n for n in mh.face_unit_names() if not n.startswith(bases.EXCLUDED_FACE_UNITS)]
    units = np.stack([mh.face_unit(n)[mesh.source] * mh.DECIMETRE for n in names])
    units = to_model_topology(model, units)
    return units[:, model.arrays["expression_vertices"]].reshape(len(units), -1)


def expressions(model, n: int, seed: int) -> np.ndarray:
    """(n, 3Vf) random face-unit combinations (sparse activations in [0, 1]), metres."""
    units = face_units(model)
    return bases.sample_face_unit_weights(len(units), n, seed) @ units
