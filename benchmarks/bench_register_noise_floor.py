"""How much of a noisy scan's ICP error the template's resolution leaves: register one world
body twice, from its noisy scan and from the noise-free twin of the same surface (a world
generated with the same seed and ``noise_sigma=0``), and score each registration against
each scan.

The noise-free registration is the best this topology does on the true surface with the
same settings. Its ICP error on the *noisy* scan is the floor a registration of that scan
reaches: the noise and the mesh's chord error (flat triangles on a curved body) add up
point by point, so the floor sits above the scan's noise level
(:func:`bench_register.noise_level_mm`). When the noisy registration scores at or below
it, the excess over the noise level is the template's resolution, not the solver fitting
the noise. (Settings that let the vertices slide along the surface lower both, at the
cost of the correspondences: ``docs/registration.md``, "The two targets not met".)

Usage (from the repository root)::

    python benchmarks/bench_register_noise_floor.py --noisy /tmp/team/world_small \\
        --clean /tmp/team/world_clean --model ghuml --item s000_00 --landmark-cache DIR

Writes ``OUT/register_noise_floor.json`` (one key per model/item; the landmark cache is the
noisy world's: the same detections serve both registrations, so only the scan differs).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_register import ROOT, get_landmarks, noise_level_mm, save  # noqa: E402


def body_item(world, prefix: str):
    items = [i for i in world.items_in(split="test") if i.kind == "body" and i.id.startswith(prefix)]
    if len(items) != 1:
        raise SystemExit(f"{world.root}: expected one test body item starting with {prefix!r}, "
                         f"found {[i.id for i in items]}")
    return items[0]


def main(argv=None) -> int:
    import ghum_dr
    from ghum_dr.register import Scan, register_scan, registration_metrics
    from ghum_dr.register.scan import prepare_scan
    from ghum_dr.world import World

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--noisy", type=Path, required=True, help="world with the default scanner noise")
    p.add_argument("--clean", type=Path, required=True, help="the same world generated noise-free")
    p.add_argument("--model", default="ghuml")
    p.add_argument("--item", default="s000_00", help="prefix of a test body item id")
    p.add_argument("--landmark-cache", type=Path, default=None, help="folder of <item id>/landmarks.json")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = p.parse_args(argv)

    model = ghum_dr.load(f"{ghum_dr.model_drjit.model_family(args.model)}-artist")
    noisy, clean = body_item(World.open(args.noisy), args.item), body_item(World.open(args.clean), args.item)
    def truth_vertices(item):
        truth = item.load_truth()
        return truth, truth.ghum_vertices if model.family == "ghum" else truth.ghuml_vertices

    truth, true_vertices = truth_vertices(noisy)
    if not np.allclose(true_vertices, truth_vertices(clean)[1]):
        raise SystemExit(f"{args.clean} is not a noise-free twin of {args.noisy}: the item's surfaces differ")
    raw = {"noisy": noisy.load_scan(), "clean": clean.load_scan()}
    scans = {name: prepare_scan(Scan(s.points, s.normals, s.colors, s.faces), kind="body", units="m")[0]
             for name, s in raw.items()}
    cache = args.landmark_cache / noisy.id if args.landmark_cache else None
    found, _, message = get_landmarks(scans["noisy"], "body", 6, cache)
    landmarks = found.for_model(model) if found is not None else None
    out = {"noise_level_mm": noise_level_mm(raw["noisy"].points, truth), "landmarks": message}
    registrations = {name: register_scan(scan, model, kind="body", landmarks=landmarks).vertices
                     for name, scan in scans.items()}
    for reg_name, vertices in registrations.items():
        for scan_name, scan in scans.items():
            m = registration_metrics(model, vertices, scan.points, true_vertices)
            out[f"{reg_name}_registration_on_{scan_name}_scan"] = {r: m[r]["icp_mm"]
                                                                    for r in ("all", "body", "head", "hands")}
        out[f"{reg_name}_vertex_mm"] = m["all"]["vertex_mm"]
    path = args.out / "register_noise_floor.json"
    result = json.loads(path.read_text()) if path.is_file() else {}
    result[f"{model.family}/{noisy.id}"] = out
    result.setdefault("commands", [])
    result["commands"] = sorted(set(result["commands"]) | {" ".join(sys.argv)})
    args.out.mkdir(parents=True, exist_ok=True)
    save(path, result)
    print(json.dumps(out, indent=1))
    print("wrote", path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
