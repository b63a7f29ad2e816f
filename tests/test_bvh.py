"""BVH reader: hierarchy, channel orders, offsets, units, frame rate, forward kinematics, errors."""
import os

import numpy as np
import pytest

from conftest import SHARED_DATA
from ghum_dr.prior.bvh import BvhError, read_bvh

HIERARCHY = """HIERARCHY
ROOT hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT knee
  {
    OFFSET 0 -10 0
    CHANNELS 3 {order}
    JOINT ankle
    {
      OFFSET 0 -8 0
      CHANNELS 1 Xrotation
      End Site
      {
        OFFSET 0 0 3
      }
    }
  }
}
MOTION
Frames: {frames}
Frame Time: 0.0083333
"""


def write(tmp_path, frames, order="Zrotation Yrotation Xrotation", n_frames=None, name="clip.bvh"):
    text = HIERARCHY.replace("{order}", order).replace(
        "{frames}", str(len(frames) if n_frames is None else n_frames))
    text += "".join(" ".join(f"{v:g}" for v in row) + "\n" for row in frames)
    path = tmp_path / name
    path.write_text(text)
    return path


def rot(axis, deg):
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = np.eye(3)
    m[i, i] = m[j, j] = c
    m[i, j], m[j, i] = -s, s
    return m


def test_hierarchy_and_frame_rate(tmp_path):
    m = read_bvh(write(tmp_path, [[0] * 10, [1] * 10, [2] * 10, [3] * 10]))
    assert m.names == ["hips", "knee", "ankle"]
    assert m.parents.tolist() == [-1, 0, 1]
    assert m.channels[2] == ["Xrotation"]
    assert m.n_frames == 4 and abs(m.fps - 120.0) < 0.01
    np.testing.assert_allclose(m.end_offsets[2], [0, 0, 3])
    half = m.subsample(60)
    assert half.n_frames == 2 and abs(half.fps - 60.0) < 0.01
    np.testing.assert_array_equal(half.values[1], m.values[2])


@pytest.mark.parametrize("order", ["Zrotation Yrotation Xrotation", "Xrotation Yrotation Zrotation",
                                   "Yrotation Xrotation Zrotation"])
def test_forward_kinematics_follows_channel_order(tmp_path, order):
    angles = {"X": 30.0, "Y": -20.0, "Z": 50.0}
    knee = [angles[c[0]] for c in order.split()]
    frame = [1, 2, 3, 90, 0, 0] + knee + [45]
    m = read_bvh(write(tmp_path, [frame], order=order))
    pos, ends = m.positions(unit=0.5, end_sites=True)
    R_root = rot(2, 90)
    R_knee = np.eye(3)
    for c in order.split():
        R_knee = R_knee @ rot("XYZ".index(c[0]), angles[c[0]])
    root = np.array([1.0, 2.0, 3.0])
    knee_p = root + R_root @ [0, -10, 0]
    ankle_p = knee_p + R_root @ R_knee @ [0, -8, 0]
    tip = ankle_p + R_root @ R_knee @ rot(0, 45) @ [0, 0, 3]
    np.testing.assert_allclose(pos[0], 0.5 * np.stack([root, knee_p, ankle_p]), atol=1e-9)
    np.testing.assert_allclose(ends[2][0], 0.5 * tip, atol=1e-9)
    # a Z-up file turned to Y-up: the file's +Z becomes +Y
    z_up = m.positions(unit=1.0, up="z")
    np.testing.assert_allclose(z_up[0, 0], [1.0, 3.0, -2.0], atol=1e-9)


def test_errors_name_the_problem(tmp_path):
    ok = [[0] * 10]
    with pytest.raises(BvhError, match="unknown channel 'Wrotation'"):
        read_bvh(write(tmp_path, ok, order="Zrotation Wrotation Xrotation"))
    with pytest.raises(BvhError, match=r"frame 1 has 9 values; the hierarchy declares 10 channels"):
        read_bvh(write(tmp_path, [[0] * 10, [0] * 9]))
    with pytest.raises(BvhError, match=r"'Frames: 5' but only 2 frame lines \(truncated file\?\)"):
        read_bvh(write(tmp_path, [[0] * 10, [0] * 10], n_frames=5))
    with pytest.raises(BvhError, match=r"no frames"):
        read_bvh(write(tmp_path, [], n_frames=0))
    assert read_bvh(write(tmp_path, [], n_frames=0), allow_empty=True).n_frames == 0
    cut = write(tmp_path, ok).read_text().split("MOTION")[0][:-40]
    (tmp_path / "cut.bvh").write_text(cut)
    with pytest.raises(BvhError, match="no MOTION section"):
        read_bvh(tmp_path / "cut.bvh")
    (tmp_path / "cut2.bvh").write_text(cut + "\nMOTION\nFrames: 1\nFrame Time: 0.01\n" + "0 " * 10)
    with pytest.raises(BvhError, match="unexpected end of file"):
        read_bvh(tmp_path / "cut2.bvh")
    bad_count = write(tmp_path, ok).read_text().replace("CHANNELS 1 Xrotation", "CHANNELS 2 Xrotation")
    (tmp_path / "count.bvh").write_text(bad_count)
    with pytest.raises(BvhError, match="unknown channel '}'|channel"):
        read_bvh(tmp_path / "count.bvh")


def test_unknown_skeleton_and_missing_joints(tmp_path):
    from ghum_dr.prior.retarget import RIGS, detect_rig, marker_targets

    m = read_bvh(write(tmp_path, [[0] * 10]))
    with pytest.raises(BvhError, match="unknown skeleton"):
        detect_rig(m)
    with pytest.raises(BvhError, match=r"needs joints \['Hips'"):
        marker_targets(m, RIGS["cmu31"])


CGSPEED = os.path.join(SHARED_DATA, "mocap", "cgspeed_original", "02_01.bvh")


@pytest.mark.skipif(not os.path.isfile(CGSPEED), reason="shared mocap data not present")
def test_real_cmu_clip_units():
    m = read_bvh(CGSPEED)
    assert len(m.names) == 31 and m.n_frames == 343 and abs(m.fps - 120) < 0.1
    pos = m.positions(unit=(1.0 / 0.45) * 2.54 / 100.0)
    head, foot = pos[:, m.index("Head")], pos[:, m.index("LeftFoot")]
    height = np.median(head[:, 1] - foot[:, 1])
    assert 1.2 < height < 1.6  # head joint above the ankle, metres
