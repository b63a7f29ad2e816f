"""Block coordinate descent and the training tooling: planted-corrective recovery, the
pose estimator, checkpoint/resume, configs and bad input."""
import json

import numpy as np
import pytest

import ghum_dr
from ghum_dr.model_drjit import TensorXf
from ghum_dr.train.bcd import BlockCoordinateDescent
from ghum_dr.train.config import DEFAULTS, ConfigError, TrainConfig
from ghum_dr.train.data import DataError, RegistrationSet
from ghum_dr.train.pose_estimator import estimate_poses
from ghum_dr.train.synthetic import planted_psd, synthetic_set


@pytest.fixture(scope="module")
def ghuml():
    """The artist GHUML by name (whatever ``ghum_dr.load("ghuml")`` is): training starts from it."""
    return ghum_dr.load("ghuml-artist")


@pytest.fixture(scope="module")
def planted(ghuml):
    return planted_psd(ghuml, seed=0)


@pytest.fixture(scope="module")
def dataset(ghuml, planted):
    return synthetic_set(ghuml, subjects=2, poses=5, seed=3, planted=planted)


def _bcd(model, data, **overrides):
    cfg = dict(DEFAULTS["bcd"], pose_every=0, train_skinning=False, train_regressor=False, lr=3e-3)
    cfg.update(overrides)
    beta = {s: np.zeros(model.n_shape) for s in data.rest}
    bcd = BlockCoordinateDescent(model, data, beta, cfg, seed=0)
    bcd.latents.beta_b[:] = _true_betas(model, data)
    return bcd


def _true_betas(model, data):
    basis, mean = model.arrays["shape_basis"].astype(float), model.arrays["vertices"].astype(float).ravel()
    return np.stack([np.linalg.lstsq(basis.T, data.rest[int(s)].ravel() - mean, rcond=None)[0] for s in data.subjects])


@pytest.mark.slow
def test_bcd_recovers_a_planted_pose_corrective(ghuml, dataset, planted):
    """Poses fixed at the truth, PSD alone: the data term falls and the learned corrective
    matches the planted one on the training poses (10 poses are too few to generalise to
    new poses; that needs the scan world's data)."""
    bcd = _bcd(ghuml, dataset, batch=4, lr=3e-3, lr_scale_psd=1.0,  # fast, weakly regularised
               w_psd_magnitude=1e-3, w_psd_smooth=1e-2)
    history = bcd.run(25, progress=False)
    assert history[-1]["data"] < 0.4 * history[0]["data"]
    theta = TensorXf(dataset.theta.astype(np.float32))
    truth, learned = planted(theta).numpy(), bcd.psd(theta).numpy()
    assert np.abs(learned - truth).mean() < 0.5 * np.abs(truth).mean()


def test_resume_equals_uninterrupted(ghuml, dataset, tmp_path, one_thread):
    whole = _bcd(ghuml, dataset, train_skinning=True, train_regressor=True)
    whole.run(2, progress=False)
    first = _bcd(ghuml, dataset, train_skinning=True, train_regressor=True)
    first.run(1, tmp_path / "ck.npz", progress=False)
    resumed = _bcd(ghuml, dataset, train_skinning=True, train_regressor=True)
    resumed.load(tmp_path / "ck.npz")
    assert resumed.epoch == 1
    resumed.run(2, progress=False)
    for a, b in zip(whole.opt.params, resumed.opt.params):
        assert np.abs(a.numpy() - b.numpy()).max() <= 1e-6 * (1 + np.abs(a.numpy()).max()), a.shape
    assert resumed.history[-1]["data"] == pytest.approx(whole.history[-1]["data"], rel=1e-4)


def test_pose_estimator_recovers_known_pose_within_limits(ghuml):
    truth = ghuml.sample(2, seed=5, pose_scale=0.2)
    targets = ghuml(truth).vertices.numpy()
    init = truth.numpy()
    init.theta = truth.theta + np.random.default_rng(0).normal(size=truth.theta.shape) * 0.05
    fit = estimate_poses(ghuml, targets, np.ones(targets.shape[:2]), ghuml.clamp(init),
                         iterations=150, global_iterations=0)
    lower, upper = ghuml.joint_limits
    assert (fit.params.theta >= lower - 1e-9).all() and (fit.params.theta <= upper + 1e-9).all()
    assert fit.errors.max() < 1.5e-3  # metres, from ~1 cm at the perturbed start
    start = np.linalg.norm(ghuml(ghuml.clamp(init)).vertices.numpy() - targets, axis=-1).mean()
    assert fit.errors.mean() < 0.3 * start


def test_data_filter_masks_close_ups(ghuml):
    rest = {0: ghuml.rest_vertices}
    data = RegistrationSet.from_arrays(ghuml, np.stack([ghuml.rest_vertices] * 3), [0, 0, 0],
                                       ["body", "head", "hand_l"], rest)
    assert data.masks[0].all()
    assert data.masks[1][ghuml.face_mask].all() and not data.masks[1][ghuml.hand_l_mask].any()
    assert data.masks[2][ghuml.hand_l_mask].all() and data.masks[2].sum() == ghuml.hand_l_mask.sum()


def test_bad_registrations_give_clear_errors(ghuml):
    rest = {0: ghuml.rest_vertices}
    with pytest.raises(DataError, match="wrong topology"):
        RegistrationSet.from_arrays(ghuml, np.zeros((1, 100, 3)), [0], ["body"], rest)
    bad = np.stack([ghuml.rest_vertices])
    bad[0, 5, 1] = np.nan
    with pytest.raises(DataError, match="NaN"):
        RegistrationSet.from_arrays(ghuml, bad, [0], ["body"], rest)
    with pytest.raises(DataError, match="empty"):
        RegistrationSet.from_arrays(ghuml, np.zeros((0, ghuml.n_vertices, 3)), [], [], rest)
    with pytest.raises(DataError, match="no rest shape"):
        RegistrationSet.from_arrays(ghuml, np.stack([ghuml.rest_vertices]), [7], ["body"], rest)
    with pytest.raises(DataError, match="unknown item kinds"):
        RegistrationSet.from_arrays(ghuml, np.stack([ghuml.rest_vertices]), [0], ["torso"], rest)
    with pytest.raises(DataError, match="does not exist"):
        RegistrationSet.from_world_truth("/nonexistent/world", ghuml)


def test_config_rejects_unknown_keys_and_bad_values(tmp_path):
    with pytest.raises(ConfigError, match="unknown config key.*'lr_typo'"):
        TrainConfig({"bcd": {"lr_typo": 1.0}})
    with pytest.raises(ConfigError, match="unknown config key"):
        TrainConfig({"epochs": 3})
    with pytest.raises(ConfigError, match="must be float"):
        TrainConfig({"bcd": {"lr": "fast"}})
    with pytest.raises(ConfigError, match="model must be"):
        TrainConfig({"model": "smpl"})
    path = tmp_path / "c.json"
    path.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        TrainConfig.load(path)
    path.write_text(json.dumps({"bcd": {"epochs": 2, "lr": 1}}))
    cfg = TrainConfig.load(path)
    assert cfg["bcd"]["epochs"] == 2 and cfg["bcd"]["lr"] == 1.0 and cfg["shape"]["latent"] == 16


def test_shipped_configs_are_valid():
    from pathlib import Path
    import ghum_dr.train
    for path in (Path(ghum_dr.train.__file__).parent / "configs").glob("*.json"):
        TrainConfig.load(path)


def _registration_folders(model, data, root, hand_item: int):
    """``data`` written the way registration (R) writes it: ``<regs>/<id>/registration.npz``
    (vertices, theta, translation, rest_vertices, model) next to a scan world that lists the
    items (manifest plus placeholder item files: from_registrations reads item metadata only).
    Item ``hand_item`` becomes a left-hand close-up; non-neutral items carry a perturbed
    rest shape (the neutral item's must win)."""
    from ghum_dr.world.dataset import FORMAT
    world, regs = root / "world", root / "registrations"
    items = []
    for i, item_id in enumerate(data.ids):
        kind = "hand_l" if i == hand_item else "body"
        pose_kind = "gesture" if i == hand_item else str(data.pose_kinds[i])
        items.append({"id": item_id, "subject": int(data.subjects[i]), "kind": kind, "pose_kind": pose_kind,
                      "split": "train" if data.subjects[i] == 0 else "test"})
        for sub, ext in (("meta", "json"), ("scans", "ply"), ("truth", "npz")):
            (world / sub).mkdir(parents=True, exist_ok=True)
            (world / sub / f"{item_id}.{ext}").write_text("")
        rest = data.rest[int(data.subjects[i])] + (0 if pose_kind == "neutral" else 1e-3)
        (regs / item_id).mkdir(parents=True)
        np.savez(regs / item_id / "registration.npz", vertices=data.vertices[i], theta=data.theta[i],
                 translation=data.translation[i], rest_vertices=rest, model=np.array("ghuml"))
    (world / "world.json").write_text(json.dumps({"format": FORMAT, "config": {}, "subjects": [], "items": items}))
    return world, regs


def test_registrations_are_read_with_their_metadata_and_filters(ghuml, dataset, tmp_path):
    world, regs = _registration_folders(ghuml, dataset, tmp_path, hand_item=2)
    data = RegistrationSet.from_registrations(regs, world, ghuml)
    assert data.ids == dataset.ids and len(data) == len(dataset)
    assert np.abs(data.vertices - dataset.vertices).max() < 1e-12
    assert np.abs(data.theta - dataset.theta).max() < 1e-12 and np.abs(data.translation - dataset.translation).max() < 1e-12
    for s in (0, 1):
        assert np.abs(data.rest[s] - dataset.rest[s]).max() < 1e-12  # the neutral item's rest shape
    assert data.kinds[2] == "hand_l" and data.masks[2].sum() == ghuml.hand_l_mask.sum()
    assert data.masks[2][ghuml.hand_l_mask].all() and data.masks[0].all()
    train = RegistrationSet.from_registrations(regs, world, ghuml, splits=("train",))
    assert set(train.subjects) == {0} and set(train.splits) == {"train"}
    (regs / dataset.ids[1] / "registration.npz").unlink()  # items without a registration are skipped
    assert len(RegistrationSet.from_registrations(regs, world, ghuml)) == len(dataset) - 1


@pytest.mark.parametrize("problem, message", [
    ("model", "registers model 'ghum'"), ("topology", "wrong topology"), ("nan", "NaN"), ("none", "no registrations")])
def test_bad_registration_folders_give_clear_errors(ghuml, dataset, tmp_path, problem, message):
    world, regs = _registration_folders(ghuml, dataset, tmp_path, hand_item=2)
    path = regs / dataset.ids[0] / "registration.npz"
    with np.load(path) as f:
        arrays = dict(f)
    if problem == "model":
        arrays["model"] = np.array("ghum")
    elif problem == "topology":
        arrays["vertices"] = arrays["vertices"][:100]
    elif problem == "nan":
        arrays["vertices"][3, 1] = np.nan
    if problem == "none":
        for item_id in dataset.ids:
            (regs / item_id / "registration.npz").unlink()
    else:
        np.savez(path, **arrays)
    with pytest.raises(DataError, match=message):
        RegistrationSet.from_registrations(regs, world, ghuml)


@pytest.mark.slow
def test_training_pipeline_end_to_end(tmp_path):
    """``train`` on a tiny synthetic config: every stage runs, the assets are written under
    the family name with the PSD factorised to the configured rank, they load as a model,
    and the report holds the Table-2 columns of the artist, trained and unfactorised models."""
    from ghum_dr.model_drjit import GhumModel, PoseSpaceDeformation
    from ghum_dr.train.loop import train
    config = TrainConfig({
        "model": "ghuml", "out": str(tmp_path / "run"), "seed": 1,
        "shape": {"population": 20, "test_population": 5, "latent": 16, "epochs": 1},
        "expression": {"samples": 40, "test_samples": 10, "latent": 20, "epochs": 1},
        "data": {"source": "synthetic", "synthetic_subjects": 2, "synthetic_poses": 2},
        "bcd": {"epochs": 2, "pose_every": 1, "pose_iterations": 3, "eval_iterations": 3},
        "export": {"psd_rank": 4}})
    report = train(config, progress=False)
    assert report["model"] == "ghuml" and report["psd_factorisation"]["rank"] == 4
    assert {"artist", "trained", "dense_psd", "no_psd"} <= set(report["test"]["mm"])
    assert len(report["bcd_history"]) == 2
    for key, path in report["assets"].items():
        assert path.endswith(f"trained_ghuml{'_pca' if key == 'pca' else ''}.npz")
        with np.load(path) as f:
            arrays = {k: f[k] for k in f.files}
        assert arrays["psd_projection"].shape == (32, 4)
        model = GhumModel("ghuml", arrays, ghum_dr.load_skeleton())
        assert type(model.pose_correctives) is PoseSpaceDeformation
        assert np.isfinite(model(model.sample(1, seed=0)).vertices.numpy()).all()
