"""Analysis-by-synthesis fitting of GHUM / GHUML to images: silhouettes, part labels, 2D keypoints.

``fit(model, targets, config) -> FitResult`` estimates one set of parameters
alpha = (theta, translation, beta_b, beta_f) seen by N >= 1 calibrated cameras (one
:class:`FitTargets` per view). The objective is a weighted sum (weights in :class:`FitConfig`)::

    E = w_sil  mean_v silhouette_loss(render_v(alpha), mask_v)
      + w_part mean_v part_loss(part_render_v(alpha), labels_v)
      + w_kp   mean_v sum_s w_s keypoint_loss(project_v(K_s(alpha)), target_vs, conf_vs, sigma)
      + w_lim  joint_limit_penalty(theta) + w_prior prior.nll(theta)
      + w_beta latent_norm(beta_b) + w_expr latent_norm(beta_f)

All terms are Dr.Jit expressions: the renders are Mitsuba ``prb_projective`` silhouettes
(edge gradients), the model is the frozen Dr.Jit forward, and one ``dr.backward`` gives the
gradient of E with respect to the free variables, which scipy's L-BFGS-B (box constraints =
the anatomical joint limits) or a projected Adam step consume.

Multi-start and stages (the GHUM paper's "initialise at 6 kinematic configurations and
optimise alpha under anatomical joint angle limits"). For each initial configuration
(:data:`INITS`, orientations relative to the first camera):

- ``rest``       the rest A-pose, facing the camera;
- ``back``       the rest pose rotated 180 deg about the vertical (person facing away);
- ``arms_down``  shoulders adducted 40 deg (arms along the body);
- ``arms_up``    shoulders abducted 100 deg (arms raised above the head);
- ``turn_left``  the rest pose turned 35 deg to the body's left about the vertical;
- ``turn_right`` the same turned 35 deg to the body's right,

the root translation is first estimated from the targets (several calibrated views:
the least-squares intersection of the rays through the torso keypoint centroid (or mask
centroid); one view: the same ray at the depth where the model's torso keypoints (or its
height, from the mask's box) have the observed pixel size, z = f * size_m / size_px; every
camera must then see the placed body, else :class:`InputError`), then:

1. ``global``: root rotation + translation, from torso keypoints (silhouette if there are
   no keypoints);
2. ``body``: the 60 body DOFs + translation, from all keypoints + pose prior (silhouette
   if there are no keypoints);
3. ``shape``: body + hands (when hand keypoints are given, or ``fit_hands=True``) + face
   DOFs and expression (when face keypoints are given, or ``fit_face=True``) + body shape
   beta_b, from keypoints + priors (skipped without keypoints);

these stages need no render when keypoints exist (milliseconds per evaluation). All inits
are then scored with the full objective (renders included), the ``config.top_k`` best go on
to

4. ``full``: the variables of ``shape`` with every term (silhouette, parts, keypoints,
   priors),

and the result is the init with the lowest final objective. The root rotation is
optimised as a rotation vector about the current orientation (converted to the model's
XYZ Euler angles inside the Dr.Jit graph) so that the pelvis' Euler gimbal lock (body
turned 90 deg) does not stall the optimiser; it is unbounded, as is the translation.
Shape latents are boxed to +-``config.beta_bound``; joint angles to the skeleton's limits
(L-BFGS-B bounds, or Adam steps projected onto the box).

Optimisers: ``"lbfgsb"`` (default) runs scipy's L-BFGS-B on variables scaled per kind
(``lbfgsb_scale``: 0.1 rad, 0.1 m, 0.5 latent units = 1) with the render seed fixed per
stage (a deterministic objective for the line search); ``"adam"`` is projected Adam with
per-kind step sizes and a new render seed per step; ``"auto"`` uses L-BFGS-B for render-free
stages and Adam for render stages. ``benchmarks/bench_fit.py`` compares them.

Units: renders use a reduced resolution (``config.render_size``: the longest image side,
cameras scaled with it, masks area-averaged, label images sampled at pixel centres); the
silhouette / part losses are means over pixels, and keypoint terms measure positions in
percent of the image's longest side (:data:`KEYPOINT_UNIT`), so the weights do not depend
on the input or render resolution. Keypoint errors and IoUs in the report are in the input
images' pixels.

Determinism: the same ``config.seed`` gives the same result up to the float-atomic order
of Dr.Jit's parallel reductions (film accumulation, gradient scatter-adds), which the
optimiser amplifies to ~1e-4 rad over a fit.
"""
from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from ghum_dr import backend  # noqa: F401  (libLLVM + variant before drjit / mitsuba)
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

from ghum_dr.fit.inputs import InputError, check_camera_sees  # noqa: E402
from ghum_dr.kinematics import axis_rotation  # noqa: E402
from ghum_dr.model_drjit import Params  # noqa: E402
from ghum_dr.scenes.camera import Camera, project_dr  # noqa: E402

REPORT_FORMAT = "ghum_dr.fit_report/1"
PARAMS_JSON_FORMAT = "ghum_dr.params_json/1"

#: The six initial kinematic configurations (see the module docstring).
INITS = ("rest", "back", "arms_down", "arms_up", "turn_left", "turn_right")
_INIT_YAW_DEG = {"rest": 0.0, "back": 180.0, "arms_down": 0.0, "arms_up": 0.0,
                 "turn_left": 35.0, "turn_right": -35.0}
_INIT_SHOULDER_Y_DEG = {"arms_down": -40.0, "arms_up": 100.0}  # left side; right is mirrored

#: Built-in keypoint sets computed from the model's own joints (no surface keypoints).
BUILTIN_SETS = ("ghum_joints", "ghum_body")
#: Torso keypoints (by name) used for the global stage, per set.
_TORSO_NAMES = {
    "mediapipe_pose": ("left_shoulder", "right_shoulder", "left_hip", "right_hip"),
    "coco17": ("left_shoulder", "right_shoulder", "left_hip", "right_hip"),
    "coco_wholebody": ("left_shoulder", "right_shoulder", "left_hip", "right_hip"),
    "ghum_joints": ("pelvis", "hip_l", "hip_r", "shoulder_l", "shoulder_r", "spine_thoracic_upper",
                    "neck_lower"),
    "ghum_body": ("pelvis", "hip_l", "hip_r", "shoulder_l", "shoulder_r", "spine_thoracic_upper",
                  "neck_lower"),
}
_HAND_SETS = {"mediapipe_hand_l": "hand_l", "mediapipe_hand_r": "hand_r"}
_FACE_SETS = ("mediapipe_face",)

STAGES = ("global", "body", "shape", "full")
#: Keypoint terms measure positions in percent of the image's longest side (so 1 unit =
#: 1.28 px at 128 px, 5.12 px at 512 px): the weights do not depend on any resolution.
KEYPOINT_UNIT = 100.0
OPTIMIZERS = ("lbfgsb", "adam", "auto")
#: Box on the flow latents in latent-space fitting (standard-normal units).
LATENT_BOUND = 6.0
_RENDER_TERMS = ("silhouette", "parts")
TERMS = ("silhouette", "parts", "keypoints", "joint_limits", "pose_prior", "latent", "expression")
#: Names FitConfig.pose_prior accepts besides a PosePrior object.
POSE_PRIORS = ("gaussian", "flow")
#: Values of FitConfig.pose_latent (None = "staged" for flow priors, angle space otherwise).
POSE_LATENT = (None, "staged", True, False)
#: Stages that optimise in the flow's latent space under pose_latent="staged".
STAGED_LATENT_STAGES = ("full",)


# ============================================================================ public data
@dataclass
class FitTargets:
    """What one view shows: its camera and any of mask, part labels, keypoints, image.

    camera: :class:`ghum_dr.scenes.Camera` (OpenCV K, R, t; width x height = the image's).
    mask: (H, W) person coverage in [0, 1] (bool, uint8 0/255 or float).
    parts: (H, W) int part labels (``model.part_names`` order), -1 = background.
    keypoints: ``{set name: (points (K, 2) pixels, confidence (K,))}`` with the set names of
    :data:`ghum_dr.fit.inputs.KEYPOINT_SETS` (or :data:`BUILTIN_SETS`, the model's joints);
    confidence 0 marks a missing point. image: (H, W, 3) RGB (uint8 sRGB, or float linear)
    for the overlays only. name: the view's name in outputs (default ``view<i>``).
    """

    camera: Camera
    mask: np.ndarray | None = None
    parts: np.ndarray | None = None
    keypoints: dict = field(default_factory=dict)
    image: np.ndarray | None = None
    name: str = ""


@dataclass
class FitConfig:
    """Settings of :func:`fit`. Iteration counts are objective evaluations per stage and init.

    optimizer: ``"lbfgsb"`` (scipy L-BFGS-B, box constraints) or ``"adam"`` (projected Adam).
    render_size: longest side (px) of the fitting renders; spp / spp_grad their samples.
    inits: which of :data:`INITS` to start from; top_k: how many go on to the ``full`` stage.
    w_*: term weights; keypoint_set_weights: per-set factors (default 1); keypoint_sigma:
    the Geman-McClure scale of the keypoint term in percent of the image's longest side
    (the keypoint term's unit, :data:`KEYPOINT_UNIT`). fit_hands / fit_face: None = when hand /
    face keypoints are given. beta_bound: box on the shape / expression latents.
    adam_lr: Adam step sizes per variable kind (rad, m, latent units), decayed
    cosine-wise to ``adam_lr_final`` x. lbfgsb_maxcor: L-BFGS-B memory.
    eval_size: longest side of the final IoU render (None: the input resolution).
    init_params: start from these parameters instead of the six configurations (their
    translation is kept: no estimate). pose_prior: a :class:`ghum_dr.losses.PosePrior`, or
    ``"gaussian"`` (:class:`ghum_dr.losses.GaussianPosePrior` of the model's skeleton, the
    default) or ``"flow"`` (:class:`ghum_dr.losses.FlowPosePrior`, the shipped
    normalizing-flow priors). pose_latent (flow priors only): where the body (48 angles) and
    hand (25 each) angles are optimised in the flow's latent space, theta = f(z), with the
    prior term 0.5 |z|^2 plus the ambient Gaussian of the other angles (face, fixed body
    joints; root excluded), the paper's hybrid. ``"staged"`` (what None means for a flow):
    the ``global`` / ``body`` / ``shape`` stages run in angle space under the Gaussian prior
    (as with ``pose_prior="gaussian"``, same weight), then the init scoring and the ``full``
    stage refine in the latent space, starting from z = f^-1(theta) of those angles;
    True: latent space in every stage; False: angle space with the flow's density
    (:class:`ghum_dr.losses.FlowPosePrior`) in every stage.
    """

    optimizer: str = "lbfgsb"
    render_size: int = 128
    spp: int = 8
    spp_grad: int = 2
    inits: tuple = INITS
    top_k: int = 2
    global_iterations: int = 60
    body_iterations: int = 150
    shape_iterations: int = 100
    full_iterations: int = 60
    w_silhouette: float = 1.0
    w_parts: float = 1.0
    w_keypoints: float = 1e-2
    w_joint_limits: float = 10.0
    w_pose_prior: float = 1e-4
    w_latent: float = 1e-5
    w_expression: float = 1e-5
    keypoint_set_weights: dict = field(default_factory=dict)
    keypoint_sigma: float = 20.0
    fit_hands: bool | None = None
    fit_face: bool | None = None
    fit_shape: bool = True
    beta_bound: float = 5.0
    adam_lr: dict = field(default_factory=lambda: {"rotation": 0.03, "translation": 0.03,
                                                   "latent": 0.1})
    adam_lr_final: float = 0.1
    lbfgsb_maxcor: int = 20
    lbfgsb_scale: dict = field(default_factory=lambda: {"rotation": 0.1, "translation": 0.1,
                                                        "latent": 0.5})
    eval_size: int | None = None
    eval_spp: int = 32
    seed: int = 0
    progress: bool = True
    init_params: Params | None = None
    pose_prior: object | None = None
    pose_latent: bool | str | None = None

    def validate(self) -> "FitConfig":
        if self.optimizer not in OPTIMIZERS:
            raise InputError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}.")
        for name in ("render_size", "spp", "spp_grad", "top_k", "eval_spp"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"FitConfig.{name} must be >= 1, got {getattr(self, name)!r}.")
        if int(self.render_size) < 16:
            raise InputError(f"render_size must be >= 16 px, got {self.render_size}.")
        for name in ("global_iterations", "body_iterations", "shape_iterations", "full_iterations"):
            if int(getattr(self, name)) < 0:
                raise InputError(f"FitConfig.{name} must be >= 0, got {getattr(self, name)!r}.")
        bad = [i for i in self.inits if i not in INITS]
        if bad or not self.inits:
            raise InputError(f"inits must be a non-empty subset of {INITS}, got {self.inits!r}.")
        for name in ("w_silhouette", "w_parts", "w_keypoints", "w_joint_limits", "w_pose_prior",
                     "w_latent", "w_expression", "keypoint_sigma", "beta_bound"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"FitConfig.{name} must be finite and >= 0, got {value!r}.")
        if self.keypoint_sigma <= 0:
            raise InputError("keypoint_sigma must be > 0.")
        if isinstance(self.pose_prior, str) and self.pose_prior not in POSE_PRIORS:
            raise InputError(f"pose_prior must be one of {POSE_PRIORS} or a PosePrior, got "
                             f"{self.pose_prior!r}.")
        if self.pose_prior is not None and not isinstance(self.pose_prior, str) \
                and not callable(getattr(self.pose_prior, "nll", None)):
            raise InputError("pose_prior must have an nll(theta) method (ghum_dr.losses.PosePrior).")
        if self.pose_latent not in POSE_LATENT:
            raise InputError(f"pose_latent must be one of {POSE_LATENT}, got {self.pose_latent!r}.")
        return self


@dataclass
class FitResult:
    """The outcome of :func:`fit`; :meth:`save` writes it, :meth:`report` summarises it.

    params: numpy :class:`Params` (batch 1). vertices (V, 3) / joints (J, 3): the posed
    model. init: the chosen initial configuration. losses / weighted_losses: final value of
    every term (unweighted / times its weight) and ``total``. iou: silhouette IoU per view
    (render and mask thresholded at 0.5, at the input resolution or ``eval_size``; None
    without a mask); soft_iou: the same without thresholds (``ghum_dr.losses.soft_iou``:
    partial edge pixels count against it, ~0.93 for a perfect fit at 128 px). keypoint_error_px:
    per view ``{set: {"mean", "median", "max", "count"}}`` in input pixels (confidence > 0
    points). history: one record per objective evaluation ``{"init", "stage", "eval",
    "total", <terms>}``. init_scores: per init, the objective after ``body`` and, for the
    refined ones, after ``full``. timings: seconds.
    """

    params: Params
    model_name: str
    vertices: np.ndarray
    joints: np.ndarray
    faces: np.ndarray
    init: str
    losses: dict
    weighted_losses: dict
    iou: list
    keypoint_error_px: list
    history: list
    init_scores: dict
    timings: dict
    config: FitConfig
    view_names: list
    soft_iou: list = field(default_factory=list)
    targets: list = field(repr=False, default_factory=list)
    projected_keypoints: list = field(repr=False, default_factory=list)
    view_keypoints: list = field(repr=False, default_factory=list)
    notes: list = field(default_factory=list)
    stages: list = field(default_factory=list)

    # ------------------------------------------------------------------ report
    def report(self) -> dict:
        """The JSON report (also ``report.json`` from :meth:`save`)."""
        cfg = {k: (v if not isinstance(v, tuple) else list(v))
               for k, v in dataclasses.asdict(_config_for_report(self.config)).items()}
        return {
            "format": REPORT_FORMAT,
            "model": self.model_name,
            "views": list(self.view_names),
            "chosen_init": self.init,
            "losses": _floats(self.losses),
            "weighted_losses": _floats(self.weighted_losses),
            "silhouette_iou": {n: (None if v is None else float(v))
                               for n, v in zip(self.view_names, self.iou)},
            "silhouette_soft_iou": {n: (None if v is None else float(v))
                                    for n, v in zip(self.view_names, self.soft_iou)},
            "keypoint_error_px": {n: e for n, e in zip(self.view_names, self.keypoint_error_px)},
            "init_scores": self.init_scores,
            "timings_s": _floats(self.timings),
            "evaluations": len(self.history),
            "stages": self.stages,
            "limit_violations_deg": _violations(self.params),
            "config": cfg,
            "notes": list(self.notes),
        }

    def save(self, out_dir, overlays: bool = True, prefix: str = "fit") -> dict:
        """Write the outputs into ``out_dir``; returns ``{kind: path}``.

        ``<prefix>_params.npz`` (:meth:`Params.save`), ``<prefix>_params.json``,
        ``<prefix>_mesh.ply``, ``<prefix>_overlay_<view>.png`` (mesh over the image, target
        keypoints green, model keypoints red, joined by yellow lines), ``<prefix>_loss.png``
        (loss curves) and ``<prefix>_report.json``. Every file is written atomically, and
        everything is rendered in memory first, so a failure writes nothing.
        """
        from ghum_dr.io import atomic_path, commit

        out_dir = os.fspath(out_dir)
        if os.path.exists(out_dir) and not os.path.isdir(out_dir):
            raise InputError(f"output path {out_dir} exists and is not a folder.")
        pngs = {}
        if overlays:
            for i, name in enumerate(self.view_names):
                pngs[f"overlay_{name}"] = _encode_png(self.overlay(i))
        pngs["loss"] = _loss_plot_png(self.history, self.init)
        report = json.dumps(_json_safe(self.report()), indent=1, allow_nan=False)
        params_json = json.dumps(_json_safe(_params_json(self.params, self.model_name)), indent=1,
                                 allow_nan=False)
        os.makedirs(out_dir, exist_ok=True)
        paths = {}

        def write_bytes(key, filename, data: bytes):
            final, tmp = atomic_path(os.path.join(out_dir, filename))
            try:
                with open(tmp, "wb") as fh:
                    fh.write(data)
                paths[key] = commit(tmp, final)
            finally:
                if tmp.exists():
                    tmp.unlink()

        paths["params"] = self.params.save(os.path.join(out_dir, f"{prefix}_params.npz"),
                                           model=self.model_name)
        write_bytes("params_json", f"{prefix}_params.json", params_json.encode())
        from ghum_dr.io import write_mesh

        paths["mesh"] = write_mesh(os.path.join(out_dir, f"{prefix}_mesh.ply"), self.vertices,
                                   self.faces)
        for key, data in pngs.items():
            write_bytes(key, f"{prefix}_{_safe(key)}.png", data)
        write_bytes("report", f"{prefix}_report.json", report.encode())
        return paths

    # ------------------------------------------------------------------ overlays
    def overlay(self, view: int = 0, spp: int = 16, max_size: int = 1024) -> np.ndarray:
        """(H, W, 3) uint8 sRGB: the shaded fitted mesh over view ``view``'s image (or its
        mask, grey) plus keypoints: targets green, the model's red, joined in yellow."""
        import cv2

        from ghum_dr.scenes.render import shaded_scenes, to_srgb_uint8

        t = self.targets[view]
        cam = t.camera
        scale = min(1.0, max_size / max(cam.width, cam.height))
        cam_s = _scaled_camera(cam, scale) if scale < 1.0 else cam
        h, w = cam_s.height, cam_s.width
        if t.image is not None:
            base = _image_to_linear(t.image)
        elif t.mask is not None:
            base = np.repeat((0.15 + 0.5 * _as_mask(t.mask))[..., None], 3, axis=2)
        else:
            base = np.full((cam.height, cam.width, 3), 0.2, np.float32)
        if base.shape[:2] != (h, w):
            base = cv2.resize(base, (w, h), interpolation=cv2.INTER_AREA)
        key, ambient = shaded_scenes(self.vertices, self.faces, cam_s, spp=spp)
        a = np.array(mi.render(key, spp=spp, seed=0), dtype=np.float32)
        b = np.array(mi.render(ambient, spp=spp, seed=1), dtype=np.float32)
        opacity = 0.85  # the film's RGB is premultiplied by its alpha
        alpha = np.clip(a[..., 3:4], 0, 1)
        img = to_srgb_uint8(opacity * (a[..., :3] + b[..., :3]) + (1 - opacity * alpha) * base)
        img = np.ascontiguousarray(img)
        radius = max(1, int(round(max(w, h) / 250)))
        projected = self.projected_keypoints[view] if self.projected_keypoints else {}
        for name, (pts, conf) in self.view_keypoints[view].items():
            if name not in projected:
                continue
            model_pts = projected[name] * scale
            pts = np.asarray(pts, float) * scale
            for p, q, c in zip(pts, model_pts, np.asarray(conf, float)):
                if c <= 0 or not np.all(np.isfinite(q)):
                    continue
                pi, qi = tuple(int(round(x)) for x in p), tuple(int(round(x)) for x in q)
                cv2.line(img, pi, qi, (255, 220, 0), 1, cv2.LINE_AA)
                cv2.circle(img, pi, radius + 1, (0, 200, 0), -1, cv2.LINE_AA)
                cv2.circle(img, qi, radius, (230, 0, 0), -1, cv2.LINE_AA)
        return img


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in str(name))


def _floats(d: dict) -> dict:
    return {k: (float(v) if v is not None else None) for k, v in d.items()}


def _config_for_report(config: FitConfig) -> FitConfig:
    prior = config.pose_prior
    return dataclasses.replace(config, init_params=None,
                               pose_prior=prior if isinstance(prior, str) else getattr(prior, "name", None))


def _violations(params: Params) -> list:
    from ghum_dr.kinematics import load_skeleton

    return [[j, a, round(float(v), 3)] for j, a, v in load_skeleton().violations(params.theta[0])]


def _params_json(params: Params, model_name: str) -> dict:
    from ghum_dr.kinematics import AXES, load_skeleton

    s = load_skeleton()
    p = params.numpy()
    named = {f"{s.names[j]}.{AXES[a]}": float(np.degrees(v))
             for j, a, v in zip(s.dof_joint, s.dof_axis, p.theta[0])}
    return {"format": PARAMS_JSON_FORMAT, "model": model_name, "units": "radians, metres",
            "theta": p.theta[0].tolist(), "translation": p.translation[0].tolist(),
            "beta_b": p.beta_b[0].tolist(), "beta_f": p.beta_f[0].tolist(),
            "theta_degrees_by_dof": named}


def _encode_png(img_uint8) -> bytes:
    import cv2

    arr = np.asarray(img_uint8)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(arr, cv2.COLOR_RGB2BGR) if arr.ndim == 3 else arr)
    if not ok:
        raise OSError("PNG encoding failed.")
    return buf.tobytes()


def _loss_plot_png(history: list, chosen: str) -> bytes:
    """Loss curves (total per init and stage, terms of the chosen init) as PNG bytes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax0, ax1 = fig.subplots(1, 2)
    inits = list(dict.fromkeys(r["init"] for r in history))
    for init in inits:
        rows = [r for r in history if r["init"] == init]
        x = np.arange(len(rows))
        y = np.array([max(r["total"], 1e-12) for r in rows])
        ax0.semilogy(x, y, lw=2.0 if init == chosen else 0.8, alpha=1.0 if init == chosen else 0.6,
                     label=init + (" (chosen)" if init == chosen else ""))
    ax0.set_xlabel("objective evaluation (global, body, full)")
    ax0.set_ylabel("total loss")
    ax0.set_title("all initialisations")
    ax0.legend(fontsize=7)
    rows = [r for r in history if r["init"] == chosen]
    x = np.arange(len(rows))
    for term in TERMS:
        y = np.array([r.get(term, np.nan) for r in rows], float)
        if np.isfinite(y).any() and np.nanmax(y) > 0:
            ax1.semilogy(x, np.maximum(y, 1e-12), label=term)
    stage_starts = [i for i in range(1, len(rows)) if rows[i]["stage"] != rows[i - 1]["stage"]]
    for ax in (ax1,):
        for s in stage_starts:
            ax.axvline(s, color="grey", lw=0.5, ls="--")
    ax1.set_xlabel("objective evaluation")
    ax1.set_title(f"weighted terms, init {chosen}")
    ax1.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


# ============================================================================ dependencies
class _Losses:
    """The loss functions of :mod:`ghum_dr.losses` (imported on first use)."""

    def __init__(self):
        import ghum_dr.losses as L  # noqa: N812

        self.module = L
        self.silhouette = L.silhouette_loss
        self.parts = L.part_loss
        self.keypoints = L.keypoint_loss
        self.joint_limits = L.joint_limit_penalty
        self.latent = L.latent_norm

    def iou(self, image, target) -> float:
        return float(self.module.soft_iou(image, target))

    def pose_prior(self, skeleton, prior=None):
        if prior is None or prior == "gaussian":
            return self.module.GaussianPosePrior(skeleton)
        if prior == "flow":
            from ghum_dr.prior.kinematic import load_kinematic_prior

            return self.module.FlowPosePrior(load_kinematic_prior(skeleton))
        return prior


def _part_renderer():
    from ghum_dr.scenes.parts import PartRenderer, coverage

    return PartRenderer, coverage


# ============================================================================ keypoint sets
class _KeypointModel:
    """Model keypoints per set: built-in joint sets, or ``ghum_dr.keypoints.model_keypoints``."""

    def __init__(self, model):
        self.model = model
        s = model.skeleton
        body = np.array([i for i, j in enumerate(s.joints) if j.group == "body"])
        self.builtin = {"ghum_joints": np.arange(s.n_joints), "ghum_body": body}
        self.names = {"ghum_joints": list(s.names), "ghum_body": [s.names[i] for i in body]}
        self._counts = {}

    def _external(self):
        try:
            from ghum_dr.keypoints import model_keypoints
        except ImportError:
            return None
        return model_keypoints

    def count(self, set_name: str) -> int:
        if set_name in self.builtin:
            return len(self.builtin[set_name])
        if set_name not in self._counts:
            f = self._external()
            if f is None:
                raise InputError(f"keypoint set {set_name!r} needs ghum_dr.keypoints (not installed); "
                                 f"built-in sets: {BUILTIN_SETS}.")
            try:
                out = self.model(self.model.zero_params(1))
                self._counts[set_name] = int(f(self.model, out, set_name).shape[1])
            except (KeyError, ValueError) as error:
                raise InputError(f"keypoint set {set_name!r} is not supported by the model "
                                 f"keypoints ({error}).") from None
        return self._counts[set_name]

    def target_subset(self, set_name: str, n_targets: int):
        """Indices into a detector's points for a model set that is a subset of them (the
        15-point ``mediapipe_face`` of the 478 FaceMesh points), else None."""
        if set_name in self.builtin or n_targets == self.count(set_name):
            return None
        try:
            from ghum_dr.keypoints import keypoint_set

            idx = np.asarray(keypoint_set(set_name).mediapipe_index)
        except (ImportError, KeyError, AttributeError):
            return None
        if len(idx) == self.count(set_name) and idx.min() >= 0 and idx.max() < n_targets:
            return idx
        return None

    def points(self, output, set_name: str) -> "mi.Point3f":
        """(K,) mi.Point3f world positions of batch row 0 (differentiable)."""
        if set_name in self.builtin:
            idx = self.builtin[set_name]
            return dr.gather(mi.Point3f, output.joints.array, mi.UInt32(idx.astype(np.uint32)),
                             mode=dr.ReduceMode.Direct)
        kp = self._external()(self.model, output, set_name)
        return dr.unravel(mi.Point3f, kp.array)

    def torso(self, set_name: str) -> np.ndarray | None:
        names = _TORSO_NAMES.get(set_name)
        if names is None:
            return None
        if set_name in self.names:
            order = self.names[set_name]
        else:
            from ghum_dr.fit.inputs import KEYPOINT_SETS

            order = list(KEYPOINT_SETS.get(set_name, ()))
        idx = [order.index(n) for n in names if n in order]
        return np.array(idx, int) if len(idx) >= 2 else None


# ============================================================================ views
@dataclass
class _View:
    name: str
    camera: Camera          # input resolution
    fit_camera: Camera      # render resolution
    scale: float
    unit: float             # keypoint units per input pixel (KEYPOINT_UNIT / longest side)
    mask: np.ndarray | None  # at render resolution, float32
    mask_full: np.ndarray | None
    parts: np.ndarray | None  # at render resolution, int
    keypoints: dict          # set -> (points in keypoint units (K, 2), conf (K,), torso idx)
    keypoints_full: dict     # set -> (points (K, 2), conf (K,))


def _as_mask(mask) -> np.ndarray:
    m = np.asarray(mask)
    if m.dtype == bool:
        return m.astype(np.float32)
    if np.issubdtype(m.dtype, np.integer):
        return m.astype(np.float32) / (255.0 if m.max(initial=0) > 1 else 1.0)
    return m.astype(np.float32)


def _image_to_linear(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3]
    if img.dtype == np.uint8:
        x = img.astype(np.float32) / 255.0
        return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)
    return np.clip(img.astype(np.float32), 0, None)


def _scaled_camera(camera: Camera, scale: float) -> Camera:
    """The camera for an image resampled by ``scale`` (size rounded up; K scaled exactly)."""
    w = max(1, int(math.ceil(camera.width * scale - 1e-6)))
    h = max(1, int(math.ceil(camera.height * scale - 1e-6)))
    K = camera.K.copy()
    K[:2] *= scale
    return Camera(K, camera.R, camera.t, w, h)


def _area_matrix(n_out: int, n_in: int, scale: float) -> np.ndarray:
    """(n_out, n_in) weights averaging input pixels over each output pixel's footprint."""
    edges = np.arange(n_out + 1) / scale
    lo, hi = edges[:-1, None], edges[1:, None]
    x0 = np.arange(n_in)[None, :]
    overlap = np.clip(np.minimum(hi, x0 + 1) - np.maximum(lo, x0), 0, None)
    norm = overlap.sum(axis=1, keepdims=True)
    return overlap / np.maximum(norm, 1e-12)


def _resample_mask(mask: np.ndarray, cam_out: Camera, scale: float) -> np.ndarray:
    ay = _area_matrix(cam_out.height, mask.shape[0], scale)
    ax = _area_matrix(cam_out.width, mask.shape[1], scale)
    return np.ascontiguousarray((ay @ mask.astype(np.float64) @ ax.T).astype(np.float32))


def _resample_labels(labels: np.ndarray, cam_out: Camera, scale: float) -> np.ndarray:
    v = np.minimum(((np.arange(cam_out.height) + 0.5) / scale).astype(int), labels.shape[0] - 1)
    u = np.minimum(((np.arange(cam_out.width) + 0.5) / scale).astype(int), labels.shape[1] - 1)
    return np.ascontiguousarray(labels[v[:, None], u[None, :]])


def _prepare_views(model, targets, config: FitConfig, kpm: _KeypointModel) -> list[_View]:
    """Validate every input (clear errors before anything runs) and resample to render size."""
    if isinstance(targets, FitTargets):
        targets = [targets]
    targets = list(targets)
    if not targets:
        raise InputError("fit needs at least one FitTargets (view).")
    views, names = [], set()
    for i, t in enumerate(targets):
        if not isinstance(t, FitTargets):
            raise InputError(f"view {i}: expected FitTargets, got {type(t).__name__}.")
        name = str(t.name or f"view{i}")
        where = f"view {i} ({name})"
        if name in names:
            raise InputError(f"{where}: duplicate view name.")
        names.add(name)
        cam = t.camera
        if not isinstance(cam, Camera):
            raise InputError(f"{where}: camera must be a ghum_dr.scenes.Camera, got "
                             f"{type(cam).__name__}.")
        if abs(cam.fx - cam.fy) > 1e-6 * cam.fx or cam.K[0, 1] != 0:
            raise InputError(f"{where}: the renderer needs square pixels and no skew "
                             f"(fx={cam.fx}, fy={cam.fy}, skew={cam.K[0, 1]}).")
        size = (cam.height, cam.width)
        mask_full = None
        if t.mask is not None:
            m = np.asarray(t.mask)
            if m.ndim != 2:
                raise InputError(f"{where}: mask must be (H, W), got shape {m.shape}.")
            if m.shape != size:
                raise InputError(f"{where}: mask is {m.shape[1]}x{m.shape[0]} (WxH) but the camera "
                                 f"image is {cam.width}x{cam.height}.")
            mask_full = _as_mask(m)
            if not np.all(np.isfinite(mask_full)) or mask_full.min() < 0 or mask_full.max() > 1:
                raise InputError(f"{where}: mask values must lie in [0, 1].")
            if mask_full.max() <= 0:
                raise InputError(f"{where}: mask is empty (no person pixels).")
        parts = None
        if t.parts is not None:
            p = np.asarray(t.parts)
            if p.shape != size or not np.issubdtype(p.dtype, np.integer):
                raise InputError(f"{where}: parts must be an (H, W) = {size} integer label image, "
                                 f"got {p.dtype} {p.shape}.")
            n_parts = len(model.part_names)
            if p.min() < -1 or p.max() >= n_parts:
                raise InputError(f"{where}: part labels must be in [-1, {n_parts - 1}].")
            parts = p
        if t.image is not None:
            img = np.asarray(t.image)
            if img.ndim not in (2, 3) or img.shape[:2] != size:
                raise InputError(f"{where}: image is {img.shape} but the camera image is "
                                 f"{cam.width}x{cam.height}.")
        if not isinstance(t.keypoints, dict):
            raise InputError(f"{where}: keypoints must be a dict {{set: (points, confidence)}}.")
        kps_full = {}
        for set_name, value in t.keypoints.items():
            kps_full[set_name] = _check_keypoints(kpm, set_name, value, f"{where}: keypoints")
        if mask_full is None and parts is None and not any(c.max() > 0 for _, c in kps_full.values()):
            raise InputError(f"{where}: nothing to fit (no mask, part labels or keypoints with "
                             "confidence > 0).")
        scale = float(config.render_size) / max(cam.width, cam.height)
        fit_cam = _scaled_camera(cam, scale)
        unit = KEYPOINT_UNIT / max(cam.width, cam.height)
        kps = {}
        for set_name, (pts, conf) in kps_full.items():
            kps[set_name] = (pts * unit, conf, kpm.torso(set_name))
        views.append(_View(
            name=name, camera=cam, fit_camera=fit_cam, scale=scale, unit=unit,
            mask=None if mask_full is None else _resample_mask(mask_full, fit_cam, scale),
            mask_full=mask_full,
            parts=None if parts is None else _resample_labels(parts, fit_cam, scale),
            keypoints=kps, keypoints_full=kps_full))
    return views, targets


def _check_keypoints(kpm: _KeypointModel, set_name, value, where):
    """Validated (points (K, 2), confidence (K,)) float64 of one target set, in the model's
    keypoint order (a detector's full FaceMesh is reduced to the model's subset)."""
    try:
        pts, conf = value
    except (TypeError, ValueError):
        raise InputError(f"{where}: set {set_name!r} must be (points (K, 2), confidence (K,)).") from None
    expected = kpm.count(set_name)  # InputError for sets the model does not have
    try:
        pts = np.asarray(pts, np.float64)
        conf = None if conf is None else np.asarray(conf, np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: set {set_name!r}: points and confidences must be numbers.") from None
    n = pts.shape[0] if pts.ndim == 2 else -1
    subset = kpm.target_subset(set_name, n) if n > 0 else None
    counts = f"{expected}" if subset is None else f"{expected} (or the detector's {n})"
    if pts.ndim != 2 or pts.shape[1] != 2 or (n != expected and subset is None):
        raise InputError(f"{where}: set {set_name!r}: expected {counts} [x, y] points, got "
                         f"shape {pts.shape}.")
    conf = np.ones(n) if conf is None else conf
    if conf.shape != (n,):
        raise InputError(f"{where}: set {set_name!r}: expected {n} confidences (one per point), "
                         f"got shape {conf.shape}.")
    if not np.all(np.isfinite(pts)):
        raise InputError(f"{where}: set {set_name!r}: points contain NaN or infinite values "
                         "(mark missing points with confidence 0).")
    if not np.all(np.isfinite(conf)) or conf.min() < 0 or conf.max() > 1:
        raise InputError(f"{where}: set {set_name!r}: confidences must lie in [0, 1].")
    if subset is not None:
        pts, conf = pts[subset], conf[subset]
    return pts, conf


# ============================================================================ renders
class _SilhouetteViews:
    """Differentiable silhouettes of one mesh in N views: one Mitsuba scene, N sensors.

    One ``params.update()`` (BVH rebuild, the fixed cost of a render) serves all views; the
    set-up is that of :class:`ghum_dr.scenes.SilhouetteRenderer` (``prb_projective``
    max_depth 1, sppi = sppc = 0, self-emitting black mesh, box filter, sample_border).
    """

    KEY = "body.vertex_positions"

    def __init__(self, cameras, faces, vertices, spp, spp_grad):
        from ghum_dr.scenes import (SILHOUETTE_INTEGRATOR, body_mesh, signed_volume,
                                    to_mitsuba_sensor)

        faces = np.asarray(faces)
        if signed_volume(vertices, faces) < 0:
            faces = faces[:, ::-1].copy()
        scene = {"type": "scene", "integrator": dict(SILHOUETTE_INTEGRATOR),
                 "body": body_mesh(np.asarray(vertices, np.float32), faces, smooth_normals=False,
                                   bsdf={"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}},
                                   emitter={"type": "area", "radiance": {"type": "rgb", "value": 1.0}})}
        for i, cam in enumerate(cameras):
            scene[f"sensor{i:03d}"] = to_mitsuba_sensor(cam, sample_border=True, spp=spp,
                                                        pixel_format="luminance")
        self.scene = mi.load_dict(scene)
        self.sensors = self.scene.sensors()
        self.shapes = [(c.height, c.width) for c in cameras]
        order = sorted(range(len(cameras)), key=lambda i: f"sensor{i:03d}")
        self.sensor_index = {view: k for k, view in enumerate(order)}
        self.params = mi.traverse(self.scene)
        self.params.keep([self.KEY])
        self.spp, self.spp_grad = int(spp), int(spp_grad)

    def render(self, vertices_flat, seed, spp=None, spp_grad=None) -> list:
        from ghum_dr.scenes import update_vertices

        update_vertices(self.params, self.KEY, vertices_flat)
        out = []
        for view, shape in enumerate(self.shapes):
            img = mi.render(self.scene, self.params, sensor=self.sensors[self.sensor_index[view]],
                            spp=int(spp or self.spp), spp_grad=int(spp_grad or self.spp_grad),
                            seed=_render_seed(seed, view))
            out.append(mi.TensorXf(img.array, shape))
        return out


# ============================================================================ parameterisation
def _render_seed(seed, view) -> int:
    """A 32-bit render seed per (objective seed, view)."""
    return (int(seed) * 7919 + int(view)) % (2 ** 32)


def _json_safe(value):
    """Non-finite floats -> None (JSON has no NaN), numpy scalars -> Python, recursively."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(float(value)) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    return value


def _jit_float(array) -> "mi.Float":
    """numpy -> a Dr.Jit-owned ``mi.Float`` (float64 input copies into aligned memory)."""
    return mi.Float(np.ascontiguousarray(np.asarray(array, np.float64).ravel()))


def _euler_xyz(R: np.ndarray) -> np.ndarray:
    """Angles (a, b, c) with R = Rx(a) Ry(b) Rz(c)."""
    b = math.asin(float(np.clip(R[0, 2], -1.0, 1.0)))
    a = math.atan2(-R[1, 2], R[2, 2])
    c = math.atan2(-R[0, 1], R[0, 0])
    return np.array([a, b, c])


def _rot_xyz(angles) -> np.ndarray:
    return axis_rotation(0, angles[0]) @ axis_rotation(1, angles[1]) @ axis_rotation(2, angles[2])


def _rodrigues_np(w) -> np.ndarray:
    w = np.asarray(w, float)
    t = float(np.linalg.norm(w))
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if t < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + math.sin(t) / t * K + (1 - math.cos(t)) / t ** 2 * K @ K


def _rodrigues_dr(w):
    """3x3 nested list of mi.Float (width 1) = exp([w]x), safe (finite gradients) at w = 0."""
    t2 = dr.square(w[0]) + dr.square(w[1]) + dr.square(w[2])
    small = t2 < 1e-8
    t = dr.sqrt(dr.maximum(t2, 1e-8))
    a = dr.select(small, 1.0 - t2 / 6.0, dr.sin(t) / t)
    b = dr.select(small, 0.5 - t2 / 24.0, (1.0 - dr.cos(t)) / dr.maximum(t2, 1e-8))
    K = [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]
    K2 = [[sum(K[i][k] * K[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    return [[(1.0 if i == j else 0.0) + a * K[i][j] + b * K2[i][j] for j in range(3)]
            for i in range(3)]


@dataclass
class _Layout:
    """Which variables are free in a stage, their packing into x, bounds and step sizes."""

    base: Params                 # numpy, batch 1 (float64)
    theta_free: np.ndarray       # theta indices (non-root) optimised
    root_free: bool
    R_ref: np.ndarray            # root orientation the rotation vector is relative to
    trans_free: bool
    beta_b_free: bool
    beta_f_free: bool
    lower: np.ndarray            # joint limits
    upper: np.ndarray
    beta_bound: float
    latent: object | None = None  # a KinematicPrior: free flow blocks are packed as latents z

    def __post_init__(self):
        n = len(self.theta_free)
        self.sl_theta = slice(0, n)
        k = n
        self.sl_root = slice(k, k + 3 * self.root_free)
        k += 3 * self.root_free
        self.sl_trans = slice(k, k + 3 * self.trans_free)
        k += 3 * self.trans_free
        nb, nf = self.base.beta_b.shape[1], self.base.beta_f.shape[1]
        self.sl_beta_b = slice(k, k + nb * self.beta_b_free)
        k += nb * self.beta_b_free
        self.sl_beta_f = slice(k, k + nf * self.beta_f_free)
        k += nf * self.beta_f_free
        self.size = k
        n_dofs = self.base.theta.shape[1]
        self.theta_map = np.zeros(n_dofs, np.uint32)
        self.theta_map[self.theta_free] = np.arange(n, dtype=np.uint32)
        self.theta_active = np.zeros(n_dofs, bool)
        self.theta_active[self.theta_free] = True
        base_theta = self.base.theta[0].copy()
        base_theta[self.theta_free] = 0.0
        if self.root_free:
            base_theta[:3] = 0.0
        self.base_theta = base_theta
        self._init_latent()
        # Dr.Jit constants, built once (fresh numpy buffers per call would change kernel hashes)
        self._jit = {
            "base_theta": _jit_float(base_theta),
            "theta_map": mi.UInt32(self.theta_map.astype(np.uint32)),
            "theta_active": mi.Bool(self.theta_active),
            "root_onehot": [_jit_float(np.eye(n_dofs)[i]) for i in range(3)],
        }
        for name, value in (("translation", self.base.translation), ("beta_b", self.base.beta_b),
                            ("beta_f", self.base.beta_f)):
            self._jit[name] = mi.TensorXf(_jit_float(value), value.shape)
        for name, sl in (("translation", self.sl_trans), ("beta_b", self.sl_beta_b),
                         ("beta_f", self.sl_beta_f)):
            self._jit["idx_" + name] = mi.UInt32(np.arange(sl.start, sl.stop, dtype=np.uint32))
        for b, (dofs, slots) in self.latent_blocks.items():
            where = np.zeros(n_dofs, np.uint32)
            where[dofs] = np.arange(len(dofs), dtype=np.uint32)
            active = np.zeros(n_dofs, bool)
            active[dofs] = True
            self._jit["z_" + b] = (mi.UInt32(slots.astype(np.uint32)), mi.UInt32(where), mi.Bool(active))
        dr.eval(self._jit)

    def _init_latent(self):
        """Flow blocks whose DOFs are all free hold latents z in their theta slots."""
        self.latent_blocks = {}
        if self.latent is None:
            return
        free = set(int(d) for d in self.theta_free)
        for b, dofs in self.latent.dofs.items():
            if set(int(d) for d in dofs) <= free:
                self.latent_blocks[b] = (np.asarray(dofs), self.theta_map[dofs].astype(np.int64))
                self.theta_active[dofs] = False

    def latent_z(self, xf) -> list:
        """[(block, TensorXf (1, D) latents)] gathered from the packed ``xf``."""
        return [(b, mi.TensorXf(dr.gather(mi.Float, xf, self._jit["z_" + b][0], mode=dr.ReduceMode.Direct),
                                (1, len(dofs)))) for b, (dofs, _) in self.latent_blocks.items()]

    def x0(self) -> np.ndarray:
        x = np.zeros(self.size)
        x[self.sl_theta] = self.base.theta[0, self.theta_free]
        for b, (_, slots) in self.latent_blocks.items():
            x[slots] = self.latent.encode(self.base.theta[:1], b)[0]
        if self.trans_free:
            x[self.sl_trans] = self.base.translation[0]
        if self.beta_b_free:
            x[self.sl_beta_b] = self.base.beta_b[0]
        if self.beta_f_free:
            x[self.sl_beta_f] = self.base.beta_f[0]
        return x

    def bounds(self) -> list:
        lo = np.full(self.size, -np.inf)
        hi = np.full(self.size, np.inf)
        lo[self.sl_theta], hi[self.sl_theta] = self.lower[self.theta_free], self.upper[self.theta_free]
        for _, slots in self.latent_blocks.values():
            lo[slots], hi[slots] = -LATENT_BOUND, LATENT_BOUND
        for sl in (self.sl_beta_b, self.sl_beta_f):
            lo[sl], hi[sl] = -self.beta_bound, self.beta_bound
        return lo, hi

    def lr(self, rates: dict) -> np.ndarray:
        lr = np.zeros(self.size)
        lr[self.sl_theta] = rates["rotation"]
        lr[self.sl_root] = rates["rotation"]
        lr[self.sl_trans] = rates["translation"]
        lr[self.sl_beta_b] = rates["latent"]
        lr[self.sl_beta_f] = rates["latent"]
        for _, slots in self.latent_blocks.values():
            lr[slots] = rates["latent"]
        return lr

    def params(self, x: np.ndarray) -> Params:
        """numpy Params (float64) for the packed vector x."""
        p = self.base.numpy()
        p.theta[0, self.theta_free] = x[self.sl_theta]
        for b, (dofs, slots) in self.latent_blocks.items():
            p.theta[0, dofs] = self.latent.decode(x[slots], b)[0]
        if self.root_free:
            p.theta[0, :3] = _euler_xyz(self.R_ref @ _rodrigues_np(x[self.sl_root]))
        if self.trans_free:
            p.translation[0] = x[self.sl_trans]
        if self.beta_b_free:
            p.beta_b[0] = x[self.sl_beta_b]
        if self.beta_f_free:
            p.beta_f[0] = x[self.sl_beta_f]
        return p

    def params_dr(self, xf) -> Params:
        """Differentiable Params (TensorXf) built from the grad-enabled mi.Float ``xf``."""
        n_dofs = self.base.theta.shape[1]
        jit = self._jit
        theta = jit["base_theta"]
        if len(self.theta_free):
            theta = theta + dr.gather(mi.Float, xf, jit["theta_map"], jit["theta_active"],
                                      mode=dr.ReduceMode.Direct)
        for b, z in self.latent_z(xf):
            _, where, active = jit["z_" + b]
            angles = self.latent.decode_dr(z, b).array
            theta = theta + dr.gather(mi.Float, angles, where, active, mode=dr.ReduceMode.Direct)
        if self.root_free:
            k = self.sl_root.start
            w = [dr.gather(mi.Float, xf, mi.UInt32(k + i)) for i in range(3)]
            D = _rodrigues_dr(w)
            Rr = self.R_ref.tolist()
            R = [[sum(Rr[i][k2] * D[k2][j] for k2 in range(3)) for j in range(3)] for i in range(3)]
            b = dr.asin(dr.clip(R[0][2], -1.0 + 1e-7, 1.0 - 1e-7))
            a = dr.atan2(-R[1][2], R[2][2])
            c = dr.atan2(-R[0][1], R[0][0])
            for i, ang in enumerate((a, b, c)):
                theta = theta + jit["root_onehot"][i] * ang
        fields = []
        # Fixed fields stay attached to the AD graph (zero gradient) so that the model's
        # frozen functions always see the same grad-enabled inputs: one recording per
        # batch size instead of one per stage layout.
        attach = (dr.gather(mi.Float, xf, mi.UInt32(0)) * 0.0) if dr.grad_enabled(xf) else None
        for name, free in (("translation", self.trans_free), ("beta_b", self.beta_b_free),
                           ("beta_f", self.beta_f_free)):
            if free:
                fields.append(mi.TensorXf(dr.gather(mi.Float, xf, jit["idx_" + name],
                                                    mode=dr.ReduceMode.Direct),
                                          tuple(jit[name].shape)))
            elif attach is not None:
                fields.append(mi.TensorXf(jit[name].array + attach, tuple(jit[name].shape)))
            else:
                fields.append(jit[name])
        return Params(mi.TensorXf(theta, (1, n_dofs)), *fields)


# ============================================================================ objective
class _Objective:
    """E(x) and dE/dx for a stage's layout and active terms (see the module docstring).

    Renders: views with part labels get a :class:`ghum_dr.scenes.parts.PartRenderer`
    (their silhouette term uses its coverage, the sum of the part channels: no second
    render); the other views with masks share one multi-sensor silhouette scene.
    """

    def __init__(self, model, views: list[_View], config: FitConfig, kpm: _KeypointModel,
                 losses: _Losses):
        self.model, self.views, self.config, self.kpm, self.losses = model, views, config, kpm, losses
        self.lower, self.upper = model.joint_limits
        self.prior = losses.pose_prior(model.skeleton, config.pose_prior)
        # the prior of angle-space stages: under "staged" latent fitting, the Gaussian prior
        self.angle_prior = (losses.pose_prior(model.skeleton, "gaussian")
                            if self.latent_mode() == "staged" else self.prior)
        self._silhouettes = None
        self._parts = None
        self.sil_views = [i for i, v in enumerate(views) if v.mask is not None and v.parts is None]
        self.part_views = [i for i, v in enumerate(views) if v.parts is not None]
        self._mask_tensors = [None if v.mask is None else mi.TensorXf(v.mask) for v in views]
        self._part_targets = {}
        self.has_mask = any(v.mask is not None for v in views)
        self.has_parts = bool(self.part_views)
        self.has_keypoints = any(c.max() > 0 for v in views for _, c, _ in v.keypoints.values())
        self.evaluations = 0
        self.render_evaluations = 0

    # -- renderers (built on first use, from the current mesh) -------------------------
    def _build_renderers(self, vertices_np):
        c = self.config
        if self._silhouettes is None and self.sil_views:
            cams = [self.views[i].fit_camera for i in self.sil_views]
            self._silhouettes = _SilhouetteViews(cams, self.model.faces, vertices_np, c.spp, c.spp_grad)
        if self._parts is None and self.part_views:
            PartRenderer, _ = _part_renderer()
            from ghum_dr.losses import one_hot

            n_parts = len(self.model.part_names)
            self._parts = {i: PartRenderer(self.views[i].fit_camera, self.model.faces, vertices_np,
                                           self.model.part_labels, n_parts, c.spp, c.spp_grad)
                           for i in self.part_views}
            self._part_targets = {i: mi.TensorXf(one_hot(self.views[i].parts, n_parts))
                                  for i in self.part_views}

    def render_terms(self, vertices_flat, seed, silhouette: bool, parts: bool) -> dict:
        """{'silhouette': mean over masked views, 'parts': mean over labelled views} (unweighted)."""
        if (self._silhouettes is None and self.sil_views) or (self._parts is None and self.part_views):
            self._build_renderers(dr.detach(vertices_flat).numpy().reshape(-1, 3))
        sil, prt = [], []
        if silhouette and self.sil_views:
            images = self._silhouettes.render(vertices_flat, seed)
            sil += [self.losses.silhouette(img, self._mask_tensors[i])
                    for img, i in zip(images, self.sil_views)]
        if self.part_views and (parts or (silhouette and any(self.views[i].mask is not None
                                                              for i in self.part_views))):
            _, coverage = _part_renderer()
            for i in self.part_views:
                img = self._parts[i].render(vertices_flat, seed=_render_seed(seed, 101 + i))
                if parts:
                    prt.append(self.losses.parts(img, self._part_targets[i]))
                if silhouette and self.views[i].mask is not None:
                    sil.append(self.losses.silhouette(coverage(img), self._mask_tensors[i]))
        out = {}
        if sil:
            out["silhouette"] = sum(sil) / len(sil)
        if prt:
            out["parts"] = sum(prt) / len(prt)
        return out

    # -- terms ----------------------------------------------------------------------
    def default_terms(self, stage: str) -> set:
        c = self.config
        terms = {"joint_limits"} if c.w_joint_limits > 0 else set()
        if stage == "global":
            if self.has_keypoints:
                return {"keypoints_torso"}
            return {"silhouette"} if self.has_mask else {"parts"}
        if c.w_pose_prior > 0:
            terms.add("pose_prior")
        if self.has_keypoints and c.w_keypoints > 0:
            terms.add("keypoints")
        if stage == "body":
            if not self.has_keypoints:
                terms.add("silhouette" if self.has_mask else "parts")
            return terms
        if c.w_latent > 0:
            terms.add("latent")
        if c.w_expression > 0:
            terms.add("expression")
        if stage == "shape":
            return terms
        if self.has_mask and c.w_silhouette > 0:
            terms.add("silhouette")
        if self.has_parts and c.w_parts > 0:
            terms.add("parts")
        return terms

    def __call__(self, layout: _Layout, x: np.ndarray, terms: set, seed: int, grad: bool = True):
        """(total, gradient (float64) or None, {term: weighted value})."""
        c = self.config
        xf = _jit_float(x)
        if grad:
            dr.enable_grad(xf)
        p = layout.params_dr(xf)
        out = self.model(p)
        parts = {}
        if "keypoints" in terms or "keypoints_torso" in terms:
            kp = self._keypoint_term(out, torso_only="keypoints_torso" in terms)
            if kp is not None:
                parts["keypoints"] = c.w_keypoints * kp
        want_sil = "silhouette" in terms and self.has_mask
        want_parts = "parts" in terms and self.has_parts
        if want_sil or want_parts:
            rendered = self.render_terms(out.vertices.array, seed, want_sil, want_parts)
            if "silhouette" in rendered:
                parts["silhouette"] = c.w_silhouette * rendered["silhouette"]
            if "parts" in rendered:
                parts["parts"] = c.w_parts * rendered["parts"]
            self.render_evaluations += 1
        if "joint_limits" in terms:
            parts["joint_limits"] = c.w_joint_limits * self.losses.joint_limits(
                p.theta, self.lower, self.upper)
        if "pose_prior" in terms:
            parts["pose_prior"] = c.w_pose_prior * self._pose_prior(layout, xf, p.theta)
        if "latent" in terms and layout.beta_b_free:
            parts["latent"] = c.w_latent * self.losses.latent(p.beta_b)
        if "expression" in terms and layout.beta_f_free:
            parts["expression"] = c.w_expression * self.losses.latent(p.beta_f)
        total = sum(parts.values()) if parts else mi.Float(0.0)
        g = None
        if grad:
            dr.backward(total)
            g = np.asarray(dr.grad(xf).numpy(), np.float64)
            if not np.all(np.isfinite(g)):
                g = np.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0)
        dr.eval(*parts.values())
        values = {k: float(dr.detach(v).numpy().ravel()[0]) for k, v in parts.items()}
        self.evaluations += 1
        return float(sum(values.values())), g, values

    def _pose_prior(self, layout, xf, theta):
        """angle_prior.nll(theta), or with latent blocks 0.5 |z|^2 + the ambient Gaussian."""
        if not layout.latent_blocks:
            return self.angle_prior.nll(theta)
        total = layout.latent.ambient_nll(theta)
        for _, z in layout.latent_z(xf):
            total = total + 0.5 * dr.sum(dr.square(z.array))
        return total

    def latent_mode(self):
        """The latent mode of the config: "staged", True (latent in every stage) or False."""
        kinematic = getattr(self.prior, "kinematic", None)
        mode = self.config.pose_latent
        if mode is None:
            mode = "staged" if kinematic is not None else False
        if mode and kinematic is None:
            raise InputError(f"pose_latent={mode!r} needs a flow pose prior (pose_prior='flow').")
        return mode

    def latent_prior(self, stage: str = "full"):
        """The KinematicPrior to optimise in during ``stage``, or None for angle space."""
        mode = self.latent_mode()
        use = mode is True or (mode == "staged" and stage in STAGED_LATENT_STAGES)
        return self.prior.kinematic if use else None

    def _keypoint_term(self, out, torso_only: bool):
        cfg = self.config
        total, weight_sum = None, 0.0
        cache = {}
        for view in self.views:
            for set_name, (pts, conf, torso) in view.keypoints.items():
                if torso_only:
                    if torso is None:
                        continue
                    keep = np.zeros(len(conf), np.float32)
                    keep[torso] = 1.0
                    conf = conf * keep
                if conf.max() <= 0:
                    continue
                if set_name not in cache:
                    cache[set_name] = self.kpm.points(out, set_name)
                proj = project_dr(view.camera, cache[set_name]) * view.unit
                w = float(cfg.keypoint_set_weights.get(set_name, 1.0))
                term = w * self.losses.keypoints(proj, pts, conf, cfg.keypoint_sigma)
                total = term if total is None else total + term
                weight_sum += 1.0
        if total is None and torso_only:  # no torso keypoints known: all of them
            return self._keypoint_term(out, torso_only=False)
        return None if total is None else total / weight_sum


# ============================================================================ optimisers
class _Recorder:
    def __init__(self, history, init, stage, bar):
        self.history, self.init, self.stage, self.bar = history, init, stage, bar
        self.best = (math.inf, None)
        self.count = 0

    def __call__(self, x, f, values):
        self.count += 1
        self.history.append({"init": self.init, "stage": self.stage, "eval": self.count,
                             "total": f, **values})
        if f < self.best[0]:
            self.best = (f, np.array(x, copy=True))
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{f:.4g}", refresh=False)


class _SingleThreadedBlas:
    """Context manager: OpenBLAS (numpy's and scipy's) limited to one thread, restored after.

    L-BFGS-B's BLAS calls are tiny, but OpenBLAS' worker threads busy-wait after each one
    and take the cores from Dr.Jit's kernels: on 2 cores a keypoint evaluation inside
    L-BFGS-B took 17-21 ms instead of 6 ms. (threadpoolctl does the same; it is not a
    dependency.) Linux only: elsewhere, or when no OpenBLAS is loaded, a no-op.
    """

    _NAMES = (("openblas_set_num_threads", "openblas_get_num_threads"),
              ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
              ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
              ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"))

    def __enter__(self):
        self._restore = []
        try:
            import ctypes

            import scipy.optimize  # noqa: F401  (loads scipy's OpenBLAS)

            with open("/proc/self/maps") as fh:
                paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower()
                                and ln.split()[-1].startswith("/")})
            for path in paths:
                lib = ctypes.CDLL(path)
                for set_name, get_name in self._NAMES:
                    if hasattr(lib, set_name) and hasattr(lib, get_name):
                        setter, getter = getattr(lib, set_name), getattr(lib, get_name)
                        setter.argtypes, getter.restype = [ctypes.c_int], ctypes.c_int
                        self._restore.append((setter, int(getter())))
                        setter(1)
        except (OSError, ValueError, AttributeError):  # pragma: no cover - non-Linux
            pass
        return self

    def __exit__(self, *exc):
        for setter, n in self._restore:
            setter(max(1, n))
        return False


def _run_lbfgsb(objective, layout, terms, x0, budget, seed, record, maxcor, scales):
    """scipy L-BFGS-B on z = x / scale (per-variable-kind scales precondition the problem:
    radians, metres and latent units differ, and the first step is 1 in z units)."""
    from scipy.optimize import minimize

    lo, hi = layout.bounds()
    x0 = np.clip(x0, lo, hi)
    scale = layout.lr(scales)
    state = {"n": 0}

    class _Budget(Exception):
        pass

    def fun(z):
        if state["n"] >= budget:
            raise _Budget
        state["n"] += 1
        x = np.clip(z * scale, lo, hi)
        f, g, values = objective(layout, x, terms, seed)
        record(x, f, values)
        return f, g * scale

    bounds = list(zip(np.where(np.isfinite(lo), lo / scale, None),
                      np.where(np.isfinite(hi), hi / scale, None)))
    try:
        with _SingleThreadedBlas():
            res = minimize(fun, x0 / scale, jac=True, method="L-BFGS-B", bounds=bounds,
                           options={"maxiter": budget, "maxfun": budget, "maxcor": maxcor,
                                    "ftol": 1e-12, "gtol": 1e-10})
        message = str(res.message)
    except _Budget:
        message = "evaluation budget reached"
    return (record.best[1] if record.best[1] is not None else x0), message


def _run_adam(objective, layout, terms, x0, budget, seed, record, lr0, lr_final, stochastic):
    lo, hi = layout.bounds()
    x = np.clip(np.array(x0, float), lo, hi)
    lr0 = layout.lr(lr0)
    m = np.zeros_like(x)
    v = np.zeros_like(x)
    b1, b2, eps = 0.9, 0.999, 1e-8
    for it in range(budget):
        f, g, values = objective(layout, x, terms, seed + (it if stochastic else 0))
        record(x, f, values)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        mh = m / (1 - b1 ** (it + 1))
        vh = v / (1 - b2 ** (it + 1))
        frac = it / max(budget - 1, 1)
        lr = lr0 * (lr_final + (1 - lr_final) * 0.5 * (1 + math.cos(math.pi * frac)))
        x = np.clip(x - lr * mh / (np.sqrt(vh) + eps), lo, hi)
    return (record.best[1] if record.best[1] is not None else x), "evaluation budget reached"


# ============================================================================ initialisation
def _camera_up_forward(camera: Camera):
    """World 'up' seen by the camera (image up) and the direction from the body to it."""
    up = -camera.R[1]
    toward = -camera.R[2]
    return up / np.linalg.norm(up), toward / np.linalg.norm(toward)


def _facing_rotation(camera: Camera, yaw_deg: float) -> np.ndarray:
    """Root rotation: body +Y along the camera's image up, +Z towards the camera, turned by yaw."""
    up, toward = _camera_up_forward(camera)
    z = toward - up * float(up @ toward)
    z = z / np.linalg.norm(z)
    x = np.cross(up, z)
    base = np.stack([x, up, z], axis=1)  # columns: body axes in world
    return base @ axis_rotation(1, math.radians(yaw_deg))


def _init_pose(model, name: str, camera: Camera) -> Params:
    p = model.zero_params(1)
    p.theta[0, :3] = _euler_xyz(_facing_rotation(camera, _INIT_YAW_DEG[name]))
    if name in _INIT_SHOULDER_Y_DEG:
        a = _INIT_SHOULDER_Y_DEG[name]
        model.set_angle(p, "shoulder_l", "y", a)
        model.set_angle(p, "shoulder_r", "y", -a)
    p.theta[0] = np.clip(p.theta[0], *model.joint_limits)
    return p


def _observations(views: list[_View], kpm: _KeypointModel):
    """Per view: (centroid px (2,), matched {set: idx}) from torso keypoints, keypoints or mask."""
    obs = []
    for v in views:
        pts_all, sets = [], {}
        for set_name, (pts, conf) in v.keypoints_full.items():
            torso = kpm.torso(set_name)
            idx = np.flatnonzero(conf > 0)
            if torso is not None and np.sum(conf[torso] > 0) >= 2:
                idx = torso[conf[torso] > 0]
            if len(idx) >= 2:
                sets[set_name] = idx
                pts_all.append(pts[idx])
        if sets:
            # prefer torso-capable sets, else the largest set
            torso_sets = {k: i for k, i in sets.items() if kpm.torso(k) is not None}
            chosen = torso_sets or sets
            centroid = np.concatenate([v.keypoints_full[k][0][i] for k, i in chosen.items()]).mean(0)
            obs.append(("keypoints", centroid, chosen))
        elif v.mask_full is not None:
            ys, xs = np.nonzero(v.mask_full > 0.5)
            if len(ys) == 0:
                ys, xs = np.nonzero(v.mask_full > 0)
            centroid = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
            obs.append(("mask", centroid, (ys.min(), ys.max() + 1, xs.min(), xs.max() + 1)))
        else:
            obs.append(None)
    return obs


def _ray(camera: Camera, uv):
    d_cam = np.linalg.solve(camera.K, np.array([uv[0], uv[1], 1.0]))
    d = camera.R.T @ d_cam
    return camera.center, d / np.linalg.norm(d), d_cam[2] / np.linalg.norm(d_cam)


def _estimate_translation(model, kpm, views, obs, pose: Params) -> np.ndarray:
    """Root translation putting ``pose`` where the targets see the body (module docstring)."""
    out = model(pose)
    vertices = out.vertices.numpy()[0]
    rays = []
    for v, o in zip(views, obs):
        if o is None:
            continue
        kind, centroid, extra = o
        if kind == "keypoints":
            pts3 = np.concatenate([kpm_points_np(kpm, out, k)[i] for k, i in extra.items()])
        else:
            pts3 = vertices
        rays.append((v, centroid, pts3, kind, extra))
    if not rays:
        raise InputError("no view has keypoints or a mask to place the body.")
    if len(rays) >= 2:  # least-squares intersection of the rays through the centroids
        A, b = np.zeros((3, 3)), np.zeros(3)
        for v, centroid, pts3, kind, extra in rays:
            c, d, _ = _ray(v.camera, centroid)
            P = np.eye(3) - np.outer(d, d)
            A += P
            b += P @ c
        if np.linalg.cond(A) < 1e6:
            target = np.linalg.solve(A, b)
            centre3 = np.mean([r[2].mean(0) for r in rays], axis=0)
            return pose.translation[0] + target - centre3
    v, centroid, pts3, kind, extra = rays[0]
    cam = v.camera
    # size of the model points seen face-on at unit depth vs their size in pixels
    pc = cam.R @ (pts3 - pts3.mean(0)).T  # camera-aligned offsets
    if kind == "keypoints":
        target_px = np.concatenate([v.keypoints_full[k][0][i] for k, i in extra.items()])
        size_m = np.sqrt(np.mean(np.sum(pc[:2].T ** 2, axis=1)))
        size_px = np.sqrt(np.mean(np.sum((target_px - target_px.mean(0)) ** 2, axis=1)))
    else:
        y0, y1, x0, x1 = extra
        size_m = max(np.ptp(pc[1]), 1e-3)
        size_px = float(y1 - y0)
        if np.ptp(pc[0]) / size_m * cam.fx > np.ptp(pc[1]) / size_m * cam.fy:  # lying body
            size_m, size_px = np.ptp(pc[0]), float(x1 - x0)
    if not size_px > 1.0:
        raise InputError(f"view {v.name}: the targets are too small to place the body "
                         f"({size_px:.1f} px).")
    depth = 0.5 * (cam.fx + cam.fy) * size_m / size_px
    c, d, cos_axis = _ray(cam, centroid)
    target = c + d * depth / max(cos_axis, 1e-3)
    return pose.translation[0] + target - pts3.mean(0)


def kpm_points_np(kpm: _KeypointModel, output, set_name) -> np.ndarray:
    pts = kpm.points(output, set_name)
    return np.stack([pts.x.numpy(), pts.y.numpy(), pts.z.numpy()], axis=1).astype(np.float64)


# ============================================================================ fit
def _free_theta(model, groups) -> np.ndarray:
    s = model.skeleton
    idx = np.concatenate([s.group_dofs(g) for g in groups])
    return np.sort(idx[s.dof_joint[idx] != 0])


def _root_rotation(params: Params) -> np.ndarray:
    return _rot_xyz(params.theta[0, :3])


def fit(model, targets, config: FitConfig | None = None) -> FitResult:
    """Fit ``model`` (a :class:`ghum_dr.GhumModel` or its name) to one or more views.

    targets: a :class:`FitTargets` or a list (one per calibrated view, same person, same
    instant). config: :class:`FitConfig` (defaults when None). Returns a :class:`FitResult`;
    nothing is written (see :meth:`FitResult.save`). Raises
    :class:`ghum_dr.fit.inputs.InputError` (a ValueError) for inconsistent inputs (mask or
    part image of the wrong size, keypoint sets with wrong counts, a camera that does not
    see the placed body, ...) before any optimisation.
    """
    import ghum_dr

    t_start = time.perf_counter()
    config = (config or FitConfig()).validate()
    if isinstance(model, str):
        model = ghum_dr.load(model)
    kpm = _KeypointModel(model)
    views, targets = _prepare_views(model, targets, config, kpm)
    losses = _Losses()
    objective = _Objective(model, views, config, kpm, losses)
    lower, upper = model.joint_limits
    obs = _observations(views, kpm)
    latent = objective.latent_prior("full")

    has_hand = {g: any(k in v.keypoints and v.keypoints[k][1].max() > 0 for v in views)
                for k, g in _HAND_SETS.items()}
    has_face = any(k in v.keypoints and v.keypoints[k][1].max() > 0 for v in views for k in _FACE_SETS)
    hand_groups = [g for g in ("hand_l", "hand_r")
                   if (config.fit_hands if config.fit_hands is not None else has_hand.get(g, False))]
    fit_face = config.fit_face if config.fit_face is not None else has_face
    full_groups = ["body"] + hand_groups + (["face"] if fit_face else [])

    # ---- initial configurations, placed in front of the cameras
    starts = {}
    if config.init_params is not None:
        p0 = config.init_params.numpy()
        if p0.batch_size != 1:
            raise InputError("init_params must have batch size 1.")
        starts["given"] = Params(p0.theta[:1], p0.translation[:1], p0.beta_b[:1], p0.beta_f[:1])
    else:
        for name in config.inits:
            pose = _init_pose(model, name, views[0].camera)
            pose.translation[0] = _estimate_translation(model, kpm, views, obs, pose)
            starts[name] = pose
    starts, unseen = _starts_in_view(model, views, starts)
    t_init = time.perf_counter()

    history: list = []
    timings = {"setup": t_init - t_start}
    scores: dict = {}
    results: dict = {}
    stage_log: list = []
    bar_cls = _tqdm() if config.progress else None

    def run_stage(init, stage, params, groups, terms, budget, seed):
        if budget <= 0 or not terms:
            return params, None
        layout = _Layout(base=params.numpy(), theta_free=_free_theta(model, groups) if groups else
                         np.zeros(0, int), root_free=True, R_ref=_root_rotation(params),
                         trans_free=True,
                         beta_b_free=stage in ("shape", "full") and config.fit_shape,
                         beta_f_free=stage in ("shape", "full") and fit_face,
                         lower=lower, upper=upper, beta_bound=config.beta_bound,
                         latent=objective.latent_prior(stage))
        bar = bar_cls(total=budget, desc=f"fit {init}/{stage}", leave=False) if bar_cls else None
        record = _Recorder(history, init, stage, bar)
        t0 = time.perf_counter()
        optimizer = config.optimizer
        if optimizer == "auto":
            optimizer = "adam" if any(t in terms for t in _RENDER_TERMS) else "lbfgsb"
        try:
            if optimizer == "lbfgsb":
                x, message = _run_lbfgsb(objective, layout, terms, layout.x0(), budget, seed, record,
                                         config.lbfgsb_maxcor, config.lbfgsb_scale)
            else:
                x, message = _run_adam(objective, layout, terms, layout.x0(), budget, seed, record,
                                       config.adam_lr, config.adam_lr_final,
                                       stochastic=any(t in terms for t in _RENDER_TERMS))
        finally:
            if bar is not None:
                bar.close()
        seconds = time.perf_counter() - t0
        timings[f"{stage}"] = timings.get(stage, 0.0) + seconds
        timings[f"{stage}_evaluations"] = timings.get(f"{stage}_evaluations", 0) + record.count
        stage_log.append({"init": init, "stage": stage, "optimizer": optimizer,
                          "evaluations": record.count, "best": record.best[0],
                          "first": history[-record.count]["total"] if record.count else None,
                          "seconds": seconds, "terms": sorted(terms), "message": message})
        return layout.params(x), record.best[0]

    # ---- stages 1-3 for every init (render-free when keypoints exist)
    seed0 = int(config.seed) * 100003
    for k, (name, pose) in enumerate(starts.items()):
        p, _ = run_stage(name, "global", pose, [], objective.default_terms("global"),
                         config.global_iterations, seed0 + 1000 * k + 1)
        p, _ = run_stage(name, "body", p, ["body"], objective.default_terms("body"),
                         config.body_iterations, seed0 + 1000 * k + 2)
        if objective.has_keypoints:
            p, _ = run_stage(name, "shape", p, full_groups, objective.default_terms("shape"),
                             config.shape_iterations, seed0 + 1000 * k + 3)
        results[name] = p
    full_terms = objective.default_terms("full")
    t0 = time.perf_counter()
    for name, p in results.items():
        layout = _full_layout(model, p, full_groups, config, fit_face, lower, upper, latent)
        f, _, values = objective(layout, layout.x0(), full_terms, seed0 + 7, grad=False)
        scores[name] = {"before_full": f}
    timings["scoring"] = time.perf_counter() - t0
    ranked = sorted(results, key=lambda n: scores[n]["before_full"])
    refined = ranked[:max(1, min(config.top_k, len(ranked)))]
    for k, name in enumerate(refined):
        p, _ = run_stage(name, "full", results[name], full_groups, full_terms,
                         config.full_iterations, seed0 + 1000 * k + 4)
        results[name] = p
        layout = _full_layout(model, p, full_groups, config, fit_face, lower, upper, latent)
        f, _, values = objective(layout, layout.x0(), full_terms, seed0 + 11, grad=False)
        scores[name]["final"] = f
        scores[name]["final_terms"] = values
    best = min(refined, key=lambda n: scores[n]["final"])
    params = results[best]
    params.theta[0] = np.clip(params.theta[0], lower, upper)  # exact box (float32 round-off)
    t_fit = time.perf_counter()

    # ---- final evaluation
    layout = _full_layout(model, params, full_groups, config, fit_face, lower, upper, latent)
    terms_all = full_terms | ({"keypoints"} if objective.has_keypoints else set())
    _, _, weighted = objective(layout, layout.x0(), terms_all, seed0 + 11, grad=False)
    weights = {"silhouette": config.w_silhouette, "parts": config.w_parts,
               "keypoints": config.w_keypoints, "joint_limits": config.w_joint_limits,
               "pose_prior": config.w_pose_prior, "latent": config.w_latent,
               "expression": config.w_expression}
    unweighted = {k: (v / weights[k] if weights[k] > 0 else 0.0) for k, v in weighted.items()}
    weighted["total"] = sum(weighted.values())
    unweighted["total"] = weighted["total"]
    out = model(params)
    vertices = out.vertices.numpy()[0].astype(np.float64)
    joints = out.joints.numpy()[0].astype(np.float64)
    iou, soft_iou = _final_iou(views, model, vertices, config, losses)
    kp_err, projected = _keypoint_errors(views, kpm, out)
    timings["evaluation"] = time.perf_counter() - t_fit
    timings["total"] = time.perf_counter() - t_start
    timings["evaluations"] = objective.evaluations
    timings["render_evaluations"] = objective.render_evaluations
    if timings.get("full_evaluations"):
        timings["seconds_per_render_iteration"] = timings["full"] / timings["full_evaluations"]
    notes = [f"init {name!r} skipped: {why}" for name, why in unseen.items()]
    if objective.has_mask and not objective.has_keypoints:
        notes.append("no keypoints: global and body stages used the silhouette")
    for name in scores:
        scores[name] = {k: (_floats(v) if isinstance(v, dict) else float(v))
                        for k, v in scores[name].items()}
    return FitResult(params=params, model_name=model.name, vertices=vertices, joints=joints,
                     faces=np.asarray(model.faces), init=best, losses=unweighted,
                     weighted_losses=weighted, iou=iou, soft_iou=soft_iou, keypoint_error_px=kp_err,
                     history=history, init_scores=scores, timings=timings, config=config,
                     view_names=[v.name for v in views], targets=targets,
                     projected_keypoints=projected, notes=notes, stages=stage_log,
                     view_keypoints=[v.keypoints_full for v in views])


def _starts_in_view(model, views, starts: dict) -> tuple[dict, dict]:
    """Keep the initial configurations every camera sees; return them and, per dropped
    init, why. A start pose can leave a tight crop (``arms_up`` raises the hands above the
    head) while the others fit: only when no start is seen is the input at fault, and then
    :class:`InputError` says why for the first one."""
    kept, unseen = {}, {}
    for name, pose in starts.items():
        joints = model(pose).joints.numpy()[0]
        for v in views:
            try:
                check_camera_sees(v.camera, joints)
            except InputError as error:
                unseen[name] = (f"view {v.name}: the camera does not see the body placed from "
                                f"the targets (init {name!r}): {error}")
                break
        else:
            kept[name] = pose
    if not kept:
        raise InputError(next(iter(unseen.values())))
    if unseen:
        warnings.warn(f"fit: init(s) {sorted(unseen)} skipped, the camera does not see them "
                      f"(see FitResult.notes)", stacklevel=3)
    return kept, unseen


def _full_layout(model, params, groups, config, fit_face, lower, upper, latent=None) -> _Layout:
    return _Layout(base=params.numpy(), theta_free=_free_theta(model, groups), root_free=True,
                   R_ref=_root_rotation(params), trans_free=True, beta_b_free=config.fit_shape,
                   beta_f_free=fit_face, lower=lower, upper=upper, beta_bound=config.beta_bound,
                   latent=latent)


def _tqdm():
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm


def hard_iou(image, target, threshold: float = 0.5) -> float:
    """IoU of two coverage images thresholded at ``threshold`` (1.0 when both are empty)."""
    a = np.asarray(image) >= threshold
    b = np.asarray(target) >= threshold
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union


def _final_iou(views, model, vertices, config, losses):
    """Silhouette IoU per view (hard, masks thresholded at 0.5; and soft), from a primal
    render at the input (or ``eval_size``) resolution."""
    from ghum_dr.scenes import SilhouetteRenderer

    out, soft = [], []
    for v in views:
        if v.mask_full is None:
            out.append(None)
            soft.append(None)
            continue
        cam, mask = v.camera, v.mask_full
        if config.eval_size and max(cam.width, cam.height) > config.eval_size:
            scale = config.eval_size / max(cam.width, cam.height)
            cam = _scaled_camera(cam, scale)
            mask = _resample_mask(mask, cam, scale)
        r = SilhouetteRenderer(cam, model.faces, vertices, config.eval_spp, 1)
        with dr.suspend_grad():
            img = r.render(None, seed=12345).numpy()
        out.append(hard_iou(img, mask))
        soft.append(losses.iou(img, mask))
    return out, soft


def _keypoint_errors(views, kpm, out):
    errors, projected = [], []
    for v in views:
        e, proj = {}, {}
        for set_name, (pts, conf) in v.keypoints_full.items():
            p3 = kpm_points_np(kpm, out, set_name)
            uv = v.camera.project(p3)
            proj[set_name] = uv
            ok = conf > 0
            if ok.any():
                d = np.linalg.norm(uv[ok] - pts[ok], axis=1)
                e[set_name] = {"mean": float(d.mean()), "median": float(np.median(d)),
                               "max": float(d.max()), "count": int(ok.sum())}
        errors.append(e)
        projected.append(proj)
    return errors, projected
