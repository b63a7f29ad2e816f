"""A synthetic hand-pose set: named grasps and gestures, with seeded random variations.

There is no hand motion capture in this project's data, so the hand prior is trained on
this *synthetic* set (the paper used 2,400 captured poses of 40 people). Each named pose
gives per-finger curls (degrees of flexion at the MCP, PIP and DIP joints), finger
spread and a thumb configuration; :func:`sample_hand_poses` varies them (a global curl
factor, per-finger curl jitter, per-DOF noise) and clips to the joint limits.

Conventions (``ghum_dr/assets/skeleton.tsv``): finger flexion is -x; MCP abduction y is
positive towards the index (radial) side of the left hand. Thumb (left hand): thumb_1
(CMC) +x together with -y swings the thumb across the palm (opposition), -x / +y abducts
it away from the index; thumb_2 (MCP) and thumb_3 (IP) flex with -x, like the fingers.
The right hand is the mirrored left hand (``skeleton.mirror_theta``: x kept, y and z
negated). Angles are returned in radians inside the 121-DOF theta layout (other DOFs
zero). The thumb angles were chosen by a grid search with GHUM's forward kinematics on
the mean shape (tips = the ``mediapipe_hand_*`` surface keypoints); the resulting
contacts (pinch: thumb tip ~1 cm from the index tip, fist: thumb over the index and
middle fingers, ...) are checked in ``tests/test_prior_hands.py``. This table is the one
source of hand gestures: the scan world (``ghum_dr.world.poses``) poses its hands from it.
"""
from __future__ import annotations

import numpy as np

FINGERS = ("index", "middle", "ring", "pinky")

# name: (curls {finger: (mcp, pip, dip)} degrees of flexion, spread {finger: deg},
#        thumb {dof: deg} with dofs thumb_1.x, thumb_1.y, thumb_2.x, thumb_2.y, thumb_3.x)
# Measured on the mean shape (thumb tip to ...): _THUMB_TUCK 2.5 cm from the index/middle
# PIP joints of the fist (over the fingers); _THUMB_OPPOSE 3.5 cm from the power grasp's
# index tip (room for a handle); _THUMB_TIP 1.1 cm from the pinch's index tip.
_REL = {"index": (15, 20, 10), "middle": (20, 25, 12), "ring": (25, 30, 15), "pinky": (30, 35, 18)}
_CURLED = (85, 100, 60)
_FIST = {f: _CURLED for f in FINGERS}
_PINCH_INDEX = (40, 50, 30)
_THUMB_REST = {"thumb_1.x": 10, "thumb_1.y": -10, "thumb_2.x": -10, "thumb_3.x": -10}
_THUMB_TUCK = {"thumb_1.x": 40, "thumb_1.y": -20, "thumb_2.x": 10, "thumb_3.x": -60}
_THUMB_OPPOSE = {"thumb_1.x": 20, "thumb_1.y": -20, "thumb_2.x": -10, "thumb_3.x": -60}
_THUMB_TIP = {"thumb_1.x": 40, "thumb_1.y": -20, "thumb_2.x": -20, "thumb_3.x": -80}
_THUMB_OUT = {"thumb_1.x": -30, "thumb_1.y": 30, "thumb_2.x": 0, "thumb_3.x": 0}

POSES = {
    "flat": ({f: (0, 0, 0) for f in FINGERS}, {}, {}),
    "relaxed": (_REL, {"index": 3, "ring": -3, "pinky": -6}, _THUMB_REST),
    "spread": ({f: (0, 0, 0) for f in FINGERS}, {"index": 15, "middle": 0, "ring": -10, "pinky": -20},
               _THUMB_OUT),
    "fist": (_FIST, {}, _THUMB_TUCK),
    "point": ({**_FIST, "index": (0, 0, 0)}, {}, _THUMB_TUCK),
    "v_sign": ({**_FIST, "index": (0, 0, 0), "middle": (0, 0, 0)}, {"index": 12, "middle": -8},
               _THUMB_TUCK),
    "thumbs_up": (_FIST, {}, {"thumb_1.x": -10, "thumb_1.y": 10, "thumb_2.x": 0, "thumb_3.x": 0}),
    "pinch": ({**_REL, "index": _PINCH_INDEX}, {}, _THUMB_TIP),
    "ok_sign": ({"index": _PINCH_INDEX, "middle": (5, 5, 0), "ring": (5, 5, 0), "pinky": (5, 5, 0)},
                {"ring": -5, "pinky": -12}, _THUMB_TIP),
    "tripod": ({"index": (45, 45, 25), "middle": (50, 50, 25), "ring": (30, 35, 15), "pinky": (35, 40, 20)},
               {}, {"thumb_1.x": 40, "thumb_1.y": -30, "thumb_2.x": -10, "thumb_3.x": -80}),
    "power_grasp": ({f: (50, 60, 30) for f in FINGERS}, {}, _THUMB_OPPOSE),
    "spherical_grasp": ({f: (35, 40, 25) for f in FINGERS}, {"index": 10, "ring": -8, "pinky": -15},
                        _THUMB_OPPOSE),
    "hook": ({f: (0, 90, 60) for f in FINGERS}, {}, _THUMB_REST),
    "lateral_pinch": ({**_FIST, "index": (50, 60, 30)}, {},
                      {"thumb_1.x": 40, "thumb_1.y": -10, "thumb_2.x": 10, "thumb_3.x": -70}),
}


def _dof(skeleton, joint, axis):
    return skeleton.dof_index(joint, axis)


def left_hand_theta(name: str, skeleton=None) -> np.ndarray:
    """theta (121,) radians with the named pose of :data:`POSES` on the left hand (not
    clipped; every pose is inside the limits), all other DOFs zero."""
    skeleton = skeleton or _skeleton()
    if name not in POSES:
        raise KeyError(f"unknown hand pose {name!r}; known: {sorted(POSES)}")
    curls, spread, thumb = POSES[name]
    theta = np.zeros(skeleton.n_dofs)
    for f in FINGERS:
        for k, curl in enumerate(curls.get(f, (0, 0, 0))):
            theta[_dof(skeleton, f"{f}_{k + 1}_l", "x")] = -np.radians(curl)
        theta[_dof(skeleton, f"{f}_1_l", "y")] = np.radians(spread.get(f, 0.0))
    for key, value in thumb.items():
        joint, axis = key.split(".")
        theta[_dof(skeleton, f"{joint}_l", axis)] = np.radians(value)
    return theta


def place_hand(skeleton, left: np.ndarray, side: str) -> np.ndarray:
    """Left-hand theta -> theta with that pose on ``side`` ('l', 'r' or 'both')."""
    if side not in ("l", "r", "both"):
        raise ValueError(f"side must be 'l', 'r' or 'both', got {side!r}.")
    left_dofs = skeleton.group_dofs("hand_l")
    out = np.zeros(left.shape)
    if side in ("l", "both"):
        out[..., left_dofs] = left[..., left_dofs]
    if side in ("r", "both"):
        mirrored = skeleton.mirror_theta(left)
        right_dofs = skeleton.group_dofs("hand_r")
        out[..., right_dofs] = mirrored[..., right_dofs]
    return skeleton.clamp(out)


def hand_pose_library(skeleton=None, side: str = "both") -> dict:
    """{pose name: theta (121,) radians} for every named pose of :data:`POSES` on ``side``."""
    skeleton = skeleton or _skeleton()
    return {name: place_hand(skeleton, left_hand_theta(name, skeleton), side) for name in POSES}


def sample_hand_poses(n: int, seed: int = 0, skeleton=None, side: str = "both",
                      noise_deg: float = 6.0, curl_range=(0.75, 1.2), names=None):
    """(theta (n, 121) radians, labels (n,) pose names): random variations of the named poses.

    Each sample picks a pose (uniformly from ``names``, default all), scales all curls by a
    factor in ``curl_range``, jitters each finger's curl by +-15 %, adds N(0, noise_deg^2)
    to every hand DOF and clips to the limits. With side='both' the two hands get
    independent samples. Deterministic in ``seed``.
    """
    skeleton = skeleton or _skeleton()
    names = list(names or POSES)
    bad = [k for k in names if k not in POSES]
    if bad:
        raise KeyError(f"unknown hand poses {bad}; known: {sorted(POSES)}")
    rng = np.random.default_rng(seed)
    left_dofs = skeleton.group_dofs("hand_l")
    base = {k: left_hand_theta(k, skeleton) for k in names}
    sides = ["l", "r"] if side == "both" else [side]
    theta = np.zeros((int(n), skeleton.n_dofs))
    labels = []
    for s in sides:
        pick = rng.integers(len(names), size=int(n))
        labels.append([names[i] for i in pick])
        left = np.stack([base[names[i]] for i in pick])
        scale = rng.uniform(*curl_range, size=(int(n), 1))
        finger_jitter = {f: rng.uniform(0.85, 1.15, size=int(n)) for f in FINGERS}
        for f in FINGERS:
            for k in range(3):
                d = _dof(skeleton, f"{f}_{k + 1}_l", "x")
                left[:, d] *= scale[:, 0] * finger_jitter[f]
        left[:, left_dofs] += rng.normal(size=(int(n), len(left_dofs))) * np.radians(noise_deg)
        theta += place_hand(skeleton, skeleton.clamp(left), s)
    return theta, np.array(labels[0] if len(labels) == 1 else [f"{a}|{b}" for a, b in zip(*labels)])


def _skeleton():
    from ghum_dr.kinematics import load_skeleton

    return load_skeleton()
