"""Terms on a subject's rest skeleton c = C X-bar for rest-shape fusion (supplementary 1.1).

All of them act on the rest joint centres through the model's joint-centre regressor C
(J, V), so they are linear in the rest vertices X-bar (V, 3), flattened row-major to x (3V,):

- **Bone directions** (supp. eq. 8): with t_ia, t_ib two unit vectors orthogonal to the
  template's bone from joint i's parent p(i) to i,

      E_o(x) = 1/J sum_{i != root} ((c_i - c_p(i)) . t_ia)^2 + ((c_i - c_p(i)) . t_ib)^2

  zero when every rest bone points like the template's (the 'A' pose), whatever its length.
  It removes the null space of eq. 7 where a rest limb turns instead of its joint angle.
- **Hard constraints** h(x) = G x - h0 = 0: the root joint at the template's root joint
  (3 rows: removes the translation ambiguity), and left/right symmetric rest joints
  c_i = S c_m(i) with S = diag(-1, 1, 1) the mirror across the sagittal plane x = 0
  (3 rows per left/right pair, 1 row (x = 0) per midline joint other than the root). The
  pairing m(i) is ``model.skeleton.mirror`` (the skeleton table's ``mirror`` column).
- :class:`AugmentedLagrangian` enforces h = 0 on top of any Gauss-Newton system:
  L(x, lam) = E(x) + lam . h(x) + mu / 2 |h(x)|^2, multipliers lam <- lam + mu h after each
  inner solve; between solves of new systems (:meth:`AugmentedLagrangian.adapt`) mu is
  raised x10 when |h| did not fall by 4x and is still above a tolerance.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

MIRROR = np.array([-1.0, 1.0, 1.0])    # S: the sagittal mirror (model faces +Z, Y up, x left/right)


def _xyz(matrix: sp.spmatrix) -> sp.csr_matrix:
    """(R, V) map over vertices -> (3R, 3V) on row-major flattened (V, 3) coordinates."""
    return sp.kron(sp.csr_matrix(matrix), sp.identity(3), format="csr")


class RestSkeleton:
    """Eq. 8 and the hard constraints of a model's rest skeleton (see module docstring).

    regressor: (J, V) sparse joint-centre regressor C; template_joints: (J, 3) C of the
    template's mean rest shape (metres) — the reference bone directions and root position.
    """

    def __init__(self, skeleton, regressor: sp.spmatrix, template_joints: np.ndarray):
        self.skeleton = skeleton
        self.regressor = sp.csr_matrix(regressor)
        self.template_joints = np.asarray(template_joints, np.float64)
        J, V = self.regressor.shape
        self.n_vertices = V
        self._joints = _xyz(self.regressor)                          # (3J, 3V): x -> c
        self.bone_jacobian = self._bone_jacobian()                   # (2(J-1), 3V) constant
        self.constraint_matrix, self.constraint_target = self._constraints()

    @classmethod
    def of(cls, model, articulation=None) -> "RestSkeleton":
        """The rest skeleton terms of ``model`` (GHUM or GHUML)."""
        from ghum_dr.register.articulation import Articulation

        art = articulation or Articulation(model)
        return cls(model.skeleton, art.regressor, art.regressor @ np.asarray(model.rest_vertices, np.float64))

    def joints(self, rest: np.ndarray) -> np.ndarray:
        """(J, 3) rest joint centres C X-bar of rest vertices (V, 3)."""
        return self.regressor @ np.asarray(rest, np.float64)

    # -- eq. 8 ----------------------------------------------------------------------------
    def bone_residuals(self, rest: np.ndarray) -> np.ndarray:
        """(2(J-1),) residuals with ``bone_energy = sum(residuals ** 2)``."""
        return self.bone_jacobian @ np.asarray(rest, np.float64).ravel()

    def bone_energy(self, rest: np.ndarray) -> float:
        """E_o (m^2) of rest vertices (V, 3)."""
        return float(np.sum(self.bone_residuals(rest) ** 2))

    def bone_gradient(self, rest: np.ndarray) -> np.ndarray:
        """dE_o / d X-bar, (V, 3)."""
        return (2.0 * (self.bone_jacobian.T @ self.bone_residuals(rest))).reshape(-1, 3)

    def _bone_jacobian(self) -> sp.csr_matrix:
        parents = self.skeleton.parents
        child = np.flatnonzero(parents >= 0)
        bone = self.template_joints[child] - self.template_joints[parents[child]]
        direction = bone / np.linalg.norm(bone, axis=1, keepdims=True)
        t_a, t_b = _orthonormal_pair(direction)
        n, J = len(child), len(parents)
        # (2n, 3J): row 2k   = t_a . (c_child - c_parent), row 2k+1 = t_b . (...)
        rows = np.repeat(np.arange(2 * n), 6)
        cols, vals = [], []
        for k, (i, p) in enumerate(zip(child, parents[child])):
            for t in (t_a[k], t_b[k]):
                cols += [3 * i, 3 * i + 1, 3 * i + 2, 3 * p, 3 * p + 1, 3 * p + 2]
                vals += [*t, *(-t)]
        T = sp.csr_matrix((np.array(vals) / np.sqrt(J), (rows, np.array(cols))), shape=(2 * n, 3 * J))
        return (T @ self._joints).tocsr()

    # -- hard constraints -------------------------------------------------------------------
    def constraint_residuals(self, rest: np.ndarray) -> np.ndarray:
        """h(X-bar) (m,) metres: root offset from the template root, then symmetry rows."""
        return self.constraint_matrix @ np.asarray(rest, np.float64).ravel() - self.constraint_target

    def violation(self, rest: np.ndarray) -> dict:
        """Largest root offset and symmetry error of rest vertices (V, 3), metres."""
        c = self.joints(rest)
        mirror = self.skeleton.mirror
        return {"root_m": float(np.linalg.norm(c[0] - self.template_joints[0])),
                "symmetry_m": float(np.linalg.norm(c - c[mirror] * MIRROR, axis=1).max())}

    def _constraints(self) -> tuple[sp.csr_matrix, np.ndarray]:
        J = self.regressor.shape[0]
        mirror = self.skeleton.mirror
        E = sp.identity(3 * J, format="csr")
        rows = [E[0:3]]                                             # root: c_0 = template root
        target = [self.template_joints[0]]
        flip = sp.diags(MIRROR)
        for i in range(1, J):
            m = mirror[i]
            if m == i:                                              # midline: x = 0
                rows.append(E[3 * i:3 * i + 1])
                target.append(np.zeros(1))
            elif i < m:                                             # c_i - S c_m = 0
                rows.append(E[3 * i:3 * i + 3] - flip @ E[3 * m:3 * m + 3])
                target.append(np.zeros(3))
        G = (sp.vstack(rows) @ self._joints).tocsr()
        return G, np.concatenate(target)


def _orthonormal_pair(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) unit vectors -> two (n, 3) unit vectors orthogonal to them and each other."""
    helper = np.where(np.abs(direction[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t_a = np.cross(direction, helper)
    t_a /= np.linalg.norm(t_a, axis=1, keepdims=True)
    return t_a, np.cross(direction, t_a)


class AugmentedLagrangian:
    """Linear equality constraints G x = h0 added to Gauss-Newton systems (see module docstring).

    G: (m, n) sparse, h0: (m,). penalty: initial mu, in the units of the energy per m^2.
    tolerance: |h| (metres) below which mu is no longer raised.
    """

    def __init__(self, G: sp.spmatrix, h0: np.ndarray, penalty: float, growth: float = 10.0,
                 tolerance: float = 1e-7):
        self.G = sp.csr_matrix(G)
        self.h0 = np.asarray(h0, np.float64)
        self.multipliers = np.zeros(len(self.h0))
        self.penalty = float(penalty)
        self.growth, self.tolerance = growth, tolerance
        self._last_norm = np.inf

    def residuals(self, x: np.ndarray) -> np.ndarray:
        return self.G @ x - self.h0

    def value(self, x: np.ndarray) -> float:
        """lam . h + mu / 2 |h|^2."""
        h = self.residuals(x)
        return float(self.multipliers @ h + 0.5 * self.penalty * h @ h)

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """d value / dx = G^T (lam + mu h), to add to a Gauss-Newton system's gradient."""
        return self.G.T @ (self.multipliers + self.penalty * self.residuals(x))

    def hessian(self) -> sp.csr_matrix:
        """mu G^T G (constant), to add to a Gauss-Newton system's Hessian."""
        return (self.penalty * (self.G.T @ self.G)).tocsr()

    def update(self, x: np.ndarray) -> float:
        """After an inner solve: lam <- lam + mu h(x). Returns |h(x)| (metres)."""
        h = self.residuals(x)
        self.multipliers = self.multipliers + self.penalty * h
        return float(np.linalg.norm(h))

    def adapt(self, norm: float) -> None:
        """Before a new system is factorised: mu *= growth when |h| = ``norm`` fell by less
        than 4x since the last call and is above the tolerance."""
        if norm > self.tolerance and norm > 0.25 * self._last_norm:
            self.penalty *= self.growth
        self._last_norm = norm
