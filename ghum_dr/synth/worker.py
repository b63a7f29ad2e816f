"""One worker's state (model, renderer, pose source) and the files of one sample.

:class:`SampleWorker` is what every backend runs — in-process, in each process of a pool and
in each Ray actor: built once (model load, scene build, first-call JIT), then
:meth:`SampleWorker.files` for any index returns that sample's files as bytes, which the
driver writes. Workers never write into the dataset themselves, so a Ray cluster needs no
shared file system, and resuming only has to trust the driver's atomic writes.
"""
from __future__ import annotations

import numpy as np

from ghum_dr.io import npz_bytes
from ghum_dr.synth import writer
from ghum_dr.synth.config import SynthConfig
from ghum_dr.synth.render import SynthRenderer, background_image
from ghum_dr.synth.sample import draw_sample



class SampleWorker:
    """Renders samples of one dataset (``config``, ``seed``).

    threads: Dr.Jit worker threads for this worker (None keeps Dr.Jit's default; a pool of
    K processes on C cores uses C // K each). Outputs do not depend on it.
    """

    def __init__(self, config: SynthConfig, seed: int, threads: int | None = None):
        import drjit as dr

        import ghum_dr
        from ghum_dr.synth.poses import pose_source

        if threads is not None:
            dr.set_thread_count(max(1, int(threads)))
        self.config, self.seed = config, int(seed)
        self.model = ghum_dr.load(config.model)
        self.poses = pose_source(config, self.model)
        self.renderer = SynthRenderer(self.model, config.width, config.height, config.spp)
        self.palette = writer.part_palette(len(self.model.part_names))

    def sample(self, index: int):
        """The :class:`~ghum_dr.synth.sample.Sample` of ``index`` (no rendering)."""
        return draw_sample(self.model, self.config, self.seed, index, self.poses)

    def files(self, index: int) -> dict:
        """Relative path -> bytes of every file of sample ``index`` (see :mod:`writer`)."""
        from ghum_dr.scenes.render import to_srgb_uint8

        sample = self.sample(index)
        c = self.config
        background = background_image(sample.background, c.width, c.height, c.background.folder)
        images = self.renderer.render(sample, background)
        names = writer.sample_files(index)
        files = {
            names["rgb"]: writer.png_bytes(to_srgb_uint8(images.rgb)),
            names["mask"]: writer.png_bytes(images.mask.astype(np.uint8) * 255),
            names["parts"]: writer.indexed_png_bytes(images.parts, self.palette),
            names["depth"]: writer.exr_bytes({"Z": images.depth}),
            names["normals"]: writer.exr_bytes({"RGB": images.normals}),
            names["cameras"]: writer.json_bytes(camera_json(sample.camera)),
            names["params"]: npz_bytes(sample.params.file_arrays(self.model.name)),
        }
        kp2d, kp3d = keypoint_json(self.model, sample, images.depth)
        files[names["keypoints"]] = writer.json_bytes(kp2d)
        files[names["keypoints3d"]] = writer.json_bytes(kp3d)
        meta = {
            "format": writer.FORMAT, "index": int(index), "seed": self.seed,
            "lighting": sample.lighting, "background": sample.background, "skin": sample.skin,
            "render_seed": sample.render_seed, "pose_source": c.pose.source,
            "params": {k: v.tolist() for k, v in sample.params.file_arrays(self.model.name).items()
                       if v.dtype.kind == "f"},
            "coverage": float(images.mask.mean()),
            "files": {rel: {"bytes": len(data), "sha256": writer.sha256(data)}
                      for rel, data in sorted(files.items())},
        }
        files[names["meta"]] = writer.json_bytes(meta)
        return files


def camera_json(camera) -> dict:
    """``ghum_dr.cameras/1`` document of one camera (OpenCV K, R, t)."""
    from ghum_dr.fit.inputs import CAMERAS_FORMAT

    return {"format": CAMERAS_FORMAT, "cameras": [{
        "name": "view0", "K": camera.K.tolist(), "R": camera.R.tolist(), "t": camera.t.tolist(),
        "width": camera.width, "height": camera.height}]}


def keypoint_json(model, sample, depth=None) -> tuple[dict, dict]:
    """(2D ``ghum_dr.keypoints/1``, 3D ``ghum_dr.keypoints3d/1``) documents of a sample.

    2D: every set of :data:`ghum_dr.keypoints.SET_NAMES`, in the detector conventions the
    fitting reads (``mediapipe_face`` as the 478 FaceMesh slots with the model's 15 points
    filled in and confidence 0 elsewhere). Confidence 1 when the point lies in front of the
    camera and inside the image, else 0 (occlusion does not change it).
    3D: the model's points of each set (its own names), world and camera frame, metres, and,
    given the depth map (H, W), ``visible``: inside the image and not hidden by the body —
    :func:`visible_keypoints`.
    """
    from ghum_dr.fit.inputs import KEYPOINTS_FORMAT, KEYPOINT_SETS
    from ghum_dr.keypoints import SET_NAMES, keypoint_set, keypoints_numpy

    cam = sample.camera
    sets2d, sets3d = {}, {}
    for name in SET_NAMES:
        world = keypoints_numpy(model, (sample.vertices[None], sample.joints[None]), name)[0]
        local = cam.to_camera(world)
        uv = cam.project(world)
        inside = ((local[:, 2] > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width)
                  & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height))
        uv = np.where(local[:, 2:3] > 1e-6, uv, 0.0)
        kset = keypoint_set(name)
        sets3d[name] = {"names": list(kset.names), "world": world.tolist(),
                        "camera": local.tolist(), "kinds": list(kset.kinds)}
        if depth is not None:
            sets3d[name]["visible"] = visible_keypoints(uv, local[:, 2], inside, kset.kinds, depth).tolist()
        if name == "mediapipe_face":
            slots = len(KEYPOINT_SETS[name])
            points, conf = np.zeros((slots, 2)), np.zeros(slots)
            points[kset.mediapipe_index] = uv
            conf[kset.mediapipe_index] = inside
            sets3d[name]["mediapipe_index"] = kset.mediapipe_index.tolist()
        else:
            points, conf = uv, inside.astype(np.float64)
        sets2d[name] = {"points": points.tolist(), "confidence": conf.tolist()}
    size = [cam.width, cam.height]
    return ({"format": KEYPOINTS_FORMAT, "image_size": size, "sets": sets2d},
            {"format": writer.KEYPOINTS3D_FORMAT, "image_size": size, "sets": sets3d})


#: How far behind the visible surface a keypoint may lie and still count as visible, metres:
#: surface points lie on the surface; joint centres lie inside the body, up to about half a
#: limb's (or the torso's) thickness below it.
VISIBILITY_TOLERANCE = {"surface": 0.02, "joint": 0.15}


def visible_keypoints(uv, z, inside, kinds, depth) -> np.ndarray:
    """(K,) bool: keypoints inside the image whose camera depth ``z`` is at most the
    tolerance (:data:`VISIBILITY_TOLERANCE`, by kind) behind the depth map at their pixel
    (background pixels hide nothing). A heuristic for joints, exact up to the tolerance for
    surface points."""
    h, w = depth.shape
    u = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, h - 1)
    surface = depth[v, u]
    tolerance = np.array([VISIBILITY_TOLERANCE[k] for k in kinds])
    return inside & ((surface == 0) | (z <= surface + tolerance))
