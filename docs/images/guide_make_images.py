"""Regenerate the user guide's pictures (docs/images/guide_*.png).

    .venv/bin/python docs/images/guide_make_images.py

- guide_conventions.png: the mean body in its rest pose with the world axes (X red = the
  body's left, Y green = up, Z blue = facing) and the keypoint sets projected by an OpenCV
  camera.
- guide_synth_grid.png: four samples of a 256 px synthetic dataset (seed 0).
- guide_fit_overlay.png: a fit to a real photo, downscaled from
  benchmarks/results/real_photos (written by benchmarks/bench_real_photos.py).
"""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
HERE = Path(__file__).resolve().parent


def conventions():
    import matplotlib.pyplot as plt

    import ghum_dr
    from ghum_dr.keypoints import keypoints_numpy
    from ghum_dr.scenes import Camera, render_shaded, to_srgb_uint8

    model = ghum_dr.load("ghum")
    out = model(model.zero_params())
    vertices = out.vertices.numpy()[0]
    size = 512
    views = {"front (camera on +Z)": Camera.look_at((0.0, 0.0, 3.6), (0.0, 0.0, 0.0), width=size, height=size, fov_y_deg=35),
             "three-quarter": Camera.look_at((2.3, 0.8, 2.7), (0.0, 0.0, 0.0), width=size, height=size, fov_y_deg=35)}
    fig, axes = plt.subplots(1, 2, figsize=(10, 5.2))
    colours = {"mediapipe_pose": "lime", "coco17": "yellow", "mediapipe_hand_l": "cyan",
               "mediapipe_hand_r": "magenta", "mediapipe_face": "orange"}
    for ax, (title, cam) in zip(axes, views.items()):
        ax.imshow(to_srgb_uint8(render_shaded(vertices, model.faces, cam, spp=16)))
        origin = np.array([0.0, 0.0, 0.0])
        for axis, colour, label in ((0, "red", "+X (left)"), (1, "green", "+Y (up)"), (2, "blue", "+Z (front)")):
            tip = origin.copy()
            tip[axis] = 0.5
            a, b = cam.project(np.stack([origin, tip]))
            ax.annotate("", xy=b, xytext=a, arrowprops={"arrowstyle": "->", "color": colour, "lw": 2})
            ax.text(*b, label, color=colour, fontsize=9, weight="bold")
        for name, colour in colours.items():
            uv = cam.project(keypoints_numpy(model, out, name)[0])
            ax.scatter(uv[:, 0], uv[:, 1], s=7, c=colour, edgecolors="k", linewidths=0.3, label=name)
        ax.set_xlim(0, size)
        ax.set_ylim(size, 0)
        ax.set_title(title)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0].legend(loc="lower left", fontsize=7, markerscale=2)
    fig.tight_layout()
    fig.savefig(HERE / "guide_conventions.png", dpi=80)
    plt.close(fig)


def synth_grid():
    import matplotlib.pyplot as plt

    from ghum_dr.synth import generate
    from ghum_dr.synth.preview import sample_grid

    with tempfile.TemporaryDirectory() as tmp:
        generate(Path(tmp) / "ds", 4, seed=0, config={"image_size": 256}, progress=False)
        fig = sample_grid(Path(tmp) / "ds", range(4))
        fig.savefig(HERE / "guide_synth_grid.png", dpi=80)
        plt.close(fig)


def fit_overlay():
    import cv2

    source = ROOT / "benchmarks/results/real_photos/yogait_t5/fit_overlay_yogait_t5.png"
    if not source.is_file():
        print(f"skipped guide_fit_overlay.png: {source} not found")
        return
    image = cv2.imread(str(source))
    scale = 480 / image.shape[1]
    small = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(HERE / "guide_fit_overlay.png"), small)


if __name__ == "__main__":
    import matplotlib

    matplotlib.use("Agg")
    conventions()
    synth_grid()
    fit_overlay()
    print("wrote", sorted(p.name for p in HERE.glob("guide_*.png")))
