"""Kinematic priors: flow speed, retargeting speed, and fitting with / without the flow prior.

Usage (from the repository root)::

    .venv/bin/python benchmarks/bench_prior.py --out benchmarks/results
    .venv/bin/python benchmarks/bench_prior.py --out /tmp/r --skip fits recovery photos   # speed only

Writes ``OUT/prior.json``. Sections:

- ``flow``: log-density (numpy in / out, and Dr.Jit TensorXf forward + backward) and sampling
  for batch 1 and 1,024, body and hand flows; median of ``--repeats`` after warm-up, timed
  to ``dr.sync_thread()``; the first call (JIT compile) reported separately.
- ``retarget``: seconds per 1,000 frames (30 fps) on one CMU clip, and the numbers of the
  dataset build in ``--retarget-report`` (``report.json`` of ``ghum-dr prior retarget``).
- ``fits``: the monocular synthetic recovery case of ``tests/test_fit.py`` /
  ``bench_fit.py`` (keypoints + silhouette, default FitConfig) and its keypoint-only
  variant, fitted with no pose prior, the Gaussian prior and the flow prior (default
  ``pose_latent="staged"``): mean body-joint error (no alignment), IoU, time.
- ``recovery``: keypoint-only monocular recovery with two kinds of ground truth,
  independent Gaussian angles (the family of ``tests/test_fit.py``) and held-out mocap
  frames (:func:`recovery_truth`), ``--recovery-cases`` (8) per kind, fitted with the
  priors of ``--recovery-priors`` (:data:`RECOVERY_PRIORS`; default no prior, the Gaussian
  prior and the flow prior): per-case errors, and means / medians over the cases in
  ``summary``. ``--recovery-split validation`` fits the validation cases (other seeds and
  frames, used to choose settings) into section ``recovery_validation`` instead. Every fit
  is checkpointed to ``OUT/prior_recovery_rows.json`` (resume; delete it to refit).
- ``training``: copied from ``--training-report`` (held-out log-likelihood of the flows and
  the diagonal-Gaussian / GMM baselines, training time).
- ``photos``: the real photos of ``bench_real_photos.py`` fitted with the flow prior
  (default ``pose_latent="staged"``; each finished photo is checkpointed to
  ``OUT/prior_photos_rows.json``, which a rerun resumes from: delete it to refit);
  overlays under ``OUT/prior_real_photos/<photo>/``, compared with the Gaussian-prior fits
  that ``bench_real_photos.py`` saved in ``OUT/real_photos/`` (same FitConfig otherwise):
  per photo IoU, keypoint error and the body flow's log-density of the fitted pose.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:
    sys.path.insert(0, REPO)


def _timed(fn, repeats):
    import drjit as dr

    dr.sync_thread()
    t0 = time.perf_counter()
    fn()
    dr.sync_thread()
    first = time.perf_counter() - t0
    fn()
    samples = []
    for _ in range(repeats):
        dr.sync_thread()
        t0 = time.perf_counter()
        fn()
        dr.sync_thread()
        samples.append(time.perf_counter() - t0)
    return {"first_call_s": first, "median_s": float(np.median(samples)),
            "min_s": float(np.min(samples)), "n": repeats}


def bench_flow(repeats) -> dict:
    import drjit as dr

    from ghum_dr.prior import load_kinematic_prior
    from ghum_dr.prior.flow import _tensor

    prior = load_kinematic_prior()
    res = {}
    for name, block in (("body", "body"), ("hand", "hand_l")):
        flow = prior.flows[block]
        entry = {"dim": flow.dim, "couplings": flow.n_couplings, "parameters": flow.n_parameters(),
                 "parameters_per_coupling": flow.n_parameters(True)}
        for batch in (1, 1024):
            x = flow.sample(batch, seed=1)

            def grad_step():
                t = _tensor(x)
                dr.enable_grad(t)
                dr.backward(dr.sum(flow.log_prob(t).array))
                dr.eval(dr.grad(t))

            entry[f"batch{batch}"] = {
                "log_prob_numpy": _timed(lambda: flow.log_prob(x), repeats),
                "log_prob_and_gradient_drjit": _timed(grad_step, repeats),
                "sample": _timed(lambda: flow.sample(batch, seed=2), repeats)}
            e = entry[f"batch{batch}"]
            print(f"  {name} B={batch:5d}: log_prob {e['log_prob_numpy']['median_s'] * 1e3:.2f} ms, "
                  f"+grad {e['log_prob_and_gradient_drjit']['median_s'] * 1e3:.2f} ms, "
                  f"sample {e['sample']['median_s'] * 1e3:.2f} ms")
        res[name] = entry
    res["full_theta_sample"] = {f"batch{b}": _timed(lambda b=b: prior.sample(b, seed=3), repeats)
                                for b in (1, 1024)}
    return res


def bench_retarget(clip, report_path) -> dict:
    import ghum_dr
    from ghum_dr.prior import RetargetConfig, read_bvh, retarget

    res = {}
    if clip and Path(clip).is_file():
        model = ghum_dr.load("ghum")
        motion = read_bvh(clip)
        retarget(motion.subsample(10), model, RetargetConfig(iterations=1, pose_iterations=5))  # warm-up
        r = retarget(motion, model, RetargetConfig(), clip=Path(clip).stem)
        res["clip"] = {"path": os.path.relpath(clip, REPO), **{k: v for k, v in r.summary().items()
                                                                if k != "marker_mean_mm"}}
        print(f"  retarget {Path(clip).name}: {r.summary()['seconds_per_1000_frames']:.1f} s per 1000 "
              f"frames, mean error {r.error_mm.mean():.1f} mm")
    if report_path and Path(report_path).is_file():
        rep = json.loads(Path(report_path).read_text())
        res["dataset_build"] = {k: rep[k] for k in ("frames_fitted", "frames_kept", "seconds",
                                                    "seconds_per_1000_frames", "mean_error_mm", "config")}
        res["dataset_build"]["per_clip"] = [{k: c[k] for k in ("clip", "frames", "kept_after_dedupe",
                                                               "split", "mean_mm", "median_mm", "p95_mm",
                                                               "seconds")} for c in rep["clips"]]
    return res


def _body_log_prob(theta):
    from ghum_dr.prior import load_kinematic_prior

    return float(load_kinematic_prior().log_prob(theta[None])["body"][0])


def bench_fits() -> dict:
    import ghum_dr
    from bench_fit import metrics, synthetic_case
    from ghum_dr.fit import FitConfig, FitTargets, fit

    model = ghum_dr.load("ghum")
    p, out, targets = synthetic_case(model, 1, 128)
    kp_only = [FitTargets(camera=t.camera, keypoints=t.keypoints, name=t.name) for t in targets]
    priors = {"none": dict(w_pose_prior=0.0), "gaussian": dict(pose_prior="gaussian"),
              "flow": dict(pose_prior="flow")}
    res = {"truth_body_log_prob": _body_log_prob(p.theta[0])}
    for case, tg in (("keypoints+silhouette", targets), ("keypoints_only", kp_only)):
        res[case] = {}
        for name, kw in priors.items():
            r = fit(model, tg, FitConfig(progress=False, **kw))
            m = metrics(model, r, p, out)
            m["body_log_prob"] = _body_log_prob(r.params.theta[0])
            res[case][name] = m
            print(f"  {case:22s} prior {name:8s}: joint error {m['joint_error_mm']:5.1f} mm "
                  f"(aligned {m['joint_error_translation_aligned_mm']:5.1f}), IoU "
                  f"{m['iou'][0] if m['iou'][0] is not None else float('nan'):.3f}, {m['seconds']:.0f} s")
    return res


#: Pose priors compared in the recovery section (FitConfig overrides). "flow" is the
#: default flow fit (``pose_latent="staged"``); "flow_latent" optimises in the latent space
#: in every stage (``pose_latent=True``, the first version).
RECOVERY_PRIORS = {"none": dict(w_pose_prior=0.0), "gaussian": dict(pose_prior="gaussian"),
                   "flow": dict(pose_prior="flow"),
                   "flow_latent": dict(pose_prior="flow", pose_latent=True),
                   "flow_angles": dict(pose_prior="flow", pose_latent=False)}
#: Truth families of the recovery section.
RECOVERY_KINDS = ("gaussian", "mocap")
#: Case sets: "test" (reported) and "validation" (for choosing settings; other seeds and
#: other frames of the held-out clips).
RECOVERY_SPLITS = ("test", "validation")


def recovery_truth(model, kind: str, k: int, split: str = "test"):
    """Truth Params of recovery case ``k`` (0, 1, ...) of ``kind`` in ``split``:

    - 'gaussian': ``model.sample(seed=s, pose_scale=0.12)`` (independent Gaussian angles
      around the A-pose, the truth family of ``tests/test_fit.py``), s = 3 + k for
      'test' (k = 0 is the test_fit case), 1003 + k for 'validation';
    - 'mocap': the same shape / expression, body angles from held-out mocap frame
      ``k * N // 8`` ('test'; from k = 8 on, shifted by N // 24 per round of 8) or
      ``(2 k + 1) * N // 16`` ('validation', between the test frames) of
      ``load_mocap_poses('test')`` (N = 759 frames of the walk, run, hop, dance, basketball
      clips the flow never saw), hands from ``sample_hand_poses(seed=k)`` (seed 1000 + k
      for 'validation'), face zero.
    Both get the monocular case's root rotation (yaw 20 deg) and translation."""
    from ghum_dr.prior import load_mocap_poses, sample_hand_poses

    if split not in RECOVERY_SPLITS:
        raise ValueError(f"split must be one of {RECOVERY_SPLITS}, got {split!r}.")
    test = split == "test"
    p = model.sample(seed=(3 if test else 1003) + k, pose_scale=0.12, shape_scale=1.0,
                     expression_scale=0.5)
    if kind == "mocap":
        frames = load_mocap_poses("test")
        n = len(frames)
        frame = (k % 8) * n // 8 + (k // 8) * n // 24 if test else ((2 * k + 1) * n // 16) % n
        theta = frames[frame].copy()
        hands, _ = sample_hand_poses(1, seed=k if test else 1000 + k, skeleton=model.skeleton)
        hand_dofs = np.concatenate([model.skeleton.group_dofs("hand_l"), model.skeleton.group_dofs("hand_r")])
        theta[hand_dofs] = hands[0, hand_dofs]
        p.theta[0] = model.skeleton.clamp(theta)
    elif kind != "gaussian":
        raise ValueError(f"kind must be 'gaussian' or 'mocap', got {kind!r}.")
    p.theta[0, :3] = [0.05, np.radians(20), 0.0]
    p.translation[0] = [0.05, 0.0, 0.1]
    return p


def _summary(rows, priors) -> dict:
    """Mean / median errors per prior over the cases every prior fitted."""
    ok = [r for r in rows if all(name in r for name in priors)]
    out = {"cases": [r["case"] for r in ok]}
    for name in priors:
        out[name] = {}
        for key in ("joint_error_mm", "joint_error_translation_aligned_mm"):
            v = [r[name][key] for r in ok]
            out[name][key] = {"mean": float(np.mean(v)) if v else None,
                              "median": float(np.median(v)) if v else None}
    return out


def bench_recovery(out: Path, cases: int = 8, split: str = "test", priors=("none", "gaussian", "flow"),
                   size: int = 128) -> dict:
    """Monocular keypoint-only recovery (MediaPipe-pose 2D keypoints of one 128 px view,
    the camera of ``bench_fit.synthetic_case``), default FitConfig, for both truth kinds
    of :func:`recovery_truth` and the priors named (keys of :data:`RECOVERY_PRIORS`).

    Cases the fit refuses before optimising (an init the camera does not see: the same
    for every prior) are recorded as skipped and replaced by the next case index, so that
    ``cases`` cases per kind are fitted. Every finished fit is checkpointed to
    ``OUT/prior_recovery_rows.json`` (atomic); a rerun reuses it (resume)."""
    import ghum_dr
    from bench_fit import metrics
    from ghum_dr.fit import FitConfig, FitTargets, fit
    from ghum_dr.fit.inputs import InputError
    from ghum_dr.io import atomic_path, commit
    from ghum_dr.keypoints import keypoints_numpy
    from ghum_dr.scenes import look_at

    model = ghum_dr.load("ghum")
    a = np.radians(15)
    eye = np.array([0.0, 0.1, 0.0]) + 3.4 * np.array([np.sin(a), 0.05, np.cos(a)])
    cam = look_at(eye, [0.0, 0.05, 0.05], width=size, height=size, fov_y_deg=30)
    checkpoint = out / "prior_recovery_rows.json"
    done = json.loads(checkpoint.read_text()) if checkpoint.is_file() else {}

    def save(key, value):
        done[key] = value
        final, tmp = atomic_path(checkpoint)
        tmp.write_text(json.dumps(done, indent=1, default=float))
        commit(tmp, final)

    res = {"split": split, "priors": {n: {k: v for k, v in RECOVERY_PRIORS[n].items()} for n in priors}}
    for kind in RECOVERY_KINDS:
        res[kind], res[kind + "_skipped"] = [], []
        k = 0
        while len(res[kind]) < cases:
            p = recovery_truth(model, kind, k, split)
            out_true = model(p)
            pts = cam.project(keypoints_numpy(model, out_true, "mediapipe_pose")[0])
            targets = [FitTargets(camera=cam, keypoints={"mediapipe_pose": (pts, np.ones(len(pts)))},
                                  name="cam0")]
            row = {"case": k, "truth_body_log_prob": _body_log_prob(p.theta[0])}
            for name in priors:
                key = f"{split}/{kind}/{k}/{name}"
                if key not in done:
                    try:
                        r = fit(model, targets, FitConfig(progress=False, **RECOVERY_PRIORS[name]))
                    except InputError as error:
                        save(key, {"skipped": str(error)})
                    else:
                        m = metrics(model, r, p, out_true)
                        m["body_log_prob"] = _body_log_prob(r.params.theta[0])
                        save(key, m)
                    m = done[key]
                    if "skipped" not in m:
                        print(f"  {split} {kind:8s} case {k} prior {name:11s}: joint error "
                              f"{m['joint_error_mm']:6.1f} mm (aligned "
                              f"{m['joint_error_translation_aligned_mm']:5.1f}), log p "
                              f"{m['body_log_prob']:6.1f} (truth {row['truth_body_log_prob']:6.1f}), "
                              f"init {m['chosen_init']}, {m['seconds']:.0f} s", flush=True)
                if "skipped" in done[key]:
                    row = {"case": k, "skipped": done[key]["skipped"]}
                    break
                row[name] = done[key]
            (res[kind + "_skipped"] if "skipped" in row else res[kind]).append(row)
            k += 1
    res["summary"] = {kind: _summary(res[kind], priors) for kind in RECOVERY_KINDS}
    for kind in RECOVERY_KINDS:
        print(f"  {split} {kind}: " + ", ".join(
            f"{n} {res['summary'][kind][n]['joint_error_mm']['mean']:.1f} / "
            f"{res['summary'][kind][n]['joint_error_translation_aligned_mm']['mean']:.1f} mm"
            for n in priors))
    return res


def bench_photos(out: Path) -> dict:
    import ghum_dr
    from bench_real_photos import SKIER
    from ghum_dr.fit import FitConfig, FitTargets, fit
    from ghum_dr.fit.coco import coco_ground_truth, pck, shared_data_dir
    from ghum_dr.fit.detect import NoPersonError, detect_person
    from ghum_dr.fit.inputs import default_camera, load_image
    from ghum_dr.keypoints import keypoints_numpy
    from ghum_dr.model_drjit import Params

    folder = shared_data_dir() / "images"
    if not folder.is_dir():
        return {"skipped": f"{folder} is absent"}
    from ghum_dr.io import atomic_path, commit

    model = ghum_dr.load("ghum")
    checkpoint = out / "prior_photos_rows.json"  # one row per finished photo (resume)
    rows = json.loads(checkpoint.read_text()) if checkpoint.is_file() else {}
    for path in sorted(folder.glob("*.jpg")):
        if path.name in rows:
            continue
        image = load_image(path)
        h, w = image.shape[:2]
        camera = default_camera(w, h)
        try:
            det = detect_person(image, name=path.name)
        except NoPersonError as error:
            rows[path.name] = {"skipped": str(error)}
            continue
        keypoints = det.keypoint_sets()
        keypoints.pop("coco17", None)
        row = {}
        gaussian = out / "real_photos" / path.stem / "fit_report.json"
        if gaussian.is_file():  # bench_real_photos.py's fit (Gaussian prior, same config)
            rg = json.loads(gaussian.read_text())
            pg = Params.load(out / "real_photos" / path.stem / "fit_params.npz")
            row["gaussian"] = {"iou": rg["silhouette_iou"][path.stem],
                               "keypoint_error_px": {k: v["mean"] for k, v in
                                                     rg["keypoint_error_px"][path.stem].items()},
                               "body_log_prob": _body_log_prob(pg.theta[0]),
                               "source": str(gaussian.relative_to(out))}
        for name in ("flow",):
            r = fit(model, [FitTargets(camera=camera, mask=det.mask, keypoints=keypoints, image=image,
                                       name=path.stem)], FitConfig(progress=False, pose_prior=name))
            r.save(out / "prior_real_photos" / path.stem)
            row[name] = {"iou": r.iou[0], "init": r.init, "seconds": r.timings["total"],
                         "keypoint_error_px": {k: v["mean"] for k, v in r.keypoint_error_px[0].items()},
                         "body_log_prob": _body_log_prob(r.params.theta[0]),
                         "limit_violations": len(model.limit_violations(r.params))}
            if path.name == SKIER:
                gt, visible, bbox = coco_ground_truth(path.name)
                fitted = camera.project(keypoints_numpy(model, (r.vertices[None], r.joints[None]),
                                                        "coco17")[0])
                row[name]["pck@0.1"] = pck(fitted, gt, visible, bbox)
        rows[path.name] = row
        final, tmp = atomic_path(checkpoint)
        tmp.write_text(json.dumps(rows, indent=1, default=float))
        commit(tmp, final)
        print(f"  {path.name}: " + ", ".join(
            f"{k} IoU {v['iou']:.3f} body kp {v['keypoint_error_px'].get('mediapipe_pose', float('nan')):.1f} px "
            f"log p {v['body_log_prob']:.1f}" for k, v in row.items()))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path(REPO) / "benchmarks" / "results")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--clip", default=os.path.join(REPO, "..", "shared", "data", "mocap",
                                                   "cgspeed_original", "05_06.bvh"))
    ap.add_argument("--retarget-report", default=None, help="report.json of a dataset build")
    ap.add_argument("--training-report", default=None, help="prior_report.json of `ghum-dr prior train`")
    ap.add_argument("--skip", nargs="*", default=[],
                    choices=("flow", "retarget", "fits", "recovery", "photos"))
    ap.add_argument("--recovery-cases", type=int, default=8, help="cases per truth kind")
    ap.add_argument("--recovery-split", default="test", choices=RECOVERY_SPLITS)
    ap.add_argument("--recovery-priors", nargs="+", default=["none", "gaussian", "flow"],
                    choices=tuple(RECOVERY_PRIORS))
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.join(REPO, "benchmarks"))

    import drjit as dr
    import mitsuba as mi

    from ghum_dr.io import atomic_path, commit

    report = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                          "drjit": dr.__version__, "mitsuba": mi.__version__, "variant": mi.variant()},
              "loadavg_start": list(os.getloadavg())}
    t0 = time.perf_counter()
    previous = args.out / "prior.json"
    if previous.is_file():  # keep sections this run skips
        old = json.loads(previous.read_text())
        report.update({k: old[k] for k in ("flow", "retarget", "training", "fits", "recovery",
                                           "recovery_validation", "photos") if k in old})
    sections = {"flow": lambda: bench_flow(args.repeats),
                "retarget": lambda: bench_retarget(args.clip, args.retarget_report),
                "fits": bench_fits,
                "recovery": lambda: bench_recovery(args.out, args.recovery_cases, args.recovery_split,
                                                   args.recovery_priors),
                "photos": lambda: bench_photos(args.out)}
    if args.training_report and Path(args.training_report).is_file():
        rep = json.loads(Path(args.training_report).read_text())
        report["training"] = {k: ({kk: vv for kk, vv in v.items() if kk != "history"}
                                  if isinstance(v, dict) else v) for k, v in rep.items()}
    for name, fn in sections.items():
        if name not in args.skip:
            print(name)
            validation = name == "recovery" and args.recovery_split == "validation"
            key = "recovery_validation" if validation else name
            report[key] = fn()
            report["seconds"] = time.perf_counter() - t0
            report["loadavg_end"] = list(os.getloadavg())
            final, tmp = atomic_path(previous)  # after every section: a long run keeps its parts
            tmp.write_text(json.dumps(report, indent=1, default=float))
            commit(tmp, final)
    print(f"wrote {previous} in {report['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
