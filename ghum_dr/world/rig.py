"""Posing MakeHuman's full artist rig (163 bones) from GHUM joint angles, with dual-quaternion skinning.

The scan world is deliberately *not* generated with the 63-joint linear-blend model: a
GHUM pose ``theta`` (121 rotations, skeleton DOF order) is mapped onto the rig bones each
GHUM joint merges (``makehuman_bones`` in ``skeleton.tsv``) and the mesh is deformed with
MakeHuman's own per-bone weights and dual-quaternion skinning (DQS), so that what the
model's linear blend skinning on 63 joints cannot reproduce is left for its pose-space
correctives to learn.

Mapping a joint's rotation onto its bones. The world-frame rotation of joint j is
``G_j = F_j R_local F_j^T`` (``kinematics`` conventions; ``F_j`` the subject's rest frames).
Its listed bones play one of three roles:

- *driver*: a listed bone whose parent is not listed by the same joint. Drivers rotate by
  ``G_j`` about the joint centre (for the root: the whole rig, plus the translation; for the
  chest: ``spine01`` and both breasts together), except the five toes of a ``toes_*`` joint,
  which each bend about their own head (their heads lie on the slanted MTP line, ~2 cm
  apart front to back, so one common pivot would shear the forefoot).
- *chain*: a listed bone that is the only listed child of a listed bone (``upperarm02``
  after ``upperarm01``, ``neck03`` after ``neck02``, ``lowerleg02`` ...). ``G_j`` is split
  into swing and twist about the driver's rest bone axis, ``G = S T``; the driver takes
  ``S T^(1/k)`` and each of the k-1 chain bones ``T^(1/k)`` about its own head, which
  spreads the twist along the segment like MakeHuman's twist bones (the chain bones'
  heads lie on the axis, so the segment's end still turns by exactly ``G_j``).
- *follower*: any other listed bone (metacarpals, breasts, ``pelvis.L/R``): no motion of
  its own. Unlisted bones (most face bones, toe tips) follow their parent.

Consequence (tested): the posed joint centres -- heads of each joint's first bone -- equal
GHUM forward kinematics of ``theta`` on the subject's own rest joints and frames exactly,
while the skin between them is MakeHuman's DQS, not 63-joint LBS.
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np

from ghum_dr.kinematics import Skeleton, local_rotations, load_skeleton
from ghum_dr.template import makehuman as mh
from ghum_dr.template import rigging

DRIVER, CHAIN, FOLLOWER = "driver", "chain", "follower"
OWN_PIVOT_JOINTS = ("toes_l", "toes_r")  # drivers that bend about their own heads


@dataclasses.dataclass(frozen=True)
class BonePlan:
    """How each rig bone moves under a GHUM pose (subject-independent).

    names: bone names, parents before children. parent: (B,) int, -1 for the rig root.
    joint: (B,) GHUM joint each bone is listed by, -1 if unlisted. role: (B,) str.
    chain_length: (B,) number of bones the joint's twist is split over (1 if no chain).
    own_pivot: (B,) True where a driver bends about its own head instead of the joint centre.
    """

    names: tuple
    parent: np.ndarray
    joint: np.ndarray
    role: tuple
    chain_length: np.ndarray
    own_pivot: np.ndarray


@functools.lru_cache(maxsize=None)
def bone_plan(rig_name: str = "default") -> BonePlan:
    skeleton = load_skeleton()
    rig = mh.rig(rig_name)
    order, seen = [], set()

    def visit(bone):
        if bone in seen:
            return
        parent = rig[bone]["parent"]
        if parent:
            visit(parent)
        seen.add(bone)
        order.append(bone)

    for bone in rig:
        visit(bone)
    index = {b: i for i, b in enumerate(order)}
    listed = {b: j for j, joint in enumerate(skeleton.joints) for b in joint.makehuman_bones}
    joint = np.array([listed.get(b, -1) for b in order])
    parent = np.array([index[rig[b]["parent"]] if rig[b]["parent"] else -1 for b in order])
    role = []
    for i, b in enumerate(order):
        p = parent[i]
        if joint[i] < 0:
            role.append(FOLLOWER)
        elif p < 0 or joint[p] != joint[i]:
            role.append(DRIVER)
        else:
            siblings = np.flatnonzero((parent == p) & (joint == joint[i]))
            role.append(CHAIN if len(siblings) == 1 and role[p] in (DRIVER, CHAIN) else FOLLOWER)
    role = tuple(role)
    chain = np.ones(len(order), int)
    own = np.zeros(len(order), bool)
    for j in range(skeleton.n_joints):
        members = np.flatnonzero(joint == j)
        drivers = [m for m in members if role[m] == DRIVER]
        chains = [m for m in members if role[m] == CHAIN]
        chain[members] = 1 + len(chains)
        if chains and len(drivers) != 1:
            raise ValueError(f"joint {skeleton.names[j]}: a twist chain needs exactly one driver bone.")
        if skeleton.names[j] in OWN_PIVOT_JOINTS:
            own[drivers] = True
    return BonePlan(tuple(order), parent, joint, role, chain, own)


@dataclasses.dataclass(frozen=True)
class RestRig:
    """A subject's rig at rest (metres): bone heads/tails (B, 3), GHUM joint centres,
    tails and rest frames (J, 3) / (J, 3, 3), from the subject's hm08 rest vertices."""

    heads: np.ndarray
    tails: np.ndarray
    centres: np.ndarray
    joint_tails: np.ndarray
    frames: np.ndarray


def rest_rig(body_hm08: np.ndarray, frames: np.ndarray | None = None,
             rig_name: str = "default") -> RestRig:
    """Rest rig of a subject from its (19158, 3) hm08 vertices in metres.

    frames: (J, 3, 3) joint frames the pose angles are expressed in; default the frames
    :func:`rigging.rest_frames` builds on this subject (the world uses the GHUM
    template's frames, so that world poses are GHUM poses).
    """
    plan, rig, skeleton = bone_plan(rig_name), mh.rig(rig_name), load_skeleton()
    heads = np.array([mh.bone_point(rig[b]["head"], body_hm08) for b in plan.names])
    tails = np.array([mh.bone_point(rig[b]["tail"], body_hm08) for b in plan.names])
    centres, joint_tails = rigging.joint_points(skeleton, rig, body_hm08)
    if frames is None:
        frames = rigging.rest_frames(skeleton, centres, joint_tails)
    return RestRig(heads, tails, centres, joint_tails, frames)


# --------------------------------------------------------------------- rotations

def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (w, x, y, z), w >= 0.

    Shepperd's method: the largest of 4w^2, 4x^2, 4y^2, 4z^2 is taken from the diagonal,
    the other components from off-diagonal sums and differences (no sqrt of a round-off
    residue, so the identity maps to exactly (1, 0, 0, 0)).
    """
    R = np.asarray(R, float)
    m = R.reshape(-1, 3, 3)
    d0, d1, d2 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    candidates = np.stack([1 + d0 + d1 + d2, 1 + d0 - d1 - d2, 1 - d0 + d1 - d2, 1 - d0 - d1 + d2], 1)
    pick = candidates.argmax(1)
    s21, s02, s10 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    a10, a02, a21 = m[:, 1, 0] + m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 2, 1] + m[:, 1, 2]
    rows = {0: (candidates[:, 0], s21, s02, s10), 1: (s21, candidates[:, 1], a10, a02),
            2: (s02, a10, candidates[:, 2], a21), 3: (s10, a02, a21, candidates[:, 3])}
    q = np.zeros((len(m), 4))
    for k, components in rows.items():
        on = pick == k
        q[on] = np.stack(components, 1)[on]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), any norm -> (..., 3, 3) rotations."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` (rad) about the unit ``axis`` (3,)."""
    half = 0.5 * angle
    return matrix_from_quat(np.r_[np.cos(half), np.sin(half) * axis])


def twist_angle(R: np.ndarray, axis: np.ndarray) -> float:
    """Angle (rad, in (-pi, pi]) of the twist part of ``R`` about the unit ``axis`` (R = S T)."""
    q = quat_from_matrix(R)
    return float(2.0 * np.arctan2(q[1:] @ axis, q[0]))


# ------------------------------------------------------------------------ posing

def joint_world_rotations(theta: np.ndarray, frames: np.ndarray,
                          skeleton: Skeleton | None = None) -> np.ndarray:
    """(J, 3, 3) per-joint rotation in rest-world coordinates, G_j = F_j R_local F_j^T."""
    skeleton = skeleton or load_skeleton()
    local = local_rotations(skeleton, np.asarray(theta, float)[None])[0]
    return frames @ local @ np.swapaxes(frames, -1, -2)


def bone_transforms(rest: RestRig, theta: np.ndarray, translation=(0.0, 0.0, 0.0),
                    rig_name: str = "default"):
    """World transforms of every rig bone for a GHUM pose: x -> R_b x + t_b.

    theta (121,) rad in skeleton DOF order; translation (3,) m added to the root joint.
    Returns R (B, 3, 3), t (B, 3).
    """
    plan = bone_plan(rig_name)
    G = joint_world_rotations(theta, rest.frames)
    n = len(plan.names)
    R, t = np.zeros((n, 3, 3)), np.zeros((n, 3))
    eye = np.eye(3)
    for b in range(n):
        j, role = plan.joint[b], plan.role[b]
        D, pivot = eye, rest.heads[b]
        if role == DRIVER:
            D = G[j]
            k = plan.chain_length[b]
            if k > 1:  # keep the swing, take 1/k of the twist; the chain bones add the rest
                axis = rigging._unit(rest.tails[b] - rest.heads[b])
                D = D @ axis_angle_matrix(axis, -twist_angle(D, axis) * (k - 1) / k)
            if not plan.own_pivot[b]:
                pivot = rest.centres[j]
        elif role == CHAIN:
            driver = _driver_of(plan, b)
            axis = rigging._unit(rest.tails[driver] - rest.heads[driver])
            D = axis_angle_matrix(axis, twist_angle(G[j], axis) / plan.chain_length[b])
        local_t = pivot - D @ pivot
        p = plan.parent[b]
        if p < 0:
            R[b], t[b] = D, local_t + np.asarray(translation, float)
        else:
            R[b], t[b] = R[p] @ D, R[p] @ local_t + t[p]
    return R, t


def _driver_of(plan: BonePlan, b: int) -> int:
    while plan.role[b] != DRIVER:
        b = plan.parent[b]
    return b


def posed_joints(rest: RestRig, R: np.ndarray, t: np.ndarray, rig_name: str = "default") -> np.ndarray:
    """(J, 3) posed GHUM joint centres: each joint's first bone head moved by that bone's
    parent (the root bone's own motion for the root; a bone's own rotation fixes its head)."""
    plan, skeleton = bone_plan(rig_name), load_skeleton()
    index = {b: i for i, b in enumerate(plan.names)}
    first = np.array([index[joint.makehuman_bones[0]] for joint in skeleton.joints])
    mover = np.where(plan.parent[first] >= 0, plan.parent[first], first)
    return np.einsum("jik,jk->ji", R[mover], rest.centres) + t[mover]


# ---------------------------------------------------------------------- skinning

@functools.lru_cache(maxsize=None)
def skin_weight_matrix(source_key: bytes, rig_name: str = "default") -> np.ndarray:
    """(V, B) dense MakeHuman artist weights for the hm08 vertex ids ``source``, rows summing
    to 1 (dense: 13,524 x 163 is 18 MB and makes the blends plain matrix products).

    source_key: ``source.astype(int64).tobytes()`` (hashable for the cache).
    """
    source = np.frombuffer(source_key, np.int64)
    plan = bone_plan(rig_name)
    weights = mh.rig_weights(rig_name)
    position = np.full(len(mh.base_mesh().vertices), -1)
    position[source] = np.arange(len(source))
    W = np.zeros((len(source), len(plan.names)))
    for b, name in enumerate(plan.names):
        pairs = weights.get(name)
        if pairs is None or not len(pairs):
            continue
        rows = position[pairs[:, 0].astype(int)]
        keep = rows >= 0
        np.add.at(W[:, b], rows[keep], pairs[keep, 1])
    total = W.sum(axis=1, keepdims=True)
    if (total <= 0).any():
        raise ValueError(f"{int((total <= 0).sum())} vertices carry no MakeHuman skin weight.")
    W /= total
    W.flags.writeable = False
    return W


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], -1)


def dual_quaternion_skin(vertices: np.ndarray, W: np.ndarray, R: np.ndarray,
                         t: np.ndarray) -> np.ndarray:
    """Dual-quaternion skinning (Kavan et al. 2008): (V, 3) rest vertices -> posed (V, 3).

    W: (V, B) weights (rows sum to 1); R (B, 3, 3), t (B, 3) bone world transforms.
    Antipodal quaternions are aligned to each vertex's strongest bone before blending.
    """
    real = quat_from_matrix(R)                                     # (B, 4)
    dual = 0.5 * _quat_mul(np.concatenate([np.zeros((len(t), 1)), t], 1), real)
    pivot = real[W.argmax(axis=1)]                                 # (V, 4)
    signed = W * np.where(pivot @ real.T < 0.0, -1.0, 1.0)
    b_real, b_dual = signed @ real, signed @ dual                  # (V, 4)
    norm = np.linalg.norm(b_real, axis=1, keepdims=True)
    b_real, b_dual = b_real / norm, b_dual / norm
    conj = b_real * np.array([1.0, -1.0, -1.0, -1.0])
    translation = 2.0 * _quat_mul(b_dual, conj)[:, 1:]
    return np.einsum("vij,vj->vi", matrix_from_quat(b_real), vertices) + translation


def linear_blend_skin(vertices: np.ndarray, W: np.ndarray, R: np.ndarray,
                      t: np.ndarray) -> np.ndarray:
    """Linear blend skinning with the same weights and transforms (the reference DQS is
    compared to): sum_b w_vb (R_b x_v + t_b)."""
    rows, cols = np.nonzero(W)
    moved = np.einsum("nij,nj->ni", R[cols], vertices[rows]) + t[cols]
    out = np.zeros_like(vertices, dtype=float)
    np.add.at(out, rows, W[rows, cols][:, None] * moved)
    return out
