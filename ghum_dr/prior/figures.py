"""Picture grids of bodies and hands sampled from the kinematic priors (the paper's Fig. 4).

    python -m ghum_dr.prior.figures docs/images [--seed 0] [--size 256]

writes ``prior_samples.png`` (shape ~ N(0, I), body + hand poses from the flows, face
expression ~ N(0, 0.5^2), facing the camera), ``prior_hands.png`` (left-hand close-ups of
hand-flow samples, the hand mesh alone, seen from the front and below, where the thumb
and the finger pads show),
``prior_hand_library.png`` (the 14 named poses of the synthetic hand-pose library the
hand flow is trained on, left hand, same view, labelled) and ``prior_mocap.png``
(retargeted held-out mocap frames, for comparison with the samples).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def _frame(vertices, size, fov=30.0, azimuth=0.0, elevation=0.0):
    from ghum_dr.cli import framing_camera
    from ghum_dr.scenes import Camera

    if not elevation:
        return framing_camera(vertices, size, azimuth, fov)
    centre = 0.5 * (vertices.min(0) + vertices.max(0))
    radius = np.linalg.norm(vertices - centre, axis=1).max()
    distance = 1.1 * radius / np.tan(np.radians(fov) / 2)
    a, e = np.radians(azimuth), np.radians(elevation)
    eye = centre + distance * np.array([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)])
    return Camera.look_at(eye, centre, (0, 1, 0), width=size, height=size, fov_y_deg=fov)


def _grid(tiles, columns):
    rows = [np.concatenate(tiles[i:i + columns], axis=1) for i in range(0, len(tiles), columns)]
    return np.concatenate(rows, axis=0)


def render_samples(model, theta, size, seed, shape_seed=None, azimuth=20.0):
    from ghum_dr.scenes import render_shaded

    rng = np.random.default_rng(seed if shape_seed is None else shape_seed)
    params = model.zero_params(len(theta))
    params.theta[:] = theta
    params.theta[:, :3] = 0.0
    params.beta_b[:] = rng.normal(size=params.beta_b.shape)
    params.beta_f[:] = rng.normal(size=params.beta_f.shape) * 0.5
    out = model(params)
    tiles = []
    for i in range(len(theta)):
        v = out.vertices.numpy()[i]
        tiles.append(render_shaded(v, model.faces, _frame(v, size, azimuth=azimuth), spp=16, seed=i))
    return tiles


def render_hands(model, theta, size):
    from ghum_dr.scenes import render_shaded

    params = model.zero_params(len(theta))
    params.theta[:] = theta
    params.theta[:, :3] = 0.0
    out = model(params)
    mask = np.asarray(model.hand_l_mask, bool)
    faces = np.asarray(model.faces)
    hand_faces = faces[mask[faces].all(axis=1)]  # the hand alone: the body would occlude it
    tiles = []
    for i in range(len(theta)):
        v = out.vertices.numpy()[i]
        tiles.append(render_shaded(v, hand_faces, _frame(v[mask], size, fov=30, azimuth=0, elevation=-30),
                                   spp=16, seed=i))
    return tiles


def _label(tile, text):
    import cv2

    tile = np.ascontiguousarray(tile)
    scale = tile.shape[0] / 256
    cv2.putText(tile, text, (int(6 * scale), int(20 * scale)), cv2.FONT_HERSHEY_SIMPLEX,
                0.55 * scale, (0.0,) * tile.shape[2], max(1, int(round(scale))), cv2.LINE_AA)
    return tile


def render_hand_library(model, size):
    """Labelled tiles of every pose of :func:`ghum_dr.prior.hand_pose_library` (left hand)."""
    from ghum_dr.prior import hand_pose_library

    library = hand_pose_library(model.skeleton, side="l")
    tiles = render_hands(model, np.stack(list(library.values())), size)
    return [_label(t, name) for t, name in zip(tiles, library)]


def main(argv=None) -> int:
    import ghum_dr
    from ghum_dr.prior import load_kinematic_prior, load_mocap_poses
    from ghum_dr.scenes import save_png

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=int, default=256)
    args = ap.parse_args(argv)
    model = ghum_dr.load("ghum")
    prior = load_kinematic_prior(model.skeleton)
    theta = prior.sample(8, seed=args.seed)
    paths = [save_png(args.out / "prior_samples.png", _grid(render_samples(model, theta, args.size,
                                                                           args.seed), 4))]
    hands = np.zeros((8, model.skeleton.n_dofs))  # hand-flow angles only: the wrist stays at rest
    hand_dofs = model.skeleton.group_dofs("hand_l")
    hands[:, hand_dofs] = prior.sample(8, seed=args.seed + 1)[:, hand_dofs]
    paths.append(save_png(args.out / "prior_hands.png", _grid(render_hands(model, hands, args.size), 4)))
    paths.append(save_png(args.out / "prior_hand_library.png",
                          _grid(render_hand_library(model, args.size), 7)))
    mocap = load_mocap_poses("test")
    pick = np.random.default_rng(args.seed).choice(len(mocap), 8, replace=False)
    paths.append(save_png(args.out / "prior_mocap.png",
                          _grid(render_samples(model, mocap[pick], args.size, args.seed), 4)))
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
