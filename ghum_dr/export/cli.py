"""The ``ghum-dr export`` subcommand: a parameter file as a rigged glTF 2.0 body.

    ghum-dr export PARAMS.npz --out BODY.glb [--model ghum|ghuml] [--index I]
                   [--animate] [--fps F]

PARAMS.npz is a ``ghum_dr.params/1`` file (``Params.save``; what fit, synth and train
write). Row ``--index`` gives the shape, expression and the pose of the nodes; with
``--animate`` every row becomes a keyframe (the rows must share one shape).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "write a parameter file as a rigged glTF 2.0 body (.glb / .gltf)"


def add_export_command(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("export", help=HELP, description=__doc__.split("\n\n")[0])
    p.add_argument("params", type=Path, metavar="PARAMS.npz", help="ghum_dr.params/1 file")
    p.add_argument("--out", type=Path, required=True, help="output .glb or .gltf")
    p.add_argument("--model", default="ghum", choices=("ghum", "ghuml"))
    p.add_argument("--index", type=int, default=0, help="row giving shape and pose (default 0)")
    p.add_argument("--animate", action="store_true", help="one keyframe per row of PARAMS")
    p.add_argument("--fps", type=float, default=30.0, help="keyframes per second (default 30)")
    return p


def run_export_command(args) -> int:
    import ghum_dr
    from ghum_dr.export import export_gltf

    try:
        model = ghum_dr.load(args.model)
        params = ghum_dr.Params.load(args.params)
        path = export_gltf(args.out, model, params, index=args.index, animate=args.animate,
                           fps=args.fps, name=args.model)
    except (ValueError, FileNotFoundError, OSError) as error:
        print(f"ghum-dr export: error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0
