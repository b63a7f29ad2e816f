"""The ACAP stage alone, started from the scan world's truth: what the free-form rounds do
to a registration that begins with the true rest shape and the true angles.

Usage (from the repository root)::

    python benchmarks/bench_register_from_truth.py --world /tmp/team/world_clean \\
        --model ghum --items s000_01_body_mocap s000_02_body_random

For each body scan: the vertex error (mm, per region) of the template's linear blend
skinning of the true rest shape at the true angles (no fitting), then of
:func:`ghum_dr.register.register_scan` with that pose and rest shape as its start and ACAP
reference (``init``, ``rest_prior`` at weight 0), no stage-2 iterations, no hand restarts
and no pose updates: only the ACAP rounds move, once with the joint centres held in each
Gauss-Newton step and once with ``exact_joint_centres``. The world's bodies are posed by
MakeHuman's dual-quaternion rig, so the first line is the skinning mismatch and the others
show whether the rounds reduce it or drift. Writes ``OUT/register_from_truth.json`` (one
key per model / item / variant; re-runs replace their keys).
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def truth_start(model, item):
    """(scan, truth vertices (V, 3), rest (V, 3), theta, translation) of a world body in
    ``model``'s topology; the translation absorbs the rigs' mean offset."""
    from ghum_dr.register.articulation import Articulation
    from ghum_dr.register.scan import Scan, prepare_scan

    s, t = item.load_scan(), item.load_truth()
    a = t.arrays
    scan, _ = prepare_scan(Scan(s.points, s.normals, s.colors, s.faces), kind="body", units="m")
    rest = a["expressed_rest_ghum_vertices"]
    truth = t.ghum_vertices if model.family == "ghum" else t.ghuml_vertices
    if model.family == "ghuml":   # the rest shape carried onto GHUML as the world carries its truth
        from ghum_dr.template import ghuml
        from ghum_dr.template.mesh import ghum_mesh
        from ghum_dr.world.generate import shipped_ghuml_correspondence
        rest = ghuml.transfer(rest, shipped_ghuml_correspondence(), ghum_mesh().triangles)
    theta = np.asarray(a["theta"], float)
    art = Articulation(model)
    translation = a["translation"] + (truth - art.pose(rest, theta, a["translation"]).vertices).mean(0)
    return scan, truth, rest, theta, translation


def region_errors(model, vertices, truth) -> dict:
    from ghum_dr.register.metrics import region_masks

    e = 1000 * np.linalg.norm(vertices - truth, axis=1)
    return {r: round(float(e[m].mean()), 3) for r, m in region_masks(model).items()}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--world", required=True)
    parser.add_argument("--model", default="ghum", choices=["ghum", "ghuml"])
    parser.add_argument("--items", nargs="+", required=True, help="world body item ids")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = parser.parse_args(argv)

    import ghum_dr
    from ghum_dr.register import RegisterConfig, register_scan, registration_metrics
    from ghum_dr.register.articulation import Articulation
    from ghum_dr.world import World

    model = ghum_dr.load(f"{args.model}-artist")
    items = {i.id: i for i in World.open(args.world).items}
    path = Path(args.out) / "register_from_truth.json"
    results = json.loads(path.read_text()) if path.is_file() else {}
    for item_id in args.items:
        if item_id not in items or items[item_id].kind != "body":
            raise SystemExit(f"bench_register_from_truth: {item_id!r} is not a body item of {args.world}")
        scan, truth, rest, theta, translation = truth_start(model, items[item_id])
        lbs = Articulation(model).pose(rest, theta, translation).vertices
        entry = {"lbs_at_truth_vertex_mm": region_errors(model, lbs, truth)}
        for variant, exact in (("centres_held", False), ("exact_joint_centres", True)):
            config = RegisterConfig(param_iterations=0, hand_restart_iterations=0, acap_pose_iterations=0,
                                    exact_joint_centres=exact)
            start = time.perf_counter()
            reg = register_scan(scan, model, kind="body", rest_prior=rest, config=config,
                                init={"theta": theta, "translation": translation})
            metrics = registration_metrics(model, reg.vertices, scan.points, truth)
            entry[variant] = {"vertex_mm": region_errors(model, reg.vertices, truth),
                              "icp_mm": round(metrics["all"]["icp_mm"], 4),
                              "acap_seconds": round(reg.report["timings"]["acap_s"], 1),
                              "wall_seconds": round(time.perf_counter() - start, 1)}
            print(args.model, item_id, variant, entry[variant], flush=True)
        results[f"{args.model}/{item_id}"] = entry
    results["machine"] = {"platform": platform.platform(), "processor": platform.processor()}
    results["command"] = "python benchmarks/bench_register_from_truth.py --world WORLD --model M --items ..."
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=1))
    tmp.replace(path)
    print("wrote", path)
    return results


if __name__ == "__main__":
    main()
