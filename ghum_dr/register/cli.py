"""The ``ghum-dr register`` subcommand: register GHUM / GHUML to scans.

    ghum-dr register SCAN [SCAN ...] [--kind body|head|hand_l|hand_r] [--model ghum|ghuml]
                     [--units m|cm|mm|auto] [--landmarks L.json] --out DIR
    ghum-dr register --world DIR [--split test] [--kinds body ...] [--limit N] --out DIR
    ghum-dr register --world DIR --subject-fusion [--fusion-closeups neutral ...] --out DIR

Single scans (PLY/OBJ mesh or point cloud) write ``<out>/<scan stem>/``; ``--world`` runs
over a scan-world dataset (``ghum_dr.world``), writes ``<out>/<item id>/`` per item with
metrics against the world's ground truth, and keeps ``<out>/manifest.json`` up to date. Items
whose ``registration.npz`` and ``metrics.json`` exist and are newer than the scan are
skipped (resumable; a regenerated world item is registered again); ``--limit``
bounds the number registered in one call (chunks under a time budget).
``--subject-fusion`` instead fuses each subject's rest shape from its neutral scans and
registers its other scans with the pull towards it (:mod:`ghum_dr.register.fusion`).

Scans get landmarks detected on Mitsuba renders (MediaPipe, :mod:`ghum_dr.register.landmarks`;
``--no-detect`` turns it off); scans without colour are rendered uniformly grey (shading
only); when nothing is detected they are registered by ICP alone, or with supplied landmarks,
except a single body scan: MediaPipe found a person in the renders of every world body and
statue benchmarked, so a body scan with no person in them is refused (``--no-detect``
registers it anyway). A registration is refused when it does not explain the scan
(:func:`check_person`) and warned about when it leaves over 2 % of it uncovered.
Landmarks JSON (optional, metres): ``{"joints": {"wrist_l": [x, y, z], ...},
"surface": {"<model landmark name>": [x, y, z], ...}}``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HELP = "register the template to scans (ICP + ACAP), single files or a scan world"
# A registration whose scan still sits this far from the mesh did not find a person.
NOT_A_PERSON_CHAMFER_MM = 25.0
NOT_A_PERSON_OUTLIERS = 0.3
# Bumped when the solver changes results: batch mode redoes items registered by another.
# 3: landmark-driven articulated pose starts (+ the rigid one) + landmark outlier rejection.
# 4: softer ACAP schedule (10 rounds to 3e-5), CG solves, principal-axis close-up starts.
SOLVER_VERSION = 4


def add_register_command(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("register", help=HELP, description=__doc__.split("\n\n")[0])
    p.add_argument("scans", nargs="*", type=Path, metavar="SCAN", help="scan files (PLY/OBJ)")
    p.add_argument("--world", type=Path, default=None, help="scan-world dataset folder (batch mode)")
    p.add_argument("--split", default=None, choices=("train", "val", "test"), help="world split (default all)")
    p.add_argument("--kinds", nargs="+", default=["body", "head", "hand_l", "hand_r"],
                   choices=("body", "head", "hand_l", "hand_r"), help="world item kinds")
    p.add_argument("--limit", type=int, default=None, help="register at most N world items this call")
    p.add_argument("--kind", default="body", choices=("body", "head", "hand_l", "hand_r"),
                   help="what the scan files show (default body)")
    p.add_argument("--model", default="ghum", choices=("ghum", "ghuml"))
    p.add_argument("--units", default="m", choices=("m", "dm", "cm", "mm", "auto"))
    p.add_argument("--landmarks", type=Path, default=None, metavar="L.json",
                   help="3D landmarks to use instead of detecting them")
    p.add_argument("--no-detect", action="store_true",
                   help="do not detect landmarks on renders (ICP only, or --landmarks)")
    p.add_argument("--views", type=int, default=8, help="landmark renders per sphere radius (3 radii)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--subject-fusion", action="store_true",
                   help="with --world: per subject, fuse a rest shape from its neutral scans, then register "
                        "its posed scans with a pull to it (--limit counts subjects)")
    p.add_argument("--fusion-closeups", nargs="+", default=["neutral"], metavar="POSE_KIND",
                   help="pose kinds of the close-ups fused with the neutral body (default neutral)")
    p.add_argument("--quiet", action="store_true")
    return p


def run_register_command(args) -> int:
    import ghum_dr
    from ghum_dr.register.scan import ScanError

    if not args.scans and args.world is None:
        print("ghum-dr register: give SCAN files or --world DIR.", file=sys.stderr)
        return 2
    model = ghum_dr.load(f"{args.model}-artist")  # registration deforms the artist template
    try:
        if args.world is not None and args.subject_fusion:
            from ghum_dr.register.fusion import run_fusion_command

            return run_fusion_command(args, model)
        if args.world is not None:
            return _run_world(args, model)
        landmarks = load_landmarks(args.landmarks, model) if args.landmarks else None
        for path in args.scans:
            _register_file(path, args, model, landmarks)
    except (ScanError, NotAPersonError) as exc:
        print(f"ghum-dr register: {exc}", file=sys.stderr)
        return 1
    return 0


class NotAPersonError(ValueError):
    """The registered template does not explain the scan."""


def check_person(metrics: dict, what: str, person_seen: bool = False) -> None:
    """Refuse a registration that does not explain its scan: a Chamfer distance over
    ``NOT_A_PERSON_CHAMFER_MM``, or, unless a detector saw a person in the landmark renders
    (``person_seen``), over ``NOT_A_PERSON_OUTLIERS`` of the scan's points more than 5 cm
    from it. A person in drapery or on a pedestal leaves more than that uncovered (the
    DancingGirl statue: 48 %, Chamfer 10 mm), and so can a box (64 %, a slab of a body's
    size 27 %): without a detector's word the fraction is all there is to go on."""
    chamfer, outliers = metrics["all"]["chamfer_mm"], metrics["outlier_fraction"]
    too_far = outliers > NOT_A_PERSON_OUTLIERS and not person_seen
    if chamfer is None or chamfer > NOT_A_PERSON_CHAMFER_MM or too_far:
        raise NotAPersonError(
            f"{what}: the registered body does not match the scan (Chamfer {chamfer} mm, "
            f"{100 * outliers:.0f}% of scan points > 5 cm from it). Is it a person (of kind "
            f"given by --kind), upright with Y up, in the given units?")


def load_landmarks(path, model):
    """Read a landmarks JSON into :class:`ghum_dr.register.Landmarks`."""
    import numpy as np

    from ghum_dr.register.register import Landmarks
    from ghum_dr.register.scan import ScanError

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ScanError(f"Cannot read landmarks {path}: {exc}") from exc
    out = Landmarks()
    for name, xyz in data.get("joints", {}).items():
        out.joints.append((model.skeleton.index(name), np.asarray(xyz, float)))
    for name, xyz in data.get("surface", {}).items():
        if name not in model.landmarks:
            raise ScanError(f"{path}: unknown surface landmark {name!r}; known: {sorted(model.landmarks)}")
        tri, bary = model.landmarks[name]
        out.surface.append((tri, bary, np.asarray(xyz, float)))
    return out


def detect_landmarks(scan, args, model, out_dir, kind, scan_path=None, refuse_without_person=False):
    """Landmark capture for a scan of ``kind`` (grey renders when it has no colours): writes
    landmarks.json/.png; returns Landmarks, or None (with the reason printed) when they cannot be detected, or with
    ``refuse_without_person`` raises :class:`NotAPersonError` then. A
    ``landmarks.json`` already in ``out_dir`` and newer than ``scan_path`` is reused (the
    renders + detection are most of a registration's time; re-registering keeps them)."""
    from ghum_dr.register.landmarks import NoLandmarksError, ScanLandmarks, capture_landmarks, landmark_picture

    if args.no_detect:
        return None
    cached = out_dir / "landmarks.json"
    if (scan_path is not None and cached.is_file() and Path(scan_path).is_file()
            and cached.stat().st_mtime >= Path(scan_path).stat().st_mtime):
        return ScanLandmarks.load(cached).for_model(model)
    try:
        found, extras = capture_landmarks(scan, views_per_radius=args.views, keep_images=True, kind=kind)
    except NoLandmarksError as exc:
        if refuse_without_person:
            raise NotAPersonError(f"{scan_path}: {exc} To register it by ICP alone, pass --no-detect.") from exc
        print(f"  landmarks: {exc} Registering with ICP only.", file=sys.stderr)
        return None
    out_dir.mkdir(parents=True, exist_ok=True)
    found.save(out_dir / "landmarks.json")
    landmark_picture(out_dir / "landmarks.png", scan, found, extras)
    return found.for_model(model)


def _register_file(path, args, model, landmarks):
    from ghum_dr.register import register_scan, save_registration
    from ghum_dr.register.scan import load_scan, prepare_scan

    start = time.perf_counter()
    scan = load_scan(path)
    clean, scan_report = prepare_scan(scan, kind=args.kind, units=args.units)
    if landmarks is None:
        # a body is the one kind MediaPipe reliably finds (it misses most hand close-ups)
        landmarks = detect_landmarks(clean, args, model, args.out / Path(path).stem, args.kind, path,
                                     refuse_without_person=args.kind == "body")
    person_seen = landmarks is not None      # detected, or supplied by the user
    reg = register_scan(clean, model, kind=args.kind, landmarks=landmarks)
    metrics = save_registration(args.out / Path(path).stem, reg, model, clean.points,
                                extra={"scan": str(path), "unit_scale": scan_report["unit_scale"]})
    check_person(metrics, str(path), person_seen)
    if not args.quiet:
        print(f"{path}: ICP {metrics['all']['icp_mm']:.2f} mm, Chamfer {metrics['all']['chamfer_mm']:.2f} mm, "
              f"{time.perf_counter() - start:.0f} s -> {args.out / Path(path).stem}")


def _run_world(args, model) -> int:
    from tqdm import tqdm

    from ghum_dr.io import atomic_path, commit
    from ghum_dr.register import Scan, register_scan, save_registration
    from ghum_dr.world import World

    world = World.open(args.world)
    items = [i for i in world.items_in(split=args.split) if i.kind in args.kinds]
    manifest_path = args.out / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {
        "format": "ghum_dr.registrations/1", "world": str(args.world), "model": model.name, "items": {}}
    current = {i.id for i in world.items}
    manifest["items"] = {k: v for k, v in manifest["items"].items() if k in current}
    todo = [i for i in items if not _done(args.out / i.id, i.scan_path)]
    if args.limit is not None:
        todo = todo[:args.limit]
    for item in tqdm(todo, disable=args.quiet, desc=f"register {model.name}"):
        start = time.perf_counter()
        s = item.load_scan()
        truth = item.load_truth()
        truth_vertices = truth.ghum_vertices if model.family == "ghum" else truth.ghuml_vertices
        scan = Scan(s.points, s.normals, s.colors, s.faces)
        landmarks = detect_landmarks(scan, args, model, args.out / item.id, item.kind, item.scan_path)
        reg = register_scan(scan, model, kind=item.kind, landmarks=landmarks)
        metrics = save_registration(args.out / item.id, reg, model, s.points, truth_vertices,
                                    extra={"item": item.id, "subject": item.subject, "kind": item.kind,
                                           "pose_kind": item.pose_kind, "split": item.split,
                                           "n_landmarks": 0 if landmarks is None else len(landmarks),
                                           "solver_version": SOLVER_VERSION})
        region = "all" if item.kind == "body" else item.kind
        manifest["items"][item.id] = {"subject": item.subject, "kind": item.kind, "pose_kind": item.pose_kind,
                                      "split": item.split, "seconds": round(time.perf_counter() - start, 1),
                                      "region": region, "icp_mm": metrics[region]["icp_mm"],
                                      "vertex_mm": metrics[region].get("vertex_mm"),
                                      "uncovered_fraction": reg.report["uncovered_fraction"],
                                      "n_landmarks": 0 if landmarks is None else len(landmarks)}
        path, tmp = atomic_path(manifest_path)
        tmp.write_text(json.dumps(manifest, indent=1))
        commit(tmp, path)
    left = sum(not _done(args.out / i.id, i.scan_path) for i in items)
    if not args.quiet:
        print(f"{len(items) - left}/{len(items)} items registered in {args.out} ({left} left)")
    return 0


def _done(folder: Path, scan_path: Path | None = None) -> bool:
    """Registered by this ``SOLVER_VERSION``, and not older than the scan (a regenerated
    world, or an improved solver, registers the item again)."""
    files = [folder / "registration.npz", folder / "metrics.json"]
    if not all(f.is_file() for f in files):
        return False
    try:
        if json.loads(files[1].read_text()).get("solver_version") != SOLVER_VERSION:
            return False
    except ValueError:
        return False
    return scan_path is None or not Path(scan_path).is_file() or files[0].stat().st_mtime >= Path(scan_path).stat().st_mtime
