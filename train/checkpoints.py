"""A training run's checkpoint: what it holds, writing it, and everything checked before a run resumes.

The file is the one :func:`warpshape.checkpoint.read_checkpoint` reads (format
:data:`~warpshape.checkpoint.CHECKPOINT_FORMAT`): the model's weights and export, the optimiser,
scheduler and torch RNG states, the run's ``train_config`` and ``dataset``, its history and, for a
checkpoint written between two steps of an epoch, its ``position`` there (steps done, every rank's
generator state, the loss sums and timings so far). A resumed run must train the same data with the
same settings and model, or it would be another run under the first one's name: :func:`read_for_resume`
refuses it, naming every difference, before anything of the trainer changes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from warpshape.checkpoint import CHECKPOINT_FORMAT, READING_OPTIONS, check_data, jsonable, read_checkpoint
from warpshape.files import atomic_write

from .config import TrainConfig

# The rules that pick a model's levels; the levels they picked (factors, hops, widths, all fitted to
# the template) are what a resumed run's model is compared on.
LEVEL_RULES = ("min_coarse_vertices", "min_levels")


def training_state(*, epoch: int, position: dict | None, model, optimizer, scheduler, config: TrainConfig,
                   dataset_info: dict, history: list[dict]) -> dict:
    """Everything a resumed run needs, as the checkpoint holds it.

    ``epoch``: epochs completed; ``position``: where the run stands within epoch ``epoch + 1`` (``None``
    at an epoch's end); ``model``: the :class:`~warpshape.model.ShapePoseAutoencoder`; ``optimizer``,
    ``scheduler``: their torch objects; ``dataset_info``: the trainer's (name, options, resolved);
    ``history``: the per-epoch records so far. Tensors only, no NumPy arrays, so that it loads with
    ``weights_only=True``.
    """
    return {
        "format": CHECKPOINT_FORMAT,
        "epoch": epoch,
        "position": position,
        "model": model.state_dict(),
        "model_export": _tensors(model.export()),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "train_config": dataclasses.asdict(config),
        "dataset": dataset_info,
        "history": history,
        "rng": {"torch": torch.get_rng_state()},
    }


def write_checkpoint(path, state: dict) -> Path:
    """Write ``state`` (:func:`training_state`) to ``path`` atomically (temporary file, fsync, rename):
    an interrupted write leaves the previous checkpoint as it was."""
    path = Path(path)
    with atomic_write(path) as fh:
        torch.save(state, fh)
    return path


def read_for_resume(path, *, model, train_set, dataset_info: dict, config: TrainConfig, epochs: str = "given",
                    new_run: str = "another --out or --overwrite") -> dict:
    """The checkpoint at ``path``, read and checked for a run that resumes from it.

    Args:
        path: a run's ``checkpoint.pt``.
        model: the resumed run's fresh model, compared on its configuration (not its weights).
        train_set, dataset_info: its training data and the trainer's record of it.
        config: its :class:`~warpshape.train.config.TrainConfig`.
        epochs, new_run: as in :meth:`~warpshape.train.trainer.Trainer.resume`.

    Raises:
        ValueError: naming ``path``: a shipped model (no optimiser state), other data, other settings
            (:func:`check_resumable`) or another model. Nothing is changed.
    """
    ckpt = read_checkpoint(path)
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: a shipped model (weights only, no optimiser state) cannot be resumed; "
                         "train a run of your own")
    if data_identity(ckpt["dataset"]) != data_identity(dataset_info):
        raise ValueError(f"{path}: was trained on {data_identity(ckpt['dataset'])}, not on "
                         f"{data_identity(dataset_info)}")
    check_data(ckpt["dataset"], train_set, path)
    check_resumable(path, ckpt["train_config"], config, epochs, new_run)
    saved = jsonable({**_defaults(type(model.config)), **ckpt["model_export"]["config"]})
    now = jsonable(model.config.to_dict())
    diff = [f"{k} {saved.get(k)} there, {now.get(k)} here" for k in _differing(saved, now) if k not in LEVEL_RULES]
    if diff:
        raise ValueError(f"{path}: the model differs from the checkpoint's ({'; '.join(diff)}); "
                         "resume with the same --preset, --shape-dim, --pose-dim and --kernels; a run of an "
                         f"older warpshape whose preset built another model cannot be resumed: train a new "
                         f"one ({new_run})")
    return ckpt


def restore(path, ckpt: dict, model, optimizer, scheduler) -> None:
    """Load ``ckpt``'s weights into ``model``, its states into ``optimizer`` and ``scheduler``, and
    torch's global RNG state; ``ValueError`` naming ``path`` for a state that does not fit."""
    model.load_state_dict(ckpt["model"])  # validates every buffer (ValueError)
    try:
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        torch.set_rng_state(ckpt["rng"]["torch"])
    except (KeyError, RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: unusable optimiser or RNG state ({type(exc).__name__}: {exc})") from None


def check_resumable(path, saved_config: dict, config: TrainConfig, epochs: str = "given",
                    new_run: str = "another --out or --overwrite") -> None:
    """Raise ``ValueError`` (naming every setting) if a run whose checkpoint ``path`` holds
    ``saved_config`` (its ``train_config``) cannot go on under ``config``; ``epochs`` and ``new_run`` as
    in :meth:`~warpshape.train.trainer.Trainer.resume`. Nothing is read but the two configurations."""
    if epochs not in ("given", "saved", "exact"):
        raise ValueError(f"epochs must be 'given', 'saved' or 'exact', got {epochs!r}")
    # A setting added after the checkpoint was written counts as its default (what the run used).
    saved = jsonable({**_defaults(TrainConfig), **saved_config})
    now = jsonable(dataclasses.asdict(config))
    # A checkpoint written before the preset was recorded says nothing about it; the rest decides.
    diff = [k for k in _differing(saved, now) if k != "epochs" and (k != "preset" or "preset" in saved_config)]
    # More epochs extend a run (its cosine restarts with the same period); fewer would stop it before
    # its cosine reaches the floor, and a later plain resume would take them for the run's length.
    fewer = epochs == "given" and now["epochs"] < saved["epochs"]
    if saved["epochs"] != now["epochs"] and (epochs == "exact" or fewer):
        why = (f"; --epochs {saved['epochs']} takes that run as it is" if epochs == "exact"
               else "; fewer would end it before its cosine schedule does")
        diff.append(f"epochs: {saved['epochs']} there, {now['epochs']} here{why}")
    if diff:
        raise ValueError(f"{path}: settings differ from the checkpoint's ({', '.join(diff)}); "
                         "resume with the same settings (a run of an older warpshape whose preset had "
                         f"other settings cannot be resumed with that preset: train a new one, with {new_run})")


def check_position(path, position: dict, world: int, steps_per_epoch: int, device) -> None:
    """Refuse (``ValueError``) a position within an epoch that a run of ``world`` processes, with
    ``steps_per_epoch`` steps an epoch and generators on ``device``, cannot take up."""
    try:
        step, states, sums = int(position["step"]), list(position["generators"]), list(position["sums"])
        for key in ("timings", "seconds"):
            position[key]
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path}: its position within the epoch is unreadable") from None
    if len(sums) != len(states):
        raise ValueError(f"{path}: its position within the epoch is unreadable (the ranks' records disagree)")
    if len(states) != world:
        raise ValueError(f"{path}: was written within an epoch by {len(states)} process(es), whose random streams "
                         f"it holds; resume it with {len(states)} (this run has {world})")
    if not 0 < step < steps_per_epoch:
        raise ValueError(f"{path}: was written at step {step} of an epoch, which has {steps_per_epoch} steps here")
    probe = torch.Generator(device=device)
    try:
        for state in states:
            probe.set_state(state)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"{path}: its random streams do not fit a {device} generator (it was written on another "
                         f"kind of device; {type(exc).__name__})") from None


def data_identity(info: dict) -> dict:
    """``dataset_info`` as given (name and command-line options), without the options that do not
    change the data (``cache``, ``quiet``) and without ``resolved``, which :func:`check_data` compares."""
    info = jsonable(info)
    if isinstance(info, dict):
        info.pop("resolved", None)
        if isinstance(info.get("options"), dict):
            info["options"] = {k: v for k, v in info["options"].items() if k not in READING_OPTIONS}
    return info


def _tensors(obj):
    """NumPy arrays -> tensors, recursively (so checkpoints load with ``weights_only=True``)."""
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, dict):
        return {k: _tensors(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_tensors(v) for v in obj)
    return obj


def _differing(saved: dict, now: dict) -> list[str]:
    """The keys, of either dict, whose values differ (a key missing on one side counts), sorted."""
    return sorted(k for k in saved.keys() | now.keys() if saved.get(k) != now.get(k))


def _defaults(cls) -> dict:
    """``{field: default}`` of a dataclass whose fields all have defaults."""
    return {f.name: f.default for f in dataclasses.fields(cls)}


__all__ = ["LEVEL_RULES", "check_position", "check_resumable", "data_identity", "read_checkpoint", "read_for_resume",
           "restore", "training_state", "write_checkpoint"]
