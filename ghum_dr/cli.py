"""The ``ghum-dr`` command.

    ghum-dr demo [--model ghum|ghuml] [--seed S] [--size PX] [--out DIR]
    ghum-dr info [--model ghum|ghuml]
    ghum-dr skeleton
    ghum-dr fit IMAGE [IMAGE ...] [--keypoints K.json ...] [--masks M.png ...] [--cameras C.json]
    ghum-dr synth --n N --out DIR [--seed S] [--config FILE] [--workers K] [--ray [ADDRESS]]
    ghum-dr export PARAMS.npz --out BODY.glb [--model NAME] [--animate] [--fps F]   (rigged glTF 2.0)
    ghum-dr train CONFIG.json [--out DIR] [--install]
    ghum-dr build-assets [--out DIR]
    ghum-dr world --subjects N --poses M --out DIR [--seed S] [--heads H] [--hands K] [--overwrite]
    ghum-dr register SCAN [SCAN ...] | --world DIR [--model ghum|ghuml] --out DIR   (scan registration)
    ghum-dr prior retarget|train|sample ...   (mocap retargeting, flow pose priors)
"""
from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path

import numpy as np


def framing_camera(vertices: np.ndarray, size: int, azimuth_deg: float = 0.0, fov_deg: float = 30.0):
    """A camera that frames ``vertices`` (V, 3) from ``azimuth_deg`` around +Y (0 = front)."""
    from ghum_dr.scenes import Camera

    low, high = vertices.min(axis=0), vertices.max(axis=0)
    centre = 0.5 * (low + high)
    half_extent = 0.5 * max(high[1] - low[1], np.hypot(high[0] - low[0], high[2] - low[2]))
    distance = 1.15 * half_extent / np.tan(np.radians(fov_deg) / 2) + 0.5 * (high[2] - low[2])
    a = np.radians(azimuth_deg)
    eye = centre + distance * np.array([np.sin(a), 0.0, np.cos(a)])
    return Camera.look_at(eye, centre, (0, 1, 0), width=size, height=size, fov_y_deg=fov_deg)


def demo(model_name: str, seed: int, size: int, out: Path) -> dict:
    """Sample a body, render two views with Mitsuba, write PNG, mesh and parameters."""
    import ghum_dr
    from ghum_dr.scenes import render_shaded, save_png

    start = time.perf_counter()
    model = ghum_dr.load(model_name)
    params = model.sample(seed=seed, pose_scale=0.12)
    output = model(params)
    vertices = output.vertices.numpy()[0]
    views = [render_shaded(vertices, model.faces, framing_camera(vertices, size, az), spp=32, seed=seed)
             for az in (0.0, 35.0)]
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "image": save_png(out / f"{model_name}_demo.png", np.concatenate(views, axis=1)),
        "mesh": model.export(out / f"{model_name}_demo.ply", output),
        "params": params.save(out / f"{model_name}_demo_params.npz", model=model_name),
    }
    print(f"{model}\nsampled seed {seed}: shape, expression and pose in {time.perf_counter() - start:.1f} s")
    for kind, path in paths.items():
        print(f"  {kind:7s} {path}")
    return paths


def info(model_name: str) -> None:
    import ghum_dr

    model = ghum_dr.load(model_name)
    s = model.skeleton
    print(model)
    print(f"parts ({len(model.part_names)}): {', '.join(model.part_names)}")
    print(f"face region {int(model.face_mask.sum())} vertices; hands {int(model.hand_l_mask.sum())} + "
          f"{int(model.hand_r_mask.sum())}; landmarks {len(model.landmarks)}")
    print(f"{'joint':22s} {'parent':22s} {'group':7s} axes  limits (deg)")
    for j in s.joints:
        limits = " ".join(f"[{lo:g},{hi:g}]" for lo, hi in j.limits_deg)
        print(f"{j.name:22s} {j.parent or '-':22s} {j.group:7s} {j.axes:5s} {limits}")


#: Subcommands that live with their package: name -> module defining
#: ``add_<name>_command(subparsers)`` and ``run_<name>_command(args) -> exit code``.
PACKAGE_COMMANDS = {
    "fit": "ghum_dr.fit.cli",
    "synth": "ghum_dr.synth.cli",
    "export": "ghum_dr.export.cli",
    "world": "ghum_dr.world.cli",
    "register": "ghum_dr.register.cli",
    "train": "ghum_dr.train.cli",
    "prior": "ghum_dr.prior.cli",
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="ghum-dr", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    p = commands.add_parser("demo", help="sample, render and export a body")
    p.add_argument("--model", default="ghum", choices=("ghum", "ghuml"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, default=512, help="image size in pixels")
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p = commands.add_parser("info", help="print the model and its skeleton table")
    p.add_argument("--model", default="ghum", choices=("ghum", "ghuml"))
    commands.add_parser("skeleton", help="print the skeleton table as Markdown (docs/skeleton.md)")
    for name, module in PACKAGE_COMMANDS.items():
        getattr(importlib.import_module(module), f"add_{name}_command")(commands)
    p = commands.add_parser("build-assets", help="rebuild the template assets from MakeHuman")
    p.add_argument("--out", type=Path, default=None, help="folder (default: the package's assets)")
    args = parser.parse_args(argv)
    if args.command in PACKAGE_COMMANDS:
        module = importlib.import_module(PACKAGE_COMMANDS[args.command])
        return getattr(module, f"run_{args.command}_command")(args)
    try:
        if args.command == "demo":
            demo(args.model, args.seed, args.size, args.out)
        elif args.command == "info":
            info(args.model)
        elif args.command == "skeleton":
            from ghum_dr.kinematics import load_skeleton, skeleton_markdown

            print(skeleton_markdown(load_skeleton()), end="")
        else:
            from ghum_dr.template import build

            build.main([] if args.out is None else ["--out", str(args.out)])
    except (ValueError, FileNotFoundError, RuntimeError) as error:
        print(f"ghum-dr: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
