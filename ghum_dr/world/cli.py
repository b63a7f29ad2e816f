"""``ghum-dr world``: generate (or resume) a synthetic scan world.

    ghum-dr world --subjects N --poses M --out DIR [--seed S] [--heads H] [--hands K]
                  [--noise-mm SIGMA] [--val V] [--test T] [--overwrite] [--no-contact-sheets]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HELP = "generate a synthetic scan world (MakeHuman subjects, rig-posed, virtual scanners)"


def add_world_command(subparsers) -> argparse.ArgumentParser:
    """Add the ``world`` subcommand to an ``argparse`` subparsers object; returns its parser."""
    p = subparsers.add_parser("world", help=HELP, description=__doc__.split("\n\n")[0])
    p.add_argument("--subjects", type=int, required=True, help="number of subjects (>= 1)")
    p.add_argument("--poses", type=int, default=3,
                   help="posed body scans per subject besides the neutral A-pose scan (default 3)")
    p.add_argument("--heads", type=int, default=1, help="head close-ups per subject (default 1)")
    p.add_argument("--hands", type=int, default=2,
                   help="hand close-ups per subject, alternating left/right (default 2)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise-mm", type=float, default=1.0,
                   help="depth noise sigma of the body scanner in mm (default 1)")
    p.add_argument("--closeup-noise-mm", type=float, default=0.5,
                   help="depth noise sigma of the head/hand scanners in mm (default 0.5)")
    p.add_argument("--val", type=int, default=None, help="validation subjects (default min(4, N // 3))")
    p.add_argument("--test", type=int, default=None, help="test subjects (default min(4, N // 3))")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a different world (or write into a non-empty folder)")
    p.add_argument("--no-contact-sheets", action="store_true", help="skip the per-subject PNGs")
    return p


def run_world_command(args, log=print) -> int:
    """Run ``ghum-dr world`` for parsed ``args``; returns the exit status (0 ok, 2 error)."""
    from ghum_dr.world import generate_world

    start = time.perf_counter()
    try:
        world = generate_world(args.out, subjects=args.subjects, poses=args.poses, seed=args.seed,
                               heads=args.heads, hands=args.hands, overwrite=args.overwrite,
                               noise_sigma=args.noise_mm / 1000.0,
                               closeup_noise_sigma=args.closeup_noise_mm / 1000.0,
                               val_subjects=args.val, test_subjects=args.test,
                               contact_sheets=not args.no_contact_sheets)
    except ValueError as error:
        print(f"ghum-dr world: error: {error}", file=sys.stderr)
        return 2
    counts = {s: len(world.items_in(split=s)) for s in ("train", "val", "test")}
    log(f"{world}\n  splits (scans): {counts}\n  manifest {Path(args.out) / 'world.json'} "
        f"({time.perf_counter() - start:.0f} s)")
    return 0
