"""Pose and expression sources of the scan world, all as GHUM parameters.

Every pose is a ``theta`` (121,) in radians, skeleton DOF order, inside the joint limits;
expressions are intensities of MakeHuman's 52 face units (applied as shape targets before
posing, like MakeHuman does). Sources:

- :func:`neutral_pose`: the template's A-pose (all angles zero).
- :func:`random_pose`: body angles ~ N(0, (scale * range)^2) clipped to the limits (range
  capped at 180 deg), the spine and neck at half that and the legs at 0.6 of it (mostly
  standing poses, as a body scanner sees them), a random gesture on each hand and
  small eye/jaw motion; root rotation only about the vertical axis.
- :func:`gesture_pose`: the named hand gestures of :data:`GESTURES` (the kinematic
  prior's hand-pose library ``ghum_dr.prior.hand_poses.POSES``: flat, relaxed, spread,
  fist, point, pinch, grasps, ...) with per-angle jitter.
- :func:`random_expression`: 2-5 face units with random intensities.
- :func:`mocap_poses` / :func:`mocap_pose`: retargeted CMU frames shipped by
  ``ghum_dr.prior`` (else None; the generator then plans random poses instead), turned to
  a random heading, with random hand gestures.
"""
from __future__ import annotations

import numpy as np

from ghum_dr.kinematics import Skeleton, load_skeleton
from ghum_dr.prior.hand_poses import POSES as HAND_POSES, left_hand_theta
from ghum_dr.template import makehuman as mh

# The hand gestures are the kinematic prior's hand-pose library (one table for the world
# and the hand prior's training data): names -> (curls, spread, thumb) in degrees, left
# hand; see ghum_dr/prior/hand_poses.py for the conventions and the measured contacts.
GESTURES = HAND_POSES
EXCLUDED_FACE_UNITS = ("eyeLook",)  # gaze is the eye joints' job, as in the GHUM template


def neutral_pose(skeleton: Skeleton | None = None) -> np.ndarray:
    return np.zeros((skeleton or load_skeleton()).n_dofs)


def gesture_pose(name: str, side: str, rng: np.random.Generator | None = None,
                 jitter_deg: float = 4.0, theta: np.ndarray | None = None,
                 skeleton: Skeleton | None = None) -> np.ndarray:
    """``theta`` (121,) with gesture ``name`` on hand ``side`` ('l' or 'r'), clipped to limits.

    jitter_deg: std. dev. of per-angle noise (0 for the exact gesture). theta: a pose to
    modify (copied); default the neutral pose.
    """
    skeleton = skeleton or load_skeleton()
    if name not in GESTURES:
        raise ValueError(f"unknown gesture {name!r}; choose from {sorted(GESTURES)}.")
    if side not in ("l", "r"):
        raise ValueError(f"side must be 'l' or 'r', got {side!r}.")
    out = neutral_pose(skeleton) if theta is None else np.array(theta, float)
    hand = left_hand_theta(name, skeleton)
    dofs = skeleton.group_dofs("hand_l")
    if rng is not None and jitter_deg > 0:
        hand[dofs] += np.radians(jitter_deg) * rng.standard_normal(len(dofs))
    if side == "r":
        hand = skeleton.mirror_theta(hand)
        dofs = skeleton.group_dofs("hand_r")
    out[dofs] = hand[dofs]
    return skeleton.clamp(out)


def random_pose(rng: np.random.Generator, scale: float = 0.22, max_yaw_deg: float = 30.0,
                skeleton: Skeleton | None = None) -> tuple[np.ndarray, dict]:
    """A random pose within the joint limits; returns (theta (121,), description dict)."""
    skeleton = skeleton or load_skeleton()
    span = np.minimum(skeleton.upper - skeleton.lower, np.pi)
    centre = np.clip(0.0, skeleton.lower, skeleton.upper)
    theta = np.zeros(skeleton.n_dofs)
    body = skeleton.group_dofs("body")
    names = np.array(skeleton.names)[skeleton.dof_joint]
    spine = np.array([n.startswith(("spine", "chest", "neck", "head")) for n in names])
    legs = np.array([n.startswith(("hip", "knee", "ankle", "toes")) for n in names])
    sigma = scale * span * np.where(spine, 0.5, np.where(legs, 0.6, 1.0))
    theta[body] = centre[body] + sigma[body] * rng.standard_normal(len(body))
    root = np.flatnonzero(skeleton.dof_joint == 0)
    theta[root] = 0.0
    yaw = float(rng.uniform(-max_yaw_deg, max_yaw_deg))
    theta[skeleton.dof_index("pelvis", "y")] = np.radians(yaw)
    face = skeleton.group_dofs("face")
    theta[face] = 0.15 * span[face] * rng.standard_normal(len(face))
    gestures = {}
    for side in "lr":
        gestures[side] = str(rng.choice(sorted(GESTURES)))
        theta = gesture_pose(gestures[side], side, rng, theta=theta, skeleton=skeleton)
    return skeleton.clamp(theta), {"yaw_deg": yaw, "gestures": gestures, "scale": scale}


def face_units_for_expressions() -> list[str]:
    return [n for n in mh.face_unit_names() if not n.startswith(EXCLUDED_FACE_UNITS)]


def random_expression(rng: np.random.Generator, count: tuple[int, int] = (2, 5),
                      intensity: tuple[float, float] = (0.3, 1.0)) -> dict[str, float]:
    """Face unit name -> intensity in [0, 1] for a random expression."""
    names = face_units_for_expressions()
    k = int(rng.integers(count[0], count[1] + 1))
    chosen = rng.choice(len(names), size=k, replace=False)
    values = rng.uniform(*intensity, size=k)
    return {names[i]: float(v) for i, v in sorted(zip(chosen, values))}


def expression_offsets(expression: dict[str, float]) -> np.ndarray:
    """(19158, 3) metres: the sum of the face units' offsets times their intensities."""
    out = np.zeros((len(mh.base_mesh().vertices), 3))
    for name, value in expression.items():
        out += value * _face_unit_m(name)
    return out


_FACE_UNIT_CACHE: dict[str, np.ndarray] = {}


def _face_unit_m(name: str) -> np.ndarray:
    if name not in _FACE_UNIT_CACHE:
        if name not in mh.face_unit_names():
            raise ValueError(f"unknown face unit {name!r}; see makehuman.face_unit_names().")
        _FACE_UNIT_CACHE[name] = mh.face_unit(name) * mh.DECIMETRE
    return _FACE_UNIT_CACHE[name]


def mocap_poses():
    """(N, 121) retargeted CMU mocap poses from ``ghum_dr.prior.load_mocap_poses`` (root
    rotation = the mocap's global orientation, hands and face zero), or None when that
    module or its shipped pose file is not available."""
    try:
        from ghum_dr.prior import load_mocap_poses
        poses = np.asarray(load_mocap_poses(), float)
    except (ImportError, OSError, ValueError, KeyError):
        return None
    skeleton = load_skeleton()
    if poses.ndim != 2 or poses.shape[1] != skeleton.n_dofs or not len(poses):
        return None
    return skeleton.clamp(poses)


def mocap_pose(poses: np.ndarray, rng: np.random.Generator, max_yaw_deg: float = 30.0,
               skeleton: Skeleton | None = None) -> tuple[np.ndarray, dict]:
    """A random frame of ``poses`` (N, 121), turned to face a random heading within
    +-max_yaw_deg of +Z (the lean and tilt of the mocap root are kept), with a random
    gesture on each hand. Returns (theta, description)."""
    from scipy.spatial.transform import Rotation

    skeleton = skeleton or load_skeleton()
    frame = int(rng.integers(len(poses)))
    theta = poses[frame].copy()
    root = [skeleton.dof_index("pelvis", a) for a in "xyz"]
    R = Rotation.from_euler("XYZ", theta[root])          # pelvis frame = world: Rx Ry Rz
    forward = R.apply([0.0, 0.0, 1.0])
    heading = np.arctan2(forward[0], forward[2])
    yaw = float(rng.uniform(-max_yaw_deg, max_yaw_deg))
    theta[root] = (Rotation.from_euler("Y", np.radians(yaw) - heading) * R).as_euler("XYZ")
    gestures = {}
    for side in "lr":
        gestures[side] = str(rng.choice(sorted(GESTURES)))
        theta = gesture_pose(gestures[side], side, rng, theta=theta, skeleton=skeleton)
    return skeleton.clamp(theta), {"mocap_frame": frame, "yaw_deg": yaw, "gestures": gestures}
