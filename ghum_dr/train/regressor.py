"""Joint-centre correction (eq. 7): c(X~) = C-bar X~ + Delta-C X~.

Delta-C is local: joint j reads only the vertices it skins (the artist support), one
scalar weight per (vertex, influence) -- 4V parameters instead of a dense 3V x 3J matrix.
Each joint's correction weights are centred to sum to zero, so the correction moves with
the body (translation-invariant) and the corrected regressor still sums to 1 per joint.
The model consumes it as one sparse regressor (C-bar's entries, then the correction's),
so the trained asset ships the merged ``regressor_rows/cols/values``.
"""
from __future__ import annotations

import numpy as np

import drjit as dr
from ghum_dr.model_drjit import Array3f, Float, TensorXf, UInt32

DIRECT = dr.ReduceMode.Direct


class JointCorrection:
    """Trainable local regressor correction on top of the template's C-bar."""

    def __init__(self, rows, cols, values, skin_joints: np.ndarray, support: np.ndarray, n_joints: int):
        v, k = np.nonzero(support)
        self.base_rows, self.base_cols = np.asarray(rows), np.asarray(cols)
        self.base_values = Float(np.asarray(values, np.float32))
        self.rows = np.asarray(skin_joints)[v, k].astype(np.int32)
        self.cols = v.astype(np.int32)
        self.n_joints = n_joints
        self._rows = UInt32(self.rows.astype(np.uint32))
        count = np.bincount(self.rows, minlength=n_joints).astype(np.float32)
        self._count = Float(np.maximum(count, 1))
        self.delta = TensorXf(np.zeros(len(self.rows), np.float32))

    @property
    def parameters(self) -> list:
        return [self.delta]

    def correction(self, delta: TensorXf | None = None) -> Float:
        """(nnz,) zero-sum-per-joint correction weights."""
        d = (self.delta if delta is None else delta).array
        total = dr.zeros(Float, self.n_joints)
        dr.scatter_reduce(dr.ReduceOp.Add, total, d, self._rows)
        return d - dr.gather(Float, total / self._count, self._rows, mode=DIRECT)

    def merged(self):
        """(rows, cols, values Float): C-bar's entries followed by the correction's."""
        rows = np.concatenate([self.base_rows, self.rows]).astype(np.int32)
        cols = np.concatenate([self.base_cols, self.cols]).astype(np.int32)
        return rows, cols, dr.concat([self.base_values, self.correction()])

    def centres(self, vertices: np.ndarray, correction: Float) -> Float:
        """Delta-C X~ (flat J*3) of one rest mesh (V, 3) numpy: for the penalties."""
        x = Float(np.asarray(vertices, np.float32).ravel())
        out = dr.zeros(Float, self.n_joints * 3)
        cols = UInt32(self.cols.astype(np.uint32))
        for axis in range(3):
            dr.scatter_reduce(dr.ReduceOp.Add, out, correction * dr.gather(Float, x, cols * 3 + axis),
                              self._rows * 3 + axis)
        return out


def bone_alignment(centres: Float, template: np.ndarray, parents: np.ndarray) -> Float:
    """Mean over bones of 1 - cos(angle) between corrected bone directions c_j - c_p(j)
    and the template's (J, 3) directions (the paper's bone-direction alignment)."""
    child = np.flatnonzero(parents >= 0)
    ref = template[child] - template[parents[child]]
    length = np.linalg.norm(ref, axis=1)
    keep = length > 1e-4
    child, ref = child[keep], ref[keep] / length[keep, None]
    c = dr.gather(Array3f, centres, UInt32(child.astype(np.uint32)), mode=DIRECT)
    p = dr.gather(Array3f, centres, UInt32(parents[child].astype(np.uint32)), mode=DIRECT)
    d = c - p
    cos = dr.dot(d, Array3f(*(Float(ref[:, a].astype(np.float32)) for a in range(3)))) / dr.sqrt(dr.squared_norm(d) + 1e-12)
    return dr.sum(1.0 - cos) / len(child)
