"""A training run's curves: losses per epoch from ``metrics.jsonl``, and the held-out pose-transfer
error where the run recorded it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .layout import save_png
from .style import DPI

_CURVES = (("loss", "total", "0.1"), ("loss_cross", "cross-consistency", "tab:blue"),
           ("loss_self", "self-consistency", "tab:orange"))


def read_metrics(path) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such metrics file")
    records = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{n}: not a JSON line ({exc.msg})") from None
        if not isinstance(record, dict) or "epoch" not in record or "loss" not in record:
            raise ValueError(f"{path}:{n}: expected an object with 'epoch' and 'loss'")
        records.append(record)
    if not records:
        raise ValueError(f"{path}: no epochs recorded")
    return records


def training_curves(metrics_jsonl_path, path, *, title: str | None = None) -> Path:
    """Plot a run's losses per epoch (and held-out pose-transfer error, if recorded).

    Args:
        metrics_jsonl_path: ``metrics.jsonl`` written by ``warpshape-train``: one JSON object per line
            with ``epoch``, ``loss``, ``loss_cross``, ``loss_self`` (L1, metres), ``seconds`` and
            optionally ``val_pose_transfer_mm`` and ``val_reconstruction_mm``.
        path: the PNG to write (parent folders are created; written atomically).
        title: a line above the plot (default: the run folder's name).

    Returns:
        ``path`` as a ``Path``.
    """
    from matplotlib.figure import Figure

    records = read_metrics(metrics_jsonl_path)
    epochs = np.array([float(r["epoch"]) for r in records])
    val = [(float(r["epoch"]), float(r["val_pose_transfer_mm"])) for r in records
           if r.get("val_pose_transfer_mm") is not None]
    fig = Figure(figsize=(9.0 if val else 5.0, 3.4), dpi=DPI, facecolor="white")
    axes = fig.subplots(1, 2 if val else 1, squeeze=False)[0]
    ax = axes[0]
    from matplotlib.ticker import MaxNLocator

    positive = True
    for key, name, colour in _CURVES:
        ys = np.array([float(r[key]) if r.get(key) is not None else np.nan for r in records])
        if np.all(np.isnan(ys)):
            continue
        positive &= bool(np.nanmin(ys) > 0)
        ax.plot(epochs, ys, marker="o" if len(epochs) < 30 else None, ms=3, lw=1.5, color=colour, label=name)
    finite = [y for key, _, _ in _CURVES for r in records if (y := r.get(key)) is not None]
    # A log axis only pays when the losses span more than a decade; otherwise it hides the changes.
    if positive and finite and max(finite) / min(finite) > 10:
        ax.set_yscale("log")
    for a in axes:
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("epoch")
    ax.set_ylabel("L1 loss (m)")
    ax.set_title("training losses", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, frameon=False)
    if val:
        ve, vm = np.array(val).T
        marker = "o" if len(ve) < 30 else None
        axes[1].plot(ve, vm, marker=marker, ms=3, lw=1.5, color="tab:green", label="pose transfer")
        rec = [(float(r["epoch"]), float(r["val_reconstruction_mm"])) for r in records
               if r.get("val_reconstruction_mm") is not None]
        if rec:
            re_, rm = np.array(rec).T
            axes[1].plot(re_, rm, marker=marker, ms=3, lw=1.5, color="tab:purple", label="reconstruction")
            axes[1].legend(fontsize=8, frameon=False)
        axes[1].set_xlabel("epoch")
        axes[1].set_ylabel("held-out error (mm)")
        axes[1].set_title(f"held-out pose transfer (last {vm[-1]:.1f} mm)", fontsize=10)
        axes[1].grid(True, alpha=0.3)
    seconds = sum(float(r.get("seconds", 0.0) or 0.0) for r in records)
    name = title if title is not None else Path(metrics_jsonl_path).resolve().parent.name
    fig.suptitle(f"{name}: {len(records)} epochs, {seconds / 60:.1f} min", fontsize=11)
    fig.tight_layout()
    return save_png(fig, path)

