"""The ``ghum-dr prior`` subcommand: retarget mocap, train the flow priors, sample poses.

    ghum-dr prior retarget BVH [BVH ...] --out DIR [--fps 30] [--iterations 3] [--quiet]
    ghum-dr prior train --out DIR [--dataset DIR/poses.npz] [--steps-body N]
                        [--steps-hand N] [--seed 0] [--install] [--quiet]
    ghum-dr prior sample --n N --out POSES.npz [--seed S] [--face zero|uniform]

``retarget`` writes ``DIR/poses.npz`` + ``DIR/report.json`` (resumable, one cache file per
clip); ``train`` writes ``DIR/prior_body_flow.npz``, ``DIR/prior_hand_flow.npz``,
``DIR/prior_report.json`` and loss curves (resumable from checkpoints); ``--install``
copies the flows (and, with ``--dataset``, the dataset) into ``ghum_dr/assets``.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

HELP = "kinematic priors: retarget BVH mocap, train the flow priors, sample poses"


def add_prior_command(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("prior", help=HELP, description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="prior_command", required=True)
    r = sub.add_parser("retarget", help="fit the GHUM skeleton to BVH clips")
    r.add_argument("bvh", nargs="+", type=Path, metavar="BVH")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--fps", type=float, default=30.0, help="subsample clips to this frame rate")
    r.add_argument("--iterations", type=int, default=3, help="coordinate-descent rounds")
    r.add_argument("--quiet", action="store_true")
    t = sub.add_parser("train", help="train the body and hand flows")
    t.add_argument("--out", type=Path, required=True)
    t.add_argument("--dataset", type=Path, default=None, help="poses.npz (default: shipped)")
    t.add_argument("--steps-body", type=int, default=None, help="default: train.BODY_TRAINING")
    t.add_argument("--steps-hand", type=int, default=None, help="default: train.HAND_TRAINING")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--install", action="store_true", help="copy the results into ghum_dr/assets")
    t.add_argument("--quiet", action="store_true")
    s = sub.add_parser("sample", help="sample full-body poses (theta) from the shipped priors")
    s.add_argument("--n", type=int, required=True)
    s.add_argument("--out", type=Path, required=True, help=".npz with theta (N, 121)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--face", default="zero", choices=("zero", "uniform"))
    return p


def run_prior_command(args, log=print) -> int:
    try:
        if args.prior_command == "retarget":
            from ghum_dr.prior.dataset import build_pose_dataset
            from ghum_dr.prior.retarget import RetargetConfig

            missing = [str(p) for p in args.bvh if not p.is_file()]
            if missing:
                raise FileNotFoundError(f"no such BVH file(s): {missing}")
            report = build_pose_dataset(args.bvh, args.out, progress=not args.quiet,
                                        config=RetargetConfig(fps=args.fps, iterations=args.iterations))
            log(f"retargeted {report['frames_fitted']} frames ({report['frames_kept']} kept), mean "
                f"error {report['mean_error_mm']:.1f} mm, {report['seconds_per_1000_frames']:.0f} s per "
                f"1000 frames -> {args.out / 'poses.npz'}")
        elif args.prior_command == "train":
            from ghum_dr.prior.train import train_priors

            report = train_priors(args.out, dataset=args.dataset, steps_body=args.steps_body,
                                  steps_hand=args.steps_hand, seed=args.seed, progress=not args.quiet)
            log(json.dumps({k: report[k]["test_log_likelihood"] for k in ("body", "hand")}, indent=1))
            if args.install:
                assets = Path(__file__).resolve().parents[1] / "assets"
                for name in ("prior_body_flow.npz", "prior_hand_flow.npz"):
                    shutil.copyfile(args.out / name, assets / name)
                if args.dataset is not None:
                    shutil.copyfile(args.dataset, assets / "poses_cmu_body.npz")
                log(f"installed into {assets}")
        else:
            import numpy as np

            from ghum_dr.io import atomic_path, commit
            from ghum_dr.prior.kinematic import sample_poses

            if args.n < 1:
                raise ValueError(f"--n must be >= 1, got {args.n}.")
            theta = sample_poses(args.n, seed=args.seed, face=args.face)
            final, tmp = atomic_path(args.out)
            with open(tmp, "wb") as fh:
                np.savez(fh, theta=theta, seed=args.seed)
            log(f"wrote {commit(tmp, final)}: theta {theta.shape}")
    except (ValueError, FileNotFoundError, KeyError) as error:
        print(f"ghum-dr prior: error: {error}", file=sys.stderr)
        return 2
    return 0
