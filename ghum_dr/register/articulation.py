"""Articulating a free rest shape with the template skeleton and artist skinning (numpy).

Registration deforms the rest shape vertex by vertex, so it cannot use the model's shape
space; this module poses any rest shape ``rest`` (V, 3) with the model's joint-centre
regressor (c = C rest), forward kinematics and linear blend skinning — the same eqs. (1)-(3)
as :mod:`ghum_dr.model_drjit` (checked against it in the tests) — and gives the analytic
Jacobians Gauss-Newton needs:

- d posed vertices / d (theta, translation): (V, 3, n_dofs + 3). A rotation DOF of joint j
  turns everything skinned to j's subtree about the world axis u_k through the joint:
  d x / d theta_k = u_k x (x - p_j), weighted by the skin weights of the subtree.
- for fixed pose and joint centres, posed vertices are affine in the rest vertices:
  x*_i = M_i x_i + o_i with M_i = sum_k w_ik R_k (:meth:`Articulation.linear_map`);
- the joint centres c = C rest move the bones too: at fixed pose the bones' skinning
  translations are linear in them (:meth:`Articulation.translation_map`), so the whole map
  rest -> posed is affine.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from ghum_dr.kinematics import axis_rotation, forward_kinematics


@dataclasses.dataclass
class Posed:
    """A posed rest shape: vertices (V, 3), joints (J, 3) world positions, rotations (J, 3, 3)
    world joint rotations, centres (J, 3) rest joint centres, theta (n_dofs,), translation (3,)."""

    vertices: np.ndarray
    joints: np.ndarray
    rotations: np.ndarray
    centres: np.ndarray
    theta: np.ndarray
    translation: np.ndarray


class Articulation:
    """The model's skeleton, regressor and skinning as float64 numpy."""

    def __init__(self, model):
        a = model.arrays
        self.skeleton = model.skeleton
        self.frames = np.asarray(a["joint_frames"], np.float64)
        self.skin_joints = np.asarray(a["skin_joints"], np.int64)
        self.skin_weights = np.asarray(a["skin_weights"], np.float64)
        J, V = model.skeleton.n_joints, model.n_vertices
        self.regressor = sp.csr_matrix(
            (np.asarray(a["regressor_values"], np.float64),
             (np.asarray(a["regressor_rows"]), np.asarray(a["regressor_cols"]))), shape=(J, V))
        self.n_dofs = model.skeleton.n_dofs
        # subtree[j, m]: joint m is j or one of its descendants
        parents = model.skeleton.parents
        subtree = np.eye(J, dtype=bool)
        for m in range(J):
            p = parents[m]
            while p >= 0:
                subtree[p, m] = True
                p = parents[p]
        self.subtree = subtree
        self._vertex_in_subtree = None

    def pose(self, rest: np.ndarray, theta: np.ndarray, translation: np.ndarray) -> Posed:
        """Pose ``rest`` (V, 3) with theta (n_dofs,) radians and translation (3,) metres."""
        centres = self.regressor @ rest
        rot, pos = forward_kinematics(self.skeleton, theta[None], translation[None], centres, self.frames)
        rot, pos = rot[0], pos[0]
        offset = pos - np.einsum("jab,jb->ja", rot, centres)        # x* = R_j x + offset_j
        j, w = self.skin_joints, self.skin_weights
        moved = np.einsum("vkab,vb->vka", rot[j], rest) + offset[j]
        vertices = np.einsum("vk,vka->va", w, moved)
        return Posed(vertices, pos, rot, centres, np.asarray(theta, float), np.asarray(translation, float))

    def linear_map(self, posed: Posed) -> tuple[np.ndarray, np.ndarray]:
        """(M (V, 3, 3), o (V, 3)) with posed = M rest + o at fixed pose and joint centres."""
        j, w = self.skin_joints, self.skin_weights
        offset = posed.joints - np.einsum("jab,jb->ja", posed.rotations, posed.centres)
        M = np.einsum("vk,vkab->vab", w, posed.rotations[j])
        o = np.einsum("vk,vka->va", w, offset[j])
        return M, o

    def translation_map(self, posed: Posed) -> np.ndarray:
        """(3J, 3J) G = d t / d c at ``posed``'s fixed pose: how the rest joint centres c move
        the bones' skinning translations t_k = p_k - R_k c_k (x*_i = sum_k w_ik (R_k x_i + t_k)).
        Block (k, m) is D_m = R_parent(m) - R_m (identity for the root's parent) when m is k
        or one of its ancestors, else zero: moving c_m moves joint m and all below it by
        R_parent(m) dc_m, and the bones from m down take back R_m dc_m."""
        parents = np.asarray(self.skeleton.parents)
        parent_rot = np.where((parents < 0)[:, None, None], np.eye(3), posed.rotations[np.maximum(parents, 0)])
        D = parent_rot - posed.rotations                                  # (J, 3, 3)
        J = len(D)
        G = self.subtree.T[:, None, :, None] * np.transpose(D, (1, 0, 2))[None]   # (k, a, m, b)
        return G.reshape(3 * J, 3 * J)

    def dof_axes(self, posed: Posed) -> np.ndarray:
        """(n_dofs, 3) world rotation axis of every angle of ``posed``."""
        s = self.skeleton
        parents = s.parents
        axes = np.zeros((self.n_dofs, 3))
        partial = {}
        for k in range(self.n_dofs):  # within a joint the DOFs are x, y, z in order: Rx Ry Rz
            jnt, ax = s.dof_joint[k], s.dof_axis[k]
            p = parents[jnt]
            base = (posed.rotations[p] if p >= 0 else np.eye(3)) @ self.frames[jnt]
            pre = partial.get(jnt, np.eye(3))
            axes[k] = base @ pre @ np.eye(3)[ax]
            partial[jnt] = pre @ axis_rotation(ax, posed.theta[k])
        return axes

    def jacobian(self, posed: Posed, rest: np.ndarray, vertices: np.ndarray | None = None) -> np.ndarray:
        """d posed vertices / d [theta, translation]: (n, 3, n_dofs + 3) for ``vertices`` ids
        (all when None). Joint centres are held at ``posed.centres``."""
        ids = np.arange(len(rest)) if vertices is None else np.asarray(vertices)
        j, w = self.skin_joints[ids], self.skin_weights[ids]
        offset = posed.joints - np.einsum("jab,jb->ja", posed.rotations, posed.centres)
        moved = np.einsum("vkab,vb->vka", posed.rotations[j], rest[ids]) + offset[j]   # (n, I, 3)
        dof_joint = self.skeleton.dof_joint
        inside = self.subtree[dof_joint][:, j]                    # (n_dofs, n, I)
        weight = np.einsum("dvk,vk->dv", inside, w)               # (n_dofs, n)
        centroid = np.einsum("dvk,vk,vka->dva", inside, w, moved)  # (n_dofs, n, 3)
        lever = centroid - weight[..., None] * posed.joints[dof_joint][:, None]
        axes = self.dof_axes(posed)
        J = np.cross(axes[:, None, :], lever)                      # (n_dofs, n, 3)
        out = np.empty((len(ids), 3, self.n_dofs + 3))
        out[:, :, :self.n_dofs] = np.transpose(J, (1, 2, 0))
        out[:, :, self.n_dofs:] = np.eye(3)
        return out

    def joint_jacobian(self, posed: Posed) -> np.ndarray:
        """d joint positions / d [theta, translation]: (J, 3, n_dofs + 3)."""
        dof_joint = self.skeleton.dof_joint
        strict = self.subtree[dof_joint] & (np.arange(len(posed.joints))[None] != dof_joint[:, None])
        lever = strict[..., None] * (posed.joints[None] - posed.joints[dof_joint][:, None])
        J = np.cross(self.dof_axes(posed)[:, None, :], lever)
        out = np.empty((len(posed.joints), 3, self.n_dofs + 3))
        out[:, :, :self.n_dofs] = np.transpose(J, (1, 2, 0))
        out[:, :, self.n_dofs:] = np.eye(3)
        return out
