"""Scan registration: seconds per scan, memory peak and errors (world test split, real scans).

Usage (from the repository root; each call registers at most ``--limit`` new scans and
resumes from the JSON it writes, so long runs are split into calls under 10 minutes)::

    python benchmarks/bench_register.py --world /tmp/team/world_clean --models ghuml \\
        --tag clean_ghuml --landmark-cache /tmp/lm_clean --limit 3
    python benchmarks/bench_register.py --real --models ghuml --tag real_ghuml    # no --world: real scans only

Per scan: wall and CPU seconds of ``register_scan`` (``time.process_time``: the machine is
shared, so CPU time is the comparable number; stage timings inside), landmark capture
seconds (renders + MediaPipe + triangulation, skipped when a cached ``landmarks.json`` is
found under ``--landmark-cache/<item id>/``; it is written there otherwise), the process's
peak resident memory after the scan (``ru_maxrss``; the process only grows), the
per-region metrics of :func:`ghum_dr.register.registration_metrics` (ICP, Chamfer; vertex
error for world items, against the world's ground truth), and for world items the
triangulated landmarks against the ground-truth keypoints (mm: body joints, face, hands)
and the scan's noise level in ICP units (:func:`noise_level_mm`).
Real scans from ``../shared/data/scans`` (``--real``): the DancingGirl and Maria statues
(bodies in drapery, PLY without colour: grey renders, no ground truth) and the Lee Perry-Smith head (OBJ + colour map,
units detected). Writes ``OUT/register_<tag>.json``. Steady state is not separated: each
registration runs for tens of seconds, and first-call numpy/scipy costs are negligible.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "scans"
REAL = {"dancinggirl": ("dancinggirl_thorvaldsen_statue/DancingGirl.ply", "body"),
        "maria": ("maria_thorvaldsen_statue/Maria.ply", "body"),
        "lee_perry_smith_head": ("lee_perry_smith_head_scan/LeePerrySmith.obj", "head")}
LANDMARK_GROUPS = {"body_joints": ("mediapipe_pose",), "face": ("mediapipe_face",),
                   "hands": ("mediapipe_hand_l", "mediapipe_hand_r")}


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def landmark_accuracy(found, truth) -> dict:
    """Triangulated landmarks vs the world's ground-truth keypoints (GHUM truth mesh and
    joints through the keypoint tables), per group: count, median and mean error (mm), and
    the median against the keypoints moved by the packaged landmark calibration
    (``calibrated_median_mm``: what is left after removing MediaPipe's measured bias)."""
    import ghum_dr
    from ghum_dr.register.calibration import default_calibration, expected_landmarks, world_sample

    ghum = ghum_dr.load("ghum-artist")  # the world's truth is in the artist's rig
    sample = world_sample(truth, found, ghum)
    out = {}
    for group, names in LANDMARK_GROUPS.items():
        errors, calibrated = [], []
        for name in names:
            if name not in found.sets:
                continue
            points = np.asarray(found.sets[name]["points"], np.float64)
            ok = np.isfinite(points).all(1)
            for reference, into in ((expected_landmarks(sample, name, ghum), errors),
                                    (expected_landmarks(sample, name, ghum, default_calibration()), calibrated)):
                into += (1000 * np.linalg.norm(points[ok] - reference[ok], axis=1)).tolist()
        out[group] = ({"n": len(errors), "median_mm": float(np.median(errors)), "mean_mm": float(np.mean(errors)),
                       "calibrated_median_mm": float(np.median(calibrated))} if errors else {"n": 0})
    return out


def noise_level_mm(scan_points, truth) -> float:
    """The scan's own ICP error: mean |normal component| (mm) of each scan point's offset
    from the ground-truth surface point it was sampled at (world truth arrays; flying-pixel
    outliers excluded). A perfect registration scores this, not zero."""
    import ghum_dr

    a, faces = truth.arrays, np.asarray(ghum_dr.load("ghum-artist").faces)
    V, tri, ok = truth.ghum_vertices, a["scan_triangle"], ~a["scan_outlier"]
    corners = V[faces[tri]]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    offset = scan_points - np.einsum("nk,nkd->nd", a["scan_barycentric"], corners)
    return float(1000 * np.abs((offset * normal).sum(1))[ok].mean())


def get_landmarks(scan, kind, views, cache: Path | None):
    """(ScanLandmarks or None, seconds spent detecting or None when cached, message)."""
    from ghum_dr.register.landmarks import NoLandmarksError, ScanLandmarks, capture_landmarks

    if cache is not None and (cache / "landmarks.json").is_file():
        return ScanLandmarks.load(cache / "landmarks.json"), None, "cached"
    if cache is not None and (cache / "none.txt").is_file():
        return None, None, (cache / "none.txt").read_text()
    t0 = time.perf_counter()
    try:
        found, _ = capture_landmarks(scan, views_per_radius=views, kind=kind)
    except NoLandmarksError as exc:
        found, message = None, str(exc)
    else:
        message = "detected"
    seconds = round(time.perf_counter() - t0, 1)
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        if found is not None:
            found.save(cache / "landmarks.json")
        else:
            (cache / "none.txt").write_text(message)
    return found, seconds, message


def run_one(scan, model, kind, truth=None, views=6, cache=None, units="auto", config=None):
    from ghum_dr.register import register_scan, registration_metrics
    from ghum_dr.register.scan import prepare_scan

    out = {"n_points": int(len(scan.points)), "kind": kind}
    clean, _ = prepare_scan(scan, kind=kind, units=units)
    found, seconds, message = get_landmarks(clean, kind, views, cache)
    out["landmark_seconds"], out["landmark_status"] = seconds, message
    landmarks = None
    if found is not None:
        landmarks = found.for_model(model)
        out["landmarks"] = found.count()
        if truth is not None:
            out["landmark_accuracy"] = landmark_accuracy(found, truth)
    t0, c0 = time.perf_counter(), time.process_time()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reg = register_scan(clean, model, kind=kind, landmarks=landmarks, config=config)
    out["register_seconds"] = round(time.perf_counter() - t0, 1)
    out["register_cpu_seconds"] = round(time.process_time() - c0, 1)
    out["warnings"] = [str(w.message) for w in caught]
    out["init"] = reg.report["init"]
    out["uncovered_fraction"] = reg.report["uncovered_fraction"]
    out["stage_seconds"] = {k: round(v, 1) for k, v in reg.report["timings"].items()}
    truth_vertices = None
    if truth is not None:
        truth_vertices = truth.ghum_vertices if model.family == "ghum" else truth.ghuml_vertices
    out["metrics"] = registration_metrics(model, reg.vertices, clean.points, truth_vertices)
    out["region"] = "all" if kind == "body" else kind
    out["peak_rss_mb"] = round(peak_mb(), 0)
    return out


def register_config(overrides: list[str]):
    """A RegisterConfig with ``FIELD=VALUE`` overrides (Python literals); clear errors for
    unknown fields or values that are not literals."""
    import ast

    from ghum_dr.register import RegisterConfig

    fields = {f.name for f in dataclasses.fields(RegisterConfig)}
    values = {}
    for item in overrides:
        name, sep, text = item.partition("=")
        if not sep or name not in fields:
            raise SystemExit(f"--config {item!r}: expected FIELD=VALUE with FIELD one of {sorted(fields)}")
        try:
            values[name] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            raise SystemExit(f"--config {item!r}: {text!r} is not a Python literal (a number, tuple, ...)") from None
    return RegisterConfig(**values)


def save(path: Path, result: dict) -> None:
    from ghum_dr.io import atomic_path, commit

    path, tmp = atomic_path(path)
    tmp.write_text(json.dumps(result, indent=1, default=lambda v: v.item() if isinstance(v, np.generic) else str(v)))
    commit(tmp, path)


def main(argv=None) -> int:
    import ghum_dr
    from ghum_dr.register import Scan, load_scan

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--world", type=Path, default=None, help="scan-world folder (none: real scans only)")
    p.add_argument("--split", default="test")
    p.add_argument("--kinds", nargs="+", default=["body", "head", "hand_l", "hand_r"])
    p.add_argument("--items", nargs="*", default=None, help="only world items whose id starts with one of these")
    p.add_argument("--models", nargs="+", default=["ghuml"])
    p.add_argument("--limit", type=int, default=None, help="register at most N new scans this call")
    p.add_argument("--views", type=int, default=6, help="landmark renders per sphere radius (3 radii)")
    p.add_argument("--landmark-cache", type=Path, default=None, help="folder of <item id>/landmarks.json")
    p.add_argument("--real", action="store_true", help="also the real scans in ../shared/data/scans")
    p.add_argument("--tag", default="world", help="output file register_<tag>.json")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    p.add_argument("--config", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="RegisterConfig overrides for ablations, e.g. tangent_lock=0 'acap_stiffness=(1, 0.1)'")
    args = p.parse_args(argv)
    path = args.out / f"register_{args.tag}.json"
    result = json.loads(path.read_text()) if path.is_file() else {"world": {}, "real": {}}
    result.update({"machine": {"platform": platform.platform(), "python": sys.version.split()[0],
                               "cpus": os.cpu_count(), "load_average": os.getloadavg()},
                   "world_path": str(args.world)})
    result.setdefault("commands", [])
    result["commands"] = sorted(set(result["commands"]) | {" ".join(sys.argv)})
    args.out.mkdir(parents=True, exist_ok=True)
    budget = args.limit if args.limit is not None else 10 ** 9
    config = register_config(args.config)
    earlier = result.get("config_overrides", [] if result["world"] or result["real"] else args.config)
    result["config_overrides"] = args.config
    if earlier != args.config:
        raise SystemExit(f"{path} holds results with --config {earlier}, not {args.config}: "
                         "pass another --tag")
    for name in args.models:
        model = ghum_dr.load(f"{ghum_dr.model_drjit.model_family(name)}-artist")  # registration deforms the artist template
        if args.world is not None:
            from ghum_dr.world import World

            world = World.open(args.world)
            items = [i for i in world.items_in(split=args.split) if i.kind in args.kinds
                     and (not args.items or any(i.id.startswith(x) for x in args.items))]
            for item in items:
                key = f"{name}/{item.id}"
                if key in result["world"] and "noise_level_mm" not in result["world"][key]:
                    result["world"][key]["noise_level_mm"] = noise_level_mm(item.load_scan().points, item.load_truth())
                    save(path, result)
                if key in result["world"] or budget <= 0:
                    continue
                s, t = item.load_scan(), item.load_truth()
                cache = args.landmark_cache / item.id if args.landmark_cache else None
                r = run_one(Scan(s.points, s.normals, s.colors, s.faces), model, item.kind, t, args.views,
                            cache, units="m", config=config)
                r["pose_kind"] = item.pose_kind
                r["noise_level_mm"] = noise_level_mm(s.points, t)
                result["world"][key] = r
                budget -= 1
                save(path, result)
                print(key, r["register_seconds"], "s", r["register_cpu_seconds"], "cpu s",
                      json.dumps(r["metrics"][r["region"]]), flush=True)
        if args.real and SHARED.is_dir():
            for key, (rel, kind) in REAL.items():
                if f"{name}/{key}" in result["real"] or budget <= 0:
                    continue
                cache = args.landmark_cache / key if args.landmark_cache else None
                r = run_one(load_scan(SHARED / rel), model, kind, views=args.views, cache=cache, config=config)
                result["real"][f"{name}/{key}"] = r
                budget -= 1
                save(path, result)
                print(name, key, r["register_seconds"], "s", json.dumps(r["metrics"][r["region"]]), flush=True)
    print("wrote", path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
