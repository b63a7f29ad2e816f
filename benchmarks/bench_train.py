"""Training speed (ghum_dr.train) and the trained model's evaluation speed.

Usage (from the repository root)::

    .venv/bin/python benchmarks/bench_train.py --out benchmarks/results
    .venv/bin/python benchmarks/bench_train.py --out /tmp/r --models ghuml --repeats 20

Writes ``OUT/train.json``:

- ``bcd_epoch``: one block-coordinate-descent model epoch (Adam on PSD, skinning, joint
  regressor) over 64 synthetic posed items = one batch of 64 (the paper's batch size),
  steady state after one warm-up epoch; ``pose_step``: one pose re-estimation of those 64
  items (L-BFGS-B, ``--pose-iterations`` iterations).
- ``vae_epoch``: one shape-VAE epoch over 800 rest shapes (batch 64).
- ``full_config_s`` and ``report``: wall time and results of a finished training run, read
  from its ``report.json`` (``--report MODEL=PATH``; default ``out/train_full_<model>/``):
  the Table-2 analogue per region for the artist, the trained model and every ablation
  (``table2_mm``), the PSD factorisation, the VAE-vs-PCA errors (main latent size and the
  ablation sizes when the run had them), the pose-step errors and the BCD epoch times.
- ``eval_speed``: forward (and forward+backward w.r.t. theta/translation/betas) of the
  artist and trained models at batch 1 and 64, median over ``--repeats`` calls on inputs
  built beforehand (TensorXf, as bench_model's ``tensor`` path), timed to
  ``dr.sync_thread()``; trained = VAE decoders + PSD.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:
    sys.path.insert(0, REPO)


def _median_ms(fn, repeats: int) -> float:
    import drjit as dr
    fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        dr.sync_thread()
        samples.append(time.perf_counter() - start)
    return float(np.median(samples) * 1e3)


def bench_bcd(name: str, pose_iterations: int) -> dict:
    import ghum_dr
    from ghum_dr.train.bcd import BlockCoordinateDescent
    from ghum_dr.train.config import DEFAULTS
    from ghum_dr.train.synthetic import planted_psd, synthetic_set

    model = ghum_dr.load(f"{name}-artist")
    data = synthetic_set(model, subjects=8, poses=7, seed=0, planted=planted_psd(model, 0))
    cfg = dict(DEFAULTS["bcd"], pose_every=0, pose_iterations=pose_iterations)
    bcd = BlockCoordinateDescent(model, data, {s: np.zeros(model.n_shape) for s in data.rest}, cfg, 0)
    bcd.model_epoch()  # warm-up: records the frozen kernels
    start = time.perf_counter()
    epochs = 3
    for _ in range(epochs):
        bcd.model_epoch()
    epoch_s = (time.perf_counter() - start) / epochs
    start = time.perf_counter()
    bcd.pose_step(pose_iterations)
    return {"items": len(data), "bcd_epoch_s": epoch_s, "pose_step_s": time.perf_counter() - start,
            "pose_iterations": pose_iterations}


def bench_vae(name: str) -> dict:
    import ghum_dr
    from ghum_dr.train.vae import VAE
    from ghum_dr.train.vae_training import fit_vae

    model = ghum_dr.load(f"{name}-artist")
    rng = np.random.default_rng(0)
    data = model.rest_vertices.ravel() + rng.normal(size=(800, model.n_shape)) @ model.arrays["shape_basis"]
    vae = VAE.from_pca(data, 16)
    fit_vae(vae, data, 1, 64, 1e-3, 1e-5, 0, progress=False)
    start = time.perf_counter()
    fit_vae(vae, data, 3, 64, 1e-3, 1e-5, 0, progress=False)
    return {"samples": len(data), "vae_epoch_s": (time.perf_counter() - start) / 3}


def bench_eval(name: str, trained_path: str | None, repeats: int) -> dict:
    import drjit as dr
    import ghum_dr
    from ghum_dr.model_drjit import GhumModel

    models = {"artist": ghum_dr.load(f"{name}-artist")}
    if trained_path and os.path.isfile(trained_path):
        with np.load(trained_path) as f:
            models["trained"] = GhumModel(name, {k: f[k] for k in f.files}, ghum_dr.load_skeleton())
    out = {}
    for label, model in models.items():
        for batch in (1, 64):
            inputs = [model.sample(batch, seed=k).to_drjit() for k in range(repeats + 1)]
            grads = [model.sample(batch, seed=k).to_drjit(requires_grad=True) for k in range(repeats + 1)]
            calls = iter(range(10 ** 6))
            fwd = _median_ms(lambda: model(inputs[next(calls) % len(inputs)]).vertices.array, repeats)

            def fwd_bwd():
                p = grads[next(calls) % len(grads)]
                dr.backward(dr.sum(model(p).vertices.array))
                return dr.grad(p.theta)
            out[f"{label}_B{batch}"] = {"forward_ms": fwd, "forward_backward_ms": _median_ms(fwd_bwd, repeats)}
    return out


def report_summary(report: dict, path: str) -> dict:
    """The numbers of a training ``report.json`` that docs/training.md quotes."""
    latent = {kind: {k: v for k, v in report[kind].items() if k not in ("history", "config")}
              for kind in ("shape", "expression")}
    history = report.get("bcd_history", [])
    return {"path": path, "data": report.get("data"), "items": report.get("items"),
            "table2_mm": report.get("test", {}).get("mm"), "test_items": report.get("test", {}).get("items"),
            "psd_factorisation": report.get("psd_factorisation"), "latent_spaces": latent,
            "pose_step_error_mm": [h["pose_error_mm"] for h in history if "pose_error_mm" in h],
            "bcd_epoch_s_median": float(np.median([h["epoch_seconds"] for h in history])) if history else None}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--models", nargs="+", default=["ghuml", "ghum"])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--pose-iterations", type=int, default=30)
    parser.add_argument("--report", action="append", default=[], metavar="MODEL=PATH",
                        help="report.json of a finished training run of MODEL (repeatable)")
    args = parser.parse_args(argv)
    reports = dict(item.split("=", 1) for item in args.report)
    results = {"machine": {"cpus": os.cpu_count()}, "models": {}}
    for name in args.models:
        r = {"bcd": bench_bcd(name, args.pose_iterations), "vae": bench_vae(name)}
        report = reports.get(name, os.path.join(REPO, "out", f"train_full_{name}", "report.json"))
        if os.path.isfile(report):
            with open(report) as f:
                full = json.load(f)
            r["full_config_s"] = full["seconds"]
            r["report"] = report_summary(full, report)
        trained = os.path.join(REPO, "ghum_dr", "assets", f"trained_{name}.npz")
        r["eval_speed"] = bench_eval(name, trained, args.repeats)
        results["models"][name] = r
        print(name, json.dumps(r, indent=1))
    os.makedirs(args.out, exist_ok=True)
    from ghum_dr.io import atomic_path, commit
    path, tmp = atomic_path(os.path.join(args.out, "train.json"))
    tmp.write_text(json.dumps(results, indent=1))
    commit(tmp, path)
    print("wrote", path)


if __name__ == "__main__":
    main()
