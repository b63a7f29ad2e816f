"""Registration quality per region (the paper's Table 1, plus ground-truth vertex error).

- ICP error: mean point-to-plane distance from scan points to their closest points on the
  registered mesh (normal of the mesh there), millimetres.
- Chamfer: bidirectional mean closest-point distance, scan -> mesh surface and mesh
  vertices -> scan points, averaged, millimetres.
- Vertex error: mean distance between registered and ground-truth vertices in the template
  topology (scan-world truth), millimetres.

Regions: "body" (all template vertices except head and hands), "head" (head and neck
parts and the face region), "hands" (both hand masks), "hand_l", "hand_r". A close-up is
judged on its own region (the rest of the template is not observed). Scan points count in the region
of the template triangle they are closest to.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ghum_dr.register.closest import MeshIndex

REGION_NAMES = ("all", "body", "head", "hands", "hand_l", "hand_r")
OUTLIER_DISTANCE = 0.05   # m: scan points farther than this from the registered mesh are outliers


def region_masks(model) -> dict[str, np.ndarray]:
    """Region name -> (V,) bool vertex mask."""
    part = np.array(model.part_names)[model.part_labels]
    head = np.isin(part, ["head", "neck"]) | model.face_mask
    hands = model.hand_l_mask | model.hand_r_mask
    return {"all": np.ones(model.n_vertices, bool), "body": ~head & ~hands, "head": head, "hands": hands,
            "hand_l": model.hand_l_mask.copy(), "hand_r": model.hand_r_mask.copy()}


def registration_metrics(model, vertices: np.ndarray, scan_points: np.ndarray, truth_vertices=None,
                         max_distance: float = OUTLIER_DISTANCE) -> dict:
    """Per-region metrics dict (mm) of a registered mesh ``vertices`` (V, 3) against a scan.

    ``max_distance`` (m): scan points farther than this from the mesh are outliers (not
    counted; their fraction is reported). ``truth_vertices``: (V, 3) ground truth or None.
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(model.faces, np.int64)
    hits = MeshIndex(faces, len(vertices)).query(np.asarray(scan_points, np.float64), vertices)
    plane = np.abs(((scan_points - hits.points) * hits.normals).sum(1))
    corner = faces[hits.triangles, np.argmax(hits.bary, axis=1)]
    inlier = hits.distance < max_distance
    back = cKDTree(scan_points).query(vertices)[0]
    masks = region_masks(model)
    out = {"n_scan_points": int(len(scan_points)), "outlier_fraction": float(np.mean(~inlier))}
    per_vertex_truth = None
    if truth_vertices is not None:
        per_vertex_truth = np.linalg.norm(vertices - np.asarray(truth_vertices, np.float64), axis=1)
    for name, mask in masks.items():
        sel = mask[corner] & inlier
        r = {"icp_mm": _mean(plane[sel]), "chamfer_mm": None, "n_points": int(sel.sum())}
        vsel = mask & (back < max_distance)
        if sel.any() and vsel.any():
            r["chamfer_mm"] = 0.5 * (_mean(hits.distance[sel]) + _mean(back[vsel]))
        if per_vertex_truth is not None:
            r["vertex_mm"] = _mean(per_vertex_truth[mask])
            r["vertex_max_mm"] = float(1000 * per_vertex_truth[mask].max())
        out[name] = r
    return out


def _mean(values) -> float | None:
    return float(1000 * np.mean(values)) if len(values) else None


def vertex_errors(vertices, truth_vertices) -> np.ndarray:
    """(V,) per-vertex distances in millimetres."""
    return 1000 * np.linalg.norm(np.asarray(vertices) - np.asarray(truth_vertices), axis=1)


def scan_distance_per_vertex(vertices: np.ndarray, scan_points: np.ndarray) -> np.ndarray:
    """(V,) distance from each registered vertex to its nearest scan point, millimetres
    (the error shown on heatmaps when there is no ground truth)."""
    return 1000 * cKDTree(scan_points).query(vertices)[0]
