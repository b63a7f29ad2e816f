"""The dataset driver: folder checks, manifest, resume, backends, progress and summary.

:func:`generate` renders samples ``0 .. n-1`` of dataset ``seed`` into a folder (layout in
:mod:`ghum_dr.synth.writer`). Samples already complete are skipped, so an interrupted run
continues where it stopped (``resume=True``), and a larger ``n`` later extends a dataset.
Which worker renders a sample never changes its bytes.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from ghum_dr.synth import writer
from ghum_dr.synth.config import ConfigError, SynthConfig


class DatasetError(ValueError):
    """The output folder cannot take this dataset (unwritable, foreign or mismatching)."""


@dataclass
class Summary:
    """What one :func:`generate` call did (also written to ``summary.json``; run-specific,
    unlike the samples)."""

    out: str
    requested: int
    rendered: int
    skipped: int
    seconds: float
    samples_per_s: float
    backend: str
    workers: int


def manifest(config: SynthConfig, seed: int, n: int) -> dict:
    """The ``manifest.json`` document (no timestamps: equal datasets have equal manifests)."""
    import ghum_dr
    from ghum_dr.keypoints import SET_NAMES

    model = ghum_dr.load(config.model)
    return {
        "format": writer.FORMAT,
        "ghum_dr_version": ghum_dr.__version__,
        "seed": int(seed),
        "n": int(n),
        "model": config.model,
        "config": config.to_dict(),
        "part_names": list(model.part_names),
        "part_palette": writer.part_palette(len(model.part_names)),
        "keypoint_sets": list(SET_NAMES),
        "layout": {k: f"{k}/{{index:06d}}{writer.SUFFIX[k]}" for k in writer.FOLDERS},
        "conventions": {
            "units": "metres", "world": "right-handed, Y up, the body faces +Z",
            "camera": "OpenCV: x_cam = R x_world + t, +z forward, y down; pixel centres at +0.5",
            "depth": "camera-frame z (metres) of the pixel-centre hit, 0 = background",
            "normals": "outward unit normal in camera axes (x right, y down, z forward), 0 = background",
            "parts": "indexed PNG, 0 = background, p + 1 = part_names[p]",
            "mask": "255 where the pixel-centre ray hits the body",
            "rgb": "sRGB, anti-aliased over the background",
        },
    }


def _check_writable(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise DatasetError(f"output path {out} exists and is not a folder.")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test.", dir=out)
        os.close(fd)
        os.remove(probe)
    except OSError as error:
        raise DatasetError(f"cannot write to output folder {out}: {error.strerror or error}. "
                           "Choose a folder you can write to.") from None


def read_manifest(out) -> dict | None:
    """The manifest of a dataset folder, None when there is none; DatasetError when it is
    not a ghum_dr synth manifest."""
    path = Path(out) / writer.MANIFEST
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise DatasetError(f"{path} is unreadable ({error}).") from None
    if not isinstance(data, dict) or data.get("format") != writer.FORMAT:
        raise DatasetError(f"{path} is not a {writer.FORMAT} manifest.")
    return data


def prepare_folder(out: Path, config: SynthConfig, seed: int, n: int, resume: bool,
                   overwrite: bool) -> int:
    """Check ``out`` and write the manifest; returns the dataset size to record.

    An empty or missing folder is always fine. A folder holding a dataset is continued with
    ``resume`` (same seed and config, else an error) or replaced with ``overwrite`` (only
    the dataset's own files are removed). A non-empty folder holding anything else is
    refused either way.
    """
    if resume and overwrite:
        raise DatasetError("give either --resume or --overwrite, not both.")
    _check_writable(out)
    existing = read_manifest(out)
    others = [p.name for p in out.iterdir() if not p.name.startswith(".write-test.")]
    size = int(n)
    if existing is None and others:
        raise DatasetError(f"{out} is not empty ({', '.join(sorted(others)[:5])}"
                           f"{', ...' if len(others) > 5 else ''}) and holds no ghum_dr synth "
                           "dataset; choose an empty or new folder.")
    if existing is not None:
        described = f"{out} holds a dataset (seed {existing.get('seed')}, n {existing.get('n')})"
        if overwrite:
            for name in (*writer.FOLDERS, writer.MANIFEST, "summary.json"):
                target = out / name
                if target.is_dir():
                    shutil.rmtree(target)
                elif target.exists():
                    target.unlink()
        elif resume:
            if existing.get("seed") != int(seed):
                raise DatasetError(f"{described}; it cannot be resumed with seed {seed}. Use "
                                   "the same seed, or overwrite it.")
            if existing.get("config") != config.to_dict():
                changed = sorted(k for k in config.to_dict()
                                 if existing.get("config", {}).get(k) != config.to_dict()[k])
                raise DatasetError(f"{described} with another config (differs in: "
                                   f"{', '.join(changed) or 'unknown keys'}); resume with the "
                                   "same config, or overwrite it.")
            size = max(size, int(existing.get("n", 0)))
        else:
            raise DatasetError(f"{described}; pass --resume (resume=True) to continue it or "
                               "--overwrite (overwrite=True) to replace it.")
    writer.write_atomic(out / writer.MANIFEST, writer.json_bytes(manifest(config, seed, size)))
    return size


def _backend(indices, config, seed, workers, ray_address, use_ray):
    from ghum_dr.synth import parallel

    if use_ray:
        from ghum_dr.synth.ray_backend import run_ray

        return "ray", run_ray(indices, config, seed, address=ray_address, workers=workers)
    if workers is None or workers <= 1:
        return "process", parallel.run_in_process(indices, config, seed)
    return "processes", parallel.run_processes(indices, config, seed, workers)


def generate(out, n: int, seed: int = 0, config: SynthConfig | dict | None = None,
             workers: int | None = None, ray: bool = False, ray_address: str | None = None,
             resume: bool = False, overwrite: bool = False, progress: bool = True) -> Summary:
    """Render samples ``0 .. n-1`` of dataset ``seed`` into folder ``out``.

    config: a :class:`SynthConfig`, a dict of overrides, or None (defaults). workers:
    processes on this machine (None or 1 = in this process), or Ray actors with ``ray=True``
    (None = one per CPU of the cluster)
    (``ray_address`` None starts a local Ray; else ``ray.init(address=...)``). resume /
    overwrite: what to do when ``out`` already holds a dataset (see :func:`prepare_folder`).
    Returns a :class:`Summary` (printed with ``progress``). Raises :class:`DatasetError`
    or :class:`~ghum_dr.synth.config.ConfigError` before anything is rendered.
    """
    from tqdm import tqdm

    if int(n) != n or n < 0:
        raise ConfigError(f"n must be a non-negative integer, got {n!r}.")
    if int(seed) != seed or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}.")
    if workers is not None and (int(workers) != workers or workers < 1):
        raise ConfigError(f"workers must be a positive integer, got {workers!r}.")
    if not isinstance(config, SynthConfig):
        config = SynthConfig.from_dict(config)
    out = Path(out)
    prepare_folder(out, config, int(seed), int(n), resume, overwrite)
    if config.pose.source != "model":  # fail now, not in every worker
        import ghum_dr
        from ghum_dr.synth.poses import pose_source

        pose_source(config, ghum_dr.load(config.model))
    writer.remove_stale_temporaries(out)
    todo = [i for i in range(int(n)) if not writer.is_complete(out, i)]
    start = time.perf_counter()
    backend, results = _backend(todo, config, int(seed), workers, ray_address, ray)
    rendered = 0
    with tqdm(total=len(todo), desc=f"synth {out.name}", unit="sample", disable=not progress) as bar:
        for _index, files in results:
            writer.write_sample(out, files)
            rendered += 1
            bar.update(1)
    seconds = time.perf_counter() - start
    summary = Summary(out=str(out), requested=int(n), rendered=rendered,
                      skipped=int(n) - len(todo), seconds=round(seconds, 3),
                      samples_per_s=round(rendered / seconds, 3) if rendered and seconds > 0 else 0.0,
                      backend=backend, workers=int(workers or 1))
    writer.write_atomic(out / "summary.json", writer.json_bytes(asdict(summary)))
    if progress:
        print(f"synth: {summary.rendered} rendered, {summary.skipped} already complete, "
              f"{summary.requested} requested -> {out} ({summary.seconds:.1f} s, "
              f"{summary.samples_per_s:.2f} samples/s, {backend} x{workers or 1})")
    return summary
