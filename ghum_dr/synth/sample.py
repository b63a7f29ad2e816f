"""Drawing one sample's random choices from (dataset seed, sample index) alone.

:func:`draw_sample` turns ``(config, seed, index)`` into a :class:`Sample`: model parameters,
camera, lighting, background and skin albedo, all plain numbers (JSON-ready) plus the
posed mesh. Nothing depends on which worker draws it, or in which order: the sample's
randomness is ``numpy.random.SeedSequence(seed, spawn_key=(index,))``, split into one child
stream per aspect (body, camera, lighting, background, skin, renderer), so changing e.g.
the camera ranges of a config leaves the bodies of the same seed unchanged.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ghum_dr.model_drjit import Params
from ghum_dr.scenes.camera import Camera
from ghum_dr.synth.config import ConfigError, SynthConfig, background_images

ASPECTS = ("body", "camera", "lighting", "background", "skin", "render")


@dataclass
class Sample:
    """One sample's parameters.

    index: position in the dataset; params: numpy :class:`Params` with batch 1; camera:
    :class:`Camera` (OpenCV K, R, t); lighting / background: JSON-ready dicts with a
    ``kind`` (see :func:`draw_lighting`, :func:`draw_background`); skin: linear RGB albedo
    (3,); render_seed: uint32 seed of the renderer's sampler. vertices (V, 3) / joints
    (63, 3): the posed mesh in metres (float32 as evaluated by the model).
    """

    index: int
    params: Params
    camera: Camera
    lighting: dict
    background: dict
    skin: list
    render_seed: int
    vertices: np.ndarray
    joints: np.ndarray


def sample_streams(seed: int, index: int) -> dict:
    """One ``numpy.random.Generator`` per aspect of sample ``index`` of dataset ``seed``."""
    if int(seed) < 0 or int(index) < 0:
        raise ValueError(f"seed and index must be >= 0, got {seed}, {index}.")
    root = np.random.SeedSequence(int(seed), spawn_key=(int(index),))
    return {name: np.random.default_rng(child) for name, child in zip(ASPECTS, root.spawn(len(ASPECTS)))}


def _uniform(rng, pair):
    low, high = pair
    return float(low) if low == high else float(rng.uniform(low, high))


def _weighted_choice(rng, weights: dict) -> str:
    names = sorted(weights)  # a fixed order, whatever the file's key order
    w = np.array([weights[n] for n in names], np.float64)
    return names[int(rng.choice(len(names), p=w / w.sum()))]


# ---------------------------------------------------------------------------- body
def draw_params(model, config: SynthConfig, rng, poses=None) -> Params:
    """Shape, expression and pose (numpy Params, batch 1).

    The model source uses :meth:`GhumModel.sample` (latent priors); ``poses`` (a callable
    ``rng -> theta (n_dofs,)``, see :func:`ghum_dr.synth.poses.pose_source`) replaces the
    body and hand angles for the flow and mocap sources (the face DOFs stay).
    """
    params = model.sample(1, seed=int(rng.integers(2**63)), shape_scale=config.shape.scale,
                          expression_scale=config.expression.scale, pose_scale=config.pose.scale)
    if poses is not None:
        theta = np.asarray(poses(rng), np.float64).reshape(1, -1)
        if theta.shape != params.theta.shape:
            raise ConfigError(f"pose source {config.pose.source!r} gave theta of shape "
                              f"{theta.shape}; expected {params.theta.shape}.")
        face = model.skeleton.group_dofs("face")  # jaw, eyelids, eyes: from the model source
        theta[:, face] = params.theta[:, face]
        params.theta = model.skeleton.clamp(theta)
    return params


# ---------------------------------------------------------------------------- camera
def draw_camera(config: SynthConfig, rng, vertices) -> Camera:
    """A look-at camera around the posed body (see :class:`CameraConfig`)."""
    c = config.camera
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    target = 0.5 * (low + high) + rng.normal(size=3) * c.target_jitter
    azimuth, elevation = math.radians(_uniform(rng, c.azimuth_deg)), math.radians(_uniform(rng, c.elevation_deg))
    distance, fov, roll = _uniform(rng, c.distance), _uniform(rng, c.fov_deg), math.radians(_uniform(rng, c.roll_deg))
    eye = target + distance * np.array([math.cos(elevation) * math.sin(azimuth), math.sin(elevation),
                                        math.cos(elevation) * math.cos(azimuth)])
    cam = Camera.look_at(eye, target, (0.0, 1.0, 0.0), width=config.width, height=config.height,
                         fov_y_deg=fov)
    cr, sr = math.cos(roll), math.sin(roll)
    spin = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])  # about the view axis
    return Camera(cam.K, spin @ cam.R, spin @ cam.t, cam.width, cam.height)


# ---------------------------------------------------------------------------- lighting
def _direction(azimuth, elevation):
    return [math.cos(elevation) * math.sin(azimuth), math.sin(elevation),
            math.cos(elevation) * math.cos(azimuth)]


def draw_lighting(config: SynthConfig, rng, vertices) -> dict:
    """Lighting parameters (JSON-ready).

    environment: ``intensity``, ``zenith`` / ``horizon`` / ``ground`` linear RGB, a sun
    ``sun_direction`` (unit, towards the sun) of ``sun_strength`` (peak radiance relative to
    the sky). area: ``lights`` (``position`` metres, ``target``, ``size`` metres, ``radiance``
    RGB) and a uniform ``fill`` radiance.
    """
    light = config.lighting
    kind = _weighted_choice(rng, {k: w for k, w in light.kinds.items() if w > 0})
    if kind == "environment":
        warmth = rng.uniform(-0.15, 0.15)
        return {
            "kind": "environment",
            "intensity": _uniform(rng, light.environment_intensity),
            "zenith": [0.55 - warmth, 0.7, 0.9 + warmth],
            "horizon": [float(x) for x in rng.uniform(0.7, 1.0, 3)],
            "ground": [float(x) for x in rng.uniform(0.15, 0.45, 3)],
            "sun_direction": _direction(rng.uniform(-math.pi, math.pi),
                                        math.radians(_uniform(rng, light.sun_elevation_deg))),
            "sun_strength": _uniform(rng, light.sun_strength),
        }
    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    lights = []
    for _ in range(light.area_count):
        d = np.array(_direction(rng.uniform(-math.pi, math.pi), rng.uniform(0.1, 1.3)))
        tint = rng.uniform(0.85, 1.0, 3)
        lights.append({
            "position": (centre + d * _uniform(rng, light.area_distance)).tolist(),
            "target": centre.tolist(),
            "size": _uniform(rng, light.area_size),
            "radiance": (tint * _uniform(rng, light.area_intensity)).tolist(),
        })
    return {"kind": "area", "lights": lights, "fill": float(light.area_fill)}


# ---------------------------------------------------------------------------- background
def draw_background(config: SynthConfig, rng) -> dict:
    """Background parameters (JSON-ready): ``solid`` (``color`` linear RGB), ``noise``
    (``cells`` across, ``seed``) or ``images`` (``image`` path relative to the folder,
    ``crop`` [x0, y0, x1, y1] as fractions, ``flip`` horizontally)."""
    bg = config.background
    kind = _weighted_choice(rng, {k: w for k, w in bg.kinds.items() if w > 0})
    if kind == "solid":
        return {"kind": "solid", "color": [float(x) for x in rng.uniform(0.02, 0.8, 3)]}
    if kind == "noise":
        return {"kind": "noise", "cells": int(round(_uniform(rng, bg.noise_cells))),
                "seed": int(rng.integers(2**32))}
    images = background_images(bg.folder)
    choice = images[int(rng.integers(len(images)))]
    scale = rng.uniform(0.5, 1.0)
    x0, y0 = rng.uniform(0.0, 1.0 - scale, 2)
    return {"kind": "images", "image": choice.relative_to(bg.folder).as_posix(),
            "crop": [float(x0), float(y0), float(x0 + scale), float(y0 + scale)],
            "flip": bool(rng.integers(2))}


def draw_skin(config: SynthConfig, rng) -> list:
    """Linear RGB diffuse albedo of the skin (3 floats)."""
    base = np.asarray(config.skin.palette[int(rng.integers(len(config.skin.palette)))], np.float64)
    factor = rng.uniform(1.0 - config.skin.jitter, 1.0 + config.skin.jitter)
    return [float(x) for x in np.clip(base * factor, 0.0, 1.0)]


# ---------------------------------------------------------------------------- all
def draw_sample(model, config: SynthConfig, seed: int, index: int, poses=None) -> Sample:
    """Sample ``index`` of dataset ``seed``: everything but the images.

    model: the :class:`~ghum_dr.model_drjit.GhumModel` named by ``config.model``; poses:
    the pose source callable for the flow / mocap sources (None for ``"model"``).
    """
    streams = sample_streams(seed, index)
    params = draw_params(model, config, streams["body"], poses)
    out = model(params)
    vertices, joints = out.vertices.numpy()[0], out.joints.numpy()[0]
    return Sample(
        index=int(index), params=params,
        camera=draw_camera(config, streams["camera"], vertices),
        lighting=draw_lighting(config, streams["lighting"], vertices),
        background=draw_background(config, streams["background"]),
        skin=draw_skin(config, streams["skin"]),
        render_seed=int(streams["render"].integers(2**32)),
        vertices=np.array(vertices), joints=np.array(joints))
