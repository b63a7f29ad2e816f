"""The ``ghum-dr fit`` subcommand: fit GHUM / GHUML to one or more images.

    ghum-dr fit IMAGE [IMAGE ...] [--keypoints K.json ...] [--masks M.png ...]
                [--cameras C.json] [--model ghum] [--out DIR] [--size 256] [--iterations N]
                [--optimizer lbfgsb|adam] [--inits INIT ...] [--pose-prior gaussian|flow]
                [--seed S] [--quiet]

One image = a monocular fit; several images = one person seen by calibrated cameras at the
same instant (``--cameras`` is then required, one camera per image in order). Keypoints
(``ghum_dr.keypoints/1`` JSON) and masks (images or ``.npy``) are given per image, in image
order; where either is missing the image is run through MediaPipe
(:func:`ghum_dr.fit.detect.detect_person`). Without ``--cameras`` a single image gets
:func:`ghum_dr.fit.inputs.default_camera`. Everything is loaded and validated before the fit
starts, and outputs are written only after it succeeds (each file atomically).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HELP = "fit the body model to images (keypoints, masks; MediaPipe when absent)"


def add_fit_command(subparsers) -> argparse.ArgumentParser:
    """Add the ``fit`` subcommand to an ``argparse`` subparsers object; returns its parser."""
    p = subparsers.add_parser("fit", help=HELP, description=__doc__.split("\n\n")[0])
    p.add_argument("images", nargs="+", type=Path, metavar="IMAGE",
                   help="image(s); several = calibrated multi-view (needs --cameras)")
    p.add_argument("--keypoints", nargs="+", type=Path, default=None, metavar="K.json",
                   help="keypoint files (ghum_dr.keypoints/1), one per image")
    p.add_argument("--masks", nargs="+", type=Path, default=None, metavar="M.png",
                   help="person masks (image or .npy, 1 = person), one per image")
    p.add_argument("--cameras", type=Path, default=None, metavar="C.json",
                   help="cameras (ghum_dr.cameras/1), one per image in order")
    p.add_argument("--model", default="ghum", choices=("ghum", "ghuml"))
    p.add_argument("--out", type=Path, default=Path("out/fit"), help="output folder")
    p.add_argument("--size", type=int, default=256,
                   help="longest side of the fitting renders, pixels (default 256)")
    p.add_argument("--iterations", type=int, default=None, metavar="N",
                   help="objective evaluations of the render stage per refined init "
                        "(default: FitConfig.full_iterations)")
    p.add_argument("--optimizer", default=None, choices=("lbfgsb", "adam"),
                   help="default: FitConfig.optimizer")
    p.add_argument("--inits", nargs="+", default=None, metavar="INIT",
                   choices=("rest", "back", "arms_down", "arms_up", "turn_left", "turn_right"),
                   help="initial configurations to start from (default: all six)")
    p.add_argument("--pose-prior", default=None, choices=("gaussian", "flow"),
                   help="pose prior: diagonal Gaussian (default) or the normalizing-flow priors "
                        "(angle-space stages under the Gaussian prior, then body and hands refined "
                        "in the flow's latent space)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def _one_per_image(values, images, what):
    from ghum_dr.fit.inputs import InputError

    if values is None:
        return [None] * len(images)
    if len(values) != len(images):
        raise InputError(f"--{what}: got {len(values)} files for {len(images)} images "
                         f"(give one per image, in image order).")
    return list(values)


def build_targets(args, log=print) -> list:
    """Load (and, where needed, detect) every view's inputs; returns ``FitTargets`` per image.

    Raises :class:`ghum_dr.fit.inputs.InputError` (naming the file) for unreadable or
    inconsistent inputs and :class:`ghum_dr.fit.detect.NoPersonError` when detection finds
    nobody; nothing is written.
    """
    from ghum_dr.fit.fitting import FitTargets
    from ghum_dr.fit.inputs import (InputError, default_camera, load_cameras, load_image,
                                    load_keypoints, load_mask)

    images = list(args.images)
    kp_files = _one_per_image(args.keypoints, images, "keypoints")
    mask_files = _one_per_image(args.masks, images, "masks")
    if args.cameras is not None:
        cameras = list(load_cameras(args.cameras).values())
        if len(cameras) != len(images):
            raise InputError(f"{args.cameras}: {len(cameras)} cameras for {len(images)} images "
                             "(one per image, in order).")
    elif len(images) > 1:
        raise InputError("several images are a calibrated multi-view fit: give --cameras "
                         "(one camera per image).")
    else:
        cameras = [None]
    targets = []
    for i, (path, kp_file, mask_file, cam) in enumerate(zip(images, kp_files, mask_files, cameras)):
        image = load_image(path)
        h, w = image.shape[:2]
        if cam is None:
            cam = default_camera(w, h)
        elif (cam.width, cam.height) != (w, h):
            raise InputError(f"{args.cameras}: camera {i} is {cam.width}x{cam.height} but "
                             f"{path} is {w}x{h}.")
        keypoints, mask = None, None
        if kp_file is not None:
            kp = load_keypoints(kp_file)
            if tuple(kp.image_size) != (w, h):
                raise InputError(f"{kp_file}: keypoints are for a {kp.width}x{kp.height} image "
                                 f"but {path} is {w}x{h}.")
            keypoints = dict(kp.sets)
        if mask_file is not None:
            mask = load_mask(mask_file, size=(w, h))
        if keypoints is None or mask is None:
            from ghum_dr.fit.detect import detect_person

            det = detect_person(image, name=str(path))
            log(f"detected {path.name}: pose {int((det.pose_conf > 0.5).sum())}/33, "
                f"hands {det.has_hand_l:d}{det.has_hand_r:d}, face {det.has_face:d} "
                f"({det.seconds:.2f} s)")
            if keypoints is None:
                keypoints = det.keypoint_sets()
                keypoints.pop("coco17", None)  # the same points as mediapipe_pose
            if mask is None:
                mask = det.mask
        targets.append(FitTargets(camera=cam, mask=mask, keypoints=keypoints, image=image,
                                  name=path.stem if path.stem not in [t.name for t in targets]
                                  else f"{path.stem}_{i}"))
    return targets


def supported_sets(model, targets, log=print) -> list:
    """Drop keypoint sets the model cannot produce (with a note); keep the rest."""
    from ghum_dr.fit.fitting import _KeypointModel
    from ghum_dr.fit.inputs import InputError

    kpm = _KeypointModel(model)
    for t in targets:
        for name in list(t.keypoints):
            try:
                kpm.count(name)
            except InputError as error:
                log(f"note: keypoint set {name!r} is not used ({error})")
                del t.keypoints[name]
    return targets


def run_fit_command(args, log=print) -> int:
    """Run ``ghum-dr fit`` for parsed ``args``; returns the exit status (0 ok, 2 error)."""
    try:
        import ghum_dr
        from ghum_dr.fit.fitting import FitConfig, fit

        start = time.perf_counter()
        if int(args.size) < 16:
            raise ValueError(f"--size must be >= 16 pixels, got {args.size}.")
        if args.iterations is not None and int(args.iterations) < 0:
            raise ValueError(f"--iterations must be >= 0, got {args.iterations}.")
        targets = build_targets(args, log=log)
        model = ghum_dr.load(args.model)
        targets = supported_sets(model, targets, log=log)
        overrides = {"render_size": int(args.size), "seed": int(args.seed),
                     "progress": not args.quiet}
        if args.iterations is not None:
            overrides["full_iterations"] = int(args.iterations)
        if args.optimizer is not None:
            overrides["optimizer"] = args.optimizer
        if getattr(args, "pose_prior", None):
            overrides["pose_prior"] = args.pose_prior
        if getattr(args, "inits", None):
            overrides["inits"] = tuple(args.inits)
        result = fit(model, targets, FitConfig(**overrides))
        paths = result.save(args.out)
        log(f"fit {len(targets)} view(s) with {model.name} in {time.perf_counter() - start:.1f} s; "
            f"chosen init {result.init!r}, total loss {result.losses['total']:.4g}")
        for name, iou, err in zip(result.view_names, result.iou, result.keypoint_error_px):
            kp = ", ".join(f"{k} {v['mean']:.1f} px" for k, v in err.items())
            log(f"  {name}: IoU {'-' if iou is None else f'{iou:.3f}'}; keypoints {kp or '-'}")
        for kind, path in paths.items():
            log(f"  {kind:12s} {path}")
        return 0
    except (ValueError, FileNotFoundError, RuntimeError, OSError) as error:
        print(f"ghum-dr fit: error: {error}", file=sys.stderr)
        return 2


def main(argv=None) -> int:
    """``python -m ghum_dr.fit.cli IMAGE ...`` (the same as ``ghum-dr fit``)."""
    parser = argparse.ArgumentParser(prog="ghum-dr")
    commands = parser.add_subparsers(dest="command", required=True)
    add_fit_command(commands)
    args = parser.parse_args(["fit", *(sys.argv[1:] if argv is None else argv)])
    return run_fit_command(args)


if __name__ == "__main__":
    sys.exit(main())
