"""Datasets of registered meshes: made on the spot from parametric models, or the user's own.

``load(name_or_path, split="train", **options)`` returns a :class:`MeshDataset`:

- ``"smal"`` (the trainer's default): animals in random poses. The real SMAL model if given
  (``smal_model=`` / ``$WARPSHAPE_SMAL_MODEL``), else warpshape's own SMAL-like quadruped (honestly named
  ``smal-quadruped``). See :mod:`warpshape.datasets.smal`.
- ``"humans"``, ``"hands"``, ``"faces"``: from the ``anny`` parametric human model (optional extra,
  ``pip install "warpshape[anny]"``). See :mod:`warpshape.datasets.anny_sets`.
- ``"amass"``: AMASS motion sequences posed with their SMPL+H (or SMPL-X) body model, at the paper's
  protocol (``root=``, ``body_model=``; the user's registered downloads). See :mod:`warpshape.datasets.amass`.
- ``"mano"``: MANO right hands and mirrored left hands (``model=``, ``left_model=``). See
  :mod:`warpshape.datasets.mano`.
- a folder ``root/<subject>/.../*.ply|obj|off`` (COMA's layout among them) or an ``.npz`` file. See :mod:`warpshape.datasets.user`.

Splits are by subject: ``"test"`` holds ``max(1, round(test_fraction * S))`` subjects chosen by a seeded
shuffle (``test_fraction`` 0.1 = the paper's 9:1), ``"train"`` the others, ``"all"`` everything.
Generated data is cached under ``$WARPSHAPE_CACHE`` (else the user cache folder), keyed by every option.
"""

from __future__ import annotations

import functools
import inspect
from pathlib import Path

from .base import SPLITS, MeshDataset, held_out_subjects, split_dataset
from .cli import add_dataset_arguments, check_dataset_arguments, dataset_options
from .sampling import TripletSampler, sample_triplets

NAMES = ("smal", "humans", "hands", "faces", "amass", "mano")

__all__ = [
    "NAMES", "SPLITS", "MeshDataset", "TripletSampler", "add_dataset_arguments", "check_dataset_arguments",
    "check_options", "dataset_options",
    "held_out_subjects", "load", "options_of", "sample_triplets", "split_dataset",
]


def _loader(name_or_path):
    if isinstance(name_or_path, str) and name_or_path in NAMES:
        if name_or_path == "smal":
            from .smal import load_smal

            return load_smal
        if name_or_path == "amass":
            from .amass import load_amass

            return load_amass
        if name_or_path == "mano":
            from .mano import load_mano

            return load_mano
        from . import anny_sets

        return getattr(anny_sets, f"load_{name_or_path}")
    path = Path(name_or_path).expanduser()
    if path.is_dir():
        from .user import load_folder

        return functools.partial(load_folder, path)
    if path.suffix.lower() == ".npz":
        from .user import load_npz_dataset

        if not path.is_file():
            raise ValueError(f"{path}: no such file")
        return functools.partial(load_npz_dataset, path)
    raise ValueError(f"{name_or_path!r}: not a dataset name ({', '.join(NAMES)}), a folder or an .npz file")


def options_of(name_or_path) -> tuple[str, ...]:
    """The options :func:`load` takes for ``name_or_path`` (a name, folder or ``.npz`` as for :func:`load`).

    Raises:
        ValueError: if ``name_or_path`` is not a dataset name, a folder or an ``.npz`` file.
    """
    params = inspect.signature(_loader(name_or_path)).parameters.values()
    return tuple(p.name for p in params if p.kind is inspect.Parameter.KEYWORD_ONLY)


def datasets_taking(option: str) -> list[str]:
    """The dataset names (and ``"a folder or an .npz"``) whose loaders take the ``load()`` option ``option``."""
    from .user import load_folder

    owners = [n for n in NAMES if option in options_of(n)]
    folder = inspect.signature(load_folder).parameters.get(option)
    if folder is not None and folder.kind is inspect.Parameter.KEYWORD_ONLY:
        owners.append("a folder or an .npz")
    return owners


def check_options(name_or_path, options) -> None:
    """Raise ``ValueError`` naming the ``options`` (names) that ``name_or_path``'s source does not take,
    and the ones it does; nothing is read or made."""
    takes = options_of(name_or_path)
    other = [k for k in options if k not in takes]
    if other:
        verb = "does" if len(other) == 1 else "do"
        raise ValueError(f"{name_or_path}: option {', '.join(other)} {verb} not apply to this dataset "
                         f"(it takes {', '.join(takes)})")


def load(name_or_path, split: str = "train", **options) -> MeshDataset:
    """Load a dataset (see the module docstring).

    Args:
        name_or_path: ``"smal"``, ``"humans"``, ``"hands"``, ``"faces"``, ``"amass"``, ``"mano"``, a folder
            or an ``.npz`` path.
        split: ``"train"``, ``"test"`` or ``"all"`` (``"amass"`` also ``"validation"``).
        **options: source options (see each loader); an option a source does not take is an error that
            names its command-line option and the sources that take it.

    Returns:
        a :class:`MeshDataset`.
    """
    if split == "validation" and name_or_path != "amass":
        raise ValueError(f"{name_or_path}: the validation split is AMASS's own (--dataset amass); splits here are "
                         f"{', '.join(SPLITS)}")
    if split not in SPLITS and split != "validation":
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    check_options(name_or_path, options)
    return _loader(name_or_path)(split, **options)
