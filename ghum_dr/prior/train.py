"""Training the flow priors (maximum likelihood, Adam) and the baselines they are compared to.

``train_flow(flow, train, val, out_dir, ...)`` minimises the mean negative log-likelihood
of minibatches with Adam (written on Dr.Jit tensors so its state can be checkpointed),
evaluates the validation set every ``eval_every`` steps and keeps the best parameters.
Every ``checkpoint_every`` steps it writes ``<out_dir>/checkpoint.npz`` atomically
(parameters, Adam moments, best parameters, history); rerunning with the same
``out_dir`` resumes from it (minibatches are drawn from ``seed`` and the step number, so
a resumed run draws the same batches). ``loss_curve.png`` is written next to it.

Baselines on the same data: :class:`DiagonalGaussian` and :class:`GaussianMixture`
(full covariances, EM, k-means++ initialisation), both with ``log_prob(x) -> (N,)``.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ghum_dr import backend  # noqa: F401
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

from ghum_dr.io import atomic_path, commit  # noqa: E402
from ghum_dr.prior.flow import Flow, _tensor  # noqa: E402

LOG_2PI = math.log(2 * math.pi)


# ============================================================================ baselines
class DiagonalGaussian:
    """Independent Gaussians per dimension, fitted by maximum likelihood."""

    def __init__(self, data: np.ndarray, min_std: float = 1e-3):
        self.mean = data.mean(0)
        self.std = np.maximum(data.std(0), min_std)

    def log_prob(self, x) -> np.ndarray:
        r = (np.asarray(x) - self.mean) / self.std
        return -0.5 * np.sum(r * r, 1) - np.sum(np.log(self.std)) - 0.5 * len(self.mean) * LOG_2PI


class GaussianMixture:
    """K full-covariance Gaussians fitted by EM (covariances + ``reg`` I), seeded."""

    def __init__(self, data: np.ndarray, k: int, seed: int = 0, iterations: int = 100,
                 reg: float = 1e-4):
        rng = np.random.default_rng(seed)
        n, d = data.shape
        centres = [data[rng.integers(n)]]
        for _ in range(1, k):  # k-means++ seeding
            d2 = np.min([np.sum((data - c) ** 2, 1) for c in centres], axis=0)
            centres.append(data[rng.choice(n, p=d2 / d2.sum())])
        self.means = np.array(centres)
        self.covs = np.broadcast_to(np.cov(data.T) + reg * np.eye(d), (k, d, d)).copy()
        self.weights = np.full(k, 1.0 / k)
        self.reg = reg
        previous = -np.inf
        for _ in range(iterations):
            log_r = self._component_log_probs(data)
            total = _logsumexp(log_r)
            r = np.exp(log_r - total[:, None])
            nk = r.sum(0) + 1e-10
            self.weights = nk / n
            self.means = (r.T @ data) / nk[:, None]
            for j in range(k):
                c = data - self.means[j]
                self.covs[j] = (r[:, j, None] * c).T @ c / nk[j] + reg * np.eye(d)
            if total.mean() - previous < 1e-6:
                break
            previous = total.mean()

    def _component_log_probs(self, x):
        out = []
        for w, m, c in zip(self.weights, self.means, self.covs):
            L = np.linalg.cholesky(c)
            y = np.linalg.solve(L, (x - m).T)
            out.append(np.log(w) - 0.5 * np.sum(y * y, 0) - np.sum(np.log(np.diag(L)))
                       - 0.5 * len(m) * LOG_2PI)
        return np.stack(out, 1)

    def log_prob(self, x) -> np.ndarray:
        return _logsumexp(self._component_log_probs(np.asarray(x, float)))


def _logsumexp(a):
    m = a.max(1)
    return m + np.log(np.sum(np.exp(a - m[:, None]), 1))


def best_gmm(train, val, ks=(2, 4, 8, 16), seed: int = 0):
    """(GMM with the best validation log-likelihood over ``ks``, {k: val mean log-lik})."""
    scores, best = {}, None
    for k in ks:
        if k * train.shape[1] * 2 > len(train):
            continue
        g = GaussianMixture(train, k, seed=seed)
        scores[k] = float(g.log_prob(val).mean())
        if best is None or scores[k] > scores[best[0]]:
            best = (k, g)
    return best[1], scores


# ============================================================================ the flow
def _adam_state(params, keys):
    return ({k: dr.zeros(mi.TensorXf, params[k].shape) for k in keys},
            {k: dr.zeros(mi.TensorXf, params[k].shape) for k in keys})


def _numpy(d: dict) -> dict:
    return {k: np.asarray(v.numpy() if hasattr(v, "numpy") else v, np.float32) for k, v in d.items()}


def mean_log_prob(flow: Flow, data: np.ndarray, batch: int = 4096) -> float:
    """Mean log density (nats per sample) of ``data`` (N, D) under ``flow``."""
    return float(np.mean(np.concatenate([flow.log_prob(data[i:i + batch])
                                         for i in range(0, len(data), batch)])))


def train_flow(flow: Flow, train: np.ndarray, val: np.ndarray, out_dir, steps: int = 3000,
               batch: int = 256, lr: float = 1e-3, lr_final: float = 0.05, weight_decay: float = 1e-5,
               eval_every: int = 100, checkpoint_every: int = 500, seed: int = 0,
               progress: bool = True, stop_at: int | None = None, noise: float = 0.0,
               monitor: np.ndarray | None = None) -> dict:
    """Train ``flow`` in place (see the module docstring); returns the history dict.

    train, val: (N, D) angles in radians. lr decays cosine-wise to ``lr * lr_final``.
    On return the flow holds the parameters with the best validation log-likelihood.
    stop_at: end this run after that many steps (writing a checkpoint; for time-sliced
    training); a later call with the same arguments continues the same schedule.
    noise: std (radians) of Gaussian jitter added to each minibatch (smooths the density
    between the frames of the few mocap clips). monitor: optional (M, D) set whose mean
    log-likelihood is recorded at each evaluation (``history['monitor_nll']``; not used
    for model selection).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint.npz"
    keys = flow.trainable
    if not ckpt.is_file():
        flow.init_normalisation(train)
    params = flow.jit_params(requires_grad=True)
    m, v = _adam_state(params, keys)
    history = {"step": [], "train_nll": [], "val_nll": [], "monitor_nll": [], "seconds": []}
    start, best, elapsed = 0, (math.inf, None), 0.0
    if ckpt.is_file():
        with np.load(ckpt, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            flow.set_params({k[2:]: z[k] for k in z.files if k.startswith("p.")})
            params = flow.jit_params(requires_grad=True)
            m = {k: _tensor(z["m." + k]) for k in keys}
            v = {k: _tensor(z["v." + k]) for k in keys}
            start, history, elapsed = meta["step"], meta["history"], meta["elapsed"]
            best = (meta["best_val_nll"], {k[5:]: z[k] for k in z.files if k.startswith("best.")})
    b1, b2, eps = 0.9, 0.999, 1e-8
    end = steps if stop_at is None else min(steps, int(stop_at))
    bar = tqdm(range(start, end), desc="train flow", disable=not progress,
                  initial=start, total=steps)
    t0 = time.perf_counter()
    running = []
    for step in bar:
        rng = np.random.default_rng([seed, step])
        xb = train[rng.integers(len(train), size=batch)]
        if noise > 0:
            xb = xb + rng.normal(size=xb.shape) * noise
        x = _tensor(xb)
        loss = -dr.mean(flow.log_prob(x, params).array)
        dr.backward(loss)
        frac = step / max(steps - 1, 1)
        rate = lr * (lr_final + (1 - lr_final) * 0.5 * (1 + math.cos(math.pi * frac)))
        # opaque: per-step scalars as literals would recompile the update kernel every step
        rate_c1 = dr.opaque(mi.Float, rate / (1 - b1 ** (step + 1)))
        decay = dr.opaque(mi.Float, 1 - rate * weight_decay)
        inv_c2 = dr.opaque(mi.Float, 1 / (1 - b2 ** (step + 1)))
        for k in keys:
            g = dr.grad(params[k])
            m[k] = b1 * m[k] + (1 - b1) * g
            v[k] = b2 * v[k] + (1 - b2) * g * g
            new = dr.detach(params[k]) * decay - rate_c1 * m[k] / (dr.sqrt(v[k] * inv_c2) + eps)
            params[k] = new
            dr.enable_grad(params[k])
        dr.eval(params, m, v)
        running.append(float(loss.numpy()[0]))
        done = step + 1
        if done % eval_every == 0 or done == steps:
            flow.set_params(_numpy({k: params[k] for k in keys}))
            val_nll = -mean_log_prob(flow, val)
            history["step"].append(done)
            history["train_nll"].append(float(np.mean(running)))
            history["val_nll"].append(val_nll)
            if monitor is not None:
                history["monitor_nll"].append(-mean_log_prob(flow, monitor))
            history["seconds"].append(elapsed + time.perf_counter() - t0)
            running = []
            if val_nll < best[0]:
                best = (val_nll, _numpy({k: params[k] for k in keys}))
            bar.set_postfix(train=f"{history['train_nll'][-1]:.2f}", val=f"{val_nll:.2f}")
        if done % checkpoint_every == 0 or done == end:
            _save_checkpoint(ckpt, flow, params, m, v, keys, done, history,
                             elapsed + time.perf_counter() - t0, best)
    if best[1] is not None:
        flow.set_params(best[1])
    history["best_val_nll"] = best[0]
    history["train_seconds"] = history["seconds"][-1] if history["seconds"] else elapsed
    _loss_curve(out / "loss_curve.png", history)
    return history


def _save_checkpoint(path, flow, params, m, v, keys, step, history, elapsed, best):
    final, tmp = atomic_path(path)
    arrays = {"p." + k: val for k, val in _numpy({k: params[k] for k in keys}).items()}
    arrays.update({"p.mu": flow.params["mu"], "p.log_sigma": flow.params["log_sigma"]})
    arrays.update({"m." + k: val for k, val in _numpy(m).items()})
    arrays.update({"v." + k: val for k, val in _numpy(v).items()})
    if best[1] is not None:
        arrays.update({"best." + k: val for k, val in best[1].items()})
    meta = {"step": step, "history": history, "elapsed": elapsed, "best_val_nll": best[0]}
    with open(tmp, "wb") as fh:
        np.savez(fh, meta=json.dumps(meta), **arrays)
    commit(tmp, final)


def _loss_curve(path, history):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=110)
    ax.plot(history["step"], history["train_nll"], label="train (minibatch mean)")
    ax.plot(history["step"], history["val_nll"], label="validation")
    ax.set_xlabel("step")
    ax.set_ylabel("negative log-likelihood (nats)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    final, tmp = atomic_path(path)
    fig.savefig(tmp, format="png")
    plt.close(fig)
    commit(tmp, final)




# ============================================================================ the two priors
def _split_val(x: np.ndarray, fraction: float, seed: int):
    idx = np.random.default_rng(seed).permutation(len(x))
    n_val = max(1, int(round(fraction * len(x))))
    return x[idx[n_val:]], x[idx[:n_val]]


def evaluate(flow: Flow, train: np.ndarray, val: np.ndarray, test: np.ndarray, seed: int = 0) -> dict:
    """Held-out mean log-likelihood (nats per pose) of the flow and the two baselines fitted
    on ``train`` (GMM components chosen on ``val``), plus the flow's samples' limit rate."""
    gauss = DiagonalGaussian(train)
    gmm, gmm_scores = best_gmm(train, val, seed=seed)
    samples = flow.sample(2000, seed=seed + 1)
    inside = np.all((samples >= flow.lower - 1e-6) & (samples <= flow.upper + 1e-6), axis=1)
    return {"test_poses": int(len(test)), "train_poses": int(len(train)),
            "test_log_likelihood": {"flow": mean_log_prob(flow, test),
                                    "diagonal_gaussian": float(gauss.log_prob(test).mean()),
                                    f"gmm_{gmm.weights.size}": float(gmm.log_prob(test).mean())},
            "gmm_validation_by_k": gmm_scores,
            "samples_within_limits": float(inside.mean()),
            "parameters": flow.n_parameters(), "parameters_per_coupling": flow.n_parameters(True)}


#: Training settings of the shipped priors (``ghum-dr prior train`` defaults).
BODY_TRAINING = {"steps": 1200, "lr": 3e-4, "noise": 0.1, "weight_decay": 1e-4}
HAND_TRAINING = {"steps": 1500, "lr": 3e-4, "noise": 0.05, "weight_decay": 1e-4}
VALIDATION_CLIPS = 3


def train_priors(out_dir, dataset=None, steps_body: int | None = None, steps_hand: int | None = None,
                 hand_poses: int = 2400, seed: int = 0, progress: bool = True) -> dict:
    """Train the body and hand flows; writes ``prior_body_flow.npz``, ``prior_hand_flow.npz``,
    ``prior_report.json`` and per-flow loss curves under ``out_dir`` (resumable).

    dataset: a ``poses.npz`` from :func:`ghum_dr.prior.dataset.build_pose_dataset` (default:
    the shipped mocap poses). Body: :data:`VALIDATION_CLIPS` train-split clips (seeded) are
    the validation set (model selection: the best step, the GMM's component count), the
    other train clips plus their mirror images are the training data, the held-out clips
    the test set. Hand data: :func:`sample_hand_poses` (synthetic), train / test drawn from
    different seeds. Settings: :data:`BODY_TRAINING`, :data:`HAND_TRAINING`.
    """
    from ghum_dr.kinematics import load_skeleton
    from ghum_dr.prior.dataset import load_pose_dataset
    from ghum_dr.prior.hand_poses import sample_hand_poses
    from ghum_dr.prior.kinematic import block_dofs, dof_labels

    s = load_skeleton()
    out = Path(out_dir)
    data = load_pose_dataset(dataset)
    test_clip = data["split"][data["clip"]] == "test"
    body = block_dofs(s, "body")
    train_ids = np.unique(data["clip"][~test_clip])
    val_ids = np.random.default_rng(seed).choice(train_ids, VALIDATION_CLIPS, replace=False)
    val_clip = np.isin(data["clip"], val_ids) & ~test_clip
    theta_train = data["theta"][~test_clip & ~val_clip]
    body_train = np.concatenate([theta_train, s.mirror_theta(theta_train)])[:, body]
    body_val = data["theta"][val_clip][:, body]
    body_test = data["theta"][test_clip][:, body]
    hand = block_dofs(s, "hand_l")
    hand_all = sample_hand_poses(hand_poses, seed=seed, side="l")[0][:, hand]
    hand_train, hand_val = _split_val(hand_all, 0.1, seed)
    hand_test = sample_hand_poses(max(hand_poses // 4, 100), seed=seed + 7919, side="l")[0][:, hand]
    report = {"format": "ghum_dr.prior_report/1",
              "body_validation_clips": [str(data["clips"][i]) for i in val_ids]}
    for name, dofs, train, val, test, settings, steps in (
            ("body", body, body_train, body_val, body_test, BODY_TRAINING, steps_body),
            ("hand", hand, hand_train, hand_val, hand_test, HAND_TRAINING, steps_hand)):
        settings = {**settings, **({"steps": int(steps)} if steps is not None else {})}
        flow = Flow(s.lower[dofs], s.upper[dofs], seed=seed, names=dof_labels(s, dofs))
        history = train_flow(flow, train, val, out / name, seed=seed, progress=progress, eval_every=50,
                             monitor=test, **settings)
        flow.save(out / f"prior_{name}_flow.npz",
                  meta={"training": settings, "data": "retargeted CMU mocap" if name == "body"
                        else "synthetic hand-pose set (ghum_dr.prior.hand_poses)"})
        report[name] = {**evaluate(flow, train, val, test, seed), "train_seconds": history["train_seconds"],
                        "best_val_nll": history["best_val_nll"], "training": settings,
                        "history": {k: history[k] for k in ("step", "train_nll", "val_nll", "monitor_nll")}}
    final, tmp = atomic_path(out / "prior_report.json")
    tmp.write_text(json.dumps(report, indent=1))
    commit(tmp, final)
    return report
