"""Virtual 3D scanners: range images from a ring of pinhole cameras, merged into one mesh.

A capture system here is a set of depth cameras (:class:`ScannerSpec`): every camera casts
one ray per pixel at the posed body (Mitsuba ``ray_intersect_preliminary``, one scene for
all cameras). The scan is what these range images give:

- every surface point is taken from the camera that sees it most head-on (per template
  triangle; each camera also keeps the ring of triangles around its own where it sees them
  nearly as well as their owner, so neighbouring patches overlap by about one triangle
  instead of leaving seams), so overlapping views do not stack up; points seen at grazing angles
  (cos < ``min_cos``) are dropped, as structured-light scanners lose them. Surface that no
  camera sees at all -- armpits, crotch, soles, between fingers -- is a hole;
- each camera's kept pixels are meshed on its pixel grid (two triangles per 2x2 block,
  skipped across depth jumps), so the scan has its own topology (the union of range-image
  patches, seams between patches left open like an unfused raw scan);
- sensor noise: Gaussian depth noise along each ray (``noise_sigma``, default 1 mm);
  outliers: a ``outlier_fraction`` of points thrown along their ray by 2-10 cm (flying
  pixels), left unconnected;
- normals: area-weighted normals of the scan mesh (the camera direction for unconnected
  points); colours from :mod:`.appearance` at the hit's template location.

Close-ups use the same machinery with cameras on a sphere cap around the head or the hand,
finer pixel footprints, and keep only hits on the scanned parts (a cropped scan).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from scipy.ndimage import binary_dilation

from ghum_dr.scenes.camera import Camera, intrinsics

MAX_RAYS_PER_CAMERA = 400_000
COARSE = 4             # coarse pass: every 4th pixel in each direction
COARSE_SLACK = 0.1     # coarse cells refined where cos >= best cos - this
RING_SLACK = 0.12      # a ring triangle is shared only with cameras nearly as good as its owner


@dataclasses.dataclass(frozen=True)
class ScannerSpec:
    """A camera arrangement around a target (all lengths in metres, angles in degrees).

    spacing: pixel footprint at the target centre (sampling density). distance: camera to
    target centre. azimuths / elevations: camera directions as seen from the target
    (azimuth 0 = in front, +Z; elevation 0 = level); every pair is one camera, except
    ``extra`` (azimuth, elevation) pairs added as is. parts: template part names kept
    (None: all). min_cos: cosine of the steepest accepted incidence angle.
    """

    name: str
    spacing: float
    distance: float
    azimuths: tuple
    elevations: tuple
    extra: tuple = ()
    parts: tuple | None = None
    min_cos: float = 0.2
    margin: float = 0.05

    def directions(self) -> np.ndarray:
        pairs = [(a, e) for e in self.elevations for a in self.azimuths] + list(self.extra)
        a, e = np.radians(np.array(pairs, float)).T
        return np.stack([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)], 1)


BODY_SCANNER = ScannerSpec("body", spacing=0.005, distance=1.8,
                           azimuths=tuple(22.5 + 45.0 * k for k in range(8)),
                           elevations=(-35.0, 0.0, 35.0), extra=((0.0, 80.0),))
HEAD_SCANNER = ScannerSpec("head", spacing=0.0015, distance=0.55,
                           azimuths=(-150.0, -100.0, -50.0, 0.0, 50.0, 100.0, 150.0),
                           elevations=(-25.0, 10.0, 45.0), extra=((0.0, 85.0),),
                           parts=("head", "neck"), margin=0.02)
HAND_SCANNER = ScannerSpec("hand", spacing=0.001, distance=0.35,
                           azimuths=tuple(30.0 * k for k in range(12)),
                           elevations=(-50.0, 0.0, 50.0), extra=((0.0, 88.0), (0.0, -88.0)),
                           parts=("hand",), margin=0.015)  # completed to hand_l / hand_r by the caller


@dataclasses.dataclass
class RangeScan:
    """Merged range images. points/normals (N, 3); faces (F, 3); triangle (N,) template
    triangle each point came from; barycentric (N, 3); outlier (N,) bool; cameras: list of
    :class:`Camera` (the scanner heads that saw something)."""

    points: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray
    outlier: np.ndarray
    cameras: list


def scanner_cameras(spec: ScannerSpec, centre: np.ndarray, region: np.ndarray) -> list[Camera]:
    """One camera per direction of ``spec``, looking at ``centre``, its image window cropped
    to the projection of ``region`` (M, 3) points plus ``spec.margin``."""
    cameras = []
    focal = spec.distance / spec.spacing
    lo, hi = region.min(0) - spec.margin, region.max(0) + spec.margin
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    for d in spec.directions():
        eye = centre + spec.distance * d
        up = (0.0, 1.0, 0.0) if abs(d[1]) < 0.95 else (0.0, 0.0, -1.0 if d[1] > 0 else 1.0)
        base = Camera.look_at(eye, centre, up, width=1, height=1, focal=focal, principal_point=(0.0, 0.0))
        cam_pts = corners @ base.R.T + base.t
        if (cam_pts[:, 2] <= 0.05).any():
            continue  # the region reaches behind this camera: it would sit inside the volume
        uv = focal * cam_pts[:, :2] / cam_pts[:, 2:]
        (u0, v0), (u1, v1) = np.floor(uv.min(0)), np.ceil(uv.max(0))
        width, height = int(u1 - u0), int(v1 - v0)
        if width * height > MAX_RAYS_PER_CAMERA:  # keep the footprint, cap the window
            s = np.sqrt(MAX_RAYS_PER_CAMERA / (width * height))
            width, height, u0, v0 = int(width * s), int(height * s), u0 * s, v0 * s
            focal_c = focal * s
        else:
            focal_c = focal
        cameras.append(Camera(intrinsics(focal_c, focal_c, -u0, -v0), base.R, base.t, width, height))
    return cameras


class _Tracer:
    """First hits of rays on one triangle mesh (a Mitsuba scene built once, float32 rays)."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray):
        import mitsuba as mi

        from ghum_dr.scenes.body import body_mesh

        self._mi = mi
        self.scene = mi.load_dict({"type": "scene",
                                   "body": body_mesh(vertices, triangles, smooth_normals=False)})

    def trace(self, origins: np.ndarray, directions: np.ndarray):
        """origins, directions (N, 3) -> (triangle (N,) int64, -1 = miss; barycentric (N, 3);
        distance (N,), inf for a miss)."""
        import drjit as dr

        mi = self._mi
        o = np.ascontiguousarray(origins.T, np.float32)
        d = np.ascontiguousarray(directions.T, np.float32)
        ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[i]) for i in range(3))),
                       mi.Vector3f(*(mi.Float(d[i]) for i in range(3))))
        pi = self.scene.ray_intersect_preliminary(ray)
        hit = pi.is_valid()
        valid = np.asarray(hit.numpy(), bool)
        tri = np.where(valid, np.asarray(pi.prim_index.numpy(), np.int64), -1)
        # A miss leaves prim_uv uninitialised, possibly signalling NaNs that numpy's cast
        # flags as invalid: zero them on the Dr.Jit side.
        b1 = np.asarray(dr.select(hit, pi.prim_uv.x, 0.0).numpy(), np.float64)
        b2 = np.asarray(dr.select(hit, pi.prim_uv.y, 0.0).numpy(), np.float64)
        bary = np.where(valid[:, None], np.stack([1.0 - b1 - b2, b1, b2], 1), 0.0)
        dist = np.where(valid, np.asarray(pi.t.numpy(), np.float64), np.inf)
        return tri, bary, dist


def _rays(camera: Camera, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Unit world directions (N, 3) through pixel centres (rows, cols) of ``camera``."""
    K = camera.K
    y = (rows + 0.5 - K[1, 2]) / K[1, 1]
    x = (cols + 0.5 - K[0, 2] - K[0, 1] * y) / K[0, 0]
    d = np.stack([x, y, np.ones_like(x)], 1) @ camera.R   # R^T [x y 1]
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _incidence(tri, directions, face_normal):
    """(N,) cosine between each ray and the normal of the triangle it hit (0 for a miss)."""
    cos = np.zeros(len(tri))
    hit = tri >= 0
    cos[hit] = -np.einsum("ij,ij->i", face_normal[tri[hit]], directions[hit])
    return cos


def scan_range_images(vertices: np.ndarray, triangles: np.ndarray, spec: ScannerSpec,
                      centre: np.ndarray, region_vertices: np.ndarray, keep_triangles: np.ndarray,
                      rng: np.random.Generator, noise_sigma: float = 0.001,
                      outlier_fraction: float = 0.001) -> RangeScan:
    """Scan the mesh (vertices (V, 3) m, triangles (F, 3)) with the cameras of ``spec``.

    region_vertices: vertex ids that the image windows must cover; keep_triangles: (F,)
    bool, triangles whose hits are kept (the cropped part); rng: noise and outliers.
    Two passes: every COARSE-th pixel first, to find where each camera is (nearly) the
    best view; then all pixels of those coarse cells (dilated by one cell).
    """
    cameras = scanner_cameras(spec, centre, vertices[region_vertices])
    if not cameras:
        raise ValueError(f"scanner {spec.name}: no camera can see the target.")
    tracer = _Tracer(vertices, triangles)
    corners = vertices[triangles]
    face_normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    face_normal /= np.linalg.norm(face_normal, axis=1, keepdims=True) + 1e-30

    def cast(pixel_lists):
        origins, directions, cam_of = [], [], []
        for k, (cam, (r, c)) in enumerate(zip(cameras, pixel_lists)):
            d = _rays(cam, r, c)
            origins.append(np.broadcast_to(cam.center, d.shape))
            directions.append(d)
            cam_of.append(np.full(len(d), k))
        origins, directions, cam_of = map(np.concatenate, (origins, directions, cam_of))
        hits = tracer.trace(origins, directions)
        cos = _incidence(hits[0], directions, face_normal)
        usable = (hits[0] >= 0) & (cos >= spec.min_cos)
        usable[usable] &= keep_triangles[hits[0][usable]]
        best = np.full((len(triangles), len(cameras)), -np.inf)
        np.maximum.at(best, (hits[0][usable], cam_of[usable]), cos[usable])
        return origins, directions, cam_of, hits, cos, usable, best

    # coarse pass: where is each camera (nearly) the best view?
    grids = [np.mgrid[0:cam.height:COARSE, 0:cam.width:COARSE].reshape(2, -1) for cam in cameras]
    _, _, cam_of, hits, cos, usable, best = cast(grids)
    near_best = usable.copy()
    near_best[usable] = cos[usable] >= best.max(1)[hits[0][usable]] - COARSE_SLACK
    fine = []
    for k, cam in enumerate(cameras):
        shape = (-(-cam.height // COARSE), -(-cam.width // COARSE))
        cells = binary_dilation(near_best[cam_of == k].reshape(shape), np.ones((3, 3), bool))
        mask = np.kron(cells, np.ones((COARSE, COARSE), bool))[:cam.height, :cam.width]
        fine.append(np.nonzero(mask))
    origins, directions, cam_of, (tri, bary, dist), cos, usable, best = cast(fine)
    # a template triangle belongs to the camera that sees it most head-on; each camera also
    # keeps the triangles next to its own, so neighbouring patches overlap by about one
    # triangle instead of leaving seams
    owner = np.where(np.isfinite(best).any(1), best.argmax(1), -1)
    allowed = _owned_with_ring(triangles, owner, len(cameras))
    allowed &= best >= best.max(1, keepdims=True) - RING_SLACK
    usable[usable] &= allowed[tri[usable], cam_of[usable]]

    depth = dist.copy()
    depth[usable] += noise_sigma * rng.standard_normal(usable.sum())
    n_out = int(round(outlier_fraction * usable.sum()))
    outlier = np.zeros(len(tri), bool)
    if n_out:
        picked = rng.choice(np.flatnonzero(usable), size=n_out, replace=False)
        outlier[picked] = True
        depth[picked] += rng.choice([-1.0, 1.0], n_out) * rng.uniform(0.02, 0.10, n_out)
    index = np.full(len(tri), -1)
    index[usable] = np.arange(usable.sum())
    points = origins[usable] + depth[usable, None] * directions[usable]
    # longest acceptable edge: the pixel footprint stretched by the incidence, plus noise
    footprint = dist[usable] / np.array([c.K[0, 0] for c in cameras])[cam_of[usable]]
    reach = 2.5 * footprint / np.maximum(cos[usable], 0.3) + 6.0 * noise_sigma

    faces, start = [], 0
    for k, cam in enumerate(cameras):
        rows, cols = fine[k]
        n = len(rows)
        if not n:
            continue
        r0, c0 = rows.min(), cols.min()   # mesh only the refined part of the window
        grid = np.full((rows.max() - r0 + 1, cols.max() - c0 + 1), -1)
        ids = index[start:start + n].copy()
        ids[outlier[start:start + n]] = -1
        grid[rows - r0, cols - c0] = ids
        faces.append(_grid_faces(grid, points, reach))
        start += n
    faces = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    normals = _vertex_normals(points, faces, -directions[usable])
    return RangeScan(points, normals, faces, tri[usable], bary[usable], outlier[usable], cameras)


def _owned_with_ring(triangles: np.ndarray, owner: np.ndarray, n_cameras: int) -> np.ndarray:
    """(F, C) bool: triangle f may take points from camera c (c owns f or a triangle sharing
    a vertex with f). owner: (F,) camera index, -1 for triangles no camera sees."""
    from scipy import sparse

    n_faces, n_vertices = len(triangles), int(triangles.max()) + 1
    seen = owner >= 0
    own = sparse.csr_matrix((np.ones(seen.sum()), (np.flatnonzero(seen), owner[seen])),
                            shape=(n_faces, n_cameras))
    incidence = sparse.csr_matrix((np.ones(3 * n_faces), (np.repeat(np.arange(n_faces), 3),
                                                          triangles.ravel())),
                                  shape=(n_faces, n_vertices))
    at_vertex = incidence.T @ own                     # (V, C) cameras owning a triangle at v
    return (incidence @ at_vertex).toarray() > 0


def _grid_faces(grid: np.ndarray, points: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """Two triangles per 2x2 pixel block of a range image (grid (H, W) point ids, -1 empty),
    dropped where a corner is empty or an edge is longer than the largest ``reach`` (N,)
    of its corners (a depth jump).
    Winding: counter-clockwise seen from the camera (normals towards it)."""
    a, b = grid[:-1, :-1].ravel(), grid[:-1, 1:].ravel()
    c, d = grid[1:, :-1].ravel(), grid[1:, 1:].ravel()
    tris = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    tris = tris[(tris >= 0).all(1)]
    if not len(tris):
        return np.zeros((0, 3), np.int64)
    p = points[tris]
    edges = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2).max(1)
    return tris[edges < reach[tris].max(1)].astype(np.int64)


def _vertex_normals(points: np.ndarray, faces: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    normals = np.zeros_like(points)
    if len(faces):
        p = points[faces]
        fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        for k in range(3):
            np.add.at(normals, faces[:, k], fn)
    length = np.linalg.norm(normals, axis=1)
    lonely = length < 1e-20
    normals[lonely] = fallback[lonely]
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)
