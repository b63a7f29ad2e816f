"""Scans as registration input: points with optional normals, colours and faces.

A :class:`Scan` is what every scan source gives the registration — scan-world items
(``WorldItem.load_scan()``), real textured meshes (OBJ with a colour map, PLY with vertex
colours) and bare point clouds. :func:`prepare_scan` validates it and fixes what can be
fixed (NaN points dropped, missing normals estimated, units checked) with messages that say
what was wrong and what is expected.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

# Extent (largest bounding-box side, metres) a scan of each kind may have.
EXTENT_RANGE = {"body": (0.7, 2.6), "head": (0.12, 0.9), "hand_l": (0.08, 0.6), "hand_r": (0.08, 0.6)}
UNIT_SCALE = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001}
# Head anatomy for units="auto" on head scans (bounding boxes cannot tell a bust in
# decimetres from a head in metres): on the GHUML mean rest shape, the narrowest horizontal
# slice of the neck is NECK_DEPTH below the top of the head and NECK_WIDTH wide (m).
NECK_DEPTH, NECK_WIDTH = 0.205, 0.107


class ScanError(ValueError):
    """A scan that cannot be registered, with the reason and what is expected."""


@dataclasses.dataclass
class Scan:
    """points (N, 3) metres, Y up; normals (N, 3) unit or None; colors (N, 3) sRGB in
    [0, 1] or None; faces (F, 3) int into ``points`` or None (a point cloud)."""

    points: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    faces: np.ndarray | None = None
    texture: np.ndarray | None = None   # (H, W, 3) colour map for ``uvs`` (textured meshes)
    uvs: np.ndarray | None = None       # (N, 2) per-point texture coordinates

    def __len__(self) -> int:
        return len(self.points)


def load_scan(path) -> Scan:
    """Read a PLY/OBJ/OFF scan (mesh or point cloud) with trimesh, keeping colours/textures."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise ScanError(f"Scan file {path} does not exist.")
    try:
        geom = trimesh.load(path, process=False)
    except Exception as exc:  # trimesh raises many types on corrupt files
        raise ScanError(f"Could not read scan {path}: {exc}. Expected a PLY/OBJ mesh or point cloud.") from exc
    if isinstance(geom, trimesh.Scene):
        geoms = list(geom.geometry.values())
        if not geoms:
            raise ScanError(f"Scan {path} contains no geometry.")
        geom = geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    points = np.asarray(geom.vertices, np.float64)
    faces = np.asarray(geom.faces, np.int64) if getattr(geom, "faces", None) is not None and len(geom.faces) else None
    colors = texture = uvs = None
    visual = getattr(geom, "visual", None)
    if visual is not None and visual.kind == "texture" and getattr(visual.material, "image", None) is not None:
        texture = np.asarray(visual.material.image.convert("RGB"), np.float64) / 255.0
        uvs = np.asarray(visual.uv, np.float64)
        colors = sample_texture(texture, uvs)
    else:
        colors = _point_colours(geom, len(points))
    normals = None
    if faces is None and "ply" in path.suffix.lower():
        normals = _ply_normals(path, len(points))
    return Scan(points, normals, colors, faces, texture, uvs)


def _point_colours(geom, n: int) -> np.ndarray | None:
    """(n, 3) colours in [0, 1] of a mesh's vertices or a point cloud's points, or None when
    the file has none (trimesh gives a colourless point cloud an empty colour array)."""
    visual = getattr(geom, "visual", None)
    for rgba in (visual.vertex_colors if getattr(visual, "kind", None) in ("vertex", "face") else None,
                 getattr(geom, "colors", None)):
        rgba = np.asarray(rgba if rgba is not None else [], np.float64)
        if rgba.ndim == 2 and len(rgba) == n and rgba.shape[1] >= 3:
            return rgba[:, :3] / 255.0
    return None


def sample_texture(texture: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """Nearest-texel colours (N, 3) at uv (N, 2) (v up, OBJ convention)."""
    h, w = texture.shape[:2]
    u = np.clip((uvs[:, 0] % 1.0) * w, 0, w - 1).astype(int)
    v = np.clip((1 - uvs[:, 1] % 1.0) * h, 0, h - 1).astype(int)
    return texture[v, u, :3]


def _ply_normals(path, n):
    try:
        from plyfile import PlyData
    except ImportError:
        return None
    v = PlyData.read(str(path))["vertex"]
    if all(k in v.data.dtype.names for k in ("nx", "ny", "nz")):
        return np.stack([v["nx"], v["ny"], v["nz"]], 1).astype(np.float64)
    return None


def prepare_scan(scan: Scan, kind: str = "body", units: str = "m", max_points: int | None = None,
                 seed: int = 0) -> tuple[Scan, dict]:
    """Validate ``scan`` and return (clean scan in metres, report dict).

    Drops non-finite points (reported), checks the extent against :data:`EXTENT_RANGE`
    for ``kind``: ``units`` is "m", "cm", "mm" (scale given) or "auto" (a body/head/hand in
    m, cm or mm detected from its size); a size that fits no unit raises :class:`ScanError`.
    Estimates normals when missing (from faces, else from 16 neighbours, oriented away from
    the centroid axis). ``max_points``: random subset (seeded) for speed.
    """
    if kind not in EXTENT_RANGE:
        raise ScanError(f"Unknown scan kind {kind!r}; expected one of {sorted(EXTENT_RANGE)}.")
    points = np.asarray(scan.points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ScanError(f"Scan points must be an (N, 3) array, got shape {points.shape}.")
    report = {"n_input": int(len(points))}
    finite = np.isfinite(points).all(1)
    if scan.normals is not None:
        finite &= np.isfinite(scan.normals).all(1)
    report["n_nonfinite_dropped"] = int((~finite).sum())
    if finite.sum() < 100:
        raise ScanError(f"Scan has {int(finite.sum())} finite points (of {len(points)}); at least 100 are needed.")
    keep = np.flatnonzero(finite)
    faces = scan.faces
    if faces is not None and not finite.all():
        remap = np.full(len(points), -1)
        remap[keep] = np.arange(len(keep))
        faces = remap[faces]
        faces = faces[(faces >= 0).all(1)]
    pick = lambda a: None if a is None else np.asarray(a, np.float64)[keep]  # noqa: E731
    scan = Scan(points[keep], pick(scan.normals), pick(scan.colors), faces, scan.texture, pick(scan.uvs))
    scale = _unit_scale(scan.points, kind, units)
    report["unit_scale"] = scale
    if scale != 1.0:
        scan = dataclasses.replace(scan, points=scan.points * scale)
    if scan.normals is None:
        scan = dataclasses.replace(scan, normals=estimate_normals(scan))
        report["normals"] = "estimated"
    else:
        n = scan.normals / np.maximum(np.linalg.norm(scan.normals, axis=1, keepdims=True), 1e-12)
        scan = dataclasses.replace(scan, normals=n)
    if max_points is not None and len(scan.points) > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(len(scan.points), max_points, replace=False))
        scan = Scan(scan.points[idx], scan.normals[idx], None if scan.colors is None else scan.colors[idx])
    report["n_points"] = int(len(scan.points))
    return scan, report


def _unit_scale(points: np.ndarray, kind: str, units: str) -> float:
    extent = float(np.ptp(points, axis=0).max())
    lo, hi = EXTENT_RANGE[kind]
    if units == "auto" and kind == "head":
        estimate = head_scale(points)
        if estimate is not None:
            # a standard unit when within 15 %, else the estimated (odd) unit itself
            for s in UNIT_SCALE.values():
                if abs(np.log(estimate / s)) < np.log(1.15):
                    return s
            return estimate
    if units != "auto":
        if units not in UNIT_SCALE:
            raise ScanError(f"Unknown units {units!r}; expected 'auto' or one of {sorted(UNIT_SCALE)}.")
        scale = UNIT_SCALE[units]
        if not lo <= extent * scale <= hi:
            guess = [u for u, s in UNIT_SCALE.items() if lo <= extent * s <= hi]
            hint = f" It looks like {guess[0]}: pass units={guess[0]!r} (or 'auto')." if guess else ""
            raise ScanError(f"A {kind} scan should be {lo}-{hi} m across, this one is {extent * scale:.4g} m "
                            f"in units {units!r}.{hint}")
        return scale
    for u, s in UNIT_SCALE.items():
        if lo <= extent * s <= hi:
            return s
    raise ScanError(f"Cannot detect the units of a {kind} scan {extent:.4g} units across: no unit in "
                    f"{sorted(UNIT_SCALE)} gives {lo}-{hi} m. Is it a {kind}?")


def head_scale(points: np.ndarray, bins: int = 60) -> float | None:
    """Metres per scan unit of an upright (Y up) head / head-and-shoulders scan, from its
    neck: the narrowest horizontal slice (X width) between the widest slice of the head and
    the bottom, compared with :data:`NECK_DEPTH` (below the top) and :data:`NECK_WIDTH`
    (geometric mean of both ratios). None when no neck narrower than the head is found."""
    y = points[:, 1]
    top, span = float(y.max()), float(np.ptp(y))
    edges = np.linspace(top, top - span, bins + 1)
    width = np.full(bins, np.nan)
    enough = max(6, len(points) // (5 * bins))     # a sparse slice would look narrow
    for k in range(bins):
        inside = (y <= edges[k]) & (y > edges[k + 1])
        if inside.sum() >= enough:
            width[k] = np.ptp(points[inside, 0])
    depth = top - 0.5 * (edges[:-1] + edges[1:])
    upper = np.flatnonzero(depth < 0.5 * span)
    if not np.isfinite(width[upper]).any():
        return None
    head = upper[np.nanargmax(width[upper])]
    below = np.arange(head + 1, bins)
    below = below[np.isfinite(width[below])]
    if len(below) < 2:
        return None
    neck = below[np.argmin(width[below])]
    if neck == below[-1] or width[neck] > 0.8 * width[head]:
        return None                     # no narrowing: not a head with a neck
    return float(np.sqrt(NECK_DEPTH / depth[neck] * NECK_WIDTH / width[neck]))


def estimate_normals(scan: Scan, k: int = 16) -> np.ndarray:
    """(N, 3) unit normals: from the faces when present, else PCA of k neighbours oriented
    away from the vertical axis through the centroid (right for a standing person)."""
    from ghum_dr.register.closest import vertex_normals

    if scan.faces is not None and len(scan.faces):
        n = vertex_normals(scan.points, scan.faces)
        if (np.linalg.norm(n, axis=1) > 0.5).mean() > 0.99:
            return n
    points = scan.points
    _, nn = cKDTree(points).query(points, k=min(k, len(points)))
    nbrs = points[nn] - points[nn].mean(1, keepdims=True)
    cov = np.einsum("nka,nkb->nab", nbrs, nbrs)
    n = np.linalg.eigh(cov)[1][:, :, 0]
    outward = points - points.mean(0)
    outward[:, 1] = 0
    return n * np.where((n * outward).sum(1, keepdims=True) < 0, -1.0, 1.0)
