"""The retargeted mocap pose dataset: build (retarget every clip), dedupe, split, ship, load.

``build_pose_dataset(bvh_paths, out_dir)`` retargets each clip (:func:`retarget`), caching
one ``clips/<name>.npz`` per clip (a rerun resumes: finished clips are not refitted), then
writes ``poses.npz`` and ``report.json`` (per-clip fit error in mm, timings) atomically.

Dataset arrays (``poses.npz``, also the shipped ``ghum_dr/assets/poses_cmu_body.npz``):
``theta`` (N, 121) float32 radians (root rotation = the mocap's global orientation; hands
and face zero), ``clip`` (N,) int index into ``clips``, ``frame`` (N,) frame index in the
BVH file, ``error_mm`` (N,) mean marker distance of the fit, ``clips`` (C,) names,
``split`` (C,) "train"/"test", ``beta_b`` (C, K) the per-clip body shape.

Near-duplicates: within a clip a frame is kept only when it differs from every frame
kept before by more than ``dedupe_deg`` degrees in at least one body DOF (root rotation
excluded). Held-out clips: :data:`HELD_OUT` (CMU subject_trial ids), test split.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ghum_dr.io import atomic_path, commit

#: CMU trials held out for evaluating the priors (run, dance, basketball, hop, walk).
HELD_OUT = ("02_03", "05_12", "06_15", "131_03", "12_03")
FORMAT = "ghum_dr.pose_dataset/1"
SHIPPED = "poses_cmu_body.npz"


def clip_name(path) -> str:
    """'<folder>/<file stem>', e.g. 'cgspeed_original/02_01'."""
    p = Path(path)
    return f"{p.parent.name}/{p.stem}"


def cmu_trial(name: str) -> str:
    """The CMU subject_trial id of a clip name ('.../05_06_cc3' -> '05_06')."""
    stem = name.split("/")[-1]
    return "_".join(stem.split("_")[:2])


def dedupe(theta: np.ndarray, dofs: np.ndarray, threshold_rad: float) -> np.ndarray:
    """Indices of the frames kept (in order): each differs from all kept earlier ones by more
    than ``threshold_rad`` in at least one of ``dofs``."""
    kept = []
    x = theta[:, dofs]
    for i in range(len(x)):
        if not kept or np.min(np.max(np.abs(x[kept] - x[i]), axis=1)) > threshold_rad:
            kept.append(i)
    return np.array(kept, int)


def build_pose_dataset(bvh_paths, out_dir, model=None, config=None, dedupe_deg: float = 3.0,
                       progress: bool = True) -> dict:
    """Retarget all clips and write the dataset (see the module docstring). Returns the report."""
    import ghum_dr
    from ghum_dr.prior.bvh import read_bvh
    from ghum_dr.prior.retarget import RetargetConfig, retarget

    model = model or ghum_dr.load("ghum-artist")  # the skeleton the shipped pose set was retargeted on
    config = config or RetargetConfig()
    out = Path(out_dir)
    (out / "clips").mkdir(parents=True, exist_ok=True)
    paths = sorted(map(str, bvh_paths))
    if not paths:
        raise ValueError("no BVH files given.")
    bar = tqdm(paths, desc="retarget", disable=not progress)
    summaries = []
    for path in bar:
        name = clip_name(path)
        cache = out / "clips" / (name.replace("/", "__") + ".npz")
        if cache.is_file():
            with np.load(cache, allow_pickle=False) as z:
                summaries.append(json.loads(str(z["summary"])))
            continue
        res = retarget(read_bvh(path), model, config, clip=name)
        final, tmp = atomic_path(cache)
        with open(tmp, "wb") as fh:
            np.savez(fh, theta=res.theta.astype(np.float32), translation=res.translation,
                     frames=res.frames, error_mm=res.error_mm, beta_b=res.beta_b,
                     summary=json.dumps(res.summary()))
        commit(tmp, final)
        summaries.append(res.summary())
        bar.set_postfix(clip=name, mm=f"{res.error_mm.mean():.1f}")
    skeleton = model.skeleton
    dofs = np.array([d for d in skeleton.group_dofs("body") if skeleton.dof_joint[d] != 0])
    parts = {k: [] for k in ("theta", "clip", "frame", "error_mm")}
    clips, split, betas = [], [], []
    for c, path in enumerate(paths):
        name = clip_name(path)
        with np.load(out / "clips" / (name.replace("/", "__") + ".npz"), allow_pickle=False) as z:
            keep = dedupe(z["theta"], dofs, np.radians(dedupe_deg))
            parts["theta"].append(z["theta"][keep])
            parts["frame"].append(z["frames"][keep])
            parts["error_mm"].append(z["error_mm"][keep])
            parts["clip"].append(np.full(len(keep), c))
            betas.append(z["beta_b"])
            summaries[c]["kept_after_dedupe"] = int(len(keep))
        clips.append(name)
        split.append("test" if cmu_trial(name) in HELD_OUT else "train")
        summaries[c]["split"] = split[-1]
    data = {k: np.concatenate(v) for k, v in parts.items()}
    data.update(clips=np.array(clips), split=np.array(split), beta_b=np.stack(betas),
                format=np.array(FORMAT), dedupe_deg=np.array(dedupe_deg))
    final, tmp = atomic_path(out / "poses.npz")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **data)
    commit(tmp, final)
    frames = sum(s["frames"] for s in summaries)
    seconds = sum(s["seconds"] for s in summaries)
    report = {"format": "ghum_dr.retarget_report/1", "clips": summaries,
              "frames_fitted": int(frames), "frames_kept": int(len(data["theta"])),
              "seconds": seconds, "seconds_per_1000_frames": 1000.0 * seconds / max(frames, 1),
              "mean_error_mm": float(np.mean(np.concatenate(parts["error_mm"]))),
              "config": {k: getattr(config, k) for k in config.__dataclass_fields__},
              "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    final, tmp = atomic_path(out / "report.json")
    tmp.write_text(json.dumps(report, indent=1))
    commit(tmp, final)
    return report


def load_pose_dataset(path=None) -> dict:
    """Arrays of a ``poses.npz`` (default: the shipped ``poses_cmu_body.npz``), theta as
    float64 (N, 121)."""
    from importlib import resources

    if path is None:
        path = resources.files("ghum_dr.assets").joinpath(SHIPPED)
    with np.load(os.fspath(path) if not hasattr(path, "open") else path.open("rb"),
                 allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    if str(data.get("format", "")) != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} file.")
    data["theta"] = data["theta"].astype(np.float64)
    return data


def load_mocap_poses(split: str | None = None) -> np.ndarray:
    """Retargeted CMU body poses (F, 121) radians shipped with the package (root rotation =
    the mocap's global orientation, hands and face zero). split: None (all), "train", "test"."""
    data = load_pose_dataset()
    if split is None:
        return data["theta"]
    if split not in ("train", "test"):
        raise ValueError(f"split must be None, 'train' or 'test', got {split!r}.")
    return data["theta"][data["split"][data["clip"]] == split]


