"""Reading samples back, and a picture of a few: RGB + keypoints, mask, parts, depth, normals.

:func:`load_sample` returns one sample's arrays from a dataset folder; :func:`sample_grid`
draws rows of samples with matplotlib (used by notebook 04 and the user guide pictures).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ghum_dr.synth import writer

COLUMNS = ("rgb + coco17", "mask", "parts", "depth", "normals")


def load_sample(root, index: int) -> dict:
    """Arrays of sample ``index``: rgb (H, W, 3) uint8, mask (H, W) bool, parts (H, W) int
    (-1 background), depth (H, W) float32 m, normals (H, W, 3), keypoints2d / keypoints3d
    (the JSON documents), camera (:class:`~ghum_dr.scenes.Camera`), params
    (:class:`~ghum_dr.Params`), meta (dict)."""
    import cv2
    from PIL import Image

    from ghum_dr.fit.inputs import load_cameras
    from ghum_dr.model_drjit import Params

    root = Path(root)
    files = writer.sample_files(index)
    with Image.open(root / files["parts"]) as image:
        parts = np.array(image).astype(np.int64) - 1
    return {
        "rgb": cv2.cvtColor(cv2.imread(str(root / files["rgb"])), cv2.COLOR_BGR2RGB),
        "mask": cv2.imread(str(root / files["mask"]), cv2.IMREAD_GRAYSCALE) == 255,
        "parts": parts,
        "depth": writer.read_exr(root / files["depth"])["Z"],
        "normals": writer.read_exr(root / files["normals"])["RGB"],
        "keypoints2d": json.loads((root / files["keypoints"]).read_text()),
        "keypoints3d": json.loads((root / files["keypoints3d"]).read_text()),
        "camera": load_cameras(root / files["cameras"])["view0"],
        "params": Params.load(root / files["params"]),
        "meta": json.loads((root / files["meta"]).read_text()),
    }


def sample_grid(root, indices, keypoint_set: str = "coco17", cell: float = 2.2):
    """A matplotlib figure: one row per sample index, columns :data:`COLUMNS`."""
    import matplotlib.pyplot as plt

    manifest = json.loads((Path(root) / writer.MANIFEST).read_text())
    palette = np.array(manifest["part_palette"], np.uint8)
    indices = list(indices)
    fig, axes = plt.subplots(len(indices), len(COLUMNS), figsize=(cell * len(COLUMNS), cell * len(indices)),
                             squeeze=False)
    for row, index in zip(axes, indices):
        s = load_sample(root, index)
        points, conf = (np.array(s["keypoints2d"]["sets"][keypoint_set][k]) for k in ("points", "confidence"))
        row[0].imshow(s["rgb"])
        seen = conf > 0
        row[0].scatter(points[seen, 0] - 0.5, points[seen, 1] - 0.5, s=6, c="lime", edgecolors="k", linewidths=0.3)
        row[1].imshow(s["mask"], cmap="gray")
        row[2].imshow(palette[s["parts"] + 1])
        depth = np.where(s["mask"], s["depth"], np.nan)
        row[3].imshow(depth, cmap="viridis_r")
        row[4].imshow(np.where(s["mask"][..., None], 0.5 - 0.5 * s["normals"], 1.0))
        row[0].set_ylabel(f"#{index}")
        for ax, title in zip(row, COLUMNS):
            ax.set_xticks([])
            ax.set_yticks([])
            if index == indices[0]:
                ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig
