"""Rendering one synthetic sample: shaded RGB, mask, part labels, depth and normals.

:class:`SynthRenderer` keeps one Mitsuba scene per lighting kind for the life of a worker
and only writes new values into it per sample (vertex positions and colours, emitter
parameters; ``params.update()`` rebuilds the BVH, ~20 ms). Camera rays are generated in
Dr.Jit from opaque camera values, so every sample replays the same compiled kernels: no
per-sample JIT (measured: a literal-valued or non-aligned input recompiles, ~1 s).

Determinism: the images are computed without atomics. RGB calls the ``direct`` integrator's
``sample()`` on ``spp`` jittered rays per pixel (jitter and light sampling from a
``multijitter`` sampler seeded with the sample's render seed) and sums each pixel's samples
with a block reduction over adjacent lanes; Mitsuba's film would accumulate with atomics in
thread order (last-bit differences). Mask, parts, depth and normals come from one ray through each
pixel centre. So a sample's files are byte-identical whatever the worker or thread count.

Outputs (:class:`Rendered`), images (H, W) row-major, pixel (u, v) = ``img[v, u]``:

- ``rgb`` (H, W, 3) float32 linear RGB: the body (diffuse, skin albedo; eyeballs
  light grey) under the sample's lights, anti-aliased over the background through the
  per-pixel coverage ``alpha`` (fraction of the pixel's rays that hit the body).
- ``mask`` (H, W) bool: the pixel-centre ray hits the body.
- ``parts`` (H, W) int64: part id of the hit (``model.part_names``), -1 for background —
  the argmax of the barycentric weights of the hit triangle's corner labels, as
  :func:`ghum_dr.scenes.render_part_labels`.
- ``depth`` (H, W) float32: z of the hit in the OpenCV camera frame (metres along the
  optical axis, not the ray length); 0 for background.
- ``normals`` (H, W, 3) float32: the interpolated (shading) surface normal of the hit,
  outward, unit, in OpenCV camera axes (x right, y down, z forward: surfaces facing the
  camera have z < 0); 0 for background.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ghum_dr import backend  # noqa: F401  (libLLVM + variant before mitsuba)
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

from ghum_dr.scenes.body import VERTEX_COLOR, body_mesh, check_mesh, to_jit  # noqa: E402
from ghum_dr.scenes.render import srgb_to_linear  # noqa: E402

ENVMAP_SHAPE = (32, 64)   # rows (polar angle), columns (azimuth) of the procedural sky
EYE_ALBEDO = (0.75, 0.72, 0.70)
SUN_WIDTH_DEG = 10.0      # angular radius of the sun's Gaussian lobe


@dataclass
class Rendered:
    """The images of one sample (see the module docstring for each array)."""

    rgb: np.ndarray
    alpha: np.ndarray
    mask: np.ndarray
    parts: np.ndarray
    depth: np.ndarray
    normals: np.ndarray


def _opaque(value) -> "mi.Float":
    return dr.opaque(mi.Float, float(value))


def camera_values(camera) -> tuple:
    """Opaque Dr.Jit values of a camera for :func:`camera_rays`: (M (3x3 nested list),
    centre (3,)) with M = R^T K^-1 (K^-1 in closed form: K is upper triangular)."""
    fx, s, cx, fy, cy = camera.K[0, 0], camera.K[0, 1], camera.K[0, 2], camera.K[1, 1], camera.K[1, 2]
    k_inv = np.array([[1.0 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)],
                      [0.0, 1.0 / fy, -cy / fy], [0.0, 0.0, 1.0]])
    M = camera.R.T @ k_inv
    return [[_opaque(x) for x in row] for row in M], [_opaque(x) for x in camera.center]


def camera_rays(values, px, py) -> "mi.Ray3f":
    """World rays through continuous pixel coordinates ``px``, ``py`` (``mi.Float``) of an
    OpenCV camera given by :func:`camera_values`: direction ~ R^T K^-1 [u, v, 1]. The
    camera's numbers enter as opaque values, so new cameras reuse the compiled kernels."""
    M, centre = values
    d = [M[i][0] * px + M[i][1] * py + M[i][2] for i in range(3)]
    return mi.Ray3f(mi.Point3f(*centre), dr.normalize(mi.Vector3f(*d)))


# ---------------------------------------------------------------------------- lights
def envmap_directions(shape=ENVMAP_SHAPE) -> np.ndarray:
    """(rows, cols, 3) unit world directions of the texel centres of a Mitsuba ``envmap``
    (latitude-longitude, +Y up): phi = 2 pi u, theta = pi v,
    d = (sin phi sin theta, cos theta, -cos phi sin theta)."""
    rows, cols = shape
    theta = np.pi * (np.arange(rows) + 0.5) / rows
    phi = 2.0 * np.pi * (np.arange(cols) + 0.5) / cols
    t, p = np.meshgrid(theta, phi, indexing="ij")
    return np.stack([np.sin(p) * np.sin(t), np.cos(t), -np.cos(p) * np.sin(t)], axis=-1)


def sky_radiance(lighting: dict, shape=ENVMAP_SHAPE) -> np.ndarray:
    """(rows, cols, 3) float32 linear radiance of the procedural sky of an ``environment``
    lighting dict: horizon-to-zenith gradient above, ground colour below (blended across
    the horizon), plus a Gaussian sun lobe; times ``intensity``."""
    d = envmap_directions(shape)
    up = d[..., 1:2]
    zenith, horizon, ground = (np.asarray(lighting[k], np.float64) for k in ("zenith", "horizon", "ground"))
    sky = horizon + (zenith - horizon) * np.clip(up, 0.0, 1.0) ** 0.5
    blend = np.clip(up * 8.0 + 0.5, 0.0, 1.0)  # soft horizon
    radiance = blend * sky + (1.0 - blend) * ground
    sun = np.asarray(lighting["sun_direction"], np.float64)
    cos_angle = np.clip(d @ (sun / np.linalg.norm(sun)), -1.0, 1.0)
    lobe = np.exp(-(np.arccos(cos_angle) / math.radians(SUN_WIDTH_DEG)) ** 2)
    radiance = radiance + lighting["sun_strength"] * lobe[..., None] * np.array([1.0, 0.95, 0.85])
    return np.ascontiguousarray(radiance * lighting["intensity"], dtype=np.float32)


def _rectangle_transform(light: dict) -> "mi.ScalarTransform4f":
    half = 0.5 * float(light["size"])
    position, target = (np.asarray(light[k], np.float64) for k in ("position", "target"))
    view = target - position
    up = (0.0, 0.0, 1.0) if abs(view[1]) > 0.99 * np.linalg.norm(view) else (0.0, 1.0, 0.0)
    look = mi.ScalarTransform4f().look_at(origin=position.tolist(), target=target.tolist(), up=up)
    return look @ mi.ScalarTransform4f().scale([half, half, 1.0])


def vertex_normals(vertices, faces) -> np.ndarray:
    """(V, 3) float32 unit vertex normals: area-weighted sums of the face normals (faces
    counter-clockwise seen from outside), accumulated in a fixed order (deterministic)."""
    v = np.asarray(vertices, np.float64)
    face_normals = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    ids = np.asarray(faces, np.int64).T.ravel()
    weights = np.tile(face_normals, (3, 1))
    normals = np.stack([np.bincount(ids, weights[:, c], minlength=len(v)) for c in range(3)], axis=1)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return (normals / np.maximum(length, 1e-20)).astype(np.float32)


# ---------------------------------------------------------------------------- renderer
class SynthRenderer:
    """Renders samples of one model topology at one image size (see the module docstring).

    model: the :class:`~ghum_dr.model_drjit.GhumModel`; width, height: pixels; spp: RGB
    samples per pixel. Scenes are built on first use of each lighting kind (area scenes per
    light count) and reused.
    """

    def __init__(self, model, width: int, height: int, spp: int = 8):
        self.model = model
        self.width, self.height, self.spp = int(width), int(height), int(spp)
        self.faces = np.asarray(model.faces, np.int64)
        self.labels = np.asarray(model.part_labels, np.int64)
        self.n_parts = len(model.part_names)
        eyes = np.zeros(model.n_vertices, bool)
        for joint in ("eye_l", "eye_r"):
            if joint in model.skeleton.names:
                eyes[model.vertices_of(joint)] = True
        self._eyes = eyes
        self._scenes = {}
        # multi-jittered samples: measured at 8 spp, half the pixel noise of independent ones
        # (about what independent sampling gives at 32 spp) at the same cost
        self._sampler = mi.load_dict({"type": "multijitter", "sample_count": self.spp})
        n = self.width * self.height
        pix = dr.arange(mi.UInt32, n)
        self._centre_px = mi.Float(pix % self.width) + 0.5
        self._centre_py = mi.Float(pix // self.width) + 0.5
        dr.eval(self._centre_px, self._centre_py)

    # -- scenes -------------------------------------------------------------------------
    def _scene(self, lighting: dict):
        """(scene, params, fresh): fresh is True the first time a scene is used."""
        key = (lighting["kind"], len(lighting.get("lights", ())))
        fresh = key not in self._scenes
        if fresh:
            self._scenes[key] = self._build_scene(lighting)
        return (*self._scenes[key], fresh)

    def _build_scene(self, lighting: dict):
        v = self.model.rest_vertices.astype(np.float32)
        v, f = check_mesh(v, self.faces)
        mesh = body_mesh(v, f, vertex_colors=np.full((len(v), 3), 0.5, np.float32),
                         bsdf={"type": "twosided", "material": {
                             "type": "diffuse",
                             "reflectance": {"type": "mesh_attribute", "name": VERTEX_COLOR}}})
        spec = {"type": "scene", "integrator": {"type": "direct", "hide_emitters": True},
                "body": mesh}
        if lighting["kind"] == "environment":
            spec["sky"] = {"type": "envmap", "bitmap": mi.Bitmap(sky_radiance(lighting))}
        else:
            for k, _ in enumerate(lighting["lights"]):
                spec[f"area{k}"] = {"type": "rectangle", "emitter": {
                    "type": "area", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}}
            spec["fill"] = {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}
        scene = mi.load_dict(spec)
        return scene, mi.traverse(scene)

    def _update(self, sample):
        scene, params, fresh = self._scene(sample.lighting)
        # Measured: the first render after a scene's first update differs from later renders
        # of the same values in a few pixels (by up to 2/255), the second update on is stable
        # and history-free. A new scene is therefore updated twice.
        for _ in range(2 if fresh else 1):
            self._write(params, sample)
        return scene

    def _write(self, params, sample):
        v = np.ascontiguousarray(sample.vertices, np.float32)
        params["body.vertex_positions"] = to_jit(v)
        # given normals stop Mitsuba's own recomputation, which accumulates with atomics
        params["body.vertex_normals"] = to_jit(vertex_normals(v, self.faces))
        colors = np.empty((len(v), 3), np.float32)
        colors[:] = sample.skin
        colors[self._eyes] = EYE_ALBEDO
        params[f"body.{VERTEX_COLOR}"] = to_jit(colors)
        lighting = sample.lighting
        if lighting["kind"] == "environment":
            sky = sky_radiance(lighting)
            channels = params["sky.data"].shape[-1]
            if channels == 4:
                sky = np.concatenate([sky, np.ones((*sky.shape[:2], 1), np.float32)], axis=-1)
            params["sky.data"] = mi.TensorXf(to_jit(sky), sky.shape)
        else:
            for k, light in enumerate(lighting["lights"]):
                matrix = np.array(_rectangle_transform(light).matrix, np.float64)
                params[f"area{k}.to_world"] = mi.Transform4f(  # opaque: no recompilation
                    mi.Matrix4f(*(_opaque(x) for x in matrix.ravel())))
                params[f"area{k}.emitter.radiance.value"] = mi.Color3f(
                    *(_opaque(x) for x in light["radiance"]))
            params["fill.radiance.value"] = mi.Color3f(*(_opaque(lighting["fill"]) for _ in range(3)))
        params.update()

    # -- rendering ------------------------------------------------------------------------
    def render(self, sample, background: np.ndarray) -> Rendered:
        """All images of ``sample`` (a :class:`~ghum_dr.synth.sample.Sample`) over
        ``background`` (H, W, 3) float linear RGB."""
        cam = sample.camera
        if (cam.width, cam.height) != (self.width, self.height):
            raise ValueError(f"camera is {cam.width}x{cam.height}, renderer {self.width}x{self.height}.")
        scene = self._update(sample)
        rgb, alpha = self._shade(scene, cam, sample.render_seed)
        rgb = rgb + (1.0 - alpha[..., None]) * np.asarray(background, np.float32)
        mask, parts, depth, normals = self._geometry(scene, cam)
        return Rendered(np.ascontiguousarray(rgb, np.float32), alpha, mask, parts, depth, normals)

    def _shade(self, scene, cam, seed):
        h, w, spp = self.height, self.width, self.spp
        n = h * w * spp
        sampler = self._sampler
        sampler.seed(dr.opaque(mi.UInt32, int(seed)), n)
        pix = dr.arange(mi.UInt32, n) // spp  # pixel-major: a pixel's spp samples are adjacent
        jitter = sampler.next_2d()
        ray = camera_rays(camera_values(cam), mi.Float(pix % w) + jitter.x, mi.Float(pix // w) + jitter.y)
        radiance, valid, _ = scene.integrator().sample(scene, sampler, ray, None, True)
        hit = dr.select(valid, mi.Float(1.0), mi.Float(0.0))
        # per-pixel sums over adjacent lanes (a block reduction, no atomics): deterministic to
        # the last bit, whatever the thread count
        sums = [dr.block_sum(radiance[c], spp) for c in range(3)] + [dr.block_sum(hit, spp)]
        dr.eval(sums)
        scale = np.float32(1.0 / spp)
        rgb = np.stack([x.numpy() for x in sums[:3]], axis=-1) * scale
        return rgb.reshape(h, w, 3), (sums[3].numpy() * scale).reshape(h, w)

    def _geometry(self, scene, cam):
        h, w = self.height, self.width
        ray = camera_rays(camera_values(cam), self._centre_px, self._centre_py)
        pi = scene.ray_intersect_preliminary(ray)
        si = pi.compute_surface_interaction(ray)
        forward = cam.R[2]
        z = pi.t * dr.dot(ray.d, mi.Vector3f(*(_opaque(x) for x in forward)))
        n_world = si.sh_frame.n
        dr.eval(pi.prim_index, pi.prim_uv, z, n_world)
        hit = pi.is_valid().numpy().astype(bool)
        tri = pi.prim_index.numpy().astype(np.int64)
        b1, b2 = pi.prim_uv.x.numpy().astype(np.float64), pi.prim_uv.y.numpy().astype(np.float64)
        parts = np.full(h * w, -1, np.int64)
        corners = self.labels[self.faces[tri[hit]]]                  # (N, 3)
        bary = np.stack([1.0 - b1[hit] - b2[hit], b1[hit], b2[hit]], axis=1)
        weight = np.zeros((hit.sum(), self.n_parts))
        np.add.at(weight, (np.arange(hit.sum())[:, None].repeat(3, 1), corners), bary)
        parts[hit] = weight.argmax(axis=1)
        depth = np.where(hit, z.numpy(), 0.0).astype(np.float32)
        normal = np.stack([n_world[c].numpy() for c in range(3)], axis=-1).astype(np.float64)
        normal = normal @ cam.R.T
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        normal[~hit] = 0.0
        return (hit.reshape(h, w), parts.reshape(h, w), depth.reshape(h, w),
                normal.astype(np.float32).reshape(h, w, 3))


# ---------------------------------------------------------------------------- backgrounds
def background_image(spec: dict, width: int, height: int, folder="") -> np.ndarray:
    """(H, W, 3) float32 linear RGB background of a background dict
    (:func:`ghum_dr.synth.sample.draw_background`)."""
    import cv2

    kind = spec["kind"]
    if kind == "solid":
        return np.broadcast_to(np.asarray(spec["color"], np.float32), (height, width, 3)).copy()
    if kind == "noise":
        rng = np.random.default_rng(int(spec["seed"]))
        cells_x = max(1, int(spec["cells"]))
        cells_y = max(1, round(cells_x * height / width))
        grid = rng.uniform(0.03, 0.6, (cells_y + 1, cells_x + 1, 3)).astype(np.float32)
        return np.clip(cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC), 0.0, 1.0)
    if kind == "images":
        from pathlib import Path

        path = Path(folder) / spec["image"]
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"cannot read background image {path}.")
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        ih, iw = image.shape[:2]
        x0, y0, x1, y1 = spec["crop"]
        # the crop of the target aspect ratio: its width is a fraction of the largest one
        side = min(iw / width, ih / height) * (x1 - x0)
        cw, ch = max(1, int(side * width)), max(1, int(side * height))
        left = int(x0 / max(1e-9, 1.0 - (x1 - x0)) * (iw - cw)) if x1 - x0 < 1 else 0
        top = int(y0 / max(1e-9, 1.0 - (y1 - y0)) * (ih - ch)) if y1 - y0 < 1 else 0
        left, top = min(max(left, 0), iw - cw), min(max(top, 0), ih - ch)
        crop = image[top:top + ch, left:left + cw]
        if spec["flip"]:
            crop = crop[:, ::-1]
        crop = cv2.resize(np.ascontiguousarray(crop), (width, height), interpolation=cv2.INTER_AREA)
        return srgb_to_linear(crop.astype(np.float64) / 255.0).astype(np.float32)
    raise ValueError(f"unknown background kind {kind!r}.")
