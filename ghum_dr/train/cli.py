"""The ``ghum-dr train`` subcommand: learn the model end to end (sec. 3).

    ghum-dr train CONFIG.json [--out DIR] [--install] [--quiet]

CONFIG is a training configuration (``ghum_dr/train/configs/small.json`` finishes in
about a minute on synthetic data; ``full.json`` trains the shipped models on the scan
world). Rerunning with the same ``out`` resumes (finished stages are read back, block
coordinate descent continues from its last checkpoint). ``--install`` copies the trained
assets into the package (``ghum_dr/assets/trained_<model>[_pca].npz``).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

HELP = "train the model's learned parts (VAEs, PSD, skinning, joint regressor) end to end"


def add_train_command(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("train", help=HELP, description=__doc__.split("\n\n")[0])
    p.add_argument("config", type=Path, metavar="CONFIG", help="training configuration (JSON)")
    p.add_argument("--out", type=Path, default=None, help="output folder (overrides the config's)")
    p.add_argument("--install", action="store_true", help="copy the trained assets into ghum_dr/assets/")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def run_train_command(args) -> int:
    from ghum_dr.train.config import ConfigError, TrainConfig
    from ghum_dr.train.data import DataError
    from ghum_dr.train.loop import train

    try:
        config = TrainConfig.load(args.config)
        if args.out is not None:
            config["out"] = str(args.out)
        report = train(config, progress=not args.quiet)
    except (ConfigError, DataError) as error:
        print(f"ghum-dr train: {error}", file=sys.stderr)
        return 2
    if args.install:
        from ghum_dr.model_drjit import asset_path
        for path in report["assets"].values():
            shutil.copyfile(path, asset_path(Path(path).stem))
    summary = {"out": config["out"], "seconds": round(report["seconds"], 1), "test_mm": report.get("test", {}).get("mm")}
    print(json.dumps(summary, indent=1))
    return 0
