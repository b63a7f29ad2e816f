"""Fit GHUM to the real photos in ../shared/data/images and score the skier against COCO.

For every photo: MediaPipe keypoints + mask, default camera, ``ghum_dr.fit`` (the same path
as ``ghum-dr fit``), overlays saved under ``OUT/real_photos/<photo>/``. For the COCO skier,
the fitted model's COCO-17 keypoints (joints / surface points of ``ghum_dr.keypoints``)
are projected and scored with PCK@0.1 of the ground-truth bounding box, next to the PCK of
the raw MediaPipe detections. Nothing is tuned to these images.

    python benchmarks/bench_real_photos.py --out benchmarks/results [--size 128]
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path


import ghum_dr
from ghum_dr.fit import FitConfig, FitTargets, fit
from ghum_dr.fit.coco import coco_ground_truth, pck, shared_data_dir
from ghum_dr.fit.detect import NoPersonError, detect_person, to_coco17
from ghum_dr.fit.inputs import default_camera, load_image
from ghum_dr.io import atomic_path, commit
from ghum_dr.keypoints import keypoints_numpy

SKIER = "coco_val2017_000000000785.jpg"


def fit_photo(model, path: Path, out: Path, size: int) -> dict:
    image = load_image(path)
    h, w = image.shape[:2]
    camera = default_camera(w, h)
    det = detect_person(image, name=path.name)
    keypoints = det.keypoint_sets()
    keypoints.pop("coco17", None)  # the same points as mediapipe_pose
    start = time.perf_counter()
    result = fit(model, [FitTargets(camera=camera, mask=det.mask, keypoints=keypoints, image=image,
                                    name=path.stem)], FitConfig(render_size=size, progress=False))
    seconds = time.perf_counter() - start
    result.save(out / path.stem)
    row = {"seconds": round(seconds, 1), "init": result.init, "iou": result.iou[0],
           "keypoint_error_px": result.keypoint_error_px[0]}
    if path.name == SKIER:
        gt, visible, bbox = coco_ground_truth(path.name)
        fitted = camera.project(keypoints_numpy(model, (result.vertices[None], result.joints[None]), "coco17")[0])
        detected, _ = to_coco17(det)
        row["pck@0.1_fitted_model"] = pck(fitted, gt, visible, bbox)
        row["pck@0.1_mediapipe"] = pck(detected, gt, visible, bbox)
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--size", type=int, default=128, help="render size during fitting (px)")
    args = parser.parse_args(argv)
    folder = shared_data_dir() / "images"
    if not folder.is_dir():
        print(f"skipped: {folder} is absent")
        return 0
    model = ghum_dr.load("ghum")
    rows = {}
    for path in sorted(folder.glob("*.jpg")):
        try:
            rows[path.name] = fit_photo(model, path, args.out / "real_photos", args.size)
        except NoPersonError as error:
            rows[path.name] = {"skipped": str(error)}
        print(path.name, json.dumps(rows[path.name], default=float)[:300])
    report = {"machine": platform.platform(), "render_size": args.size, "photos": rows,
              "note": "photos: see ../shared/data/images/PROVENANCE.json for sources and licences"}
    path, tmp = atomic_path(args.out / "real_photos.json")
    tmp.write_text(json.dumps(report, indent=1, default=float))
    commit(tmp, path)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
