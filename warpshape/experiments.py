"""The paper's tables, reproduced on data warpshape can make (the ``warpshape-experiment`` command:
:mod:`warpshape.cli.experiment`).

- ``table1``: trains the four variants of Table 1 (full, no-arap, no-self-consistency, supervised) with
  one seed and schedule, evaluates pose transfer for each, and writes ``table1.md`` / ``table1.json``
  beside the paper's AMASS numbers; ``--variant`` (repeated) picks some of them, as for another seed of
  the two closest.
- ``table2``: retrieval by shape code and by pose code (with and without PCA) from the full model.
- ``extrapolation``: COMA's leave-one-expression-class-out protocol (12 folds, 4 + 4 latent dimensions)
  on a dataset with expression classes (``faces``), reconstruction error on each held-out class.

All three write into one folder (default ``experiments/<dataset>``), each run in its own sub-folder
(``full``, ``no-arap``, ..., ``fold_00``, ...), so ``table2`` evaluates the ``full`` run ``table1`` trained.
Runs resume: a variant or fold whose checkpoint has all its epochs is evaluated, not trained again; one
that stopped midway continues from its last epoch. Without ``--epochs`` a run must have the preset's
epochs (one made when the preset had others is another schedule, and is refused); with it, more epochs
extend a run. A run folder is locked while it trains (a second ``warpshape-experiment`` on the same
folder is refused), and a run with other data or settings than the checkpoint in its folder is refused
rather than mixed with it: pass another ``--out``.

The table functions take their settings as arguments; the runs are trained by
:mod:`warpshape.train.jobs` (one after the other, or ``--jobs N`` side by side in processes of their own).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from .files import atomic_write

DEFAULT_OUT = "experiments"

PAPER_TABLE1_MM = {"full": 19.43, "no-arap": 20.27, "no-self-consistency": 23.83, "supervised": 15.44}
PAPER_GDVAE_MM = 54.44
PAPER_TABLE2 = {  # AMASS, (E_beta, E_theta) retrieving by beta / by theta
    "GDVAE": {"by_beta": (2.80, 1.47), "by_theta": (4.71, 1.44)},
    "ours, with PCA": {"by_beta": (0.34, 1.23), "by_theta": (2.14, 0.87)},
    "ours, without PCA": {"by_beta": (0.14, 0.94), "by_theta": (0.92, 0.76)},
}
PAPER_TABLE3_MM = {"ours": 1.28, "Jiang et al.": 1.64, "FLAME": 2.00}


def _write(path: Path, text: str) -> None:
    with atomic_write(path, "w") as fh:
        fh.write(text)


def table1(train_set, val_set, info: dict, config, model_config, device, log=print, *, out: Path,
           data_options: dict, variants=None, pairs: int = 256, jobs: int = 1, epochs: str = "exact") -> dict:
    """Table 1: train (or finish) the variants' runs in ``out/<variant>``, evaluate each on ``val_set``,
    write ``table1.md`` and ``table1.json`` in ``out``; returns ``{"markdown", "results"}``.

    Args:
        train_set, val_set: the training and test splits; info: the data's ``{"name", "options"}``.
        config: the runs' :class:`~warpshape.train.config.TrainConfig` (of a preset), its ``variant``
            replaced by each run's; model_config: their :class:`~warpshape.model.ModelConfig`.
        device: torch device; log: where the progress lines go.
        out: the experiments' folder; data_options: the dataset's keyword options (the processes of
            ``jobs > 1`` load the data again from them).
        variants: the variants asked for (``None``: all four; the supervised one is skipped, with a
            line, on data without a generator unless asked for by name, which is refused).
        pairs: pose-transfer pairs of the evaluation; jobs: runs trained at once, in processes of their
            own; epochs: how the runs' epochs must relate to their checkpoints' (``"exact"`` or
            ``"given"``, :meth:`~warpshape.train.trainer.Trainer.resume`).
    """
    from .evaluation import evaluate
    from .train.config import VARIANTS, preset_schedule
    from .train.jobs import train_in_parallel, train_or_resume

    asked = variants or VARIANTS
    if variants and "supervised" in asked and not train_set.parametric:
        raise ValueError(f"--variant supervised needs a generator's ground truth, and {train_set.name} has none")
    variants = [v for v in VARIANTS if v in asked and (v != "supervised" or train_set.parametric)]
    if "supervised" in asked and "supervised" not in variants:
        log(f"supervised: skipped, {train_set.name} has no generator")
    configs = {v: dataclasses.replace(config, variant=v) for v in variants}
    schedule = preset_schedule(config)
    jobs = min(jobs, len(variants))
    if jobs > 1:
        log(f"== training {', '.join(variants)}: {jobs} at a time")
        # The dearest first (ARAP, then the generator's ground truth), so that no process is left
        # with a long run after the others have finished.
        order = sorted(variants, key=("full", "supervised", "no-arap", "no-self-consistency").index)
        train_in_parallel([dict(tag=v, dataset=info["name"], options=data_options, out=out / v, config=configs[v],
                                model_config=model_config, info=info, device=device, epochs=epochs)
                           for v in order], jobs)
    results = {}
    for variant in variants:
        log(f"== {variant}")
        model = train_or_resume(train_set, val_set, out / variant, configs[variant], model_config, info,
                                device, log, epochs=epochs)
        report = evaluate(model, val_set, num_pairs=pairs, seed=config.seed, device=device)
        results[variant] = report
        _write(out / variant / "eval.json", json.dumps(report, indent=2))
    rows = ["| variant | pose transfer (mm), mean | median | p90 | paper, AMASS (mm) |", "|---|---:|---:|---:|---:|"]
    for variant, report in results.items():
        pt = report.get("pose_transfer_mm")
        cells = [f"{pt[k]:.2f}" for k in ("mean", "median", "p90")] if pt else ["n/a"] * 3
        rows.append(f"| {variant} | " + " | ".join(cells) + f" | {PAPER_TABLE1_MM[variant]:.2f} |")
    rows.append(f"| GDVAE (paper only) | | | | {PAPER_GDVAE_MM:.2f} |")
    text = (f"# Table 1: pose transfer on {train_set.description}\n\n"
            f"Test split: {len(val_set)} meshes of {val_set.num_subjects} held-out subjects; "
            f"{results and next(iter(results.values())).get('pose_transfer_mm', {}).get('pairs', 0)} pairs "
            f"of different subjects, both directions; schedule {schedule}, seed {config.seed}.\n"
            "The paper's numbers are on AMASS (SMPL+H humans) and are shown for orientation only.\n\n"
            + "\n".join(rows) + "\n")
    _write(out / "table1.md", text)
    _write(out / "table1.json", json.dumps({"dataset": info, "schedule": schedule, "results": results}, indent=2))
    return {"markdown": text, "results": results}


def table2(train_set, val_set, info: dict, config, model_config, device, log=print, *, out: Path,
           pairs: int = 256, epochs: str = "exact") -> dict:
    """Table 2: retrieval by shape and by pose code on ``val_set`` from the full variant's run in
    ``out/full`` (trained, or finished, first: :func:`table1`'s), written to ``table2.md`` and
    ``table2.json`` in ``out``; returns ``{"markdown", "retrieval", "references"}``. The arguments as
    :func:`table1`'s (``config``'s variant is replaced by ``"full"``).
    """
    from .evaluation import evaluate, retrieval_references
    from .train.jobs import train_or_resume

    config = dataclasses.replace(config, variant="full")
    # The full model of table1 is the same run: share its folder so neither trains twice.
    model = train_or_resume(train_set, val_set, out / "full", config, model_config, info, device, log,
                            epochs=epochs)
    report = evaluate(model, val_set, num_pairs=pairs, seed=config.seed, device=device)
    if "retrieval" not in report:
        raise ValueError(f"{train_set.name}: no retrieval errors for table2: {report['skipped']['retrieval']}")
    r = report["retrieval"]
    rows = ["| method | by beta: E_beta | by beta: E_theta | by theta: E_beta | by theta: E_theta |",
            "|---|---:|---:|---:|---:|"]
    refs = retrieval_references(val_set.shape_coefficients, val_set.pose_params)
    measured = [(label, r[key]) for label, key in (
        ("warpshape, without PCA", "raw"), (f"warpshape, with PCA {tuple(r['pca_dims'])}", "pca"),
        ("warpshape, without PCA, other subjects only", "raw_other_subjects"),
        ("warpshape, with PCA, other subjects only", "pca_other_subjects")) if key in r]
    measured += [("ground-truth parameters as codes", refs["ground_truth"]),
                 ("a random neighbour (chance)", refs["chance"])]
    for label, x in measured:
        rows.append(f"| {label} | {x['by_beta']['E_beta']:.3f} | {x['by_beta']['E_theta']:.3f} | "
                    f"{x['by_theta']['E_beta']:.3f} | {x['by_theta']['E_theta']:.3f} |")
    for label, x in PAPER_TABLE2.items():
        rows.append(f"| paper (AMASS): {label} | {x['by_beta'][0]:.2f} | {x['by_beta'][1]:.2f} | "
                    f"{x['by_theta'][0]:.2f} | {x['by_theta'][1]:.2f} |")
    text = (f"# Table 2: retrieval on {val_set.description} (test split, {len(val_set)} meshes)\n\n"
            "E_beta: L2 distance of the ground-truth shape parameters of a query and the mesh retrieved; "
            "E_theta: the same for the ground-truth joint rotations as unit quaternions. Disentangled codes "
            "give low E_beta and high E_theta by beta, and the reverse by theta. The paper's numbers are "
            "SMPL parameters on AMASS and compare in direction only. The two reference rows set the scale "
            "on this split (all meshes, as the rows without 'other subjects only'): retrieval with the "
            "ground-truth parameters themselves as codes, and a random neighbour.\n\n"
            + "\n".join(rows) + "\n")
    _write(out / "table2.md", text)
    _write(out / "table2.json", json.dumps({"dataset": info, "retrieval": r, "references": refs}, indent=2))
    return {"markdown": text, "retrieval": r, "references": refs}


def extrapolation(all_set, info: dict, config, model_config, device, log=print, *, out: Path, data_options: dict,
                  jobs: int = 1, epochs: str = "exact") -> dict:
    """COMA's leave-one-expression-class-out protocol on ``all_set`` (every split of a dataset with
    expression classes): per class, a run in ``out/fold_<class>`` (``_<variant>`` added but for the full
    one) trained without it and its reconstruction error (mm) on it, beside PCA baselines; written to
    ``extrapolation.md`` and ``extrapolation.json``; returns ``{"markdown", "average_mm",
    "pca_average_mm", "folds"}``. The arguments as :func:`table1`'s (``config``'s variant is the folds'
    one; they validate nothing per epoch).
    """
    from .evaluation import pca_reconstruction_errors, reconstruction_errors
    from .train.jobs import expression_fold, train_in_parallel, train_or_resume

    if all_set.expressions is None:
        raise ValueError(f"{all_set.name}: no expression classes; the extrapolation protocol needs a dataset "
                         "with them (faces, or a COMA-layout folder)")
    classes = [int(c) for c in np.unique(all_set.expressions)]
    names = list(all_set.expression_names)  # indexed by class; a class without a name goes by its number
    name = {c: names[c] if c < len(names) else str(c) for c in classes}
    config = dataclasses.replace(config, val_pairs=0)
    variant = config.variant
    folder = {c: f"fold_{c:02d}" + ("" if variant == "full" else f"_{variant}") for c in classes}
    fold_info = {c: {**info, "fold": name[c]} for c in classes}
    jobs = min(jobs, len(classes))
    if jobs > 1:
        log(f"== training {len(classes)} folds: {jobs} at a time")
        train_in_parallel([dict(tag=folder[c], dataset=info["name"], options=data_options, hold_out=c,
                                out=out / folder[c], config=config, model_config=model_config,
                                info=fold_info[c], device=device, epochs=epochs)
                           for c in classes], jobs)
    # linear baselines of the model's code size and of twice it (4 + 4 dimensions: PCA-8 and PCA-16)
    pca = (model_config.shape_dim + model_config.pose_dim, 2 * (model_config.shape_dim + model_config.pose_dim))
    results = {}
    for k, c in enumerate(classes):
        log(f"== fold {k + 1}/{len(classes)}: {name[c]} held out")
        train_set, test_set = expression_fold(all_set, c)
        model = train_or_resume(train_set, None, out / folder[c], config, model_config, fold_info[c], device,
                                log, epochs=epochs)
        err = reconstruction_errors(model, test_set.vertices, device=device)
        results[name[c]] = {"mean_mm": float(err.mean()), "median_mm": float(np.median(err)),
                            "meshes": len(test_set),
                            "pca_mean_mm": {str(k): float(pca_reconstruction_errors(train_set.vertices, test_set.vertices,
                                                                                     k).mean())
                                            if len(train_set) > k else None for k in pca}}
    mean = float(np.mean([r["mean_mm"] for r in results.values()]))
    # A fold with no more training meshes than components has no such PCA (n/a).
    fitted = {k: [r["pca_mean_mm"][str(k)] for r in results.values()] for k in pca}
    pca_mean = {str(k): float(np.mean(v)) if None not in v else None for k, v in fitted.items()}
    cell = lambda x, bold="": "n/a" if x is None else f"{bold}{x:.2f}{bold}"  # noqa: E731
    heads = "".join(f" PCA-{k} (mm) |" for k in pca)
    rows = [f"| held-out expression | warpshape (mm), mean | median |{heads} meshes |",
            "|---|---:|---:|" + "---:|" * len(pca) + "---:|"]
    rows += [f"| {k} | {r['mean_mm']:.2f} | {r['median_mm']:.2f} |"
             + "".join(f" {cell(r['pca_mean_mm'][str(n)])} |" for n in pca) + f" {r['meshes']} |"
             for k, r in results.items()]
    rows.append(f"| **average** | **{mean:.2f}** | |" + "".join(f" {cell(pca_mean[str(n)], '**')} |" for n in pca) + " |")
    paper = ", ".join(f"{k} {v:.2f}" for k, v in PAPER_TABLE3_MM.items())
    text = (f"# Table 3: expression extrapolation on {all_set.description}\n\n"
            f"{len(classes)} folds, each trained without one expression class and evaluated on it; latent "
            f"{model_config.shape_dim} + {model_config.pose_dim}. Beside it, in the role of the paper's FLAME "
            f"row, linear models fitted to each fold's training meshes: their mean and first "
            f"{' and '.join(str(k) for k in pca)} principal components (the model's code size, and twice it), "
            f"each held-out mesh projected onto them. Paper (COMA, average mm): {paper}.\n\n"
            + "\n".join(rows) + "\n")
    _write(out / "extrapolation.md", text)
    _write(out / "extrapolation.json", json.dumps({"dataset": info, "average_mm": mean, "pca_average_mm": pca_mean,
                                                        "folds": results}, indent=2))
    return {"markdown": text, "average_mm": mean, "pca_average_mm": pca_mean, "folds": results}
