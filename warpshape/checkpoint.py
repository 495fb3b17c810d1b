"""Reading the checkpoints that ``warpshape-train`` writes (``DIR/checkpoint.pt``), and the data they name.

A checkpoint holds tensors and plain values only (the template and hierarchy as tensors), so it loads
with ``torch.load(weights_only=True)``: opening one never runs code from the file.
"""

from __future__ import annotations

import json
import pickle
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

CHECKPOINT_FORMAT = "warpshape-checkpoint-1"
# The format of a shipped model file (warpshape.models): a checkpoint's model, recipe and view, float16
# weights, no optimiser state, a card and held-out samples.
MODEL_FORMAT = "warpshape-model-1"
MODELS_DIR = Path(__file__).resolve().parent / "models"


def shipped_names() -> list[str]:
    """The shipped models' names, sorted (``["faces", "hands", "humans", "smal"]`` when all are there)."""
    return sorted(p.stem for p in MODELS_DIR.glob("*.pt"))


def _no_such(path) -> ValueError:
    return ValueError(f"{path}: no such checkpoint, and no shipped model of that name "
                      f"(shipped: {', '.join(shipped_names()) or 'none'}; warpshape-models lists them)")


def shipped_path(name: str) -> Path:
    """The file of the shipped model ``name``.

    Raises:
        ValueError: naming the shipped models, if ``name`` is none of them.
    """
    if name not in shipped_names():
        raise _no_such(name)
    return MODELS_DIR / f"{name}.pt"


def resolve(checkpoint) -> Path:
    """The file a ``--checkpoint`` value means: a path that exists (a checkpoint file or a run folder)
    wins; else the shipped model of that name.

    Raises:
        ValueError: in one line, for a path that does not exist and names no shipped model; the message
            lists the shipped models.
    """
    path = Path(checkpoint)
    if path.exists():
        return path
    if str(checkpoint) in shipped_names():
        return shipped_path(str(checkpoint))
    raise _no_such(path)


def read_checkpoint(path) -> dict:
    """Load a training checkpoint (a ``checkpoint.pt`` file, or the run folder holding one) or a shipped
    model (its name, :mod:`warpshape.models`) on the CPU.

    A path that exists wins over a shipped model's name. A shipped model's float16 weights come back as
    float32; it has no optimiser state.

    Raises:
        ValueError: in one line, if it is missing (the message lists the shipped models), unreadable
            (truncated, corrupt), holds Python objects other than tensors and plain values (refused
            unread: nothing in the file runs), or is not a warpshape checkpoint.
    """
    import torch  # here, so that naming a checkpoint (resolve, shipped_names) needs no torch

    given, path = str(path), resolve(path)
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.is_file():
        shadowed = (f"; the folder {given} here is taken before the shipped model of that name (give a path to "
                    "another folder, or run from another one)") if given in shipped_names() else ""
        raise ValueError(f"{path}: no such checkpoint{shadowed}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's own text advises weights_only=False, which would run whatever the file names.
        found = re.search(r"GLOBAL ([\w.]+)", str(exc))
        what = f" ({found.group(1)})" if found else ""
        raise ValueError(f"{path}: not a readable checkpoint: it holds Python objects{what} besides tensors and plain "
                         "values, which warpshape does not load (nothing in the file was run)") from None
    except Exception as exc:
        raise ValueError(f"{path}: not a readable checkpoint: {_unreadable(path, exc)}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") not in (CHECKPOINT_FORMAT, MODEL_FORMAT):
        raise ValueError(f"{path}: not a warpshape training checkpoint")
    if ckpt["format"] == MODEL_FORMAT:
        ckpt["model"] = {k: (v.float() if v.dtype == torch.float16 else v) for k, v in ckpt["model"].items()}
    return ckpt


def _unreadable(path: Path, exc: Exception) -> str:
    """Why ``torch.load`` could not read ``path``, in a few words on one line."""
    if isinstance(exc, OSError):
        return exc.strerror or type(exc).__name__
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except OSError as err:
        return err.strerror or type(err).__name__
    if head != b"PK\x03\x04":
        return "not a checkpoint file at all (torch.save writes a zip archive; this is not one)"
    if not zipfile.is_zipfile(path):
        return ("truncated or damaged (its zip archive has no end: a copy cut short, or a write that was "
                "killed or ran out of disk space)")
    return f"a zip archive, but not one torch.save wrote ({' '.join(str(exc).split())[:160]})"


# Dataset options that name a body-model file (read by warpshape.datasets.body_model's reader).
MODEL_FILE_OPTIONS = ("body_model", "mano_model", "mano_left_model", "smal_model", "smal_data")
# Dataset options that change how data is read, not which data it is.
READING_OPTIONS = ("cache", "quiet")
# smal's "small" size before checkpoints recorded the resolved options (it became 160 x 24 since): a
# checkpoint of that time trained on these when its options named no size.
_LEGACY_SMAL_SIZE = {"num_shapes": 40, "num_poses": 24, "vertices": 2500}
_SMAL_SIZE_OPTIONS = ("preset", "num_shapes", "num_poses", "vertices")


def jsonable(obj):
    """``obj`` as it reads back from JSON (tuples as lists, other objects as their ``str``), so that
    settings and options compare equal to what a checkpoint stored."""
    return json.loads(json.dumps(obj, default=str))


def data_options(info: dict) -> dict:
    """Options for ``warpshape.datasets.load(info["name"], ...)`` that rebuild a checkpoint's data.

    Args:
        info: the checkpoint's ``"dataset"`` entry (``name``, the ``options`` given on the command line
            and, from checkpoints of this version on, ``resolved``: the dataset's options with every
            default filled in).
    """
    options = {k: v for k, v in dict(info.get("options") or {}).items() if k not in READING_OPTIONS}
    if "resolved" not in info and info.get("name") == "smal" and not set(_SMAL_SIZE_OPTIONS) & set(options):
        options.update(_LEGACY_SMAL_SIZE)
    return options


def check_data(info: dict, dataset, path) -> None:
    """Refuse ``dataset`` (a :class:`~warpshape.datasets.MeshDataset`) if it is not the data the
    checkpoint at ``path`` was trained on: its resolved options differ from the recorded ones (or, for a
    checkpoint that predates them, from the size its options imply).

    Raises:
        ValueError: naming the options that differ.
    """
    have = {k: v for k, v in jsonable(dataset.options).items() if k not in READING_OPTIONS}
    if "resolved" in info:
        want = {k: v for k, v in jsonable(info["resolved"]).items() if k not in READING_OPTIONS}
    else:
        want = {k: v for k, v in jsonable(data_options(info)).items() if k in have}
    diff = sorted(k for k in want if want[k] != have.get(k))
    if diff:
        parts = "; ".join(f"{k} {want.get(k)!r} there, {have.get(k)!r} here" for k in diff)
        raise ValueError(f"{path}: was trained on other {info.get('name')} data ({parts})")


def load_data(info: dict, split: str, path, **reading):
    """The data a checkpoint was trained on, split ``split``: loaded with :func:`data_options` and refused
    by :func:`check_data` if it is not that data.

    Args:
        info: the checkpoint's ``"dataset"`` entry; path: the checkpoint (for messages).
        reading: options that only change how the data is read (``quiet``, ``cache``).

    Returns:
        A :class:`~warpshape.datasets.MeshDataset`.
    """
    from . import messages
    from .datasets import load

    options = data_options(info)
    for key in MODEL_FILE_OPTIONS:  # files the user did not name on this command line
        if options.get(key):
            messages.note(f"{path}: its data reads the model file {options[key]} ({key}; arrays only, as every "
                          "model file is read)")
    dataset = load(info["name"], split=split, **reading, **options)
    check_data(info, dataset, path)
    return dataset


@dataclass
class Trained:
    """A checkpoint read once, with what the commands take from it.

    Attributes:
        model: the :class:`~warpshape.model.ShapePoseAutoencoder`, in eval mode, on the device asked for.
        path: the checkpoint as given (a file, a run folder or a shipped model's name), for messages.
        checkpoint: the whole checkpoint dict (:func:`read_checkpoint`), weights included.
        dataset: its ``"dataset"`` entry (``name``, ``options``, ``resolved``; empty if it records none).
        view: the camera of that dataset (:func:`warpshape.render.dataset_view`), whose ``up`` is the
            template's up axis.
    """

    model: object
    path: str
    checkpoint: dict
    dataset: dict
    view: object

    def data(self, split: str, **reading):
        """The data the model was trained on, split ``split`` (:func:`load_data`); ``reading``:
        ``quiet``, ``cache``. Raises ``ValueError`` if the checkpoint names no dataset."""
        if "name" not in self.dataset:
            raise ValueError(f"{self.path}: the checkpoint does not say which dataset it was trained on")
        return load_data(self.dataset, split, self.path, **reading)

    @property
    def device(self):
        """The ``torch.device`` the model's parameters are on."""
        return next(self.model.parameters()).device


def load_trained(path, device=None) -> Trained:
    """Read a checkpoint (or a shipped model) once and rebuild its model: :class:`Trained`.

    Args:
        path: as for :func:`read_checkpoint`; device: where to put the model (default: CPU).

    Raises:
        ValueError: in one line naming ``path``, as :func:`read_checkpoint`, or if the model cannot be
            rebuilt from it.
    """
    from .model import ShapePoseAutoencoder
    from .render.camera import dataset_view

    ckpt = read_checkpoint(path)
    for key in ("model_export", "model"):
        if key not in ckpt:
            raise ValueError(f"{path}: the checkpoint has no {key!r}")
    try:
        model = ShapePoseAutoencoder.from_export(ckpt["model_export"])
        model.load_state_dict(ckpt["model"])
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    info = dict(ckpt.get("dataset") or {})
    return Trained(model.to(device or "cpu").eval(), str(path), ckpt, info, dataset_view(info.get("name")))


def load_model(path, device=None):
    """Rebuild a trained model from a checkpoint written by ``warpshape-train``, or a shipped model.

    Args:
        path: ``checkpoint.pt`` (or a folder holding one), or a shipped model's name (``"smal"``,
            ``"humans"``, ``"hands"``, ``"faces"``: :mod:`warpshape.models`); a path that exists wins.
        device: where to put the model (default: CPU).

    Returns:
        The :class:`~warpshape.model.ShapePoseAutoencoder` in eval mode (:func:`load_trained` also gives
        its dataset and view).
    """
    return load_trained(path, device).model
