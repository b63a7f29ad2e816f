"""Writing a registration: ``registration.npz``, ``metrics.json``, mesh and error heatmap."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ghum_dr.io import atomic_path, commit, write_mesh
from ghum_dr.register.metrics import registration_metrics, scan_distance_per_vertex, vertex_errors
from ghum_dr.register.register import _region_mask
from ghum_dr.scenes.heatmap import save_heatmap_png


def save_registration(out_dir, registration, model, scan_points, truth_vertices=None,
                      extra: dict | None = None) -> dict:
    """Write the contract's files into ``out_dir``; returns the metrics dict.

    registration.npz (vertices, theta, translation, rest_vertices, model, ...),
    metrics.json (per-region ICP / Chamfer / vertex error in mm, timings, history),
    registered.ply (posed mesh) and heatmap.png (per-vertex error: against the ground
    truth when given, else distance to the nearest scan point; the mesh rendered front and
    back, :func:`ghum_dr.scenes.heatmap.save_heatmap_png`).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics = registration_metrics(model, registration.vertices, scan_points, truth_vertices)
    if truth_vertices is not None:
        error, label = vertex_errors(registration.vertices, truth_vertices), "vertex error vs truth (mm)"
    else:
        error, label = scan_distance_per_vertex(registration.vertices, scan_points), "distance to scan (mm)"
    kind = registration.report.get("kind", "body")
    shown = _region_mask(model, kind)     # a close-up's heatmap shows the region it scanned
    save_heatmap_png(out / "heatmap.png", registration.vertices, model.faces, {"registration": error},
                     label if kind == "body" else f"{label}, {kind} region", mask=shown)
    write_mesh(out / "registered.ply", registration.vertices, model.faces)
    registration.save(out / "registration.npz")
    report = {"format": "ghum_dr.registration/1", "model": registration.model, "metrics": metrics,
              "report": registration.report, "history": registration.history, **(extra or {})}
    path, tmp = atomic_path(out / "metrics.json")
    tmp.write_text(json.dumps(report, indent=1, default=_jsonable))
    commit(tmp, path)
    return metrics


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON-serialisable: {type(value)}")
