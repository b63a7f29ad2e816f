"""Automatic landmarks on a textured scan (supplementary section 1.3).

1. **Renders**: the scan (a coloured mesh; point clouds are meshed first, see
   :func:`scan_mesh`) is rendered with Mitsuba (:func:`ghum_dr.scenes.render_shaded`, its
   colours as vertex albedo) from cameras on spheres of 3 radii centred on the scan, each set
   moving along a spiral from below the waist to above the head (:func:`spiral_cameras`).
2. **Detection**: MediaPipe Holistic with the face-crop step (:mod:`ghum_dr.fit.detect`) on
   every render: 33 body, 2 x 21 hand and 15 face landmarks (the keypoint sets of
   :mod:`ghum_dr.keypoints`). Views where nobody is found contribute nothing.
3. **Triangulation**: every landmark over all views with the robust confidence-weighted
   solver of eq. 9 (:mod:`ghum_dr.register.triangulate`).
4. **Classification**: the keypoint tables say whether a landmark is a surface point
   (nose tip, finger tips, ...) or a joint centre (elbow, knuckles, ...). Surface landmarks
   are snapped to the closest scan point when the triangulated point lies within
   ``snap_distance`` of the surface; a "surface" landmark far from the scan, or a "joint"
   landmark outside it, is dropped as unreliable.

The result converts to :class:`ghum_dr.register.register.Landmarks` for a model
(:meth:`ScanLandmarks.for_model`) and saves as JSON (``ghum_dr.landmarks/1``) with a
picture (detections on a few views + the 3D landmarks on the scan).
"""
from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ghum_dr.register.scan import Scan, ScanError
from ghum_dr.register.triangulate import triangulate

GREY_ALBEDO = 0.7       # albedo of a scan without colours in the landmark renders
SETS = ("mediapipe_pose", "mediapipe_hand_l", "mediapipe_hand_r", "mediapipe_face")


class NoLandmarksError(ScanError):
    """Landmarks cannot be detected on this scan (no colour, or no person in any render)."""


@dataclasses.dataclass
class ScanLandmarks:
    """Triangulated landmarks: per keypoint set, names (K,), points (K, 3) metres (NaN where
    not found), kinds (K,) "surface"/"joint", n_views (K,) inlier views, rms_px (K,)."""

    sets: dict
    n_renders: int
    n_detected: int

    def for_model(self, model, calibration="default"):
        """The landmarks as :class:`Landmarks` on ``model``'s topology (valid ones only).

        calibration: the detectors' measured bias (:mod:`ghum_dr.register.calibration`):
        "default" (the packaged table), a ``LandmarkCalibration``, or None (none)."""
        from ghum_dr.keypoints import keypoint_weights
        from ghum_dr.register.calibration import default_calibration
        from ghum_dr.register.register import Landmarks

        if calibration == "default":
            calibration = default_calibration()
        out = Landmarks()
        offsets = {"surface": [], "joint": []}   # (anchor, offset) per landmark, by kind
        faces = np.asarray(model.faces)
        for name, entry in self.sets.items():
            w = keypoint_weights(model, name)
            for k, (point, kind) in enumerate(zip(entry["points"], entry["kinds"])):
                if not np.isfinite(point).all():
                    continue
                n_before = len(out)
                if kind == "surface":
                    vids, bary = w.vertex_ids[k], w.vertex_w[k]
                    tri = _triangle_of(faces, vids)
                    if tri is None:
                        continue
                    order = [list(faces[tri]).index(v) for v in vids]
                    b = np.zeros(3)
                    b[order] = bary
                    out.surface.append((tri, b, np.asarray(point)))
                else:
                    (j0, j1), (_, w1) = w.joint_ids[k], w.joint_w[k]
                    out.joints.append((int(j0), np.asarray(point), int(j1), float(w1)))
                if len(out) > n_before:
                    found = calibration.offset(name, entry["names"][k]) if calibration else None
                    anchor, offset = found if found else (model.skeleton.names[0], np.zeros(3))
                    offsets[kind].append((model.skeleton.index(anchor), offset))
        if calibration:
            pairs = offsets["surface"] + offsets["joint"]
            out = Landmarks(out.surface, out.joints, np.array([a for a, _ in pairs], np.int64).reshape(-1),
                            np.array([o for _, o in pairs], np.float64).reshape(-1, 3))
        return out

    def to_json(self) -> dict:
        return {"format": "ghum_dr.landmarks/1", "n_renders": self.n_renders, "n_detected": self.n_detected,
                "sets": {s: {"names": list(e["names"]), "kinds": list(e["kinds"]),
                             "points": np.where(np.isfinite(e["points"]), e["points"], None).tolist(),
                             "n_views": np.asarray(e["n_views"]).tolist(),
                             "rms_px": np.where(np.isfinite(e["rms_px"]), e["rms_px"], None).tolist()}
                         for s, e in self.sets.items()}}

    def save(self, path) -> str:
        from ghum_dr.io import atomic_path, commit

        path, tmp = atomic_path(path)
        tmp.write_text(json.dumps(self.to_json(), indent=1))
        return commit(tmp, path)

    @classmethod
    def load(cls, path) -> "ScanLandmarks":
        """Read what :meth:`save` wrote (None entries back to NaN)."""
        data = json.loads(Path(path).read_text())
        if data.get("format") != "ghum_dr.landmarks/1":
            raise ScanError(f"{path}: not a ghum_dr.landmarks/1 file")

        def arr(values, shape):
            return np.array([np.full(shape, np.nan) if v is None else v for v in values], float)

        sets = {name: {"names": list(e["names"]), "kinds": np.array(e["kinds"]),
                       "points": arr(e["points"], 3).reshape(-1, 3), "n_views": np.asarray(e["n_views"]),
                       "rms_px": arr(e["rms_px"], ())} for name, e in data["sets"].items()}
        return cls(sets, int(data["n_renders"]), int(data["n_detected"]))

    def count(self) -> dict:
        return {s: int(np.isfinite(e["points"]).all(1).sum()) for s, e in self.sets.items()}


def _triangle_of(faces, vids):
    """Index of a triangle whose corners are ``vids`` (the keypoint tables store corners)."""
    hits = np.flatnonzero(np.isin(faces, vids).sum(1) == 3)
    if len(hits):
        return int(hits[0])
    hits = np.flatnonzero((faces == vids[np.argmax(vids >= 0)]).any(1))
    return int(hits[0]) if len(hits) else None


def spiral_cameras(centre, extent: float, views_per_radius: int = 12, radii=(1.0, 0.75, 0.55),
                   size: int = 512, fov_deg: float = 40.0, turns: float = 2.0,
                   elevation_deg=(-20.0, 50.0)):
    """Cameras on spheres around ``centre`` (3,) looking at it, moving along a spiral.

    ``extent``: the scan's largest side (m); radius 1.0 frames it whole at ``fov_deg``, the
    others are closer (detail views). Azimuth makes ``turns`` turns while the elevation goes
    from ``elevation_deg[0]`` to ``[1]``; each radius starts at a different azimuth.
    """
    from ghum_dr.scenes import Camera

    frame = 0.6 * extent / np.tan(np.radians(fov_deg) / 2)
    cams = []
    for r_index, r in enumerate(radii):
        for k in range(views_per_radius):
            t = k / max(views_per_radius - 1, 1)
            az = 2 * np.pi * (turns * t + r_index / len(radii))
            el = np.radians(elevation_deg[0] + t * (elevation_deg[1] - elevation_deg[0]))
            eye = np.asarray(centre) + r * frame * np.array([np.cos(el) * np.sin(az), np.sin(el),
                                                             np.cos(el) * np.cos(az)])
            cams.append(Camera.look_at(eye, centre, (0, 1, 0), width=size, height=size, fov_y_deg=fov_deg))
    return cams


def scan_mesh(scan: Scan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, colours) to render: the scan's own faces, or for a point cloud a
    screened Poisson surface (pymeshlab) with colours from the nearest scan point — chosen
    over splatting disks because the detectors need closed, hole-free silhouettes."""
    if scan.colors is None:
        raise NoLandmarksError("The scan has no colours: landmarks cannot be detected on renders "
                               "of it. Supply landmarks instead (--landmarks L.json).")
    if scan.faces is not None and len(scan.faces):
        return scan.points, scan.faces, scan.colors
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=scan.points, v_normals_matrix=scan.normals))
    ms.generate_surface_reconstruction_screened_poisson(depth=8)
    m = ms.current_mesh()
    v, f = m.vertex_matrix(), m.face_matrix()
    _, nn = cKDTree(scan.points).query(v)
    return v, f, scan.colors[nn]


def render_views(scan: Scan, cameras, spp: int = 8, seed: int = 0) -> list:
    """sRGB uint8 renders (H, W, 3) of the scan from each camera."""
    from ghum_dr.scenes import render_shaded, srgb_to_linear, to_srgb_uint8

    v, f, c = scan_mesh(scan)
    albedo = np.clip(srgb_to_linear(np.clip(c, 0, 1)), 0, 1)
    return [to_srgb_uint8(render_shaded(v, f, cam, spp=spp, seed=seed + i, vertex_colors=albedo))
            for i, cam in enumerate(cameras)]


def detect_views(images, detector=None) -> list:
    """MediaPipe detections per image (None where no person was found)."""
    from ghum_dr.fit.detect import NoPersonError, default_detector

    detector = detector or default_detector()
    out = []
    for i, image in enumerate(images):
        try:
            out.append(detector(image, name=f"render {i}"))
        except NoPersonError:
            out.append(None)
    return out


def _observations(detections, set_name, n):
    """(G, K, 2) pixels and (G, K) confidences of one keypoint set over the views."""
    from ghum_dr.keypoints import keypoint_set

    kset = keypoint_set(set_name)
    G = len(detections)
    pix, conf = np.full((G, len(kset), 2), np.nan), np.zeros((G, len(kset)))
    for g, d in enumerate(detections):
        if d is None:
            continue
        points, c = d.keypoint_sets()[set_name]
        if set_name == "mediapipe_face":
            points, c = points[kset.mediapipe_index], c[kset.mediapipe_index]
        ok = c > 0
        pix[g, ok], conf[g, ok] = points[ok], c[ok]
    return kset, pix, conf


CLOSEUP_SETS = {"head": "mediapipe_face", "hand_l": "mediapipe_hand_l", "hand_r": "mediapipe_hand_r"}
BODY_RADII = (1.0, 0.75, 0.55)      # sphere radii, in units of the distance that frames the scan
CLOSEUP_RADII = (2.0, 1.6, 1.3)


def detect_closeups(images, kind: str) -> list:
    """Per image, (points (K, 2), confidences (K,)) of the close-up's keypoint set, or None.

    Close-ups show no body, so Holistic (which starts from a body detection) finds nothing:
    head close-ups use MediaPipe Face Mesh, hand close-ups MediaPipe Hands (one hand; the
    scan kind says which hand it is).
    """
    from ghum_dr.fit.detect import Detector
    from ghum_dr.keypoints import keypoint_set

    solutions = Detector._solutions()
    kset = keypoint_set(CLOSEUP_SETS[kind])
    if kind == "head":
        graph = solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=1, refine_landmarks=True)
    else:
        graph = solutions.hands.Hands(static_image_mode=True, max_num_hands=1, model_complexity=1)
    out = []
    try:
        for image in images:
            h, w = image.shape[:2]
            result = graph.process(image)
            found = result.multi_face_landmarks if kind == "head" else result.multi_hand_landmarks
            if not found:
                out.append(None)
                continue
            pts = np.array([[lm.x * w, lm.y * h] for lm in found[0].landmark])
            if kind == "head":
                pts = pts[kset.mediapipe_index]
            out.append((pts, np.ones(len(pts))))
    finally:
        graph.close()
    return out


def _closeup_observations(detections, set_name):
    from ghum_dr.keypoints import keypoint_set

    kset = keypoint_set(set_name)
    pix, conf = np.full((len(detections), len(kset), 2), np.nan), np.zeros((len(detections), len(kset)))
    for g, d in enumerate(detections):
        if d is not None:
            pix[g], conf[g] = d
    return kset, pix, conf


def capture_landmarks(scan: Scan, views_per_radius: int = 12, size: int = 512, inlier_px: float = 10.0,
                      snap_distance: float = 0.02, detector=None, seed: int = 0, keep_images: bool = False,
                      kind: str = "body", grey_if_uncoloured: bool = True):
    """Render, detect, triangulate and classify landmarks on ``scan`` (metres, Y up).

    kind: "body" (Holistic: body, hands and face sets) or a close-up "head" / "hand_l" /
    "hand_r" (that part's set only, :func:`detect_closeups`). A scan without colours is
    rendered uniformly grey (``GREY_ALBEDO``) with a warning: shading alone often shows a
    person to MediaPipe (the statues of ``../shared/data/scans``); ``grey_if_uncoloured=False``
    refuses it instead. Returns (ScanLandmarks, extras) with extras {"cameras", "detections",
    "images" (when ``keep_images``)}. Raises :class:`NoLandmarksError` when no render shows a
    person (or the part), or the scan has no colours and ``grey_if_uncoloured`` is off.
    """
    if scan.colors is None and grey_if_uncoloured:
        warnings.warn("capture_landmarks: the scan has no colours; detecting on uniformly grey shaded renders.",
                      stacklevel=2)
        scan = dataclasses.replace(scan, colors=np.full((len(scan.points), 3), GREY_ALBEDO))
    centre = 0.5 * (scan.points.min(0) + scan.points.max(0))
    extent = float(np.ptp(scan.points, axis=0).max())
    closeup = kind in CLOSEUP_SETS
    # MediaPipe's palm / face detectors miss a part that fills the frame: close-ups are
    # framed with margin (measured: 0 of 9 hand views detected at radius 1, 3 of 9 at ~1.5)
    radii = CLOSEUP_RADII if closeup else BODY_RADII
    cameras = spiral_cameras(centre, extent, views_per_radius, radii=radii, size=size)
    images = render_views(scan, cameras, seed=seed)
    detections = detect_closeups(images, kind) if closeup else detect_views(images, detector)
    n_detected = sum(d is not None for d in detections)
    if n_detected < 2:
        raise NoLandmarksError(f"MediaPipe found a {'person' if not closeup else kind} in {n_detected} of "
                               f"{len(images)} renders of the scan: is it a {kind}, upright (Y up), with "
                               "colour? Supply landmarks instead.")
    tree = cKDTree(scan.points)
    sets = {}
    for name in ((CLOSEUP_SETS[kind],) if closeup else SETS):
        if closeup:
            kset, pix, conf = _closeup_observations(detections, name)
        else:
            kset, pix, conf = _observations(detections, name, len(cameras))
        tri = triangulate(cameras, pix, conf, inlier_px=inlier_px, seed=seed)
        points = tri.points.copy()
        kinds = np.array(kset.kinds)
        dist, nn = tree.query(np.nan_to_num(points))
        surface = kinds == "surface"
        snap = surface & tri.valid & (dist < snap_distance)
        points[snap] = scan.points[nn[snap]]
        points[surface & ~snap] = np.nan          # a surface landmark off the surface is wrong
        sets[name] = {"names": kset.names, "kinds": kinds, "points": points,
                      "n_views": tri.inliers.sum(0), "rms_px": tri.rms_px}
    extras = {"cameras": cameras, "detections": detections}
    if keep_images:
        extras["images"] = images
    return ScanLandmarks(sets, len(images), n_detected), extras


def landmark_picture(path, scan: Scan, landmarks: ScanLandmarks, extras: dict, n_views: int = 3) -> str:
    """PNG: a few renders with their 2D detections, and the 3D landmarks on the scan
    (red: surface, blue: joint), front and side."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ghum_dr.io import atomic_path, commit

    images, dets = extras["images"], extras["detections"]
    picks = [g for g, d in enumerate(dets) if d is not None][:: max(1, sum(d is not None for d in dets) // n_views)][:n_views]
    fig, axes = plt.subplots(1, len(picks) + 2, figsize=(4 * (len(picks) + 2), 4.5), dpi=90)
    for ax, g in zip(axes, picks):
        ax.imshow(images[g])
        groups = ([dets[g]] if isinstance(dets[g], tuple) else
                  [dets[g].keypoint_sets()[name] for name in SETS])
        for pts, c in groups:
            ok = c > 0.3
            ax.scatter(pts[ok, 0], pts[ok, 1], s=3, c="cyan")
        ax.set_title(f"render {g}")
        ax.axis("off")
    sub = scan.points[np.random.default_rng(0).choice(len(scan.points), min(20000, len(scan.points)), replace=False)]
    for ax, (a, b), title in zip(axes[len(picks):], ((0, 1), (2, 1)), ("front (x, y)", "side (z, y)")):
        ax.scatter(sub[:, a], sub[:, b], s=0.2, c="0.7")
        for e in landmarks.sets.values():
            p = e["points"]
            ok = np.isfinite(p).all(1)
            col = np.where(np.asarray(e["kinds"])[ok] == "surface", "red", "blue")
            ax.scatter(p[ok, a], p[ok, b], s=6, c=col)
        ax.set_aspect("equal")
        ax.set_title(title)
        ax.axis("off")
    path, tmp = atomic_path(path)
    fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)
    return commit(tmp, path)
