"""Expression model from un-posed heads (sec. 3.2): data, un-posing, VAE/PCA, held-out fit.

    nice python benchmarks/bench_train_expressions.py [--out /tmp/team/world_expr]
        [--stage all|data|unpose|train|eval] [--install]

Stages cache into ``--out`` (rerun resumes): expression heads of scan-world subjects
(world seed 0: world2's 12 subjects with its train/val/test split, plus extra training
subjects 12..; test subjects never trained on), un-posing with the trained GHUM/GHUML rig
(``ghum_dr.train.expressions``), the expression VAE (latent 20, PCA-initialised) and PCA
with a latent-size ablation, then the full head fit (head DOFs + expression latents) of
the test subjects with each expression space. Writes
``benchmarks/results/train_expressions.json`` and ``docs/images/train_expression_latents.png``.
``--install`` puts the new spaces into ``ghum_dr/assets/trained_<model>{,_pca}.npz`` (only
the expression arrays change) when the held-out face error does not get worse.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import ghum_dr
from ghum_dr.io import atomic_path, commit, npz_bytes
from ghum_dr.model_drjit import asset_path
from ghum_dr.train import expressions as ex
from ghum_dr.train.vae import VAE
from ghum_dr.train.vae_training import vae_and_pca

ROOT = Path(__file__).resolve().parents[1]
WORLD2_SPLITS = {0: "train", 1: "train", 2: "test", 3: "train", 4: "train", 5: "test", 6: "train",
                 7: "train", 8: "train", 9: "train", 10: "test", 11: "test"}  # world2: val -> train
EXTRA_TRAIN = range(12, 24)
PER_SUBJECT = 10
VAE_CFG = {"latent": 20, "epochs": 300, "batch": 32, "lr": 1e-3, "kl_weight": 1e-5,
           "ablation_latents": [2, 5, 10, 30, 50], "ablation_epochs": 100}
MODELS = ("ghum", "ghuml")
SEED = 0


def save(path: Path, arrays: dict) -> None:
    path, tmp = atomic_path(path)
    tmp.write_bytes(npz_bytes(arrays))
    commit(tmp, path)


def load_items(path: Path) -> ex.ExpressionItems:
    with np.load(path) as f:
        rest = {int(s): r for s, r in zip(f["rest_subjects"], f["rest"])}
        return ex.ExpressionItems(f["targets"], rest, f["subjects"], f["splits"], f["theta"],
                                  f["translation"], f["true_offsets"], [str(i) for i in f["ids"]])


def stage_data(out: Path) -> dict:
    paths = {m: out / f"items_{m}.npz" for m in MODELS}
    if not all(p.is_file() for p in paths.values()):
        splits = {**WORLD2_SPLITS, **{s: "train" for s in EXTRA_TRAIN}}
        models = {m: ghum_dr.load(f"{m}-trained") for m in MODELS}
        t = time.process_time()
        items = ex.world_expression_items(models, splits, PER_SUBJECT, seed=SEED)
        print(f"generated {len(items['ghum'].ids)} heads in {time.process_time() - t:.0f} s CPU")
        for m, it in items.items():
            subjects = sorted(it.rest)
            save(paths[m], {"targets": it.targets.astype(np.float32), "rest": np.stack([it.rest[s] for s in subjects]),
                            "rest_subjects": np.array(subjects), "subjects": it.subjects, "splits": it.splits,
                            "theta": it.theta, "translation": it.translation,
                            "true_offsets": it.true_offsets.astype(np.float32), "ids": np.array(it.ids)})
    return {m: load_items(p) for m, p in paths.items()}


def stage_unpose(out: Path, items: dict) -> dict:
    result = {}
    for m in MODELS:
        path = out / f"unposed_{m}.npz"
        if not path.is_file():
            t = time.process_time()
            u = ex.unpose_expressions(ghum_dr.load(f"{m}-trained"), items[m])
            arrays = {k: getattr(u, k) for k in ex.Unposed.__dataclass_fields__}
            arrays["cpu_seconds"] = np.array(time.process_time() - t)
            save(path, arrays)
        with np.load(path) as f:
            result[m] = {k: f[k] for k in f.files}
    return result


def unpose_summary(model, items: ex.ExpressionItems, u: dict) -> dict:
    dofs = ex.head_dofs(model.skeleton)
    fv = model.arrays["expression_vertices"]
    norm = lambda a: float(1e3 * np.linalg.norm(a, axis=-1).mean())  # noqa: E731
    return {"items": len(items.ids),
            "head_error_before_mm": float(1e3 * u["error_before"].mean()),
            "head_error_after_articulation_mm": float(1e3 * u["error_articulated"].mean()),
            "face_error_before_mm": float(1e3 * u["face_before"].mean()),
            "face_error_after_articulation_mm": float(1e3 * u["face_articulated"].mean()),
            "true_face_unit_offset_mm": norm(items.true_offsets[:, fv]),
            "residual_mm": norm(u["residuals"]),
            "residual_minus_true_face_unit_offset_mm": norm(u["residuals"] - items.true_offsets[:, fv]),
            "head_dof_error_deg_vs_generating_theta": float(np.degrees(np.abs(u["theta"][:, dofs] - items.theta[:, dofs])).mean()),
            "cpu_seconds": float(u["cpu_seconds"])}


def stage_train(out: Path, items: dict, unposed: dict) -> dict:
    spaces = {}
    for m in MODELS:
        flat = unposed[m]["residuals"].reshape(len(items[m].ids), -1)  # (M, 3Vf) m
        train, test = flat[items[m].splits == "train"], flat[items[m].splits == "test"]
        path = out / f"spaces_{m}.npz"
        vae = VAE.from_pca(train, VAE_CFG["latent"], centred=False)
        if path.is_file():
            with np.load(path) as f:
                vae.load_arrays(dict(f), "expression")
                pca_pair = (f["pca_mean"], f["pca_basis"])
                report = json.loads(str(f["report"]))
        else:
            t = time.process_time()
            vae, pca_pair, metrics = vae_and_pca(train, test, VAE_CFG["latent"], VAE_CFG, SEED, False, f"{m} face VAE")
            ablation = []
            for latent in VAE_CFG["ablation_latents"]:
                cfg = {**VAE_CFG, "epochs": VAE_CFG["ablation_epochs"]}
                _, _, a = vae_and_pca(train, test, latent, cfg, SEED, False, f"{m} L={latent}")
                ablation.append({k: v for k, v in a.items() if k != "history"})
            report = {**metrics, "ablation": ablation, "train_items": len(train), "test_items": len(test),
                      "config": VAE_CFG, "cpu_seconds": time.process_time() - t}
            save(path, {**vae.arrays("expression"), "pca_mean": pca_pair[0], "pca_basis": pca_pair[1],
                        "report": np.array(json.dumps(report))})
        spaces[m] = (vae, pca_pair, report)
    return spaces


def previous_expression(out: Path, model_name: str) -> dict:
    """The expression arrays the trained asset shipped before this script installed any
    (saved to ``out/previous_<model>.npz`` on first use, so reruns compare like with like)."""
    path = out / f"previous_{model_name}.npz"
    if not path.is_file():
        arrays = ghum_dr.load(f"{model_name}-trained").arrays
        save(path, {k: v for k, v in arrays.items() if k.startswith("expression_") and k != "expression_vertices"})
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def stage_eval(out: Path, items: dict, unposed: dict, spaces: dict) -> dict:
    results = {}
    for m in MODELS:
        path = out / f"eval_{m}.json"
        if path.is_file():
            results[m] = json.loads(path.read_text())
            continue
        model = ghum_dr.load(f"{m}-trained")
        test = items[m].subset("test")
        vae, pca_pair, _ = spaces[m]
        candidates = {"new_vae": ex.expression_arrays(vae), "new_pca": ex.expression_arrays(pca_pair),
                      "shipped_vae": previous_expression(out, m),
                      "artist_basis": {"expression_basis": ghum_dr.load(f"{m}-artist").arrays["expression_basis"]}}
        res = {}
        for name, space in candidates.items():
            t = time.process_time()
            start = unposed[m]["theta"][items[m].splits == "test"]  # the un-posed articulation
            fit = ex.fit_with_expression(model, test, space, start_theta=start)
            res[name] = {"face_mm": float(fit["face_mm"].mean()), "head_mm": float(fit["head_mm"].mean()),
                         "face_mm_per_subject": {str(s): float(fit["face_mm"][test.subjects == s].mean())
                                                 for s in sorted(test.rest)},
                         "latent": int(np.asarray(space["expression_basis"]).shape[0]),
                         "cpu_seconds": time.process_time() - t}
            print(m, name, f"{res[name]['face_mm']:.3f} mm")
        path.write_text(json.dumps(res, indent=1))
        results[m] = res
    return results


def plot(report: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(MODELS), figsize=(5 * len(MODELS), 3.6))
    for ax, m in zip(axes, MODELS):
        tr = report[m]["training"]
        rows = sorted(tr["ablation"] + [{k: tr[k] for k in ("latent", "pca_test_mm", "vae_test_mm")}],
                      key=lambda r: r["latent"])
        latents = [r["latent"] for r in rows]
        ax.plot(latents, [r["pca_test_mm"] for r in rows], "o-", label="PCA")
        ax.plot(latents, [r["vae_test_mm"] for r in rows], "s-", label="VAE")
        ax.set_xlabel("expression latent size")
        ax.set_ylabel("held-out face reconstruction error (mm)")
        ax.set_title(f"{m.upper()}: un-posed expression residuals")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def install(spaces: dict, evaluation: dict) -> dict:
    from ghum_dr.train.assemble import model_arrays

    done = {}
    for m in MODELS:
        e = evaluation[m]
        for suffix, space, new in (("", spaces[m][0], "new_vae"), ("_pca", spaces[m][1], "new_pca")):
            ok = e[new]["face_mm"] <= e["shipped_vae"]["face_mm"]
            name = f"{m}-trained{suffix.replace('_', '-')}"
            if ok:
                path = asset_path(name)
                with np.load(path, allow_pickle=False) as f:
                    arrays = {k: f[k] for k in f.files}
                arrays = model_arrays(arrays, expression=space,
                                      provenance="Expression space: un-posed world heads "
                                                 "(benchmarks/bench_train_expressions.py).")
                save(path, arrays)
            done[name] = {"installed": bool(ok), "new_face_mm": e[new]["face_mm"],
                          "previous_face_mm": e["shipped_vae"]["face_mm"]}
    return done


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="/tmp/team/world_expr")
    parser.add_argument("--stage", default="all", choices=("data", "unpose", "train", "eval", "all"))
    parser.add_argument("--install", action="store_true")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    items = stage_data(out)
    if args.stage == "data":
        return
    unposed = stage_unpose(out, items)
    if args.stage == "unpose":
        return
    spaces = stage_train(out, items, unposed)
    if args.stage == "train":
        return
    evaluation = stage_eval(out, items, unposed, spaces)
    report = {"description": __doc__.splitlines()[0], "per_subject": PER_SUBJECT,
              "test_subjects": sorted(s for s, v in WORLD2_SPLITS.items() if v == "test")}
    for m in MODELS:
        model = ghum_dr.load(f"{m}-trained")
        report[m] = {
            "unposing": {split: unpose_summary(model, items[m].subset(split),
                                               {k: v[items[m].splits == split] if np.ndim(v) else v
                                                for k, v in unposed[m].items()})
                         for split in ("train", "test")},
            "training": spaces[m][2], "full_fit_test": evaluation[m]}
    for m in MODELS:
        report[m]["training"] = {k: v for k, v in report[m]["training"].items() if k != "history"}
    if args.install:
        report["install"] = install(spaces, evaluation)
    plot(report, ROOT / "docs/images/train_expression_latents.png")
    path = ROOT / "benchmarks/results/train_expressions.json"
    path.write_text(json.dumps(report, indent=1))
    print(json.dumps({m: {"unposing_test": report[m]["unposing"]["test"],
                          "full_fit_face_mm": {k: v["face_mm"] for k, v in report[m]["full_fit_test"].items()}}
                      for m in MODELS}, indent=1))


if __name__ == "__main__":
    main()
