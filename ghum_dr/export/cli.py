"""The ``ghum-dr export`` subcommand: a parameter file as a rigged glTF 2.0 body.

    ghum-dr export PARAMS.npz --out BODY.glb [--model NAME] [--index I]
                   [--animate] [--fps F]

PARAMS.npz is a ``ghum_dr.params/1`` file (``Params.save``; what fit, synth and train
write). Row ``--index`` gives the shape, expression and the pose of the nodes; with
``--animate`` every row becomes a keyframe (the rows must share one shape). The model is
``--model``, else the one the file names (``Params.save(model=...)``: fit and synth record
theirs), else ``"ghum"``; a trained model's pose-space deformation is written as morph
targets (``ghum_dr.export.gltf``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ghum_dr.model_drjit import MODEL_FILES

HELP = "write a parameter file as a rigged glTF 2.0 body (.glb / .gltf)"


def add_export_command(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("export", help=HELP, description=__doc__.split("\n\n")[0])
    p.add_argument("params", type=Path, metavar="PARAMS.npz", help="ghum_dr.params/1 file")
    p.add_argument("--out", type=Path, required=True, help="output .glb or .gltf")
    p.add_argument("--model", choices=tuple(MODEL_FILES),
                   help="model (default: the one PARAMS names, else ghum)")
    p.add_argument("--index", type=int, default=0, help="row giving shape and pose (default 0)")
    p.add_argument("--animate", action="store_true", help="one keyframe per row of PARAMS")
    p.add_argument("--fps", type=float, default=30.0, help="keyframes per second (default 30)")
    return p


def recorded_model(path) -> str | None:
    """The model a parameter file names, when it is one ``ghum_dr.load`` knows."""
    import numpy as np

    with np.load(path, allow_pickle=False) as data:
        name = str(data["model"]) if "model" in data.files else ""
    return name if name in MODEL_FILES else None


def run_export_command(args) -> int:
    import ghum_dr
    from ghum_dr.export import export_gltf

    try:
        params = ghum_dr.Params.load(args.params)
        name = args.model or recorded_model(args.params) or "ghum"
        path = export_gltf(args.out, ghum_dr.load(name), params, index=args.index,
                           animate=args.animate, fps=args.fps, name=name)
    except (ValueError, FileNotFoundError, OSError) as error:
        print(f"ghum-dr export: error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0
