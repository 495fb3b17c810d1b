"""What a run measures and records: the seconds of each phase of its steps (:class:`Timings`), and of
each epoch a line of ``metrics.jsonl`` (the source of its curves, and what a resumed run's history must
match), TensorBoard scalars where TensorBoard is installed, and the summary line it prints.

A record is the dict :meth:`~warpshape.train.trainer.Trainer.train_epoch` returns and
:meth:`~warpshape.train.trainer.Trainer.fit` completes: ``epoch``, the mean losses, ``seconds``,
``steps``, ``lr``, ``arap_share``, ``step_seconds`` by phase, and where measured
``arap_cg_iterations``, ``val_pose_transfer_mm`` and ``val_reconstruction_mm``.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

import torch

from warpshape.files import atomic_write

PHASES = ("data", "forward", "arap", "backward", "optimizer")  # of a training step, as Timings splits it
SCALARS = ("loss", "loss_cross", "loss_self", "val_pose_transfer_mm", "val_reconstruction_mm", "arap_share")


class Timings:
    """The seconds a training step spends in each phase: ``with timings("forward"): ...`` adds the
    block's wall time, up to the end of the device's work on it (a synchronisation on CUDA), to
    ``seconds["forward"]``.

    Args:
        seconds: the dict to add to (``None``: a new one of :data:`PHASES`, all 0).
        device: the torch device whose work a phase waits for (``None`` or a CPU: none to wait for).
    """

    def __init__(self, seconds: dict | None = None, device=None):
        self.seconds = dict.fromkeys(PHASES, 0.0) if seconds is None else seconds
        self.device = torch.device(device) if device is not None else None

    @contextlib.contextmanager
    def __call__(self, phase: str):
        start = time.perf_counter()
        yield
        if self.device is not None and self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self.seconds[phase] = self.seconds.get(phase, 0.0) + time.perf_counter() - start


class EpochLog:
    """Where a run writes each epoch's record: ``out_dir/metrics.jsonl`` and, where TensorBoard is
    installed, the :data:`SCALARS` under ``out_dir/tensorboard`` (the writer opens now)."""

    def __init__(self, out_dir):
        self.path = Path(out_dir) / "metrics.jsonl"
        self.writer = _tensorboard(Path(out_dir))

    def write(self, record: dict) -> None:
        """Append ``record`` to ``metrics.jsonl`` (on disk when this returns), then to TensorBoard."""
        append(self.path, record)
        if self.writer is not None:
            for key in SCALARS:
                if key in record:
                    self.writer.add_scalar(key, record[key], record["epoch"])
            self.writer.flush()


def append(path, record: dict) -> None:
    """Append ``record`` to ``path`` (a run's ``metrics.jsonl``) as one JSON line, on disk (fsync) before
    the call returns."""
    with open(path, "a") as fh:
        fh.write(json.dumps(record) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def rewrite(path, history: list[dict]) -> None:
    """Make ``path`` (a run's ``metrics.jsonl``) hold exactly ``history``, one JSON line an epoch: a run
    killed after its metrics line but before its checkpoint left a line the checkpoint lacks. Not
    written when it already does."""
    path = Path(path)
    text = "".join(json.dumps(record) + "\n" for record in history)
    if not path.is_file() or path.read_text() != text:
        with atomic_write(path, "w") as fh:
            fh.write(text)


def summary(r: dict) -> str:
    """The line a run prints for the epoch record ``r`` (losses, seconds, ARAP's share of the step,
    held-out errors in mm)."""
    parts = [f"epoch {r['epoch']}", f"loss {r['loss']:.5f}", f"cross {r['loss_cross']:.5f}",
             f"self {r['loss_self']:.5f}", f"{r['seconds']:.1f}s", f"arap {100 * r['arap_share']:.1f}%"]
    if "val_pose_transfer_mm" in r:
        parts.append(f"val pose transfer {r['val_pose_transfer_mm']:.2f} mm")
    if "val_reconstruction_mm" in r:
        parts.append(f"reconstruction {r['val_reconstruction_mm']:.2f} mm")
    return "  ".join(parts)


def _tensorboard(out_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard is optional
        return None
    return SummaryWriter(str(out_dir / "tensorboard"))


__all__ = ["PHASES", "SCALARS", "EpochLog", "Timings", "append", "rewrite", "summary"]
