"""Landmark calibration: the detectors' measured bias against GHUM's keypoint definitions.

MediaPipe's points are not GHUM's joint centres and surface points: on the scan world's
renders (31 bodies) its shoulders sit 2.4 cm above the shoulder joint centres, its hips
1 cm inside, 1.8 cm above and 1.3 cm in front of the hip joints, its ears 2.8 cm in front
of the ear points of ``keypoints.json`` (medians; see ``docs/registration_history.md``, session 6). The bias moves with the body part, so it is measured as an
offset in rest coordinates carried by one joint (the **anchor**):

    triangulated landmark  ~  keypoint(posed body) + R_anchor @ offset

with R_anchor the anchor's world rotation (rest -> posed; identity at the rest pose). The
anchor is the keypoint's joint (joint keypoints) or the joint that skins its triangle most
(surface keypoints), or that joint's parent or grandparent, whichever predicts the bias
best: MediaPipe's shoulder, for one, follows the clavicle more than the upper arm. Offsets
are metres, GHUM rest coordinates (Y up, the body faces +Z, its left is +X).

:func:`measure_calibration` estimates them from triangulated landmarks of scans with ground
truth (the scan world): per keypoint and candidate anchor, the component-wise median of the
offsets over all scans, pooled with the mirrored offsets of its left/right counterpart
(x -> -x). A keypoint keeps the anchor with the lowest leave-one-scan-out median error, and
its offset only if that error is ``min_gain`` below the uncorrected one; the others are
left as defined. The packaged table
(``ghum_dr/assets/landmark_calibration.json``) is written by
``python -m ghum_dr.register.calibration`` and read by
:meth:`ghum_dr.register.landmarks.ScanLandmarks.for_model`.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
from importlib import resources
from pathlib import Path

import numpy as np

CALIBRATION_FILE = "landmark_calibration.json"
FORMAT = "ghum_dr.landmark_calibration/1"
MIRROR = np.diag([-1.0, 1.0, 1.0])   # rest-coordinate mirror (left <-> right)
ANCHOR_LEVELS = 3   # anchors tried per keypoint: its joint, parent and grandparent


@dataclasses.dataclass(frozen=True)
class LandmarkCalibration:
    """Offsets per keypoint: ``entries[(set name, keypoint name)] = (anchor joint name,
    offset (3,) metres, rest coordinates)``; ``report`` holds how they were measured."""

    entries: dict
    report: dict = dataclasses.field(default_factory=dict)

    def offset(self, set_name: str, keypoint: str):
        """(anchor joint name, offset (3,)) or None when the keypoint is not calibrated."""
        return self.entries.get((set_name, keypoint))

    def to_json(self) -> dict:
        sets = {}
        for (set_name, name), (anchor, offset) in sorted(self.entries.items()):
            sets.setdefault(set_name, {})[name] = {"anchor": anchor,
                                                   "offset": np.round(offset, 5).tolist()}
        return {"format": FORMAT, "frame": "metres, GHUM rest coordinates (Y up, body faces +Z, its "
                "left is +X), turned with the anchor joint's world rotation", "sets": sets, **self.report}

    @classmethod
    def from_json(cls, data: dict, source: str = "landmark calibration") -> "LandmarkCalibration":
        if data.get("format") != FORMAT:
            raise ValueError(f"{source}: format {data.get('format')!r}, expected {FORMAT!r}.")
        entries = {(set_name, name): (e["anchor"], np.asarray(e["offset"], np.float64))
                   for set_name, points in data["sets"].items() for name, e in points.items()}
        report = {k: v for k, v in data.items() if k not in ("format", "frame", "sets")}
        return cls(entries, report)

    def save(self, path) -> str:
        from ghum_dr.io import atomic_path, commit

        path, tmp = atomic_path(path)
        Path(tmp).write_text(json.dumps(self.to_json(), indent=1) + "\n")
        return commit(tmp, path)

    @classmethod
    def load(cls, path) -> "LandmarkCalibration":
        try:
            data = json.loads(Path(path).read_text())
        except ValueError as exc:
            raise ValueError(f"{path}: not a landmark calibration JSON ({exc}); write one with "
                             "`python -m ghum_dr.register.calibration`.") from exc
        return cls.from_json(data, str(path))


@functools.lru_cache(maxsize=1)
def default_calibration() -> LandmarkCalibration:
    """The packaged calibration of the landmark-capture pipeline (MediaPipe on Mitsuba renders)."""
    text = resources.files("ghum_dr.assets").joinpath(CALIBRATION_FILE).read_text()
    return LandmarkCalibration.from_json(json.loads(text), CALIBRATION_FILE)


def anchor_joints(ghum, set_name: str) -> list[str]:
    """Anchor joint name of every keypoint of a set (see the module docstring)."""
    from ghum_dr.keypoints import dense_skin_weights, keypoint_set, keypoint_weights

    kset, w = keypoint_set(set_name), keypoint_weights(ghum, set_name)
    skin = np.einsum("kc,kcj->kj", w.vertex_w, dense_skin_weights(ghum)[w.vertex_ids])   # (K, J)
    return [joint if kind == "joint" else ghum.skeleton.names[int(np.argmax(row))]
            for kind, joint, row in zip(kset.kinds, kset.joints, skin)]


@dataclasses.dataclass
class Sample:
    """One scan with ground truth: its triangulated ``landmarks``
    (:class:`~ghum_dr.register.landmarks.ScanLandmarks`), GHUM ``vertices`` (V, 3) and
    ``joints`` (J, 3) of the truth, and world joint ``rotations`` (J, 3, 3)."""

    landmarks: object
    vertices: np.ndarray
    joints: np.ndarray
    rotations: np.ndarray


def world_sample(truth, landmarks, ghum) -> Sample:
    """A :class:`Sample` of a scan-world item's ``truth`` (``item.load_truth()``), its joint
    rotations from GHUM's kinematics."""
    from ghum_dr.kinematics import forward_kinematics

    a = truth.arrays
    rot, _ = forward_kinematics(ghum.skeleton, a["theta"][None], a["translation"][None], a["rest_joints"],
                                np.asarray(ghum.arrays["joint_frames"], np.float64))
    return Sample(landmarks, np.asarray(truth.ghum_vertices, np.float64), np.asarray(truth.joints, np.float64),
                  rot[0])


def anchor_chain(ghum, joint: str, fingers: bool, levels: int = ANCHOR_LEVELS) -> list[str]:
    """``joint`` and up to ``levels - 1`` of its ancestors: the anchors tried for a keypoint.
    Without ``fingers`` the chain starts at the first joint above the fingers: a body
    detector's hand points (BlazePose's thumb, index, pinky) are coarse, and a registration
    without hand landmarks cannot estimate the finger angles that would carry them."""
    s = ghum.skeleton
    chain = [s.index(joint)]
    if not fingers:
        finger_joints = set(s.dof_joint[np.concatenate([s.group_dofs("hand_l"), s.group_dofs("hand_r")])].tolist())
        while chain[0] in finger_joints:
            chain[0] = int(s.parents[chain[0]])
    while len(chain) < levels and s.parents[chain[-1]] >= 0:
        chain.append(int(s.parents[chain[-1]]))
    return [s.names[j] for j in chain]


def expected_landmarks(sample: Sample, set_name: str, ghum, calibration: LandmarkCalibration | None = None):
    """(K, 3) where the detector's landmarks of a set lie on ``sample``'s truth: the keypoints,
    moved by R_anchor @ offset where ``calibration`` has an offset."""
    from ghum_dr.keypoints import keypoint_set, keypoints_numpy

    points = keypoints_numpy(ghum, (sample.vertices, sample.joints), set_name)[0]
    for k, name in enumerate(keypoint_set(set_name).names):
        found = calibration.offset(set_name, name) if calibration else None
        if found:
            points[k] += sample.rotations[ghum.skeleton.index(found[0])] @ found[1]
    return points


def local_offsets(samples: list[Sample], ghum) -> dict:
    """{(set, keypoint): (anchor names (C,), [(scan index, offsets (C, 3))])}: every landmark
    found, as offsets in the rest frame of each anchor of its :func:`anchor_chain`, with the
    mirrored samples of its left/right counterpart pooled in."""
    from ghum_dr.keypoints import keypoint_set

    raw, chains, anchors = {}, {}, {}
    for s, sample in enumerate(samples):
        for set_name, entry in sample.landmarks.sets.items():
            names, truth = keypoint_set(set_name).names, expected_landmarks(sample, set_name, ghum)
            if set_name not in anchors:
                anchors[set_name] = anchor_joints(ghum, set_name)
            for k, (point, anchor) in enumerate(zip(np.asarray(entry["points"], np.float64), anchors[set_name])):
                if not np.isfinite(point).all():
                    continue
                key = (set_name, names[k])
                chain = chains.setdefault(key, anchor_chain(ghum, anchor, set_name.startswith("mediapipe_hand_")))
                rot = sample.rotations[[ghum.skeleton.index(j) for j in chain]]
                raw.setdefault(key, []).append((s, np.einsum("cba,b->ca", rot, point - truth[k])))
    pooled = {}
    for key, values in raw.items():
        counterpart = _mirror_key(*key)
        mirrored = [(s, v @ MIRROR) for s, v in raw.get(counterpart, [])
                    if len(chains[counterpart]) == len(chains[key])]
        pooled[key] = (chains[key], values + mirrored)
    return pooled


def _mirror_key(set_name: str, name: str):
    from ghum_dr.keypoints import keypoint_set

    if set_name.startswith("mediapipe_hand_"):
        return ("mediapipe_hand_r" if set_name.endswith("_l") else "mediapipe_hand_l", name)
    kset = keypoint_set(set_name)
    return (set_name, kset.names[kset.mirror[kset.index(name)]])


def _leave_one_scan_out(scans: np.ndarray, offsets: np.ndarray) -> tuple[float, float]:
    """Median error (m) of offsets (n, 3) before and after correcting each scan's samples
    by the median of the other scans'."""
    before, after = [], []
    for s in np.unique(scans):
        held = scans == s
        before += np.linalg.norm(offsets[held], axis=1).tolist()
        after += np.linalg.norm(offsets[held] - np.median(offsets[~held], axis=0), axis=1).tolist()
    return float(np.median(before)), float(np.median(after))


def measure_calibration(samples: list[Sample], ghum, min_scans: int = 4, min_gain: float = 0.1,
                        report: dict | None = None) -> LandmarkCalibration:
    """Offsets from triangulated landmarks of scans with ground truth (see the module
    docstring). Each keypoint takes the anchor of its :func:`anchor_chain` with the lowest
    leave-one-scan-out median error. ``min_scans``: scans a keypoint must be found on;
    ``min_gain``: the relative drop of that error needed to keep the offset."""
    if not samples:
        raise ValueError("measure_calibration: no samples; give scans with landmarks and ground truth.")
    entries, stats = {}, {}
    for key, (chain, values) in sorted(local_offsets(samples, ghum).items()):
        scans = np.array([s for s, _ in values])
        offsets = np.array([v for _, v in values])                        # (n, C, 3)
        if len(np.unique(scans)) < min_scans:
            continue
        scores = [_leave_one_scan_out(scans, offsets[:, c]) for c in range(len(chain))]
        best = int(np.argmin([after for _, after in scores]))
        before, after = scores[best]
        keep = after < (1 - min_gain) * before
        stats["/".join(key)] = {"n": len(values), "median_mm": round(1000 * before, 1), "anchor": chain[best],
                                "calibrated_median_mm": round(1000 * after, 1), "used": bool(keep)}
        if keep:
            entries[key] = (chain[best], np.median(offsets[:, best], axis=0))
    return LandmarkCalibration(entries, {**(report or {}), "leave_one_scan_out": stats})


def main(argv=None):
    """Measure the packaged calibration from scan worlds with cached landmarks."""
    p = argparse.ArgumentParser(prog="python -m ghum_dr.register.calibration", description=main.__doc__)
    p.add_argument("--world", type=Path, action="append", required=True,
                   help="scan world (repeat; pairs with --landmarks in order)")
    p.add_argument("--landmarks", type=Path, action="append", required=True,
                   help="folder of <item id>/landmarks.json for that world")
    p.add_argument("--out", type=Path, default=Path(str(resources.files("ghum_dr.assets").joinpath(CALIBRATION_FILE))))
    args = p.parse_args(argv)
    if len(args.world) != len(args.landmarks):
        p.error("give one --landmarks folder per --world")
    import ghum_dr
    from ghum_dr.register.landmarks import ScanLandmarks
    from ghum_dr.world import World

    ghum = ghum_dr.load("ghum-artist")
    samples, used = [], []
    for world_path, folder in zip(args.world, args.landmarks):
        world = World.open(world_path)
        for item in world.items:
            path = folder / item.id / "landmarks.json"
            if item.kind == "body" and path.is_file():
                samples.append(world_sample(item.load_truth(), ScanLandmarks.load(path), ghum))
                used.append(f"{world_path.name}/{item.id}")
    report = {"measured_on": used, "detector": "capture_landmarks: MediaPipe Holistic + face crop on Mitsuba "
              "renders of world body scans, 6 views x 3 radii",
              "command": " ".join(["python -m ghum_dr.register.calibration", *(argv if argv is not None else sys.argv[1:])])}
    calibration = measure_calibration(samples, ghum, report=report)
    print(f"{len(calibration.entries)} keypoints calibrated from {len(samples)} scans -> {args.out}")
    calibration.save(args.out)


if __name__ == "__main__":
    main()
