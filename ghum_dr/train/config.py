"""Training configuration: JSON with fixed sections and keys (unknown keys are errors).

    {"model": "ghuml", "out": "out/train_small", "seed": 0,
     "shape": {...}, "expression": {...}, "bcd": {...}, "data": {...}, "export": {...}}

Every key and its default is listed in :data:`DEFAULTS` (one source of truth); see
``ghum_dr/train/configs/small.json`` (minutes) and ``full.json`` (the shipped models).
"""
from __future__ import annotations

import copy
import json
from pathlib import Path

DEFAULTS = {
    "model": "ghuml",                 # "ghum" or "ghuml"
    "out": "out/train",
    "seed": 0,
    "shape": {                        # body shape VAE + PCA on MakeHuman rest shapes (A-pose)
        "population": 200, "test_population": 50, "latent": 16, "epochs": 200, "batch": 64,
        "lr": 1e-3, "kl_weight": 1e-5, "ablation_latents": [], "ablation_epochs": 50,
    },
    "expression": {                   # face VAE + PCA on random face-unit combinations
        "samples": 1000, "test_samples": 200, "latent": 20, "epochs": 200, "batch": 64,
        "lr": 1e-3, "kl_weight": 1e-5, "ablation_latents": [], "ablation_epochs": 50,
    },
    "data": {                         # posed training data for block coordinate descent
        "source": "synthetic",        # "world" (ground truth), "registrations", "synthetic"
        "world": "", "registrations": "", "limit": 0,
        "synthetic_subjects": 4, "synthetic_poses": 6,
    },
    "bcd": {                          # block coordinate descent (sec. 3)
        "epochs": 20, "pose_every": 10, "batch": 64, "lr": 1e-3,
        "lr_scale_psd": 0.01, "lr_scale_skin": 1.0, "lr_scale_regressor": 0.1,  # x lr, per part
        "pose_iterations": 40, "eval_iterations": 60,
        "train_psd": True, "train_skinning": True, "train_regressor": True,
        # data term in mm, PSD penalties in mm^2 (see bcd.BlockCoordinateDescent.loss)
        "w_psd_magnitude": 0.1, "w_psd_smooth": 1.0, "w_psd_filter": 1.0, "w_psd_l1": 2e-6,
        "w_skin_smooth": 0.1, "w_skin_prior": 100.0, "w_mesh_smooth": 0.0,
        "w_regressor_l1": 1e-3, "w_regressor_magnitude": 20.0, "w_regressor_alignment": 10.0,
        "checkpoint_every": 1,
    },
    "export": {                       # the shipped assets (not part of a checkpoint's identity)
        # rank of the PSD output layer in the assets (train.psd.factorise; 0: all H units):
        # the model reads this many PSD latents per vertex, which sets its forward speed
        "psd_rank": 8,
    },
}


class ConfigError(ValueError):
    """A training configuration with unknown keys, wrong types or bad values."""


def _merge(defaults: dict, given: dict, where: str) -> dict:
    unknown = sorted(set(given) - set(defaults))
    if unknown:
        raise ConfigError(f"unknown config key(s) {unknown} in {where or 'the top level'}; "
                          f"valid keys: {sorted(defaults)}.")
    out = copy.deepcopy(defaults)
    for key, value in given.items():
        if isinstance(defaults[key], dict):
            if not isinstance(value, dict):
                raise ConfigError(f"config key {where + key!r} must be an object.")
            out[key] = _merge(defaults[key], value, f"{where}{key}.")
        else:
            kind = type(defaults[key])
            ok = isinstance(value, kind) or (kind is float and isinstance(value, int) and not isinstance(value, bool))
            if not ok:
                raise ConfigError(f"config key {where + key!r} must be {kind.__name__}, got {value!r}.")
            out[key] = float(value) if kind is float else value
    return out


class TrainConfig(dict):
    """A validated configuration (a dict with attribute-free access: ``cfg["bcd"]["lr"]``)."""

    def __init__(self, given: dict | None = None):
        super().__init__(_merge(DEFAULTS, given or {}, ""))
        if self["model"] not in ("ghum", "ghuml"):
            raise ConfigError(f"model must be 'ghum' or 'ghuml', got {self['model']!r}.")
        if self["data"]["source"] not in ("world", "registrations", "synthetic"):
            raise ConfigError(f"data.source must be world, registrations or synthetic, got {self['data']['source']!r}.")
        for section in ("shape", "expression", "bcd"):
            if self[section]["epochs"] < 0 or self[section]["batch"] < 1:
                raise ConfigError(f"{section}.epochs must be >= 0 and {section}.batch >= 1.")

    @classmethod
    def load(cls, path) -> "TrainConfig":
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file {path} does not exist.")
        try:
            given = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise ConfigError(f"config file {path} is not valid JSON: {error}.") from error
        if not isinstance(given, dict):
            raise ConfigError(f"config file {path} must hold a JSON object.")
        return cls(given)
