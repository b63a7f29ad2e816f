"""``train(config)``: the whole pipeline, resumable, writing everything under ``config["out"]``.

Stages (each cached in ``out/``; a rerun resumes):
1. body shape VAE + PCA on sampled MakeHuman rest shapes (``shape.npz``, held-out test set);
2. facial expression VAE + PCA on face-unit combinations (``expression.npz``);
3. block coordinate descent on posed data (``bcd_checkpoint.npz`` after every epoch);
4. evaluation on the test split vs the artist model, the trained assets
   (``trained_<model>.npz`` VAE and ``trained_<model>_pca.npz``), ``report.json``, plots.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

import ghum_dr
from ghum_dr.model_drjit import GhumModel, TensorXf
from ghum_dr.train import shapes
from ghum_dr.train.assemble import model_arrays
from ghum_dr.train.bcd import BlockCoordinateDescent
from ghum_dr.train.config import TrainConfig
from ghum_dr.train.data import RegistrationSet, save_json
from ghum_dr.train.evaluate import evaluate, plot_curves
from ghum_dr.train.vae import VAE
from ghum_dr.train.vae_training import vae_and_pca


def train(config: TrainConfig, progress: bool = True) -> dict:
    """Run (or resume) every stage; returns the report (also ``out/report.json``)."""
    out = Path(config["out"])
    out.mkdir(parents=True, exist_ok=True)
    save_json(out / "config.json", dict(config))
    start = time.perf_counter()
    artist = ghum_dr.load(f"{config['model']}-artist")  # training starts from the artist model,
    artist.name = config["model"]  # whatever the default is; files and reports use the family name
    shape_vae, shape_pca, shape_report = _latent_stage(out / "shape.npz", artist, config, "shape", progress)
    expr_vae, expr_pca, expr_report = _latent_stage(out / "expression.npz", artist, config, "expression", progress)
    learned = GhumModel(artist.name, model_arrays(artist.arrays, shape=shape_vae, expression=expr_vae), artist.skeleton)
    data = load_data(config, artist)
    train_set = data.subset(split=("train", "val")) if (data.splits != "test").any() else data
    bcd = BlockCoordinateDescent(learned, train_set, encode_subjects(learned, shape_vae, train_set.rest),
                                 config["bcd"], config["seed"])
    checkpoint = out / "bcd_checkpoint.npz"
    if checkpoint.is_file():
        bcd.load(checkpoint, expected={"bcd": config["bcd"], "data": config["data"], "seed": config["seed"]})
    bcd.tag = {"bcd": config["bcd"], "data": config["data"], "seed": config["seed"]}
    bcd.run(config["bcd"]["epochs"], checkpoint, progress)
    arrays, psd_error = bcd.exported_arrays(config["export"]["psd_rank"])
    assets = {"vae": out / f"trained_{artist.name}.npz", "pca": out / f"trained_{artist.name}_pca.npz"}
    _save_npz(assets["vae"], arrays)
    _save_npz(assets["pca"], model_arrays(arrays, shape=shape_pca, expression=expr_pca))
    report = {"model": artist.name, "config": dict(config), "data": data.source,
              "items": {"train": len(train_set), "total": len(data)},
              "shape": shape_report, "expression": expr_report, "bcd_history": bcd.history,
              "assets": {k: str(v) for k, v in assets.items()},
              "psd_factorisation": {"rank": config["export"]["psd_rank"],
                                    "relative_offset_error_on_training_poses": psd_error}}
    test = data.subset(split="test") if (data.splits == "test").any() else None
    if test is not None:
        dense = bcd.exported_arrays(0)[0] if config["export"]["psd_rank"] > 0 else None
        variants, variant_shapes = ablation_variants(artist, arrays, shape_vae, shape_pca, expr_vae, expr_pca, dense)
        report["test"] = evaluate(artist, variants, variant_shapes, test, config["bcd"]["eval_iterations"], out)
    report["seconds"] = time.perf_counter() - start
    plot_curves(report, out)
    save_json(out / "report.json", report)
    return report


def ablation_variants(artist, arrays, shape_vae, shape_pca, expr_vae, expr_pca, dense_psd=None):
    """The trained model and its ablations (name -> arrays, name -> shape space):
    trained (VAE), trained_pca (linear spaces), no_psd (trained without correctives),
    artist_skinning (trained with the artist's weights: initial vs optimised skinning),
    latents_only (the learned shape/expression spaces on the artist's rig), rig_only, and
    dense_psd (``dense_psd`` arrays: the trained model before its PSD was factorised)."""
    no_psd = {k: v for k, v in arrays.items() if not k.startswith("psd_")}
    variants = {
        "trained": arrays,
        "trained_pca": model_arrays(arrays, shape=shape_pca, expression=expr_pca),
        "no_psd": no_psd,
        "artist_skinning": model_arrays(arrays, skin_weights=artist.arrays["skin_weights"]),
        "latents_only": model_arrays(artist.arrays, shape=shape_vae, expression=expr_vae),
        # the artist's own shape/expression spaces with the trained rig (PSD, skinning,
        # regressor): isolates what block coordinate descent learned
        "rig_only": {**{k: v for k, v in arrays.items() if not k.startswith(("shape_decoder_", "expression_decoder_"))},
                     **{k: artist.arrays[k] for k in ("vertices", "shape_basis", "shape_std", "expression_basis")}},
    }
    if dense_psd is not None:
        variants["dense_psd"] = dense_psd
    artist_space = (artist.arrays["vertices"].ravel().astype(np.float64), artist.arrays["shape_basis"].astype(np.float64))
    shapes_of = {name: shape_pca if name == "trained_pca" else shape_vae for name in variants}
    shapes_of["rig_only"] = artist_space
    return variants, shapes_of


def _latent_stage(path: Path, model, config, kind: str, progress: bool):
    """Train (or load) the VAE + PCA of one latent space, with its ablation over latent sizes."""
    cfg = config[kind]
    seed = config["seed"]
    centred = kind == "shape"
    if kind == "shape":
        train_x = shapes.body_shapes(model, cfg["population"], seed + 11)
        test_x = shapes.body_shapes(model, cfg["test_population"], seed + 12, mirror=False)
    else:
        train_x = shapes.expressions(model, cfg["samples"], seed + 21)
        test_x = shapes.expressions(model, cfg["test_samples"], seed + 22)
    vae = VAE.from_pca(train_x, cfg["latent"], centred)
    if path.is_file():  # resume: reuse the stage if it was trained with this configuration
        with np.load(path, allow_pickle=False) as f:
            report = json.loads(str(f["report"]))
            if report.get("config") == {**cfg, "seed": seed}:
                vae.load_arrays(dict(f), kind)
                return vae, _pca_of(train_x, cfg["latent"], centred), report
    vae, pca_model, metrics = vae_and_pca(train_x, test_x, cfg["latent"], cfg, seed, centred, kind, progress)
    ablation = []
    for latent in cfg["ablation_latents"]:
        short = {**cfg, "epochs": cfg["ablation_epochs"]}  # the ablation's VAEs train shorter
        _, _, m = vae_and_pca(train_x, test_x, latent, short, seed, centred, f"{kind} L={latent}", progress)
        ablation.append({k: v for k, v in m.items() if k != "history"})
    report = {**metrics, "ablation": ablation, "train_size": len(train_x), "test_size": len(test_x),
              "config": {**cfg, "seed": seed}}
    from ghum_dr.io import atomic_path, commit
    final, tmp = atomic_path(path)
    with open(tmp, "wb") as f:
        np.savez(f, report=json.dumps(report), **vae.arrays(kind))
    commit(tmp, final)
    return vae, pca_model, report


def _pca_of(data, latent, centred):
    from ghum_dr.train.vae import pca
    mean, basis, _ = pca(data, latent, centred)
    return mean, basis


def encode_subjects(model: GhumModel, shape, rest: dict) -> dict:
    """Subject -> beta_b (Kb,): the VAE encoder's mean, or the PCA projection, of its rest shape."""
    subjects = sorted(rest)
    x = np.stack([rest[s].ravel() for s in subjects])
    if isinstance(shape, VAE):
        beta = shape.encode(TensorXf(np.ascontiguousarray(x, np.float32)))[0].numpy()
    else:
        mean, basis = shape
        beta = np.linalg.lstsq(basis.T, (x - mean).T, rcond=None)[0].T
    return {s: np.asarray(b, np.float64) for s, b in zip(subjects, beta)}


def load_data(config, model) -> RegistrationSet:
    d = config["data"]
    limit = d["limit"] or None
    if d["source"] == "world":
        return RegistrationSet.from_world_truth(d["world"], model, limit=limit)
    if d["source"] == "registrations":
        return RegistrationSet.from_registrations(d["registrations"], d["world"], model)
    from ghum_dr.train.synthetic import planted_psd, synthetic_set
    n = d["synthetic_subjects"]
    splits = ["test" if s == n - 1 and n > 1 else "train" for s in range(n)]
    return synthetic_set(model, n, d["synthetic_poses"], config["seed"] + 31,
                         planted=planted_psd(model, config["seed"]), splits=splits)


def _save_npz(path: Path, arrays: dict) -> None:
    from ghum_dr.template.build import save_npz
    save_npz(path, arrays)
