"""Encoding a rendered sample into its files, and the dataset folder layout.

A dataset folder (format ``ghum_dr.synth/1``)::

    manifest.json            format, package version, seed, model, the resolved config,
                             part names and palette, keypoint sets, layout
    rgb/000000.png           sRGB 8-bit RGB
    mask/000000.png          8-bit grey, 255 = person (the pixel-centre ray hits the body)
    parts/000000.png         indexed (palette) PNG: 0 = background, p + 1 = part p of
                             manifest["part_names"] (== model.part_names)
    depth/000000.exr         float32 channel Z: camera-frame z in metres, 0 = background
    normals/000000.exr       float32 channels R, G, B = x, y, z of the outward unit normal in
                             OpenCV camera axes, 0 = background
    keypoints/000000.json    2D keypoints, ghum_dr.keypoints/1 (what ``ghum-dr fit --keypoints``
                             reads): confidence 1 inside the image and in front of the camera
    keypoints3d/000000.json  ghum_dr.keypoints3d/1: per set names, world and camera points
    cameras/000000.json      ghum_dr.cameras/1 (K, R, t, width, height; OpenCV)
    params/000000.npz        ghum_dr.params/1 (Params.load): theta, translation, beta_b, beta_f
    meta/000000.json         everything else drawn for the sample (lighting, background, skin,
                             seeds) and the SHA-256 of each file above; written last, so a
                             sample is complete exactly when its meta file exists

All files are written atomically (temporary sibling + rename). Encoders are deterministic:
the same arrays give the same bytes (no timestamps: the ``.npz`` zip entries carry a fixed
date; JSON has sorted keys and Python's shortest round-trip float repr).
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from pathlib import Path

import numpy as np

FORMAT = "ghum_dr.synth/1"
KEYPOINTS3D_FORMAT = "ghum_dr.keypoints3d/1"
FOLDERS = ("rgb", "mask", "parts", "depth", "normals", "keypoints", "keypoints3d", "cameras",
           "params", "meta")
SUFFIX = {"rgb": ".png", "mask": ".png", "parts": ".png", "depth": ".exr", "normals": ".exr",
          "keypoints": ".json", "keypoints3d": ".json", "cameras": ".json", "params": ".npz",
          "meta": ".json"}
MANIFEST = "manifest.json"


def sample_name(index: int) -> str:
    return f"{int(index):06d}"


def sample_files(index: int) -> dict:
    """Folder -> relative path of each file of sample ``index``."""
    name = sample_name(index)
    return {k: f"{k}/{name}{SUFFIX[k]}" for k in FOLDERS}


# ---------------------------------------------------------------------------- encoders
def png_bytes(image) -> bytes:
    """PNG of a uint8 (H, W) grey or (H, W, 3) RGB image."""
    import cv2

    arr = np.asarray(image)
    if arr.ndim == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", arr)
    if not ok:
        raise OSError("PNG encoding failed.")
    return buf.tobytes()


def part_palette(n_parts: int) -> list:
    """[[r, g, b], ...] uint8 colours of the indexed part PNG: 0 black (background), then
    matplotlib's ``tab20`` for parts 0..n_parts-1."""
    from matplotlib import colormaps

    cmap = colormaps["tab20"]
    return [[0, 0, 0]] + [[int(round(255 * c)) for c in cmap(p % 20)[:3]] for p in range(n_parts)]


def indexed_png_bytes(labels, palette) -> bytes:
    """Palette PNG of (H, W) labels in [-1, P): pixel value label + 1."""
    from PIL import Image

    values = (np.asarray(labels) + 1).astype(np.uint8)
    image = Image.fromarray(values, mode="P")
    image.putpalette([c for rgb in palette for c in rgb])
    buf = io.BytesIO()
    image.save(buf, format="PNG", optimize=False)
    return buf.getvalue()


def exr_bytes(channels: dict) -> bytes:
    """A ZIP-compressed scanline float32 OpenEXR file holding ``channels`` (name -> (H, W)
    array; a (H, W, 3) array under "RGB" gives channels R, G, B)."""
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    data = {k: np.ascontiguousarray(v, np.float32) for k, v in channels.items()}
    fd, tmp = tempfile.mkstemp(suffix=".exr")
    os.close(fd)
    try:
        with OpenEXR.File(header, data) as f:
            f.write(tmp)
        return Path(tmp).read_bytes()
    finally:
        os.remove(tmp)


def read_exr(path) -> dict:
    """Channel name -> float32 array of an EXR file (an "RGB" entry for R, G, B)."""
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        return {k: np.array(v.pixels) for k, v in f.channels().items()}


def json_bytes(data) -> bytes:
    return (json.dumps(data, sort_keys=True, indent=1, allow_nan=False) + "\n").encode("utf-8")


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# ---------------------------------------------------------------------------- writing
def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary sibling and ``os.replace``."""
    from ghum_dr.io import atomic_path, commit

    path, tmp = atomic_path(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
        commit(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_sample(root: Path, files: dict) -> None:
    """Write one sample's files (relative path -> bytes), the meta file last."""
    meta = [k for k in files if k.startswith("meta/")]
    for rel in sorted(set(files) - set(meta)) + meta:
        write_atomic(root / rel, files[rel])


def is_complete(root: Path, index: int) -> bool:
    """True when sample ``index`` has its meta file and every file it lists, with the
    recorded sizes."""
    meta_path = root / sample_files(index)["meta"]
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        return all((root / rel).is_file() and (root / rel).stat().st_size == entry["bytes"]
                   for rel, entry in meta["files"].items())
    except (OSError, ValueError, KeyError, TypeError):
        return False


def remove_stale_temporaries(root: Path) -> int:
    """Delete temporary files a killed run left in the sample folders; returns the count."""
    count = 0
    for folder in FOLDERS:
        for tmp in (root / folder).glob(".*"):
            if tmp.is_file():
                tmp.unlink()
                count += 1
    return count
