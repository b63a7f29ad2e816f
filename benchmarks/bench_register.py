"""Scan registration: seconds per scan, memory peak and errors (world test split, real scans).

Usage (from the repository root)::

    .venv/bin/python benchmarks/bench_register.py --world out/world \\
        --models ghuml --limit 1 --out benchmarks/results

Per scan: wall seconds of ``register_scan`` (stage timings inside), landmark capture
seconds (renders + MediaPipe + triangulation; bodies and heads with colour), the process's
peak resident memory after the scan (``ru_maxrss``; the process only grows), and the
per-region metrics of :func:`ghum_dr.register.registration_metrics` (ICP, Chamfer; vertex
error for world items, against the world's ground truth). Real scans from
``../shared/data/scans`` (skipped when absent): the DancingGirl statue (body, PLY without
colour: ICP only) and the Lee Perry-Smith head (OBJ + colour map, units detected).
Writes ``OUT/register.json``. Steady state is not separated: each registration runs
for tens of seconds, and its first-call numpy/scipy costs are negligible against that.
"""
from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "scans"
REAL = {"dancinggirl": ("dancinggirl_thorvaldsen_statue/DancingGirl.ply", "body"),
        "lee_perry_smith_head": ("lee_perry_smith_head_scan/LeePerrySmith.obj", "head")}


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_one(scan, model, kind, truth=None, views=6, detect=True):
    from ghum_dr.register import register_scan, registration_metrics
    from ghum_dr.register.landmarks import NoLandmarksError, capture_landmarks

    out = {"n_points": int(len(scan.points)), "kind": kind}
    landmarks = None
    if detect and kind in ("body", "head"):
        t0 = time.perf_counter()
        try:
            found, _ = capture_landmarks(scan, views_per_radius=views)
            landmarks = found.for_model(model)
            out["landmarks"] = found.count()
        except NoLandmarksError as exc:
            out["landmarks"] = str(exc)
        out["landmark_seconds"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    reg = register_scan(scan, model, kind=kind, landmarks=landmarks, units="auto")
    out["register_seconds"] = round(time.perf_counter() - t0, 1)
    out["stage_seconds"] = {k: round(v, 1) for k, v in reg.report["timings"].items()}
    points = scan.points * reg.report["scan"]["unit_scale"]
    out["metrics"] = registration_metrics(model, reg.vertices, points, truth)
    out["peak_rss_mb"] = round(peak_mb(), 0)
    return out


def main(argv=None) -> int:
    import ghum_dr
    from ghum_dr.register import Scan, load_scan

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--world", type=Path, default=Path("out/world"))
    p.add_argument("--split", default="test")
    p.add_argument("--kinds", nargs="+", default=["body"])
    p.add_argument("--models", nargs="+", default=["ghuml"])
    p.add_argument("--limit", type=int, default=1, help="world items per model")
    p.add_argument("--views", type=int, default=6)
    p.add_argument("--no-real", action="store_true")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = p.parse_args(argv)
    result = {"machine": {"platform": platform.platform(), "python": sys.version.split()[0]},
              "command": " ".join(sys.argv), "world": {}, "real": {}}
    for name in args.models:
        model = ghum_dr.load(name)
        if args.world.is_dir():
            from ghum_dr.world import World

            world = World.open(args.world)
            items = [i for i in world.items_in(split=args.split) if i.kind in args.kinds][:args.limit]
            for item in items:
                s, t = item.load_scan(), item.load_truth()
                truth = t.ghum_vertices if name == "ghum" else t.ghuml_vertices
                r = run_one(Scan(s.points, s.normals, s.colors, s.faces), model, item.kind, truth, args.views)
                result["world"][f"{name}/{item.id}"] = r
                print(name, item.id, r["register_seconds"], "s", json.dumps(r["metrics"]["all"]), flush=True)
        if not args.no_real and SHARED.is_dir():
            for key, (rel, kind) in REAL.items():
                r = run_one(load_scan(SHARED / rel), model, kind, views=args.views)
                result["real"][f"{name}/{key}"] = r
                print(name, key, r["register_seconds"], "s", json.dumps(r["metrics"]["all"]), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "register.json"
    path.write_text(json.dumps(result, indent=1, default=lambda v: v.item() if isinstance(v, np.generic) else str(v)))
    print("wrote", path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
