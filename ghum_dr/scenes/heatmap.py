"""Per-vertex values painted on a mesh and rendered with Mitsuba: the error heatmaps of
registrations and of trained models (paper Figs. 1 and 4).

The mesh is rendered shaded (:func:`ghum_dr.scenes.render.render_shaded`) with the values
as vertex albedo, so the surface hides what lies behind it: the inside of the mouth and
the eyeballs' backs, which no scanner sees, stay out of the picture. Views look at the
body along -z ("front", the model faces +z) and +z ("back"), Y up.
"""
from __future__ import annotations

import numpy as np

from ghum_dr.io import atomic_path, commit
from ghum_dr.scenes.camera import Camera

OUTSIDE_GREY = 0.8        # albedo of vertices outside the mask (a close-up's unscanned body)
VIEW_DIRECTIONS = {"front": 1.0, "back": -1.0}   # camera on the +z / -z side


def value_colours(values: np.ndarray, cmap: str = "inferno", vmin: float = 0.0, vmax: float | None = None,
                  mask: np.ndarray | None = None) -> np.ndarray:
    """(V, 3) linear-RGB albedo: ``values`` (V,) through ``cmap`` over [vmin, vmax]
    (clipped), vertices outside ``mask`` (V,) bool grey. vmax defaults to
    :func:`default_vmax` of the masked values."""
    from matplotlib import colormaps

    from ghum_dr.scenes.render import srgb_to_linear

    values = np.asarray(values, np.float64)
    mask = np.ones(len(values), bool) if mask is None else np.asarray(mask, bool)
    vmax = default_vmax(values[mask]) if vmax is None else vmax
    t = np.clip((values - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0)
    linear = srgb_to_linear(colormaps[cmap](np.nan_to_num(t))[:, :3])
    linear[~mask] = OUTSIDE_GREY
    return linear


def default_vmax(values: np.ndarray) -> float:
    """The colour scale's top: the 90th percentile, so that far vertices saturate instead
    of washing out the rest. Far vertices include the inside of the mouth and the
    eyeballs, about 8 % of GHUML's vertices are over 10 mm from a body scan's points."""
    finite = np.asarray(values, np.float64)[np.isfinite(values)]
    return max(float(np.percentile(finite, 90)), 1e-3) if len(finite) else 1.0


def view_camera(vertices: np.ndarray, view: str, width: int, height: int, fov_y_deg: float = 30.0) -> Camera:
    """A camera framing ``vertices`` (N, 3) m from the ``view`` side ("front" / "back")."""
    if view not in VIEW_DIRECTIONS:
        raise ValueError(f"view must be one of {sorted(VIEW_DIRECTIONS)}, got {view!r}.")
    lo, hi = vertices.min(0), vertices.max(0)
    centre, extent = 0.5 * (lo + hi), hi - lo
    half = 0.55 * max(extent[1], extent[0] * height / width)
    distance = half / np.tan(np.radians(fov_y_deg) / 2) + extent[2] / 2
    eye = centre + np.array([0.0, 0.0, VIEW_DIRECTIONS[view] * distance])
    return Camera.look_at(eye, centre, (0.0, 1.0, 0.0), width=width, height=height, fov_y_deg=fov_y_deg)


def render_views(vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray, views=("front", "back"),
                 frame: np.ndarray | None = None, height: int = 360, spp: int = 8) -> list:
    """sRGB uint8 images (height, 2/3 height, 3) of the mesh (vertices (V, 3) m, faces (F, 3))
    with vertex albedo ``colours`` (V, 3), one per view, framed on ``frame`` (N, 3) (default:
    all vertices)."""
    from ghum_dr.scenes.render import render_shaded, to_srgb_uint8

    width = max(2 * height // 3, 16)
    frame = vertices if frame is None else frame
    return [to_srgb_uint8(render_shaded(vertices, faces, view_camera(frame, view, width, height), spp=spp,
                                        vertex_colors=colours))
            for view in views]


def save_heatmap_png(path, vertices: np.ndarray, faces: np.ndarray, panels: dict, label: str,
                     cmap: str = "inferno", vmin: float = 0.0, vmax: float | None = None,
                     mask: np.ndarray | None = None, views=("front", "back"), title: str | None = None,
                     height: int = 360) -> str:
    """PNG (atomic): for each ``{name: values (V,)}`` of ``panels``, the mesh rendered from
    each of ``views`` with the values painted on it; one colour bar labelled ``label``.
    ``mask`` (V,) bool: vertices shown in colour (others grey), and the part framed.
    vmax: the scale's top (default: :func:`default_vmax` over all panels' masked values);
    values above it saturate. Returns the path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    vertices = np.asarray(vertices, np.float64)
    shown = np.ones(len(vertices), bool) if mask is None else np.asarray(mask, bool)
    if vmax is None:
        vmax = default_vmax(np.concatenate([np.asarray(v, np.float64)[shown] for v in panels.values()]))
    images = {name: render_views(vertices, faces, value_colours(values, cmap, vmin, vmax, shown), views,
                                 frame=vertices[shown], height=height)
              for name, values in panels.items()}
    n = len(panels) * len(views)
    fig, axes = plt.subplots(1, n, figsize=(2.6 * n + 1.2, 4.4), dpi=100, squeeze=False)
    tiles = [(name, view, image) for name, ims in images.items() for view, image in zip(views, ims)]
    for ax, (name, view, image) in zip(axes[0], tiles):
        ax.imshow(image)
        label_parts = ([name] if len(panels) > 1 else []) + ([view] if len(views) > 1 else [])
        ax.set_title(", ".join(label_parts) or name, fontsize=9)
        ax.axis("off")
    fig.colorbar(ScalarMappable(Normalize(vmin, vmax), cmap), ax=axes[0].tolist(), label=label, shrink=0.8,
                 extend="max" if vmin == 0 else "both")
    if title:
        fig.suptitle(title)
    path, tmp = atomic_path(path)
    fig.savefig(tmp, format="png")
    plt.close(fig)
    return commit(tmp, path)
