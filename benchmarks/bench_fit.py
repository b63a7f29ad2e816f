"""Speed and convergence of the fitting engine (``ghum_dr.fit``) on synthetic GHUM renders.

Usage (from the repository root)::

    .venv/bin/python benchmarks/bench_fit.py --out benchmarks/results
    .venv/bin/python benchmarks/bench_fit.py --out /tmp/r --quick      # fewer repeats / fits

Writes ``OUT/fit_speed.json`` and prints a summary. Sections:

- ``iteration``: one objective evaluation (model forward, renders, losses, ``dr.backward``,
  gradient to numpy) at ``--size`` (default 256x256) for the term sets ``keypoints``,
  ``silhouette+keypoints`` and ``silhouette+parts+keypoints`` (the part render's coverage
  is the silhouette: one part render of 6 passes, no separate silhouette render), median /
  p10 / p90 over ``--repeats`` evaluations after warm-up, timed to ``dr.sync_thread()``.
  Target: <= 0.3 s for silhouette + parts + keypoints.
- ``fit``: whole monocular fits (default :class:`FitConfig`, plus ``render_size`` 256) of
  the synthetic recovery case of ``tests/test_fit.py``: wall time (target <= 60 s), time
  per stage, mean body-joint error (no alignment and translation-aligned), IoU, shape error.
- ``recovery`` (``OUT/fit_recovery.json``): the monocular recovery case (default
  :class:`FitConfig`, 128 px) drawn with ``--recovery-seeds`` on each of
  ``--recovery-models`` (default: the artist and the trained GHUM), every model fitting its
  own truths: per-case and mean joint errors (raw and translation-aligned), IoU, shape
  error. One case is one draw of an ill-posed problem (depth vs body size); compare means.
  Rows are checkpointed, so an interrupted run resumes.
- ``optimizers``: L-BFGS-B vs projected Adam from the same starts: (a) each render-free
  stage (global, body, shape) and the render stage (full) run from the state the default
  pipeline reaches before it, recording the objective after every evaluation and the
  evaluations / seconds needed to reach within 1% / 10% of the best value either found;
  (b) whole fits with ``optimizer="lbfgsb"`` / ``"adam"`` / ``"auto"`` (L-BFGS-B for
  render-free stages, Adam for render stages): final objective, joint error, IoU, time.

All times are wall-clock on whatever else the machine runs: ``loadavg_*`` records the load.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:
    sys.path.insert(0, REPO)


def stats(samples_s) -> dict:
    a = np.asarray(samples_s, float)
    return {"median_s": float(np.median(a)), "p10_s": float(np.percentile(a, 10)),
            "p90_s": float(np.percentile(a, 90)), "min_s": float(a.min()), "n": int(a.size)}


def load_avg():
    try:
        return list(os.getloadavg())
    except OSError:
        return None


# ----------------------------------------------------------------------------- the case
def synthetic_case(model, n_views, size, parts=False, seed=3):
    """The recovery case of tests/test_fit.py (same truth, cameras and targets; ``seed``
    draws another truth the same way)."""
    from ghum_dr.fit import FitTargets
    from ghum_dr.keypoints import keypoints_numpy
    from ghum_dr.scenes import SilhouetteRenderer, look_at

    p = model.sample(seed=seed, pose_scale=0.12, shape_scale=1.0, expression_scale=0.5)
    p.theta[0, :3] = [0.05, np.radians(20), 0.0]
    p.translation[0] = [0.05, 0.0, 0.1]
    out = model(p)
    v = out.vertices.numpy()[0]
    kp3 = keypoints_numpy(model, out, "mediapipe_pose")[0]
    targets = []
    for k in range(n_views):
        a = np.radians(15 + 360.0 * k / n_views)
        eye = np.array([0.0, 0.1, 0.0]) + 3.4 * np.array([np.sin(a), 0.05, np.cos(a)])
        cam = look_at(eye, [0.0, 0.05, 0.05], width=size, height=size, fov_y_deg=30)
        cover = SilhouetteRenderer(cam, model.faces, v, 64, 1).render(None, seed=99).numpy()
        labels = None
        if parts:
            from ghum_dr.scenes.parts import render_part_labels

            labels = render_part_labels(v, model.faces, model.part_labels, cam,
                                        n_parts=len(model.part_names))
        pts = cam.project(kp3)
        targets.append(FitTargets(camera=cam, mask=(cover >= 0.5).astype(np.float32), parts=labels,
                                  keypoints={"mediapipe_pose": (pts, np.ones(len(pts)))},
                                  name=f"cam{k}"))
    return p, out, targets


def metrics(model, result, p_true, out_true) -> dict:
    body = np.array([i for i, j in enumerate(model.skeleton.joints) if j.group == "body"])
    jt, jf = out_true.joints.numpy()[0][body], result.joints[body]

    def rest(beta):
        q = model.zero_params(1)
        q.beta_b[0] = beta
        o = model(q)
        return o.vertices.numpy()[0] - o.joints.numpy()[0][0]

    vt = rest(p_true.beta_b[0])
    return {
        "joint_error_mm": float(np.linalg.norm(jf - jt, axis=1).mean() * 1e3),
        "joint_error_translation_aligned_mm": float(
            np.linalg.norm((jf - jf.mean(0)) - (jt - jt.mean(0)), axis=1).mean() * 1e3),
        "shape_error_mm": float(np.linalg.norm(rest(result.params.beta_b[0]) - vt, axis=1).mean() * 1e3),
        "mean_shape_error_mm": float(np.linalg.norm(rest(np.zeros(model.n_shape)) - vt, axis=1).mean() * 1e3),
        "iou": [None if v is None else float(v) for v in result.iou],
        "keypoint_error_px": result.keypoint_error_px,
        "chosen_init": result.init,
        "final_objective": float(result.losses["total"]),
        "seconds": float(result.timings["total"]),
        "stage_seconds": {k: float(result.timings[k]) for k in ("global", "body", "shape", "full")
                          if k in result.timings},
        "stage_evaluations": {k: int(result.timings[k + "_evaluations"])
                              for k in ("global", "body", "shape", "full")
                              if k + "_evaluations" in result.timings},
    }


# ----------------------------------------------------------------------------- sections
def bench_iteration(model, size, repeats) -> dict:
    import drjit as dr

    from ghum_dr.fit import FitConfig
    from ghum_dr.fit import fitting as F

    p, out, targets = synthetic_case(model, 1, size, parts=True)
    cfg = FitConfig(render_size=size, progress=False)
    start = p.numpy()
    start.theta[0, F._free_theta(model, ["body"])] += 0.02
    res = {"size": size, "spp": cfg.spp, "spp_grad": cfg.spp_grad}
    variants = {
        "keypoints": ({"keypoints", "pose_prior", "joint_limits", "latent"}, False),
        "silhouette+keypoints": ({"keypoints", "silhouette", "pose_prior", "joint_limits", "latent"}, False),
        "silhouette+parts+keypoints": ({"keypoints", "silhouette", "parts", "pose_prior",
                                        "joint_limits", "latent"}, True),
    }
    for name, (terms, with_parts) in variants.items():
        ts = targets if with_parts else [F.FitTargets(camera=t.camera, mask=t.mask,
                                                      keypoints=t.keypoints) for t in targets]
        kpm = F._KeypointModel(model)
        views, _ = F._prepare_views(model, ts, cfg, kpm)
        obj = F._Objective(model, views, cfg, kpm, F._Losses())
        lay = F._full_layout(model, start, ["body"], cfg, False, *model.joint_limits)
        x = lay.x0()
        samples = []
        for i in range(repeats + 3):
            dr.sync_thread()
            t0 = time.perf_counter()
            f, g, values = obj(lay, x + 1e-4 * i, terms, i)
            dr.sync_thread()
            if i >= 3:
                samples.append(time.perf_counter() - t0)
        res[name] = {**stats(samples), "terms": sorted(values)}
        print(f"  iteration {size}px {name:28s} median {res[name]['median_s']:.3f} s "
              f"(p10 {res[name]['p10_s']:.3f}, p90 {res[name]['p90_s']:.3f})")
    res["target_s"] = 0.3
    return res


def bench_fits(model, sizes, optimizers) -> dict:
    from ghum_dr.fit import FitConfig, fit

    res = {}
    p, out, targets = synthetic_case(model, 1, 128)
    for size in sizes:
        for opt in optimizers:
            key = f"render{size}_{opt}"
            r = fit(model, targets, FitConfig(progress=False, render_size=size, optimizer=opt))
            res[key] = metrics(model, r, p, out)
            m = res[key]
            print(f"  fit {key:18s} {m['seconds']:6.1f} s  joint error {m['joint_error_mm']:5.1f} mm "
                  f"(aligned {m['joint_error_translation_aligned_mm']:5.1f})  IoU {m['iou'][0]:.3f}  "
                  f"shape {m['shape_error_mm']:.1f}/{m['mean_shape_error_mm']:.1f} mm  "
                  f"objective {m['final_objective']:.5f}")
    res["target_s"] = 60.0
    return res


def _reach(curve, times, best):
    out = {}
    for tol in (0.01, 0.10):
        hit = np.flatnonzero(np.minimum.accumulate(curve) <= best * (1 + tol))
        out[f"within_{int(tol * 100)}pct"] = (None if not len(hit) else
                                              {"evaluations": int(hit[0] + 1),
                                               "seconds": float(times[hit[0]])})
    return out


def _timed_recorder_class():
    from ghum_dr.fit import fitting as F

    class TimedRecorder(F._Recorder):
        def __init__(self, *args):
            super().__init__(*args)
            self.t0 = time.perf_counter()
            self.stamps = []

        def __call__(self, x, f, values):
            super().__call__(x, f, values)
            self.stamps.append(time.perf_counter() - self.t0)

    return TimedRecorder


def bench_optimizers(model) -> dict:
    """Each stage from the same start, both optimisers (see the module docstring)."""
    from ghum_dr.fit import FitConfig
    from ghum_dr.fit import fitting as F

    _TimedRecorder = _timed_recorder_class()
    p, out, targets = synthetic_case(model, 1, 128)
    cfg = FitConfig(progress=False)
    kpm = F._KeypointModel(model)
    views, _ = F._prepare_views(model, targets, cfg, kpm)
    obj = F._Objective(model, views, cfg, kpm, F._Losses())
    lower, upper = model.joint_limits
    start = F._init_pose(model, "rest", views[0].camera)
    start.translation[0] = F._estimate_translation(model, kpm, views, F._observations(views, kpm), start)
    plan = [("global", [], cfg.global_iterations), ("body", ["body"], cfg.body_iterations),
            ("shape", ["body"], cfg.shape_iterations), ("full", ["body"], cfg.full_iterations)]
    res = {}
    state = start
    for stage, groups, budget in plan:
        terms = obj.default_terms(stage)
        entry = {"terms": sorted(terms), "budget": budget}
        finals = {}
        for opt in ("lbfgsb", "adam"):
            layout = F._Layout(base=state.numpy(), theta_free=F._free_theta(model, groups) if groups
                               else np.zeros(0, int), root_free=True, R_ref=F._root_rotation(state),
                               trans_free=True, beta_b_free=stage in ("shape", "full"),
                               beta_f_free=False, lower=lower, upper=upper, beta_bound=cfg.beta_bound)
            history = []
            rec = _TimedRecorder(history, "rest", stage, None)
            if opt == "lbfgsb":
                x, msg = F._run_lbfgsb(obj, layout, terms, layout.x0(), budget, 7, rec,
                                       cfg.lbfgsb_maxcor, cfg.lbfgsb_scale)
            else:
                x, msg = F._run_adam(obj, layout, terms, layout.x0(), budget, 7, rec, cfg.adam_lr,
                                     cfg.adam_lr_final, stochastic=stage == "full")
            stamps = rec.stamps
            # score the result with the same fixed seed for both optimisers
            f_end, _, _ = obj(layout, x, terms, 12345, grad=False)
            curve = np.array([r["total"] for r in history])
            finals[opt] = (f_end, layout.params(x))
            entry[opt] = {"evaluations": len(curve), "seconds": stamps[-1] if stamps else 0.0,
                          "first": float(curve[0]), "best_seen": float(curve.min()),
                          "final_fixed_seed": float(f_end), "message": msg,
                          "curve": [float(c) for c in curve], "_times": stamps}
        best = min(min(entry[o]["curve"]) for o in ("lbfgsb", "adam"))
        for opt in ("lbfgsb", "adam"):
            entry[opt].update(_reach(np.array(entry[opt]["curve"]), entry[opt].pop("_times"), best))
        entry["faster"] = min(("lbfgsb", "adam"), key=lambda o: (
            (entry[o]["within_1pct"] or {"seconds": np.inf})["seconds"], entry[o]["final_fixed_seed"]))
        state = finals["lbfgsb"][1]  # the next stage starts from the default pipeline's state
        res[stage] = entry
        print(f"  stage {stage:6s}: L-BFGS-B {entry['lbfgsb']['final_fixed_seed']:.5f} "
              f"({entry['lbfgsb']['seconds']:.1f} s, to 1%: {entry['lbfgsb']['within_1pct']})  "
              f"Adam {entry['adam']['final_fixed_seed']:.5f} ({entry['adam']['seconds']:.1f} s, "
              f"to 1%: {entry['adam']['within_1pct']})  -> {entry['faster']}")
    return res


def bench_recovery(names, seeds, path) -> dict:
    """Monocular recovery of ``seeds`` truths per model, resumable (rows in ``path``)."""
    from tqdm import tqdm

    import ghum_dr
    from ghum_dr.fit import FitConfig, fit

    rows = json.loads(open(path).read())["rows"] if os.path.isfile(path) else []
    done = {(r["model"], r["seed"]) for r in rows}
    todo = [(n, s) for n in names for s in seeds if (n, s) not in done]
    models = {}
    for name, seed in tqdm(todo, desc="recovery fits"):
        model = models.setdefault(name, ghum_dr.load(name))
        p, out, targets = synthetic_case(model, 1, 128, seed=seed)
        row = {"model": name, "seed": seed, **metrics(model, fit(model, targets, FitConfig(progress=False)), p, out)}
        rows.append(row)
        print(f"  {name} seed {seed}: {row['joint_error_mm']:.1f} mm "
              f"(aligned {row['joint_error_translation_aligned_mm']:.1f}), IoU {row['iou'][0]:.3f}")
        _write_json(path, {"rows": rows})
    summary = {}
    for name in names:
        mine = [r for r in rows if r["model"] == name and r["seed"] in seeds]
        summary[name] = {key: float(np.mean([r[key] for r in mine])) for key in
                         ("joint_error_mm", "joint_error_translation_aligned_mm", "shape_error_mm",
                          "mean_shape_error_mm")}
        summary[name]["median_joint_error_mm"] = float(np.median([r["joint_error_mm"] for r in mine]))
        summary[name]["cases"] = len(mine)
        print(f"  {name}: mean {summary[name]['joint_error_mm']:.1f} mm, aligned "
              f"{summary[name]['joint_error_translation_aligned_mm']:.1f} mm over {len(mine)} cases")
    result = {"seeds": list(seeds), "summary": summary, "rows": rows}
    _write_json(path, result)
    return result


def _write_json(path, value) -> str:
    from ghum_dr.io import atomic_path, commit

    final, tmp = atomic_path(path)
    tmp.write_text(json.dumps(value, indent=1, default=float))
    return commit(tmp, final)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=os.path.join(REPO, "benchmarks", "results"))
    ap.add_argument("--model", default="ghum")
    ap.add_argument("--size", type=int, default=256, help="per-iteration benchmark resolution")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--quick", action="store_true", help="3 repeats, default-size fit only")
    ap.add_argument("--skip", nargs="*", default=[], choices=("iteration", "fit", "recovery", "optimizers"))
    ap.add_argument("--recovery-models", nargs="+", default=["ghum-artist", "ghum-trained"])
    ap.add_argument("--recovery-seeds", nargs="+", type=int, default=list(range(3, 11)))
    args = ap.parse_args(argv)

    import drjit as dr
    import mitsuba as mi

    import ghum_dr

    model = ghum_dr.load(args.model)
    report = {"machine": {"platform": platform.platform(), "processor": platform.processor(),
                          "cpus": os.cpu_count(), "python": platform.python_version(),
                          "drjit": dr.__version__, "mitsuba": mi.__version__,
                          "variant": mi.variant()},
              "model": args.model, "loadavg_start": load_avg()}
    t0 = time.perf_counter()
    if "iteration" not in args.skip:
        print("per-iteration time")
        report["iteration"] = bench_iteration(model, args.size, 3 if args.quick else args.repeats)
    if "fit" not in args.skip:
        print("whole monocular fits")
        report["fit"] = bench_fits(model, [128] if args.quick else [128, 256],
                                   ["lbfgsb"] if args.quick else ["lbfgsb", "adam", "auto"])
    if "recovery" not in args.skip:
        print("monocular recovery, artist vs trained")
        os.makedirs(args.out, exist_ok=True)
        report["recovery"] = bench_recovery(args.recovery_models, args.recovery_seeds,
                                            os.path.join(args.out, "fit_recovery.json"))["summary"]
    if "optimizers" not in args.skip:
        print("L-BFGS-B vs Adam per stage (same starts)")
        report["optimizers"] = bench_optimizers(model)
    report["seconds"] = time.perf_counter() - t0
    report["loadavg_end"] = load_avg()

    path = os.path.join(args.out, "fit_speed.json")
    if os.path.isfile(path):  # keep the sections this run skipped
        report = {**json.loads(open(path).read()), **report}
    print(f"wrote {_write_json(path, report)} in {report['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
