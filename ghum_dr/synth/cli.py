"""The ``ghum-dr synth`` subcommand: render a synthetic dataset.

    ghum-dr synth --n N --out DIR [--seed S] [--config FILE.toml|.json] [--size PX]
                  [--workers K] [--ray [ADDRESS]] [--resume | --overwrite] [--quiet]

``--workers K`` renders with K processes on this machine; ``--ray`` with Ray actors, on a
local Ray (no address) or the cluster at ADDRESS (``auto``, ``host:port``, ``ray://...``).
Files are the same whichever way they are rendered. A folder that already holds a dataset
needs ``--resume`` (continue; skips finished samples) or ``--overwrite``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "render a synthetic dataset (RGB, masks, parts, depth, normals, keypoints, cameras)"


def add_synth_command(subparsers) -> argparse.ArgumentParser:
    """Add the ``synth`` subcommand to an ``argparse`` subparsers object; returns its parser."""
    p = subparsers.add_parser("synth", help=HELP, description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, required=True, help="number of samples (indices 0 .. N-1)")
    p.add_argument("--out", type=Path, required=True, help="dataset folder")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="TOML or JSON config (see docs/synth.md)")
    p.add_argument("--size", type=int, default=None, metavar="PX",
                   help="square image size; overrides the config's image_size")
    p.add_argument("--workers", type=int, default=None, metavar="K",
                   help="processes (default 1 = this process), or Ray actors with --ray "
                        "(default: one per CPU of the cluster)")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="render on Ray: a local Ray without ADDRESS, else ray.init(address=ADDRESS)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--resume", action="store_true", help="continue the dataset in --out")
    group.add_argument("--overwrite", action="store_true", help="replace the dataset in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    return p


def run_synth_command(args) -> int:
    from ghum_dr.synth import ConfigError, DatasetError, SynthConfig, generate
    from ghum_dr.synth.config import read_config_file

    try:
        data = read_config_file(args.config) if args.config else {}
        if args.size is not None:
            data["image_size"] = [args.size, args.size]
        config = SynthConfig.from_dict(data)
        generate(args.out, args.n, seed=args.seed, config=config, workers=args.workers,
                 ray=args.ray is not None, ray_address=args.ray or None, resume=args.resume,
                 overwrite=args.overwrite, progress=not args.quiet)
    except (ConfigError, DatasetError, FileNotFoundError, RuntimeError) as error:
        print(f"ghum-dr synth: error: {error}", file=sys.stderr)
        return 2
    return 0
