"""BVH motion capture files: reader and forward kinematics.

``read_bvh(path) -> Motion`` parses the HIERARCHY (ROOT / JOINT / End Site blocks with
OFFSET and CHANNELS) and the MOTION section (``Frames:``, ``Frame Time:``, one line of
channel values per frame). Conventions of the format, as implemented here:

- Rotation channels are Euler angles in degrees, composed in the order they are listed:
  ``CHANNELS 3 Zrotation Yrotation Xrotation`` means ``R_local = Rz Ry Rx`` (intrinsic),
  so a point in the joint's frame maps to its parent's as ``p_parent = offset + t + R_local p``.
  Any order and any subset of the three axes is accepted (per joint).
- Position channels (usually only on the root) add to the joint's OFFSET, in file units.
- ``Motion.positions(unit=..., up=...)`` gives world joint positions (F, J, 3) in metres
  (file units times ``unit``), optionally turned from a Z-up file into the toolkit's Y-up.

Errors are :class:`BvhError` (a ValueError) naming the file, line and what was expected:
unknown keywords or channel names, wrong channel counts, a frame line with the wrong number
of values, fewer frame lines than ``Frames:`` announces (a truncated file) and clips with no
frames (``allow_empty=True`` reads those).
"""
from __future__ import annotations

import dataclasses
import os

import numpy as np

from ghum_dr.kinematics import axis_rotation

ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
#: Rotations that turn a file's up axis into the toolkit's +Y (right-handed).
UP_AXES = {"y": np.eye(3), "z": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])}


class BvhError(ValueError):
    """A malformed or unusable BVH file (the message names the file, line and problem)."""


@dataclasses.dataclass
class Motion:
    """A parsed BVH clip.

    names: joint names (J,), file order (parents before children); ``End Site`` blocks are
    not joints but their offsets are kept in ``end_offsets`` (joint index -> (3,) offset).
    parents: (J,) int, -1 for the root. offsets: (J, 3) file units. channels: per joint the
    channel names in file order. values: (F, C) float64 channel values (degrees / file
    units), C = total channel count. frame_time: seconds per frame. path: source file.
    """

    names: list
    parents: np.ndarray
    offsets: np.ndarray
    channels: list
    end_offsets: dict
    values: np.ndarray
    frame_time: float
    path: str = ""

    @property
    def n_frames(self) -> int:
        return int(self.values.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"{self.path}: no joint {name!r}; joints are {self.names}") from None

    def subsample(self, fps: float) -> "Motion":
        """Every k-th frame, k = round(file fps / fps) (>= 1); frame_time scaled by k."""
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps!r}.")
        step = max(1, int(round(self.fps / fps)))
        return dataclasses.replace(self, values=self.values[::step], frame_time=self.frame_time * step)

    def local_transforms(self):
        """(rotations (F, J, 3, 3), translations (F, J, 3) file units) of each joint in its
        parent's frame: translation = offset (+ position channels)."""
        f, j = self.n_frames, len(self.names)
        rot = np.broadcast_to(np.eye(3), (f, j, 3, 3)).copy()
        trans = np.broadcast_to(self.offsets, (f, j, 3)).copy()
        col = 0
        for k, chans in enumerate(self.channels):
            for name in chans:
                v = self.values[:, col]
                col += 1
                if name in POSITION_CHANNELS:
                    trans[:, k, POSITION_CHANNELS.index(name)] += v
                else:
                    rot[:, k] = rot[:, k] @ axis_rotation(ROTATION_CHANNELS.index(name), np.radians(v))
        return rot, trans

    def global_transforms(self):
        """World (rotations (F, J, 3, 3), positions (F, J, 3) file units) of every joint."""
        local_rot, local_trans = self.local_transforms()
        rot = np.empty_like(local_rot)
        pos = np.empty_like(local_trans)
        for k, p in enumerate(self.parents):
            if p < 0:
                rot[:, k], pos[:, k] = local_rot[:, k], local_trans[:, k]
            else:
                rot[:, k] = rot[:, p] @ local_rot[:, k]
                pos[:, k] = pos[:, p] + np.einsum("fij,fj->fi", rot[:, p], local_trans[:, k])
        return rot, pos

    def positions(self, unit: float = 1.0, up: str = "y", end_sites: bool = False):
        """World joint positions (F, J, 3) in metres = file units * ``unit``, turned so that
        the file's ``up`` axis ('y' or 'z') becomes +Y. With ``end_sites=True`` also returns
        {joint index: (F, 3) end-site position} for the joints that have one."""
        if up not in UP_AXES:
            raise ValueError(f"up must be one of {sorted(UP_AXES)}, got {up!r}.")
        rot, pos = self.global_transforms()
        turn = UP_AXES[up] * float(unit)
        out = pos @ turn.T
        if not end_sites:
            return out
        ends = {k: (pos[:, k] + np.einsum("fij,j->fi", rot[:, k], off)) @ turn.T
                for k, off in self.end_offsets.items()}
        return out, ends


class _Tokens:
    """Whitespace tokens with their line numbers, for error messages."""

    def __init__(self, lines, path):
        self.items = [(tok, n + 1) for n, line in enumerate(lines) for tok in line.split()]
        self.pos = 0
        self.path = path

    def error(self, message, line=None):
        line = line if line is not None else (self.items[min(self.pos, len(self.items) - 1)][1]
                                               if self.items else 0)
        return BvhError(f"{self.path}:{line}: {message}")

    def next(self, what):
        if self.pos >= len(self.items):
            raise self.error(f"unexpected end of file, expected {what} (truncated file?)")
        tok, line = self.items[self.pos]
        self.pos += 1
        return tok, line

    def expect(self, word):
        tok, line = self.next(repr(word))
        if tok != word:
            raise self.error(f"expected {word!r}, got {tok!r}", line)

    def number(self, what):
        tok, line = self.next(what)
        try:
            return float(tok)
        except ValueError:
            raise self.error(f"expected a number for {what}, got {tok!r}", line) from None


def _parse_hierarchy(tokens: _Tokens):
    names, parents, offsets, channels, ends = [], [], [], [], {}
    tokens.expect("HIERARCHY")
    tok, line = tokens.next("'ROOT'")
    if tok != "ROOT":
        raise tokens.error(f"expected 'ROOT', got {tok!r}", line)
    stack = []  # open blocks: joint index or None for an End Site

    def open_joint(parent):
        name, line = tokens.next("a joint name")
        if name in names:
            raise tokens.error(f"duplicate joint name {name!r}", line)
        names.append(name)
        parents.append(parent)
        tokens.expect("{")
        tokens.expect("OFFSET")
        offsets.append([tokens.number(f"{name} OFFSET") for _ in range(3)])
        tok, line = tokens.next("'CHANNELS'")
        if tok != "CHANNELS":
            raise tokens.error(f"joint {name!r}: expected 'CHANNELS' after OFFSET, got {tok!r}", line)
        count_tok, line = tokens.next("a channel count")
        if not count_tok.isdigit() or not 0 <= int(count_tok) <= 6:
            raise tokens.error(f"joint {name!r}: channel count must be an integer 0-6, got "
                               f"{count_tok!r}", line)
        chans = []
        for _ in range(int(count_tok)):
            ch, line = tokens.next(f"a channel name of {name!r}")
            if ch not in ROTATION_CHANNELS + POSITION_CHANNELS:
                raise tokens.error(f"joint {name!r}: unknown channel {ch!r} (declared "
                                   f"{count_tok} channels; known: {ROTATION_CHANNELS + POSITION_CHANNELS})",
                                   line)
            if ch in chans:
                raise tokens.error(f"joint {name!r}: channel {ch!r} listed twice", line)
            chans.append(ch)
        channels.append(chans)
        stack.append(len(names) - 1)

    open_joint(-1)
    while stack:
        tok, line = tokens.next("'JOINT', 'End', or '}'")
        if tok == "JOINT":
            if stack[-1] is None:
                raise tokens.error("a JOINT inside an End Site block", line)
            open_joint(stack[-1])
        elif tok == "End":
            tokens.expect("Site")
            tokens.expect("{")
            tokens.expect("OFFSET")
            ends[stack[-1]] = np.array([tokens.number("End Site OFFSET") for _ in range(3)])
            tokens.expect("}")
        elif tok == "}":
            stack.pop()
        elif tok == "CHANNELS":
            raise tokens.error(f"a second CHANNELS line for joint {names[stack[-1]]!r}", line)
        else:
            raise tokens.error(f"unknown keyword {tok!r} in the hierarchy (expected JOINT, "
                               "End Site or '}')", line)
    return names, np.array(parents), np.array(offsets, float), channels, ends


def read_bvh(path, allow_empty: bool = False) -> Motion:
    """Read a BVH file (see the module docstring). Raises :class:`BvhError` on bad input,
    ``FileNotFoundError`` when it does not exist."""
    path = os.fspath(path)
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        lines = fh.read().splitlines()
    motion_at = next((i for i, ln in enumerate(lines) if ln.strip().startswith("MOTION")), None)
    if motion_at is None:
        raise BvhError(f"{path}: no MOTION section (truncated file?)")
    tokens = _Tokens(lines[:motion_at], path)
    names, parents, offsets, channels, ends = _parse_hierarchy(tokens)
    if tokens.pos != len(tokens.items):
        raise tokens.error(f"unexpected {tokens.items[tokens.pos][0]!r} after the hierarchy")
    n_frames, frame_time, body = _parse_motion_header(lines, motion_at, path)
    n_channels = sum(len(c) for c in channels)
    rows = [(i, ln) for i, ln in enumerate(body, start=motion_at + 4) if ln.strip()]
    if len(rows) < n_frames:
        raise BvhError(f"{path}: 'Frames: {n_frames}' but only {len(rows)} frame lines "
                       "(truncated file?)")
    if len(rows) > n_frames:
        raise BvhError(f"{path}:{rows[n_frames][0]}: {len(rows) - n_frames} more frame lines than "
                       f"'Frames: {n_frames}' announces")
    values = np.empty((n_frames, n_channels))
    for k, (line_no, text) in enumerate(rows):
        parts = text.split()
        if len(parts) != n_channels:
            raise BvhError(f"{path}:{line_no}: frame {k} has {len(parts)} values; the hierarchy "
                           f"declares {n_channels} channels")
        try:
            values[k] = [float(v) for v in parts]
        except ValueError as error:
            raise BvhError(f"{path}:{line_no}: frame {k}: {error}") from None
    if n_frames == 0 and not allow_empty:
        raise BvhError(f"{path}: the clip has no frames ('Frames: 0')")
    if not np.all(np.isfinite(values)):
        raise BvhError(f"{path}: non-finite channel values")
    return Motion(names, parents, offsets, channels, ends, values, frame_time, path)


def _parse_motion_header(lines, motion_at, path):
    def field(i, key):
        if i >= len(lines) or not lines[i].strip().startswith(key):
            raise BvhError(f"{path}:{i + 1}: expected '{key} <value>' (truncated file?)")
        text = lines[i].split(":", 1)[1].strip()
        try:
            return float(text)
        except ValueError:
            raise BvhError(f"{path}:{i + 1}: bad {key!r} value {text!r}") from None

    frames = field(motion_at + 1, "Frames:")
    if frames < 0 or frames != int(frames):
        raise BvhError(f"{path}:{motion_at + 2}: 'Frames:' must be a non-negative integer, got {frames}")
    frame_time = field(motion_at + 2, "Frame Time:")
    if not frame_time > 0:
        raise BvhError(f"{path}:{motion_at + 3}: 'Frame Time:' must be > 0 seconds, got {frame_time}")
    return int(frames), frame_time, lines[motion_at + 3:]
