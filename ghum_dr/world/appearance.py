"""Procedural skin albedo with MakeHuman's region masks (lips, brows, nails, eyes).

Colours are sRGB in [0, 1], computed per surface point from attributes interpolated over the
GHUM template (so they stick to the skin under any pose and expression):

- skin: a base tone between a light and a dark anchor by a melanin value drawn from the
  subject's ethnicity weights, times a low-frequency blotch field (3 random plane waves
  over the rest position, +-5 %) and per-point pore noise (+-2 %);
- lips, finger- and toenails: MakeHuman's UV-space masks ``textures/mpfb_{lips,
  fingernails,toenails}.jpg`` read at each template vertex's UV;
- brows: MakeHuman has no brow mask on the skin (its brows are a separate proxy mesh), so
  they are drawn procedurally relative to each rest eyeball centre: an arch 1.6-2.6 cm
  above it, from 2.0 cm medial to 2.8 cm lateral, thinning outwards, on the front of the
  face, in a per-subject hair colour;
- eyes: on the eyeball meshes, sclera / iris / pupil by the angle from the eyeball's
  forward (+Z) axis (pupil within PUPIL_DEG, iris within IRIS_DEG), iris colour per subject.
"""
from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

from ghum_dr.template import makehuman as mh
from ghum_dr.template.mesh import ghum_mesh

LIGHT_SKIN = np.array([0.88, 0.71, 0.61])
DARK_SKIN = np.array([0.34, 0.22, 0.15])
MELANIN = {"african": 0.85, "asian": 0.35, "caucasian": 0.08}
LIP_TINT = np.array([0.80, 0.52, 0.52])
NAIL_COLOR = np.array([0.93, 0.80, 0.78])
SCLERA = np.array([0.92, 0.90, 0.86])
PUPIL = np.array([0.03, 0.03, 0.03])
IRIS_COLORS = np.array([[0.30, 0.18, 0.08], [0.20, 0.32, 0.50], [0.28, 0.36, 0.20],
                        [0.12, 0.07, 0.04]])  # brown, blue, green, dark brown
HAIR_COLORS = np.array([[0.10, 0.07, 0.05], [0.22, 0.14, 0.08], [0.45, 0.33, 0.20]])
IRIS_DEG, PUPIL_DEG = 26.0, 10.0  # angular radii on the eyeball, from its forward axis


@dataclasses.dataclass(frozen=True)
class Look:
    """One subject's colouring parameters (JSON-serialisable via ``asdict``)."""

    melanin: float
    skin: tuple
    hair: tuple
    iris: tuple
    blotch_directions: tuple   # (3, 3) unit vectors
    blotch_frequencies: tuple  # (3,) cycles per metre
    blotch_phases: tuple       # (3,) rad


def sample_look(rng: np.random.Generator, race_weights: dict[str, float]) -> Look:
    melanin = sum(MELANIN[r] * w for r, w in race_weights.items()) + rng.normal(0.0, 0.06)
    melanin = float(np.clip(melanin, 0.0, 1.0))
    skin = (1.0 - melanin) * LIGHT_SKIN + melanin * DARK_SKIN
    hair = HAIR_COLORS[rng.integers(len(HAIR_COLORS))] if melanin < 0.4 else HAIR_COLORS[0]
    iris = IRIS_COLORS[rng.integers(len(IRIS_COLORS))] if melanin < 0.4 else IRIS_COLORS[3]
    directions = rng.standard_normal((3, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return Look(melanin, tuple(skin), tuple(hair), tuple(iris), tuple(map(tuple, directions)),
                tuple(rng.uniform(3.0, 12.0, 3)), tuple(rng.uniform(0, 2 * np.pi, 3)))


def _vertex_uvs(mesh) -> np.ndarray:
    uv = np.zeros((len(mesh.vertices), 2))
    for c in range(4):
        ok = mesh.quads[:, c] >= 0
        uv[mesh.quads[ok, c]] = mesh.uvs[mesh.uv_quads[ok, c]]
    return uv


def _uv_mask(name: str, uv: np.ndarray) -> np.ndarray:
    image = cv2.imread(str(mh.mpfb("textures", f"mpfb_{name}.jpg")), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise mh.AssetError(f"cannot read MakeHuman mask textures/mpfb_{name}.jpg")
    image = cv2.GaussianBlur(image.astype(np.float32) / 255.0, (0, 0), 3.0)
    rows = np.clip(((1.0 - uv[:, 1]) * image.shape[0]).astype(int), 0, image.shape[0] - 1)
    cols = np.clip((uv[:, 0] * image.shape[1]).astype(int), 0, image.shape[1] - 1)
    return image[rows, cols].astype(float)


@functools.lru_cache(maxsize=None)
def region_weights() -> dict[str, np.ndarray]:
    """Per GHUM vertex (13524,) weights in [0, 1]: lips, nails, eye_l, eye_r."""
    mesh = ghum_mesh()
    uv = _vertex_uvs(mesh)
    n_body = len(mh.vertex_groups()["body"])
    out = {"lips": _uv_mask("lips", uv),
           "nails": np.maximum(_uv_mask("fingernails", uv), _uv_mask("toenails", uv))}
    for key in out:
        out[key][n_body:] = 0.0
    for k, side in enumerate("lr"):
        eye = np.zeros(len(mesh.vertices))
        eye[n_body + 72 * k:n_body + 72 * (k + 1)] = 1.0
        out[f"eye_{side}"] = eye
    return out


def brow_weight(points: np.ndarray, eye_centres: np.ndarray) -> np.ndarray:
    """(N,) in [0, 1]: procedural eyebrows over the two rest eyeball centres (2, 3), m."""
    out = np.zeros(len(points))
    for centre in eye_centres:
        side = np.sign(centre[0])
        u = (points[:, 0] - centre[0]) * side          # + lateral, - medial
        span = np.clip((u + 0.020) / 0.048, 0.0, 1.0)  # 0 medial end .. 1 lateral end
        inside = (u > -0.020) & (u < 0.028) & (points[:, 2] > centre[2] - 0.004)
        mid = centre[1] + 0.019 + 0.006 * np.sin(np.pi * span) - 0.004 * span
        half = 0.0055 * (1.0 - 0.6 * span)
        v = 1.0 - np.abs(points[:, 1] - mid) / half
        out = np.maximum(out, np.where(inside, np.clip(2.0 * v, 0.0, 1.0), 0.0))
    return out


def point_colors(look: Look, rest_points: np.ndarray, regions: dict[str, np.ndarray],
                 eye_centres: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) sRGB colours of surface points.

    rest_points: (N, 3) the points' positions on the subject's rest (unposed) surface, m.
    regions: name -> (N,) interpolated :func:`region_weights`. eye_centres: (2, 3) rest
    eyeball centres (left, right).
    """
    skin = np.asarray(look.skin)
    blotch = sum(np.sin(2 * np.pi * f * rest_points @ np.asarray(d) + p) for d, f, p in
                 zip(look.blotch_directions, look.blotch_frequencies, look.blotch_phases))
    shade = 1.0 + 0.05 * blotch / 3.0 + 0.02 * rng.standard_normal(len(rest_points))
    color = skin[None] * shade[:, None]
    smooth = lambda x: x * x * (3 - 2 * x)  # noqa: E731  (smoothstep on [0, 1])
    lips = smooth(np.clip(regions["lips"] * 1.6, 0, 1))[:, None]
    color = color * (1 - lips) + color * LIP_TINT * lips
    brows = smooth(brow_weight(rest_points, eye_centres))[:, None] * 0.85
    color = color * (1 - brows) + np.asarray(look.hair) * brows
    nails = smooth(np.clip(regions["nails"] * 1.6, 0, 1))[:, None]
    color = color * (1 - nails) + NAIL_COLOR * nails
    for k, side in enumerate("lr"):
        on = regions[f"eye_{side}"] > 0.5
        if on.any():
            d = rest_points[on] - eye_centres[k]
            angle = np.degrees(np.arccos(np.clip(d[:, 2] / np.linalg.norm(d, axis=1), -1, 1)))
            eye = np.where((angle < PUPIL_DEG)[:, None], PUPIL,
                           np.where((angle < IRIS_DEG)[:, None], np.asarray(look.iris), SCLERA))
            color[on] = eye
    return np.clip(color, 0.0, 1.0)
