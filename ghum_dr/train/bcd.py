"""Block coordinate descent (sec. 3): alternate the pose estimator (theta, translation and
the head items' expression per item, L-BFGS-B) with Adam updates of the model's learned
parts (PSD, skinning weights, joint-regressor correction) at fixed poses.

State that a checkpoint holds: every trainable tensor, Adam's moments, the per-item poses
and latents, the epoch and the loss history. Shuffling uses ``seed + epoch``, so a resumed
run replays exactly the epochs an uninterrupted one would.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

import drjit as dr
from ghum_dr.model_drjit import Float, GhumModel, Params, PoseSpaceDeformation, TensorXf, _aligned_float
from ghum_dr.train import losses
from ghum_dr.train.assemble import model_arrays
from ghum_dr.train.data import RegistrationSet
from ghum_dr.train.optim import Adam
from ghum_dr.train.pose_estimator import estimate_poses
from ghum_dr.train.psd import factorise, initial_psd
from ghum_dr.train.regressor import JointCorrection, bone_alignment
from ghum_dr.train.skinning import SkinningWeights, SkinSmoothness

# Learning-rate scale per component (config keys): Adam moves every entry by ~lr per step,
# and one PSD output entry moves a vertex by ~entry x hidden activation (32 units), so the
# PSD's step is kept at ~1e-5 (the paper's learning rate): at 1e-3 the first steps threw
# the fit off by millimetres.
LR_SCALE = {"psd": "lr_scale_psd", "skin": "lr_scale_skin", "regressor": "lr_scale_regressor"}


@dataclasses.dataclass
class Latents:
    """Per-item model inputs (numpy): poses and latents, (M, ...)."""

    theta: np.ndarray
    translation: np.ndarray
    beta_b: np.ndarray
    beta_f: np.ndarray

    def rows(self, idx) -> Params:
        return Params(self.theta[idx], self.translation[idx], self.beta_b[idx], self.beta_f[idx])

    def set_rows(self, idx, p: Params) -> None:
        for f in ("theta", "translation", "beta_b", "beta_f"):
            getattr(self, f)[idx] = getattr(p, f)


class BlockCoordinateDescent:
    """Trains PSD, skinning and the regressor correction of ``base`` (a GhumModel whose
    shape/expression spaces are already learned) on ``data``; ``beta_b`` (S, Kb) per subject."""

    def __init__(self, base: GhumModel, data: RegistrationSet, subject_beta: dict, cfg: dict, seed: int):
        data.check_topology(base)
        self.cfg, self.seed, self.data = cfg, seed, data
        a = base.arrays
        self.skin = SkinningWeights(a["skin_joints"], a["skin_weights"])
        self.correction = JointCorrection(a["regressor_rows"], a["regressor_cols"], a["regressor_values"],
                                          a["skin_joints"], self.skin.support, base.skeleton.n_joints)
        self.psd = initial_psd(base.skeleton, base.n_vertices, seed)
        rows, cols, values = self.correction.merged()
        arrays = model_arrays(a, regressor=(rows, cols, values.numpy()))
        self.model = GhumModel(base.name, arrays, base.skeleton)
        self.model.shape_decoder, self.model.expression_decoder = base.shape_decoder, base.expression_decoder
        self.smooth = losses.EdgeSmoothness(base.rest_vertices, base.faces)
        self.skin_smooth = SkinSmoothness(a["skin_joints"], self.skin.support,
                                          self.smooth.i.numpy(), self.smooth.j.numpy(), np.sqrt(self.smooth.w2.numpy()))
        subjects = sorted(data.rest)
        self.rest_sample = np.stack([data.rest[s] for s in subjects[:8]])
        self.template_centres = base.rest_joints()
        m = len(data)
        theta = np.zeros((m, base.skeleton.n_dofs)) if data.theta is None else data.theta.copy()
        translation = np.zeros((m, 3)) if data.translation is None else data.translation.copy()
        if data.translation is None:  # centroid alignment as a starting point
            translation = np.stack([(data.vertices[i][data.masks[i]] - base.rest_vertices[data.masks[i]]).mean(0)
                                    for i in range(m)])
        self.latents = Latents(theta, translation,
                               np.stack([subject_beta[int(s)] for s in data.subjects]),
                               np.zeros((m, base.n_expression)))
        self.groups = self._groups()
        self.opt = Adam([p for _, ps in self.groups for p in ps], cfg["lr"])
        self.epoch, self.history = 0, []
        self.tag = {}  # configuration stored with checkpoints (resume refuses a different one)

    # -- parameters ----------------------------------------------------------------------
    def _groups(self):
        g = []
        if self.cfg["train_psd"]:
            g.append(("psd", self.psd.parameters))
        if self.cfg["train_skinning"]:
            g.append(("skin", self.skin.parameters))
        if self.cfg["train_regressor"]:
            g.append(("regressor", self.correction.parameters))
        for _, ps in g:
            for p in ps:
                dr.enable_grad(p)
        return g

    def _adopt(self, params: list) -> None:
        """Install the optimiser's new tensors into the components."""
        it = iter(params)
        for name, ps in self.groups:
            new = [next(it) for _ in ps]
            if name == "psd":
                self.psd.hidden_weight, self.psd.hidden_bias, self.psd.output_weight = new
            elif name == "skin":
                self.skin.logits, = new
            else:
                self.correction.delta, = new
        self.groups = [(n, self._current(n)) for n, _ in self.groups]

    def _current(self, name):
        return {"psd": self.psd.parameters, "skin": self.skin.parameters,
                "regressor": self.correction.parameters}[name]

    def install(self, model: GhumModel | None = None) -> GhumModel:
        """Put the current learned parts into ``model`` (default: the training model)."""
        model = self.model if model is None else model
        model.trainable["skin_weights"] = self.skin.weights()
        model.trainable["regressor_values"] = self.correction.merged()[2]
        model.pose_correctives = self.psd
        return model

    def exported_arrays(self, psd_rank: int = 0) -> tuple[dict, float]:
        """Asset arrays of the current model (numpy), regressor pruned of zero entries, and
        the PSD output layer factorised to rank ``psd_rank`` (0: kept whole) on the
        training poses. Returns (arrays, relative RMS error of the factorised PSD offsets
        on those poses)."""
        rows, cols, values = self.correction.merged()
        values = values.numpy()
        keep = np.abs(values) > 1e-7
        keep[:len(self.correction.base_rows)] = True
        psd, error = self.psd, 0.0
        if psd_rank > 0:
            psd, error = factorise(_detached(self.psd), self.latents.theta, psd_rank)
        arrays = model_arrays(self.model.arrays, skin_weights=self.skin.weights().numpy(),
                              regressor=(rows[keep], cols[keep], values[keep]), psd=psd)
        return arrays, error

    # -- one model update ------------------------------------------------------------------
    def loss(self, idx: np.ndarray) -> tuple[Float, dict]:
        cfg, batch = self.cfg, len(idx)
        p = self.latents.rows(idx).to_drjit()
        skin = self.skin.weights()
        values = self.correction.merged()[2]
        self.model.trainable["skin_weights"] = skin
        self.model.trainable["regressor_values"] = values
        offsets = self.psd(p.theta)
        self.model.pose_correctives = lambda theta: offsets
        out = self.model(p)
        mask = _aligned_float(self.data.masks[idx].astype(np.float32).ravel())
        target = _aligned_float(self.data.vertices[idx].ravel())
        n = self.model.n_vertices
        terms = {"data": losses.vertex_error(out.vertices, target, mask)}
        if cfg["train_psd"]:
            terms["psd_magnitude"] = cfg["w_psd_magnitude"] * losses.squared_magnitude(offsets, batch, n)
            terms["psd_smooth"] = cfg["w_psd_smooth"] * self.smooth(offsets, batch)
            terms["psd_filter"] = cfg["w_psd_filter"] * losses.outside_filter(offsets, mask, batch, n)
            terms["psd_l1"] = cfg["w_psd_l1"] * losses.l1(self.psd.output_weight)
        if cfg["train_skinning"]:
            terms["skin_smooth"] = cfg["w_skin_smooth"] * self.skin_smooth(skin)
            terms["skin_prior"] = cfg["w_skin_prior"] * self.skin.prior(skin)
        if cfg["w_mesh_smooth"] > 0:
            terms["mesh_smooth"] = cfg["w_mesh_smooth"] * self.smooth(out.vertices, batch)
        if cfg["train_regressor"]:
            corr = self.correction.correction()
            terms["regressor_l1"] = cfg["w_regressor_l1"] * losses.l1(corr)
            mag, align = Float(0.0), Float(0.0)
            for rest in self.rest_sample[:2]:
                delta_c = self.correction.centres(rest, corr)
                mag = mag + dr.sum(delta_c * delta_c) / (1e-4 * self.model.skeleton.n_joints)
                base = _aligned_float(self._base_centres(rest).ravel())
                align = align + bone_alignment(base + delta_c, self.template_centres, self.model.skeleton.parents)
            terms["regressor_magnitude"] = cfg["w_regressor_magnitude"] * mag / 2
            terms["regressor_alignment"] = cfg["w_regressor_alignment"] * align / 2
        # optimise in millimetres (data) and mm^2 (PSD penalties), so the config's weights are
        # O(0.01-100) numbers; ``terms`` keep SI units for the history
        scale = {"data": 1e3, "psd_magnitude": 1e6, "psd_smooth": 1e6, "psd_filter": 1e6, "mesh_smooth": 1e6,
                 "psd_l1": 1e3, "regressor_l1": 1.0}
        total = sum((scale.get(k, 1.0) * v for k, v in terms.items()), Float(0.0))
        return total, terms

    def _base_centres(self, rest: np.ndarray) -> np.ndarray:
        a = self.model.arrays
        n = len(self.correction.base_rows)
        dense = np.zeros((self.model.skeleton.n_joints, self.model.n_vertices))
        np.add.at(dense, (a["regressor_rows"][:n], a["regressor_cols"][:n]), a["regressor_values"][:n])
        return dense @ rest

    def model_epoch(self) -> dict:
        rng = np.random.default_rng(self.seed + self.epoch)
        order = rng.permutation(len(self.data))
        scale = [self.cfg[LR_SCALE[name]] for name, ps in self.groups for _ in ps]
        sums, count = {}, 0
        for start in range(0, len(order), self.cfg["batch"]):
            idx = np.sort(order[start:start + self.cfg["batch"]])
            total, terms = self.loss(idx)
            dr.backward(total)
            self.opt.step(scale)
            self._adopt(self.opt.params)
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v.numpy()[0]) * len(idx)
            count += len(idx)
        return {k: v / count for k, v in sums.items()}

    def pose_step(self, iterations: int, free_expression: bool = True) -> float:
        """Re-estimate every item's pose (and the head items' expression) under the current model."""
        model = self.install()
        for p in (self.model.trainable["skin_weights"], self.model.trainable["regressor_values"]):
            dr.disable_grad(p)
        model.trainable["skin_weights"] = dr.detach(self.skin.weights())
        model.trainable["regressor_values"] = dr.detach(self.correction.merged()[2])
        model.pose_correctives = _detached(self.psd)  # a PoseSpaceDeformation: runs in the kernels
        errors = np.zeros(len(self.data))
        for kind in np.unique(self.data.kinds):
            free = ("theta", "translation", "beta_f") if (kind == "head" and free_expression) else ("theta", "translation")
            rows = np.flatnonzero(self.data.kinds == kind)
            for start in range(0, len(rows), self.cfg["batch"]):
                idx = rows[start:start + self.cfg["batch"]]
                fit = estimate_poses(model, self.data.vertices[idx], self.data.masks[idx], self.latents.rows(idx),
                                     free=free, iterations=iterations, global_iterations=10 if self.epoch == 0 else 0)
                self.latents.set_rows(idx, fit.params)
                errors[idx] = fit.errors
        return float(errors.mean())

    def run(self, epochs: int, checkpoint: Path | None = None, progress: bool = True) -> list:
        """Train until ``epochs`` epochs are done (resuming from ``self.epoch``)."""
        bar = tqdm(total=epochs, initial=self.epoch, desc="bcd", disable=not progress, leave=False)
        while self.epoch < epochs:
            row = {"epoch": self.epoch}
            if self.cfg["pose_every"] > 0 and self.epoch % self.cfg["pose_every"] == 0:  # 0: poses fixed
                start = time.perf_counter()
                row["pose_error_mm"] = 1e3 * self.pose_step(self.cfg["pose_iterations"])
                row["pose_seconds"] = time.perf_counter() - start
            start = time.perf_counter()
            row.update(self.model_epoch())
            row["epoch_seconds"] = time.perf_counter() - start
            self.history.append(row)
            self.epoch += 1
            bar.update(1)
            bar.set_postfix(data_mm=f"{1e3 * row['data']:.2f}")
            if checkpoint is not None and (self.epoch % self.cfg["checkpoint_every"] == 0 or self.epoch == epochs):
                self.save(checkpoint)
        bar.close()
        return self.history

    # -- checkpoints --------------------------------------------------------------------
    def state(self) -> dict:
        out = {f"param{i}": p.numpy() for i, p in enumerate(self.opt.params)}
        out.update(self.opt.state())
        out.update({f"latent_{f}": getattr(self.latents, f) for f in ("theta", "translation", "beta_b", "beta_f")})
        import json
        out["epoch"] = np.array(self.epoch)
        out["history"] = np.array(json.dumps(self.history))
        out["tag"] = np.array(json.dumps(self.tag, sort_keys=True))
        return out

    def save(self, path: Path) -> None:
        from ghum_dr.io import atomic_path, commit
        path, tmp = atomic_path(path)
        with open(tmp, "wb") as f:
            np.savez(f, **self.state())
        commit(tmp, path)

    def load(self, path: Path, expected: dict | None = None) -> None:
        """Resume from a checkpoint written by :meth:`save` (with the same ``expected`` tag)."""
        import json
        from ghum_dr.train.config import ConfigError
        with np.load(path, allow_pickle=False) as s:
            if expected is not None and json.loads(str(s["tag"])) != json.loads(json.dumps(expected)):
                raise ConfigError(f"checkpoint {path} was written with another bcd/data configuration; "
                                  "use a new output folder or delete the checkpoint.")
            params = []
            for i, p in enumerate(self.opt.params):
                t = TensorXf(np.ascontiguousarray(s[f"param{i}"], np.float32))
                dr.enable_grad(t)
                params.append(t)
            self.opt.params = params
            self._adopt(params)
            self.opt.load_state(dict(s))
            for f in ("theta", "translation", "beta_b", "beta_f"):
                setattr(self.latents, f, np.array(s[f"latent_{f}"]))
            self.epoch = int(s["epoch"])
            self.history = json.loads(str(s["history"]))


def _detached(psd: PoseSpaceDeformation) -> PoseSpaceDeformation:
    """The PSD with weights detached from training (pose steps differentiate theta only)."""
    detach = lambda t: None if t is None else dr.detach(t)  # noqa: E731
    return PoseSpaceDeformation(psd.skeleton, detach(psd.hidden_weight), detach(psd.hidden_bias),
                                detach(psd.output_weight), detach(psd.projection))
