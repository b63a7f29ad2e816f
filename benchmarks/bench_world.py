"""Speed, memory and size of the scan-world generator, plus a MediaPipe check on its renders.

Usage (from the repository root)::

    .venv/bin/python benchmarks/bench_world.py --out benchmarks/results
    .venv/bin/python benchmarks/bench_world.py --out /tmp/r --subjects 1   # quicker

Writes ``OUT/world.json`` (and ``OUT/world_mediapipe.png``: the renders MediaPipe saw,
with its landmarks). Sections:

- ``per_scan``: seconds per scan by kind (body, head, hand), generation (pose, skin, scan,
  colours, truth) and writing separately, median / min / max over the scans of subjects
  after the first (the first subject carries one-off costs: GHUML correspondence build,
  face-unit and target reads, Mitsuba start-up; reported in ``first_subject_s``);
  ``subject_s``: building one subject (shape targets, rig); ``contact_sheet_s``.
- ``dataset_200``: the wall time of a 200-scan dataset with the default mix per subject
  (1 neutral + 3 posed bodies, 1 head, 2 hands = 7 scans), estimated from the steady
  per-scan and per-subject times measured here (target < 600 s); ``cpu_s``: the same from
  process CPU time (all threads), the wall time to expect on an otherwise idle machine
  (an upper bound: Mitsuba traces on both cores).
- ``disk``: bytes per scan by kind (PLY + truth npz + meta JSON) and points per scan.
- ``memory_peak_mb``: peak resident memory of this process (``ru_maxrss``).
- ``shape``: height and BMI of the generated subjects.
- ``mediapipe``: MediaPipe Holistic on a 512 px render of a neutral body scan (pose
  landmarks found, median distance of 12 body landmarks to the projected truth joints)
  and MediaPipe FaceMesh on a render of a head close-up (face found, distance of its nose
  tip and chin points to the projected truth landmarks).
All times are wall-clock on whatever else the machine runs (``loadavg`` records the load).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:
    sys.path.insert(0, REPO)

# MediaPipe pose index -> GHUM joint for the body check
POSE_TO_JOINT = {11: "shoulder_l", 12: "shoulder_r", 13: "elbow_l", 14: "elbow_r", 15: "wrist_l",
                 16: "wrist_r", 23: "hip_l", 24: "hip_r", 25: "knee_l", 26: "knee_r",
                 27: "ankle_l", 28: "ankle_r"}


def timed_world(out: Path, subjects: int, poses: int, heads: int, hands: int, seed: int) -> dict:
    """Generate a world item by item, timing each stage."""
    from ghum_dr.world import generate
    from ghum_dr.world.contact import contact_sheet
    from ghum_dr.world.dataset import World

    config = generate.WorldConfig(subjects=subjects, poses=poses, heads=heads, hands=hands, seed=seed)
    mocap = generate.pose_sources.mocap_poses()
    items, splits = generate.plan_items(config, have_mocap=mocap is not None)
    manifest = {"format": generate.FORMAT, "config": generate.dataclasses.asdict(config),
                "subjects": [None] * subjects, "items": items, "complete": False}
    out.mkdir(parents=True, exist_ok=True)
    world = World(out, manifest)
    rows, subject_s, sheet_s, subject_cpu, sheet_cpu = [], [], [], [], []
    for s in range(subjects):
        t, c = time.perf_counter(), time.process_time()
        subject = generate.make_subject(config, s)
        subject_s.append(time.perf_counter() - t)
        subject_cpu.append(time.process_time() - c)
        manifest["subjects"][s] = generate.subject_record(subject, splits[s])
        for k, item in enumerate([i for i in world.planned if i.subject == s]):
            t0, c0 = time.perf_counter(), time.process_time()
            arrays, truth, params = generate.make_item(config, subject, generate._entry(item), k, mocap)
            t1 = time.perf_counter()
            generate.write_item(item, arrays, truth, params)
            t2, c2 = time.perf_counter(), time.process_time()
            size = sum(p.stat().st_size for p in (item.scan_path, item.truth_path, item.meta_path))
            rows.append({"subject": s, "kind": item.kind.split("_")[0], "generate_s": t1 - t0,
                         "write_s": t2 - t1, "cpu_s": c2 - c0, "bytes": size, "points": params["n_points"]})
        generate._write_json(out / "world.json", manifest)
        t, c = time.perf_counter(), time.process_time()
        contact_sheet(World(out, manifest), s, out / "contact" / f"s{s:03d}.png")
        sheet_s.append(time.perf_counter() - t)
        sheet_cpu.append(time.process_time() - c)
    return {"rows": rows, "subject_s": subject_s, "sheet_s": sheet_s, "subject_cpu_s": subject_cpu,
            "sheet_cpu_s": sheet_cpu, "world": World(out, manifest)}


def summarise(run: dict) -> dict:
    rows = run["rows"]
    steady = [r for r in rows if r["subject"] > 0] or rows
    per_scan = {}
    for kind in ("body", "head", "hand"):
        sel = [r for r in steady if r["kind"] == kind]
        if sel:
            total = np.array([r["generate_s"] + r["write_s"] for r in sel])
            per_scan[kind] = {"median_s": float(np.median(total)), "min_s": float(total.min()),
                              "max_s": float(total.max()), "n": len(sel),
                              "cpu_median_s": float(np.median([r["cpu_s"] for r in sel])),
                              "generate_median_s": float(np.median([r["generate_s"] for r in sel])),
                              "write_median_s": float(np.median([r["write_s"] for r in sel]))}
    disk = {kind: {"bytes_median": int(np.median([r["bytes"] for r in rows if r["kind"] == kind])),
                   "points_median": int(np.median([r["points"] for r in rows if r["kind"] == kind]))}
            for kind in ("body", "head", "hand") if any(r["kind"] == kind for r in rows)}
    subject_steady = float(np.median(run["subject_s"][1:] or run["subject_s"]))
    sheet = float(np.median(run["sheet_s"][1:] or run["sheet_s"]))
    mix = {"body": 4, "head": 1, "hand": 2}
    per_subject = sum(per_scan[k]["median_s"] * n for k, n in mix.items() if k in per_scan) \
        + subject_steady + sheet
    n_subjects = 200 / sum(mix.values())
    cpu_per_subject = sum(per_scan[k]["cpu_median_s"] * n for k, n in mix.items() if k in per_scan) \
        + float(np.median(run["subject_cpu_s"][1:] or run["subject_cpu_s"])) \
        + float(np.median(run["sheet_cpu_s"][1:] or run["sheet_cpu_s"]))
    first = [r["generate_s"] + r["write_s"] for r in rows if r["subject"] == 0]
    bytes_per_subject = sum(disk[k]["bytes_median"] * n for k, n in mix.items() if k in disk)
    return {"per_scan": per_scan, "subject_s": subject_steady, "contact_sheet_s": sheet,
            "first_subject_s": float(sum(first) + run["subject_s"][0] + run["sheet_s"][0]),
            "dataset_200": {"scans_per_subject": mix, "estimated_s": per_subject * n_subjects,
                            "cpu_s": cpu_per_subject * n_subjects,
                            "estimated_bytes": int(bytes_per_subject * n_subjects),
                            "target_s": 600.0},
            "disk": disk}


def mediapipe_check(world, out_png: Path) -> dict:
    from ghum_dr.fit.detect import NoPersonError, detect_person
    from ghum_dr.kinematics import load_skeleton
    from ghum_dr.scenes.render import save_png, to_srgb_uint8
    from ghum_dr.world.contact import framing_camera, render_scan

    skeleton = load_skeleton()
    result, pictures = {}, []
    body = world.items_in(pose_kind="neutral")[0]
    scan, truth = body.load_scan(), body.load_truth()
    cam = framing_camera(scan.points, 0.0, 512)
    image = to_srgb_uint8(render_scan(scan, cam, spp=16))
    try:
        det = detect_person(image)
    except NoPersonError as error:
        return {"body": {"item": body.id, "error": str(error)}}
    joints_px = cam.project(truth.joints)
    errors = [float(np.linalg.norm(det.pose[i] - joints_px[skeleton.index(j)]))
              for i, j in POSE_TO_JOINT.items() if det.pose_conf[i] > 0.5]
    result["body"] = {"item": body.id, "pose_landmarks_conf_gt_0_5": int((det.pose_conf > 0.5).sum()),
                      "median_px_to_truth_joints": float(np.median(errors)) if errors else None,
                      "n_joints_compared": len(errors), "face_found": bool(det.has_face),
                      "image_px": 512}
    pictures.append(_draw(image, det.pose[det.pose_conf > 0.5]))
    head = world.items_in(kind="head")[0]
    scan, truth = head.load_scan(), head.load_truth()
    cam = framing_camera(scan.points, 0.0, 512)
    image = to_srgb_uint8(render_scan(scan, cam, spp=16))
    face = face_mesh(image)  # a head close-up shows no body: Holistic needs one, FaceMesh does not
    with np.load(Path(REPO) / "ghum_dr" / "assets" / "ghum.npz") as a:
        names = [str(n) for n in a["landmark_names"]]
        tri, bary, triangles = a["landmark_triangles"], a["landmark_barycentric"], a["triangles"]
    entry = {"item": head.id, "face_found": face is not None, "image_px": 512}
    if face is not None:
        errors = {}
        for name, index in (("nose_tip", 1), ("chin", 152)):
            k = names.index(name)
            p = np.einsum("k,kc->c", bary[k], truth.ghum_vertices[triangles[tri[k]]])
            errors[name] = float(np.linalg.norm(face[index] - cam.project(p[None])[0]))
        entry["px_error"] = errors
    result["head"] = entry
    pictures.append(_draw(image, face[::6] if face is not None else np.zeros((0, 2))))
    save_png(out_png, np.concatenate(pictures, axis=1), linear=False)
    return result


def face_mesh(image: np.ndarray):
    """(478, 2) MediaPipe FaceMesh landmarks in pixels, or None."""
    import mediapipe as mp

    with mp.solutions.face_mesh.FaceMesh(static_image_mode=True, refine_landmarks=True,
                                         max_num_faces=1) as mesh:
        found = mesh.process(image).multi_face_landmarks
    if not found:
        return None
    h, w = image.shape[:2]
    return np.array([[p.x * w, p.y * h] for p in found[0].landmark])


def _draw(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    import cv2

    out = np.ascontiguousarray(image.copy())
    for x, y in points:
        cv2.circle(out, (int(x), int(y)), 3, (0, 255, 0), -1)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--subjects", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-mediapipe", action="store_true")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_world_") as tmp:
        run = timed_world(Path(tmp), args.subjects, poses=3, heads=1, hands=2, seed=args.seed)
        report = summarise(run)
        report["shape"] = [{k: s[k] for k in ("height_m", "bmi")} for s in run["world"].subjects]
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "world.json").write_text(json.dumps(report, indent=1))  # before the check
        if not args.no_mediapipe:
            report["mediapipe"] = mediapipe_check(run["world"], args.out / "world_mediapipe.png")
    report.update({"memory_peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                   "total_s": time.perf_counter() - started, "loadavg": list(os.getloadavg()),
                   "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
                   "subjects": args.subjects, "scans_per_subject": 7})
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "world.json").write_text(json.dumps(report, indent=1))
    for kind, r in report["per_scan"].items():
        print(f"{kind:5s} {r['median_s']:.2f} s/scan, {r['cpu_median_s']:.2f} s CPU (generate {r['generate_median_s']:.2f}, "
              f"write {r['write_median_s']:.2f}); {report['disk'][kind]['bytes_median'] / 1e6:.1f} MB, "
              f"{report['disk'][kind]['points_median']} points")
    d = report["dataset_200"]
    print(f"200 scans: ~{d['estimated_s']:.0f} s wall at this load, {d['cpu_s']:.0f} s CPU "
          f"(target {d['target_s']:.0f}), "
          f"~{d['estimated_bytes'] / 1e9:.2f} GB; memory peak {report['memory_peak_mb']:.0f} MB")
    if "mediapipe" in report:
        print("mediapipe:", json.dumps(report["mediapipe"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
