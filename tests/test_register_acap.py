"""ACAP shape prior (supplementary eqs. 4-6): zero for similarities, positive otherwise, exact gradients."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ghum_dr.register.acap import ACAP, detached_vertices, mesh_edges, template_edges, tether_edges


@pytest.fixture(scope="module")
def grid():
    """A small bumpy quad grid (5 x 4 vertices)."""
    u, v = np.meshgrid(np.linspace(0, 0.4, 5), np.linspace(0, 0.3, 4))
    x0 = np.stack([u.ravel(), v.ravel(), 0.05 * np.sin(7 * u.ravel()) * np.cos(5 * v.ravel())], 1)
    quads = [[r * 5 + c, r * 5 + c + 1, (r + 1) * 5 + c + 1, (r + 1) * 5 + c] for r in range(3) for c in range(4)]
    return x0, mesh_edges(np.array(quads))


def similarity_state(acap, x0, scale=1.3, seed=0):
    R = Rotation.random(random_state=seed).as_matrix()
    A = np.broadcast_to(scale * R, (len(x0), 3, 3))
    x = x0 @ (scale * R).T + [0.1, -0.2, 0.3]
    return np.concatenate([A.ravel(), x.ravel()])


def test_edges_of_quads_and_triangles():
    e = mesh_edges(np.array([[0, 1, 2, 3], [2, 1, 4, -1]]))
    assert {tuple(p) for p in e} == {(0, 1), (1, 2), (2, 3), (0, 3), (1, 4), (2, 4)}


def test_tethers_tie_a_detached_component_to_the_main_surface(grid):
    """A triangle floating over the grid (an eyeball over its socket) is a free rigid body
    under the polygon edges alone; the tethers make moving it against the grid cost ACAP
    energy, while a similarity of everything still costs none."""
    x0, _ = grid
    quads = np.array([[r * 5 + c, r * 5 + c + 1, (r + 1) * 5 + c + 1, (r + 1) * 5 + c]
                      for r in range(3) for c in range(4)])
    floating = np.array([[0.15, 0.1, 0.08], [0.25, 0.1, 0.08], [0.2, 0.2, 0.08]])
    x = np.concatenate([x0, floating])
    faces = np.concatenate([np.concatenate([quads[:, :3], quads[:, [0, 2, 3]]]), [[20, 21, 22]]])
    polygons = np.concatenate([quads, [[20, 21, 22, -1]]])
    assert np.flatnonzero(detached_vertices(faces, len(x))).tolist() == [20, 21, 22]
    tethers = tether_edges(x, faces, k=2)
    assert len(tethers) == 6 and (tethers[:, 1] >= 20).all() and (tethers[:, 0] < 20).all()
    nearest = np.argsort(np.linalg.norm(x0 - floating[0], axis=1))[:2]
    assert set(tethers[tethers[:, 1] == 20, 0]) == set(nearest)
    assert tether_edges(x0, np.concatenate([quads[:, :3], quads[:, [0, 2, 3]]])).shape == (0, 2)

    slid = x.copy()
    slid[20:] += [0.01, 0.0, 0.0]                     # the component slides, its maps stay identity
    state = np.concatenate([np.tile(np.eye(3), (len(x), 1, 1)).ravel(), slid.ravel()])
    assert ACAP(x, mesh_edges(polygons)).energy(state) < 1e-20
    tethered = ACAP(x, template_edges(x, faces, polygons))
    assert tethered.energy(state) > 1e-5
    assert tethered.energy(similarity_state(tethered, x, 1.2)) < 1e-20


def test_zero_for_rigid_and_conformal(grid):
    x0, edges = grid
    acap = ACAP(x0, edges, weights=(1.0, 10.0, 1.0))
    assert acap.energy(ACAP.identity(x0)) == pytest.approx(0.0, abs=1e-20)
    for scale in (1.0, 0.7, 1.5):
        assert acap.energy(similarity_state(acap, x0, scale)) < 1e-20


@pytest.mark.parametrize("which", ["stretch", "shear", "bend", "noise"])
def test_positive_otherwise(grid, which):
    x0, edges = grid
    acap = ACAP(x0, edges)
    A = np.tile(np.eye(3), (len(x0), 1, 1))
    x = x0.copy()
    if which == "stretch":   # anisotropic scale: E6 > 0 even though E4 = E5 = 0
        S = np.diag([1.3, 1.0, 1.0])
        A, x = np.broadcast_to(S, A.shape), x0 @ S.T
        assert ACAP(x0, edges, weights=(1, 1, 0)).energy(np.concatenate([A.ravel(), x.ravel()])) < 1e-20
    elif which == "shear":
        S = np.array([[1, 0.4, 0], [0, 1, 0], [0, 0, 1.0]])
        A, x = np.broadcast_to(S, A.shape), x0 @ S.T
    elif which == "bend":    # positions move, maps stay identity: E5 > 0
        x = x0 + [0, 0, 1] * (x0[:, :1] ** 2)
    else:
        x = x0 + np.random.default_rng(0).normal(scale=0.01, size=x0.shape)
    assert acap.energy(np.concatenate([np.ravel(A), x.ravel()])) > 1e-6


def test_gradient_matches_finite_differences(grid):
    x0, edges = grid
    acap = ACAP(x0, edges, weights=(0.5, 2.0, 3.0))
    rng = np.random.default_rng(3)
    z = similarity_state(acap, x0, 1.1) + rng.normal(scale=0.05, size=acap.n_unknowns)
    g = acap.gradient(z)
    h = 1e-6
    for k in rng.choice(acap.n_unknowns, 40, replace=False):
        dz = np.zeros_like(z)
        dz[k] = h
        fd = (acap.energy(z + dz) - acap.energy(z - dz)) / (2 * h)
        assert fd == pytest.approx(g[k], rel=1e-5, abs=1e-8)


def test_jacobian_matches_finite_differences(grid):
    x0, edges = grid
    acap = ACAP(x0, edges, weights=(0.5, 2.0, 3.0))
    z = ACAP.identity(x0) + np.random.default_rng(4).normal(scale=0.1, size=acap.n_unknowns)
    J = acap.jacobian(z).toarray()
    h = 1e-6
    for k in range(0, acap.n_unknowns, 7):
        dz = np.zeros_like(z)
        dz[k] = h
        fd = (acap.residuals(z + dz) - acap.residuals(z - dz)) / (2 * h)
        np.testing.assert_allclose(J[:, k], fd, atol=1e-7)
