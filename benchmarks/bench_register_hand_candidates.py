"""Which finger pose would the free-form fit choose? For one hand of a world body: register
the scan (default settings), then run the ACAP rounds alone (no stage 2, no hand
restarts, the pose held) from the registration's pose with that hand's fingers replaced
by each candidate, and score each result by the hand region's ICP error.

Candidates: the fingers the registration chose (refined by the hand restarts on the
stage-2 shape-space rest shape), every gesture of the hand-pose library unrefined on the
registration's wrist, and, as a reference, the world's true finger angles. The hand
restarts choose on the shape-space rest shape; this measures whether the ICP error after
the free-form fit, the registration's own objective, would have chosen better.

Usage (from the repository root)::

    python benchmarks/bench_register_hand_candidates.py --world /tmp/team/world_clean \\
        --model ghum --item s000_02 --side l --landmark-cache DIR

Writes ``OUT/register_hand_candidates.json`` (one key per model / item / side; re-runs
replace their key). The world's hands are posed from the same library (plus a few degrees
of jitter), so the unrefined gestures are kinder to world hands than to real ones.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_register import ROOT, get_landmarks, save  # noqa: E402
from bench_register_noise_floor import body_item  # noqa: E402


def main(argv=None) -> dict:
    import ghum_dr
    from ghum_dr.prior.hand_poses import POSES
    from ghum_dr.register import RegisterConfig, Scan, register_scan, registration_metrics
    from ghum_dr.register.scan import prepare_scan
    from ghum_dr.world import World
    from ghum_dr.world.poses import gesture_pose

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--world", type=Path, required=True)
    p.add_argument("--model", default="ghum", choices=("ghum", "ghuml"))
    p.add_argument("--item", default="s000_02", help="prefix of a test body item id")
    p.add_argument("--side", default="l", choices=("l", "r"))
    p.add_argument("--gestures", nargs="*", default=None, help="library gestures to try (default: all)")
    p.add_argument("--landmark-cache", type=Path, default=None, help="folder of <item id>/landmarks.json")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = p.parse_args(argv)

    model = ghum_dr.load(f"{args.model}-artist")
    item = body_item(World.open(args.world), args.item)
    raw, truth_record = item.load_scan(), item.load_truth()
    scan, _ = prepare_scan(Scan(raw.points, raw.normals, raw.colors, raw.faces), kind="body", units="m")
    truth = truth_record.ghum_vertices if model.family == "ghum" else truth_record.ghuml_vertices
    found, _, status = get_landmarks(scan, "body", 6, args.landmark_cache and args.landmark_cache / item.id)
    landmarks = found.for_model(model) if found is not None else None
    fingers = model.skeleton.group_dofs(f"hand_{args.side}")

    def score(vertices) -> dict:
        m = registration_metrics(model, vertices, scan.points, truth)[f"hand_{args.side}"]
        return {"hand_icp_mm": round(m["icp_mm"], 4), "hand_chamfer_mm": round(m["chamfer_mm"], 4),
                "hand_vertex_mm": round(m["vertex_mm"], 3)}

    t0 = time.perf_counter()
    reg = register_scan(scan, model, kind="body", landmarks=landmarks)
    entry = {"landmarks": status, "register_seconds": round(time.perf_counter() - t0, 1),
             "registration": score(reg.vertices)}
    true_angles = np.asarray(truth_record.params["theta"], float)[fingers]
    candidates = {"chosen (refined)": reg.theta[fingers], "truth": true_angles}
    for name in args.gestures or sorted(POSES):
        candidates[name] = gesture_pose(name, args.side, skeleton=model.skeleton)[fingers]
    acap_only = RegisterConfig(param_iterations=0, hand_restart_iterations=0, acap_pose_iterations=0)
    results = {}
    for name, angles in tqdm(candidates.items(), desc="candidates", unit="hand"):
        theta = reg.theta.copy()
        theta[fingers] = angles
        theta = model.skeleton.clamp(theta)
        fitted = register_scan(scan, model, kind="body", landmarks=landmarks, config=acap_only,
                               init={"theta": theta, "translation": reg.translation, "beta_b": reg.beta_b})
        angle_error = np.degrees(np.abs(theta[fingers] - true_angles)).mean()
        results[name] = {**score(fitted.vertices), "finger_angle_error_deg": round(float(angle_error), 2)}
        print(f"{name:>18}: {results[name]}", flush=True)
    lowest = min((n for n in results if n != "truth"), key=lambda n: results[n]["hand_icp_mm"])
    entry.update(candidates=results, lowest_icp_candidate=lowest)
    path = args.out / "register_hand_candidates.json"
    everything = json.loads(path.read_text()) if path.is_file() else {}
    everything[f"{args.model}/{item.id}/hand_{args.side}"] = entry
    everything.setdefault("commands", []).append("benchmarks/bench_register_hand_candidates.py " + " ".join(
        str(a) for a in (argv if argv is not None else sys.argv[1:])))
    save(path, everything)
    print("lowest hand ICP:", lowest, results[lowest], "| wrote", path)
    return entry


if __name__ == "__main__":
    main()
