"""The free-form stage's linear solver (:mod:`ghum_dr.register.solver`): conjugate gradients
with a Jacobi + coarse-level preconditioner, and the per-bone affine coarse basis."""
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial.transform import Rotation

from ghum_dr.register.acap import ACAP
from ghum_dr.register.solver import bone_affine_basis, solve_spd


def test_solve_spd_matches_a_direct_solve(rng):
    n = 600
    A = sp.random(n, n, density=0.01, random_state=1) + sp.eye(n)
    H = (A.T @ A + 1e-3 * sp.eye(n)).tocsr()
    b = rng.normal(size=n)
    direct = spla.spsolve(H.tocsc(), b)
    np.testing.assert_allclose(solve_spd(H, b, rtol=1e-10), direct, rtol=1e-6, atol=1e-8)
    operator = spla.aslinearoperator(H)
    np.testing.assert_allclose(solve_spd(operator, b, rtol=1e-10, diagonal=H.diagonal()), direct, rtol=1e-6, atol=1e-8)
    Z = sp.random(n, 12, density=0.2, random_state=5, format="csr")
    np.testing.assert_allclose(solve_spd(H, b, rtol=1e-10, coarse=Z), direct, rtol=1e-6, atol=1e-8)
    E = (Z.T @ (H @ Z)).toarray()
    np.testing.assert_allclose(solve_spd(operator, b, rtol=1e-10, diagonal=H.diagonal(), coarse=Z, coarse_matrix=E),
                               direct, rtol=1e-6, atol=1e-8)


def test_coarse_level_removes_the_soft_modes(rng):
    """A system that is soft (eigenvalues 1e-6 to 1e-2) along 40 directions Z and well
    conditioned elsewhere: Jacobi-CG has not resolved the soft components after 20
    iterations, the coarse level solves them exactly, so the two-level solve is accurate."""
    n, k = 200, 40
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    eigenvalues = np.concatenate([np.logspace(-6, -2, k), rng.uniform(1, 10, n - k)])
    H = sp.csr_matrix(Q @ np.diag(eigenvalues) @ Q.T)
    Z = sp.csr_matrix(Q[:, :k])
    b = rng.normal(size=n)
    exact = Q @ ((Q.T @ b) / eigenvalues)
    jacobi = solve_spd(H, b, rtol=1e-12, maxiter=20)
    two_level = solve_spd(H, b, rtol=1e-12, maxiter=20, coarse=Z)
    error = lambda x: np.linalg.norm(x - exact) / np.linalg.norm(exact)
    assert error(two_level) < 1e-6
    assert error(jacobi) > 1e-2


def _skinning(rng, V=60, bones=7, influences=3):
    """Random skinning over ``bones`` bones of which bone 4 skins nothing."""
    used = np.array([b for b in range(bones) if b != 4])
    joints = np.stack([rng.choice(used, influences, replace=False) for _ in range(V)])
    weights = rng.dirichlet(np.ones(influences), size=V)
    weights[:5, -1] = 0.0                       # zero weights add nothing
    weights /= weights.sum(1, keepdims=True)
    return joints, weights, len(used)


def _chain(V):
    return np.array([[i, i + 1] for i in range(V - 1)])


def test_bone_affine_basis_drops_unused_bones_and_blends_one_bone(rng):
    joints, weights, n_used = _skinning(rng)
    x = rng.normal(size=(len(joints), 3))
    Z = bone_affine_basis(joints, weights, x)
    assert Z.shape == (12 * len(x), 12 * n_used)
    # bone 0's translation along y moves each vertex by its skin weight on bone 0, and only in y
    move = np.asarray(Z[:, 9 + 1].todense()).ravel()
    A, X_bar = ACAP(x, _chain(len(x))).split(move)
    w0 = np.where(joints == 0, weights, 0).sum(1)
    np.testing.assert_allclose(X_bar[:, 1], w0)
    assert np.abs(X_bar[:, [0, 2]]).max() == 0 and np.abs(A).max() == 0


def test_bone_affine_basis_spans_a_global_similarity(rng):
    """The same map on every bone is a global map (the weights sum to 1): A_v = L and
    X-bar_v = L x_v + t, which ACAP does not penalise when L is a similarity."""
    joints, weights, n_used = _skinning(rng)
    x = rng.normal(size=(len(joints), 3))
    Z = bone_affine_basis(joints, weights, x)
    L = 1.2 * Rotation.random(random_state=3).as_matrix()
    t = np.array([0.1, -0.2, 0.3])
    z = Z @ np.tile(np.concatenate([L.ravel(), t]), n_used)
    acap = ACAP(x, _chain(len(x)))
    A, X_bar = acap.split(z)
    np.testing.assert_allclose(A, np.broadcast_to(L, A.shape), atol=1e-12)
    np.testing.assert_allclose(X_bar, x @ L.T + t, atol=1e-12)
    assert acap.energy(z) < 1e-20
