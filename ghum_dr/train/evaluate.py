"""Held-out evaluation (Table 2 analogue), per-vertex error heatmaps and training plots."""
from __future__ import annotations

from pathlib import Path

import numpy as np

import ghum_dr
from ghum_dr.model_drjit import GhumModel
from ghum_dr.train.data import RegistrationSet
from ghum_dr.train.pose_estimator import estimate_poses

TABLE_KINDS = {"body": ("body",), "face": ("head",), "hand": ("hand_l", "hand_r")}


def fit_items(model: GhumModel, shape, data: RegistrationSet, iterations: int, batch: int = 32):
    """Fit every item (theta, translation, beta_b from the subject's encoding, beta_f on heads).
    Returns (per-item errors (M,) m, per-vertex errors (M, V) m)."""
    from ghum_dr.train.loop import encode_subjects

    beta = encode_subjects(model, shape, data.rest)
    init = model.zero_params(len(data))
    init.beta_b[:] = np.stack([beta[int(s)] for s in data.subjects])
    if data.theta is not None:
        init.theta[:], init.translation[:] = data.theta, data.translation
    else:
        init.translation[:] = [(data.vertices[i][data.masks[i]] - model.rest_vertices[data.masks[i]]).mean(0)
                               for i in range(len(data))]
    errors = np.zeros(len(data))
    per_vertex = np.zeros(data.vertices.shape[:2])
    for kind in np.unique(data.kinds):
        rows = np.flatnonzero(data.kinds == kind)
        free = ("theta", "translation", "beta_b") + (("beta_f",) if kind == "head" else ())
        for start in range(0, len(rows), batch):
            idx = rows[start:start + batch]
            from ghum_dr.model_drjit import Params
            p = Params(*(getattr(init, f)[idx] for f in ("theta", "translation", "beta_b", "beta_f")))
            fit = estimate_poses(model, data.vertices[idx], data.masks[idx], p, free=free,
                                 iterations=iterations, global_iterations=10 if data.theta is None else 0)
            errors[idx] = fit.errors
            per_vertex[idx] = np.linalg.norm(model(fit.params).vertices.numpy() - data.vertices[idx], axis=-1)
    return errors, per_vertex


def table(errors: np.ndarray, data: RegistrationSet) -> dict:
    """Mean error (mm) per Table-2 column present in ``data`` and overall."""
    out = {"overall": float(1e3 * errors.mean())}
    for column, kinds in TABLE_KINDS.items():
        keep = np.isin(data.kinds, kinds)
        if keep.any():
            out[column] = float(1e3 * errors[keep].mean())
    return out


def evaluate(artist: GhumModel, variants: dict, variant_shapes: dict, test: RegistrationSet,
             iterations: int, out: Path) -> dict:
    """Table-2 numbers of the artist model and each trained variant on ``test``; heatmaps."""
    a = artist.arrays
    results, heat = {}, {}
    models = {"artist": (artist, (a["vertices"].ravel().astype(np.float64), a["shape_basis"].astype(np.float64)))}
    for name, arrays in variants.items():
        models[name] = (GhumModel(artist.name, arrays, artist.skeleton), variant_shapes[name])
    for name, (model, shape) in models.items():
        errors, per_vertex = fit_items(model, shape, test, iterations)
        results[name] = table(errors, test)
        body = test.kinds == "body"
        if body.any():
            heat[name] = per_vertex[body].mean(axis=0)
    if heat:
        save_heatmaps(artist, heat, Path(out) / f"train_heatmap_{artist.name}.png")
        np.savez(Path(out) / f"train_heatmap_{artist.name}.npz", **heat)
        if {"trained", "artist_skinning"} <= set(heat):
            save_difference(artist, heat["artist_skinning"], heat["trained"],
                            Path(out) / f"train_skinning_gain_{artist.name}.png",
                            "error with initial (artist) minus optimised skinning")
    return {"mm": results, "items": len(test), "subjects": sorted(int(s) for s in set(test.subjects))}


def save_heatmaps(model: GhumModel, per_vertex: dict, path: Path) -> None:
    """Front views of the rest mesh coloured by mean per-vertex error (mm), one per model."""
    from ghum_dr.scenes.heatmap import save_heatmap_png

    panels = {f"{name}: {1e3 * e.mean():.2f} mm": 1e3 * np.asarray(e) for name, e in per_vertex.items()}
    save_heatmap_png(path, model.rest_vertices, model.faces, panels, "mean vertex error (mm)", views=("front",))


def save_difference(model: GhumModel, before: np.ndarray, after: np.ndarray, path: Path, title: str) -> None:
    """Front and back views of ``before - after`` per-vertex error (mm; red: after is better)."""
    from ghum_dr.scenes.heatmap import save_heatmap_png

    d = 1e3 * (np.asarray(before) - np.asarray(after))
    limit = max(float(np.percentile(np.abs(d), 99)), 1e-3)
    save_heatmap_png(path, model.rest_vertices, model.faces, {"difference": d}, "mm", cmap="coolwarm",
                     vmin=-limit, vmax=limit, title=f"{title}: mean {d.mean():+.3f} mm")


def plot_curves(report: dict, out: Path) -> None:
    """Loss curves (VAE reconstruction, BCD data term) and the latent-size ablation."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for kind in ("shape", "expression"):
        h = np.asarray(report[kind]["history"])
        if len(h):
            axes[0].plot(1e3 * h[:, 0], label=f"{kind} VAE")
        abl = report[kind].get("ablation", [])
        if abl:
            rows = sorted(abl + [{k: report[kind][k] for k in ("latent", "pca_test_mm", "vae_test_mm")}],
                          key=lambda r: r["latent"])
            lat = [r["latent"] for r in rows]
            axes[2].plot(lat, [r["pca_test_mm"] for r in rows], "o--", label=f"{kind} PCA")
            axes[2].plot(lat, [r["vae_test_mm"] for r in rows], "o-", label=f"{kind} VAE")
    axes[0].set(xlabel="epoch", ylabel="train reconstruction (mm)", title="VAEs")
    axes[0].legend()
    bcd = report.get("bcd_history", [])
    if bcd:
        axes[1].plot([r["epoch"] for r in bcd], [1e3 * r["data"] for r in bcd], label="data term (eq. 4)")
        poses = [r for r in bcd if "pose_error_mm" in r]
        axes[1].plot([r["epoch"] for r in poses], [r["pose_error_mm"] for r in poses], "o", label="after pose step")
        axes[1].legend()
    axes[1].set(xlabel="epoch", ylabel="mm", title="block coordinate descent")
    axes[2].set(xlabel="latent size", ylabel="test error (mm)", title="VAE vs PCA")
    if axes[2].lines:
        axes[2].legend()
    fig.tight_layout()
    fig.savefig(Path(out) / f"train_curves_{report['model']}.png", dpi=100)
    plt.close(fig)
