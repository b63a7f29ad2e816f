"""Synthetic dataset throughput: samples per second with all outputs (2-core CPU, LLVM).

Usage (from the repository root)::

    .venv/bin/python benchmarks/bench_synth.py --out benchmarks/results
    .venv/bin/python benchmarks/bench_synth.py --out /tmp/r --samples 8 --no-ray

Writes ``OUT/synth.json``. Every number includes all outputs of a sample: model
evaluation, the Mitsuba scene update (BVH), RGB (``spp`` samples per pixel), the
pixel-centre geometry pass (mask, parts, depth, normals), keypoints, PNG/EXR/JSON/npz
encoding; the in-process numbers stop there, the backend numbers also write the files.

- ``in_process.<size>``: one :class:`~ghum_dr.synth.worker.SampleWorker` in this process
  (Dr.Jit's default threads). ``init_s`` (model load, renderer), ``first_sample_s`` (first
  call: kernel compilation / cache loading), then ``steady``: median / min / max seconds per
  sample and ``samples_per_s`` over ``--samples`` further samples, and a breakdown of one
  steady sample.
- ``backends.<name>``: whole runs through ``generate``-like iteration (``processes`` with
  1 and 2 workers, ``ray`` with 2 actors on a local Ray): ``startup_s`` until the first
  sample arrives, ``steady_samples_per_s`` = samples after each worker's first one divided
  by the time after the last first one (warm-up excluded), ``total_s``.

The machine is shared; ``load_average`` records how busy it was at the start.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def in_process(size: int, samples: int, spp: int) -> dict:
    import drjit as dr

    from ghum_dr.synth.config import SynthConfig
    from ghum_dr.synth.render import background_image
    from ghum_dr.synth.worker import SampleWorker

    config = SynthConfig.from_dict({"image_size": size, "spp": spp})
    start = time.perf_counter()
    worker = SampleWorker(config, seed=0)
    init = time.perf_counter() - start
    start = time.perf_counter()
    worker.files(0)
    first = time.perf_counter() - start
    # warm the other lighting kind's scene too (a second compile), then time
    kinds = {worker.sample(i).lighting["kind"]: i for i in range(1, 12)}
    for i in kinds.values():
        worker.files(i)
    times = []
    for i in range(100, 100 + samples):
        start = time.perf_counter()
        worker.files(i)
        times.append(time.perf_counter() - start)
    # breakdown of one sample
    parts = {}
    t = time.perf_counter()
    sample = worker.sample(500)
    parts["draw_and_model_s"] = time.perf_counter() - t
    t = time.perf_counter()
    background = background_image(sample.background, size, size)
    parts["background_s"] = time.perf_counter() - t
    t = time.perf_counter()
    scene = worker.renderer._update(sample)
    dr.sync_thread()
    parts["scene_update_s"] = time.perf_counter() - t
    t = time.perf_counter()
    worker.renderer._shade(scene, sample.camera, sample.render_seed)
    parts["rgb_s"] = time.perf_counter() - t
    t = time.perf_counter()
    worker.renderer._geometry(scene, sample.camera)
    parts["geometry_s"] = time.perf_counter() - t
    t = time.perf_counter()
    worker.files(500)
    parts["whole_sample_s"] = time.perf_counter() - t
    return {"size": size, "spp": spp, "init_s": round(init, 3), "first_sample_s": round(first, 3),
            "steady": {"samples": samples, "median_s": round(statistics.median(times), 4),
                       "min_s": round(min(times), 4), "max_s": round(max(times), 4),
                       "samples_per_s": round(samples / sum(times), 3)},
            "breakdown": {k: round(v, 4) for k, v in parts.items()}}


def through_backend(name: str, size: int, samples: int, spp: int, workers: int) -> dict:
    from ghum_dr.synth import parallel, writer
    from ghum_dr.synth.config import SynthConfig

    config = SynthConfig.from_dict({"image_size": size, "spp": spp})
    indices = list(range(samples))
    if name == "ray":
        from ghum_dr.synth.ray_backend import run_ray

        results = run_ray(indices, config, 0, workers=workers)
    elif workers == 1:
        results = parallel.run_in_process(indices, config, 0)
    else:
        results = parallel.run_processes(indices, config, 0, workers)
    stamps = []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        for _index, files in results:
            writer.write_sample(Path(out), files)
            stamps.append(time.perf_counter() - start)
    warm = stamps[workers - 1]
    steady = (len(stamps) - workers) / (stamps[-1] - warm) if len(stamps) > workers else 0.0
    return {"backend": name, "workers": workers, "size": size, "samples": samples,
            "startup_s": round(stamps[0], 3), "steady_samples_per_s": round(steady, 3),
            "total_s": round(stamps[-1], 3)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--samples", type=int, default=16, help="timed samples per case")
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    parser.add_argument("--spp", type=int, default=8)
    parser.add_argument("--backend-size", type=int, default=256)
    parser.add_argument("--no-ray", action="store_true")
    args = parser.parse_args(argv)
    result = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                          "load_average": os.getloadavg()},
              "in_process": {}, "backends": {}}
    for size in args.sizes:
        result["in_process"][str(size)] = r = in_process(size, args.samples, args.spp)
        print(f"in-process {size}px: {r['steady']['samples_per_s']} samples/s "
              f"(first sample {r['first_sample_s']} s)", flush=True)
    cases = [("processes", 1), ("processes", 2)] + ([] if args.no_ray else [("ray", 2)])
    for name, workers in cases:
        key = f"{name}_{workers}"
        result["backends"][key] = r = through_backend(name, args.backend_size, args.samples + 2 * workers,
                                                      args.spp, workers)
        print(f"{key} {args.backend_size}px: {r['steady_samples_per_s']} samples/s steady, "
              f"startup {r['startup_s']} s", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "synth.json"
    path.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
