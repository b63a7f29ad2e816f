"""Contact sheets: a few renders of one subject's scans, for looking at a world.

:func:`render_scan` is the Mitsuba shaded preview (``render_shaded``: key light + ambient,
anti-aliased); contact sheets use :func:`preview_scan`, z-buffered point splats with
Lambert shading in numpy (milliseconds per view), which is enough for looking at a
dataset.
"""
from __future__ import annotations

import numpy as np

from ghum_dr.scenes import Camera
from ghum_dr.scenes.render import render_shaded, save_png, srgb_to_linear

TILE = 256
BACKGROUND = np.array([0.15, 0.15, 0.18])  # linear RGB


def framing_camera(points: np.ndarray, azimuth_deg: float, size: int = TILE,
                   fov_deg: float = 30.0) -> Camera:
    """Camera looking at the bounding box of ``points`` (N, 3) from ``azimuth_deg`` around +Y."""
    low, high = np.percentile(points, 0.5, axis=0), np.percentile(points, 99.5, axis=0)
    centre = 0.5 * (low + high)
    half = 0.5 * max(high[1] - low[1], np.hypot(high[0] - low[0], high[2] - low[2]))
    a = np.radians(azimuth_deg)
    distance = 1.08 * half / np.tan(np.radians(fov_deg) / 2) + 0.5 * np.hypot(high[0] - low[0], high[2] - low[2])
    eye = centre + distance * np.array([np.sin(a), 0.0, np.cos(a)])
    return Camera.look_at(eye, centre, (0, 1, 0), width=size, height=size, fov_y_deg=fov_deg)


def render_scan(scan, camera: Camera, spp: int = 8) -> np.ndarray:
    """(H, W, 3) linear RGB render of a scan mesh with its vertex colours."""
    return render_shaded(scan.points, scan.faces, camera, spp=spp,
                         vertex_colors=srgb_to_linear(scan.colors), background=(0.15, 0.15, 0.18))


def preview_scan(scan, camera: Camera, splat: int = 2) -> np.ndarray:
    """(H, W, 3) linear RGB: the scan's points splatted (``splat`` x ``splat`` pixels,
    z-buffered), coloured and Lambert-shaded by a light at the camera's upper left plus
    ambient. Milliseconds per view, where a Mitsuba scene of a 200k-face scan costs ~1 s
    to build."""
    cam_points = scan.points @ camera.R.T + camera.t
    front = cam_points[:, 2] > 1e-6
    uv = camera.project(scan.points[front])
    depth = cam_points[front, 2]
    albedo = srgb_to_linear(scan.colors[front])
    light = camera.R.T @ np.array([-0.5, -0.7, -0.6]) / np.linalg.norm([0.5, 0.7, 0.6])
    shade = 0.3 + 0.9 * np.abs(scan.normals[front] @ light)  # one-sided range-image normals
    color = albedo * shade[:, None]
    order = np.argsort(-depth)  # far first: nearer points overwrite them
    image = np.broadcast_to(BACKGROUND, (camera.height, camera.width, 3)).copy()
    for du in range(splat):
        for dv in range(splat):
            u = np.floor(uv[order, 0]).astype(int) + du
            v = np.floor(uv[order, 1]).astype(int) + dv
            inside = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
            zbuf = np.full((camera.height, camera.width), np.inf)
            np.minimum.at(zbuf, (v[inside], u[inside]), depth[order][inside])
            nearest = inside.copy()
            nearest[inside] = depth[order][inside] <= zbuf[v[inside], u[inside]]
            image[v[nearest], u[nearest]] = color[order][nearest]
    return image


def contact_sheet(world, subject: int, path, size: int = TILE) -> str:
    """One row of renders per kind of scan of ``subject``: the neutral body (front, side,
    back), up to two posed bodies, the first head and hand close-ups. Returns the path."""
    items = [i for i in world.items if i.subject == subject]
    tiles = []
    neutral = [i for i in items if i.pose_kind == "neutral"]
    views = [(i, az) for i in neutral[:1] for az in (0.0, 90.0, 180.0)]
    views += [(i, 20.0) for i in [i for i in items if i.kind == "body" and i.pose_kind != "neutral"][:2]]
    views += [(i, 15.0) for i in [i for i in items if i.kind == "head"][:1]]
    views += [(i, 0.0) for i in [i for i in items if i.kind.startswith("hand")][:1]]
    for item, az in views:
        scan = item.load_scan()
        if scan.faces is None or not len(scan.faces):
            continue
        tiles.append(preview_scan(scan, framing_camera(scan.points, az, size)))
    if not tiles:
        raise ValueError(f"subject {subject} has no finished scans to show.")
    return save_png(path, np.concatenate(tiles, axis=1))
