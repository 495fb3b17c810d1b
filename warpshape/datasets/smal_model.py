"""The real SMAL model (Zuffi et al., CVPR 2017), read without chumpy and posed with NumPy.

SMAL ships as Python-2 pickles of dicts whose arrays are partly ``chumpy`` objects and whose joint
regressor is a ``scipy.sparse`` matrix; :func:`load_smal_pickle` reads them with the restricted unpickler
every SMPL-family file goes through (:mod:`.body_model`), which constructs nothing but NumPy arrays and
plain values.

:class:`SMALModel` is the common :class:`~.body_model.BodyModel`: ``v_template + shapedirs @ beta``,
joints from ``J_regressor``, pose corrective blend shapes ``posedirs`` on ``(R_j - I)`` of the non-root
joints, the kinematic tree ``kintree_table``, and skinning ``weights``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .body_model import BodyModel, read_pickle

ENV_MODEL = "WARPSHAPE_SMAL_MODEL"
MODEL_FILE = "smal_CVPR2017.pkl"
DATA_FILE = "smal_CVPR2017_data.pkl"
SMAL_FAMILIES = ("cat", "dog", "horse", "cow", "hippo")  # order of cluster_means in the data file


def load_smal_pickle(path) -> dict:
    """Read a SMAL pickle into a dict of NumPy arrays, without chumpy
    (:func:`~warpshape.datasets.body_model.read_pickle`, the reader every SMPL-family file goes through).

    Raises:
        ValueError: naming the file, if it is missing or cannot be read.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(
            f"{path}: no such file. The SMAL model ({MODEL_FILE}, and optionally {DATA_FILE}) is a "
            "registered download from https://smal.is.tue.mpg.de; pass its path as smal_model= / "
            f"--smal-model or set {ENV_MODEL}, or leave it unset to use warpshape's own quadruped."
        )
    return read_pickle(path)


class SMALModel(BodyModel):
    """SMAL posed by linear blend skinning (:class:`~warpshape.datasets.body_model.BodyModel`, NumPy
    float64 inside for :meth:`generate`).

    Args:
        path: ``smal_CVPR2017.pkl``.

    Attributes:
        v_template ``(V, 3)``, faces ``(F, 3)`` int64, shapedirs ``(V, 3, B)``, posedirs ``(V, 3, 9 (J-1))``
        or ``None``, J_regressor ``(J, V)``, weights ``(V, J)``, parents ``(J,)`` int64 (root ``-1``).
    """

    def __init__(self, path):
        super().__init__(path, kind="smal", arrays=load_smal_pickle(path))  # BodyModel checks the keys


def load_family_clusters(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Family means ``(5, B)`` and covariances ``(5, B, B)`` (or ``None``) from ``smal_CVPR2017_data.pkl``."""
    d = load_smal_pickle(path)
    if "cluster_means" not in d:
        raise ValueError(f"{path}: no 'cluster_means' (expected SMAL's {DATA_FILE})")
    means = np.stack([np.asarray(m, dtype=np.float64).ravel() for m in d["cluster_means"]])
    cov = d.get("cluster_cov")
    cov = None if cov is None else np.stack([np.asarray(c, dtype=np.float64) for c in cov])
    return means, cov
