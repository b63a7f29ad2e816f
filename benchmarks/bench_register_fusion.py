"""Rest-shape fusion and posed registration with the rest prior, on a scan world.

Usage (from the repository root; resumable: each registration is cached under --cache,
so a run cut short by a time budget continues where it stopped)::

    nice .venv/bin/python benchmarks/bench_register_fusion.py --world /tmp/team/world_small \\
        --model ghuml --subjects 0 --landmarks /tmp/team/registrations/ghuml_v2 \\
        --cache /tmp/team/fusion_bench --out benchmarks/results

Per subject, against the world's ground truth (mm, mean per region; GHUML truth through
the GHUM -> GHUML correspondence):

- rest shape: the neutral body registered alone (``register_scan``) vs fused with the
  subject's close-ups (``fuse_rest_shape``), vertex error of X-bar against the subject's
  true rest shape after removing the mean offset (rest shapes are defined up to a
  translation); and the posed neutral body (vertices) both ways;
- posed bodies: ``register_scan`` without vs with the pull to the fused rest shape
  (``register_posed``), posed vertex error.

Close-ups (``--closeups``): ``neutral`` (default) re-scans the neutral body's true surface
with the world's head and hand scanners (``ghum_dr.world.scanner``, close-up noise, the
body moved by up to 5 cm): neutral close-ups of the same subject, the paper's setting,
which the small world lacks; ``world`` uses the world's own close-ups, which are an
expression head and gesture hands (not neutral: expected to hurt the face and fingers);
``none`` runs the fusion on the body scan alone (separates the close-ups' effect from the
constraints' and the rest prior's).
Landmarks are read from ``--landmarks/<item id>/landmarks.json`` (cached by
``ghum-dr register --world``); close-ups are aligned from the body's pose without
landmarks. Writes ``OUT/register_fusion.json`` (merged with earlier subjects' entries).
Wall and CPU seconds per step are recorded (the machine is shared: wall is 2-3x CPU).
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np


def region_errors(model, vertices, truth, centre: bool) -> dict:
    from ghum_dr.register.metrics import region_masks

    d = np.asarray(vertices) - np.asarray(truth)
    if centre:
        d = d - d.mean(0)
    e = 1000 * np.linalg.norm(d, axis=1)
    return {k: round(float(e[m].mean()), 2) for k, m in region_masks(model).items() if k != "all"} | {
        "all": round(float(e.mean()), 2)}


def truth_of(model, truth, rest: bool):
    ghum_v = truth.rest_ghum_vertices if rest else truth.ghum_vertices
    if model.family == "ghum":
        return ghum_v
    if not rest:
        return truth.ghuml_vertices
    from ghum_dr.template.mesh import ghum_mesh

    corners = ghum_mesh().triangles[np.asarray(model.arrays["correspondence_triangle"])]
    bary = np.asarray(model.arrays["correspondence_barycentric"], np.float64)
    return np.einsum("vc,vcd->vd", bary, ghum_v[corners])


def neutral_closeup(world, body_item, kind: str):
    """A neutral close-up of ``kind`` of the body item's subject: its true neutral surface
    (GHUM topology), moved by up to 5 cm, scanned like the world's close-ups (same
    scanner, crop, noise, outliers; seeded by subject and kind)."""
    from ghum_dr.register import Scan
    from ghum_dr.template.mesh import ghum_mesh
    from ghum_dr.world import generate, scanner

    config = generate.WorldConfig(**world.config)
    rng = np.random.default_rng([config.seed, body_item.subject, 50 + ("head", "hand_l", "hand_r").index(kind)])
    shift = rng.uniform(-0.05, 0.05, 3)
    posed = body_item.load_truth().ghum_vertices + shift
    mesh = ghum_mesh()
    labels, names = generate._part_labels()
    spec = generate._scanner_for(kind, config)
    wanted = np.isin(labels, [names.index(p) for p in spec.parts])
    region = np.flatnonzero(wanted)
    centre = 0.5 * (posed[region].min(0) + posed[region].max(0))
    s = scanner.scan_range_images(posed, mesh.triangles, spec, centre, region, wanted[mesh.triangles].all(axis=1),
                                  rng, config.closeup_noise_sigma, config.outlier_fraction)
    return Scan(s.points, s.normals)


def cached(path: Path, make):
    """Registration or RestShape from ``path`` if present, else ``make()`` saved there."""
    from ghum_dr.register.fusion import RestShape

    if path.is_file():
        if path.name.startswith("rest_shape"):
            return RestShape.load(path), None
        with np.load(path) as f:
            return {k: f[k] for k in f.files}, None
    t0, c0 = time.perf_counter(), time.process_time()
    value = make()
    value.save(path)
    return value, {"wall_s": round(time.perf_counter() - t0, 1), "cpu_s": round(time.process_time() - c0, 1)}


def variant_tag(args) -> str:
    """The cache and result key suffix of a non-default FusionConfig.acap_stiffness
    ('_stiffness<s1>-<s2>-...') and acap_reference ('_reference<name>'); '' for the defaults."""
    from ghum_dr.register.fusion import FusionConfig

    tag = ""
    if tuple(args.acap_stiffness) != FusionConfig().acap_stiffness:
        tag += "_stiffness" + "-".join(f"{v:g}" for v in args.acap_stiffness)
    if args.acap_reference != FusionConfig().acap_reference:
        tag += f"_reference{args.acap_reference}"
    return tag


def run_subject(world, subject, model, args) -> dict:
    from ghum_dr.register import register_scan
    from ghum_dr.register.fusion import (FusionConfig, SubjectScan, _world_scan, fuse_rest_shape, register_neutral,
                                         register_posed)
    from ghum_dr.register.landmarks import ScanLandmarks
    from ghum_dr.register.register import Registration

    def landmarks(item):
        path = args.landmarks / item.id / "landmarks.json" if args.landmarks else None
        return ScanLandmarks.load(path).for_model(model) if path and path.is_file() else None

    cache = args.cache / model.family / f"s{subject:03d}"
    cache.mkdir(parents=True, exist_ok=True)
    items = [i for i in world.items if i.subject == subject]
    body = next(i for i in items if i.kind == "body" and i.pose_kind == "neutral")
    if args.closeups == "world":
        closeups = [(i.id, i.kind, _world_scan(i)) for i in items if i.kind != "body"]
    elif args.closeups == "none":
        closeups = []
    else:
        closeups = [(f"s{subject:03d}_{k}_neutral_rescan", k, neutral_closeup(world, body, k))
                    for k in ("head", "hand_l", "hand_r")]
    posed = [i for i in items if i.kind == "body" and i.pose_kind != "neutral"][:args.posed]
    config = FusionConfig(rest_prior=args.rest_prior, neutral_pose_prior=args.neutral_pose_prior,
                          acap_stiffness=tuple(args.acap_stiffness), acap_reference=args.acap_reference)
    out = {"subject": subject, "body": body.id, "closeups": [c[0] for c in closeups],
           "closeup_points": [len(c[2].points) for c in closeups], "timings": {}}

    tag = f"pose_prior{config.neutral_pose_prior:g}"  # the neutral registration's prior (cache key)
    reg_path = cache / f"{body.id}_{tag}.npz"
    body_reg, t = cached(reg_path, lambda: register_neutral(_world_scan(body), model, landmarks(body), config))
    out["timings"]["body_alone"] = t
    if isinstance(body_reg, dict):   # from the cache: rebuild the fields fusion needs
        body_reg = Registration(body_reg["vertices"], body_reg["rest_vertices"], body_reg["theta"],
                                body_reg["translation"], body_reg["beta_b"], body_reg["affine"].astype(np.float64),
                                model.family, [], {})
    scans = [SubjectScan(_world_scan(body), "body", landmarks(body), body.id)]
    scans += [SubjectScan(scan, kind, None, name) for name, kind, scan in closeups]
    rest, t = cached(cache / f"rest_shape_{args.closeups}_{tag}{variant_tag(args)}.npz",
                     lambda: fuse_rest_shape(scans, model, config, body_registration=body_reg))
    out["timings"]["fusion"] = t
    out["fusion_report"] = rest.report
    truth = body.load_truth()
    rest_truth = truth_of(model, truth, rest=True)
    out["rest_vertex_mm"] = {"body_alone": region_errors(model, body_reg.rest_vertices, rest_truth, True),
                             "fused": region_errors(model, rest.vertices, rest_truth, True)}
    out["neutral_posed_vertex_mm"] = {"body_alone": region_errors(model, body_reg.vertices, truth_of(model, truth, False), False),
                                      "fused": region_errors(model, rest.posed(model, body.id),
                                                             truth_of(model, truth, False), False)}
    out["posed_vertex_mm"] = {}
    for item in posed:
        truth_v = truth_of(model, item.load_truth(), rest=False)
        plain, t1 = cached(cache / f"{item.id}_plain.npz",
                           lambda: register_scan(_world_scan(item), model, landmarks=landmarks(item)))
        prior, t2 = cached(cache / f"{item.id}_rest_prior{args.rest_prior:g}_{args.closeups}_{tag}{variant_tag(args)}.npz",
                           lambda: register_posed(_world_scan(item), model, rest, landmarks=landmarks(item), config=config))
        v = lambda r: r["vertices"] if isinstance(r, dict) else r.vertices  # noqa: E731
        out["posed_vertex_mm"][item.id] = {"without_prior": region_errors(model, v(plain), truth_v, False),
                                           "with_rest_prior": region_errors(model, v(prior), truth_v, False)}
        out["timings"][item.id] = {"without_prior": t1, "with_rest_prior": t2}
    return out


def main(argv=None) -> int:
    import ghum_dr
    from ghum_dr.io import atomic_path, commit
    from ghum_dr.register import RegisterConfig
    from ghum_dr.register.fusion import FusionConfig
    from ghum_dr.world import World

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--world", type=Path, required=True)
    p.add_argument("--model", default="ghuml", choices=("ghum", "ghuml"))
    p.add_argument("--subjects", type=int, nargs="+", default=[0])
    p.add_argument("--landmarks", type=Path, default=None, help="folder of <item id>/landmarks.json")
    p.add_argument("--closeups", default="neutral", choices=("neutral", "world", "none"),
                   help="neutral: re-scans of the neutral body's true head and hands; world: the world's "
                        "close-ups; none: the body scan alone (constraints and rounds, no close-ups)")
    p.add_argument("--posed", type=int, default=2, help="posed bodies per subject")
    p.add_argument("--rest-prior", type=float, default=None, help="default: FusionConfig().rest_prior")
    p.add_argument("--neutral-pose-prior", type=float, default=None, help="default: FusionConfig().neutral_pose_prior")
    p.add_argument("--acap-stiffness", type=float, nargs="+", default=None,
                   help="FusionConfig.acap_stiffness, one per round (default: FusionConfig's)")
    p.add_argument("--acap-reference", default=None, choices=("body", "shape_space"),
                   help="FusionConfig.acap_reference (default: FusionConfig's)")
    p.add_argument("--cache", type=Path, default=Path("out/bench_fusion"))
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = p.parse_args(argv)
    if args.rest_prior is None:
        args.rest_prior = FusionConfig().rest_prior
    if args.neutral_pose_prior is None:
        args.neutral_pose_prior = FusionConfig().neutral_pose_prior
    if args.acap_reference is None:
        args.acap_reference = FusionConfig().acap_reference
    if args.acap_stiffness is None:
        args.acap_stiffness = list(FusionConfig().acap_stiffness)
    model = ghum_dr.load(f"{ghum_dr.model_drjit.model_family(args.model)}-artist")  # fusion deforms the artist template
    world = World.open(args.world)
    path = args.out / "register_fusion.json"
    result = json.loads(path.read_text()) if path.is_file() else {}
    result.update({"benchmark": "register_fusion", "world": str(args.world), "machine": platform.processor() or platform.machine(),
                   "command": "benchmarks/bench_register_fusion.py " + " ".join(argv if argv is not None else __import__("sys").argv[1:])})
    # session 6: calibrated landmarks and 3 stage-2 starts (results of older solvers keep their keys)
    key = (f"{model.family}_{args.closeups}_closeups_rest_prior{args.rest_prior:g}"
           f"_neutral_pose_prior{args.neutral_pose_prior:g}_calibrated_starts{RegisterConfig().param_starts}"
           f"{variant_tag(args)}")
    entries = result.setdefault(key, {})
    for subject in args.subjects:
        entries[f"s{subject:03d}"] = run_subject(world, subject, model, args)
        args.out.mkdir(parents=True, exist_ok=True)
        target, tmp = atomic_path(path)
        tmp.write_text(json.dumps(result, indent=1, default=float))
        commit(tmp, target)
        print(json.dumps(entries[f"s{subject:03d}"]["rest_vertex_mm"]), json.dumps(entries[f"s{subject:03d}"]["posed_vertex_mm"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
