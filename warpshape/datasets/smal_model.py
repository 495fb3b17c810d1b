"""The real SMAL model (Zuffi et al., CVPR 2017), read without chumpy and posed with NumPy.

SMAL ships as Python-2 pickles of dicts whose arrays are partly ``chumpy`` objects and whose joint
regressor is a ``scipy.sparse`` matrix. :func:`load_smal_pickle` unpickles them with a restricted
``pickle.Unpickler`` that maps every ``chumpy`` class to a stub and every ``scipy.sparse`` matrix class to
another stub, then turns the stubs' pickled state into plain NumPy arrays. Only NumPy, the two stubs and a
few harmless builtins may be constructed, so a pickle cannot run arbitrary code through ``find_class``.

:class:`SMALModel` is SMPL-style linear blend skinning: ``v_template + shapedirs @ beta``, joints from
``J_regressor``, pose corrective blend shapes ``posedirs`` on ``(R_j - I)`` of the non-root joints, the
kinematic tree ``kintree_table``, and skinning ``weights``.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from .lbs import linear_blend_skinning, rodrigues

ENV_MODEL = "WARPSHAPE_SMAL_MODEL"
MODEL_FILE = "smal_CVPR2017.pkl"
DATA_FILE = "smal_CVPR2017_data.pkl"
SMAL_FAMILIES = ("cat", "dog", "horse", "cow", "hippo")  # order of cluster_means in the data file
REQUIRED_KEYS = ("v_template", "f", "weights", "kintree_table", "J_regressor", "shapedirs")


class _ChumpyStub:
    """Stands in for any chumpy class; keeps the pickled state (chumpy pickles its ``__dict__``)."""

    def __init__(self, *args, **kwargs):
        self._args = args

    def __setstate__(self, state):
        self._state = state


class _SparseStub:
    """Stands in for a ``scipy.sparse`` matrix class; keeps its pickled ``__dict__``."""

    format = None

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        self._state = state


_ALLOWED_BUILTINS = {
    ("builtins", "object"), ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "slice"),
    ("builtins", "complex"), ("copyreg", "_reconstructor"), ("collections", "OrderedDict"),
    ("_codecs", "encode"),  # how protocol-2 pickles written by Python 3 store bytes
}


class _SafeUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module == "chumpy" or module.startswith("chumpy."):
            return type(name, (_ChumpyStub,), {})
        if module.startswith("scipy.sparse"):
            fmt = "csr" if name.startswith("csr") else "csc" if name.startswith("csc") else "coo" if name.startswith("coo") else None
            return type(name, (_SparseStub,), {"format": fmt})
        if module.startswith("numpy.core"):  # NumPy 1 pickles; NumPy 2 moved numpy.core to numpy._core
            module = "numpy._core" + module[len("numpy.core") :]
        if module == "numpy" or module.startswith("numpy.") or (module, name) in _ALLOWED_BUILTINS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name} from a SMAL pickle")


def _to_numpy(obj, where: str):
    """Replace stubs by arrays, recursively through dicts, lists and tuples."""
    if isinstance(obj, _ChumpyStub):
        state = getattr(obj, "_state", None)
        if isinstance(state, dict) and "x" in state:
            return np.asarray(_to_numpy(state["x"], where))
        if obj._args:  # ch.array(values) pickled as a constructor call
            return np.asarray(_to_numpy(obj._args[0], where))
        keys = sorted(state) if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"{where}: a chumpy object without values (state {keys}); re-export the model as arrays")
    if isinstance(obj, _SparseStub):
        import scipy.sparse as sp

        s = getattr(obj, "_state", {})
        shape = tuple(int(n) for n in s.get("_shape", s.get("shape", ())))
        if obj.format in ("csr", "csc"):
            cls = sp.csr_matrix if obj.format == "csr" else sp.csc_matrix
            m = cls((np.asarray(s["data"]), np.asarray(s["indices"]), np.asarray(s["indptr"])), shape=shape)
        elif obj.format == "coo":
            m = sp.coo_matrix((np.asarray(s["data"]), (np.asarray(s["row"]), np.asarray(s["col"]))), shape=shape)
        else:
            raise ValueError(f"{where}: unsupported sparse matrix type {type(obj).__name__}")
        return m.toarray()
    if isinstance(obj, dict):
        return {k: _to_numpy(v, f"{where}[{k!r}]") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_numpy(v, where) for v in obj)
    return obj


def load_smal_pickle(path) -> dict:
    """Read a SMAL (or any SMPL-family) pickle into a dict of NumPy arrays, without chumpy.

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
    try:
        with open(path, "rb") as fh:
            data = _SafeUnpickler(fh, encoding="latin1").load()
    except Exception as exc:  # pickle raises many types on a broken file
        raise ValueError(f"{path}: cannot read the pickle ({type(exc).__name__}: {exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a dict, got {type(data).__name__}")
    return _to_numpy(data, str(path))


class SMALModel:
    """SMAL posed by linear blend skinning (NumPy, float64 inside).

    Args:
        path: ``smal_CVPR2017.pkl``.

    Attributes:
        v_template ``(V, 3)``, faces ``(F, 3)`` int64, shapedirs ``(V, 3, B)``, posedirs ``(V, 3, 9 (J-1))``
        or ``None``, J_regressor ``(J, V)``, weights ``(V, J)``, parents ``(J,)`` int64 (root ``-1``).
    """

    def __init__(self, path):
        d = load_smal_pickle(path)
        missing = [k for k in REQUIRED_KEYS if k not in d]
        if missing:
            raise ValueError(f"{path}: not a SMAL model, missing {missing}")
        self.path = str(path)
        self.v_template = np.asarray(d["v_template"], dtype=np.float64)
        self.faces = np.asarray(d["f"], dtype=np.int64)
        self.shapedirs = np.asarray(d["shapedirs"], dtype=np.float64).reshape(len(self.v_template), 3, -1)
        self.J_regressor = np.asarray(d["J_regressor"], dtype=np.float64)
        self.weights = np.asarray(d["weights"], dtype=np.float64)
        kintree = np.asarray(d["kintree_table"]).astype(np.int64)
        num_joints = kintree.shape[1]
        # kintree_table: row 0 parent ids (root: 2**32 - 1), row 1 joint ids; joints in column order
        col_of = {int(j): c for c, j in enumerate(kintree[1])}
        self.parents = np.array([col_of.get(int(p), -1) for p in kintree[0]], dtype=np.int64)
        self.parents[0] = -1
        if np.any(self.parents[1:] >= np.arange(1, num_joints)):
            raise ValueError(f"{path}: kintree_table does not list parents before children")
        posedirs = d.get("posedirs")
        self.posedirs = None if posedirs is None else np.asarray(posedirs, dtype=np.float64).reshape(len(self.v_template), 3, -1)
        if self.posedirs is not None and self.posedirs.shape[2] != 9 * (num_joints - 1):
            raise ValueError(f"{path}: posedirs has {self.posedirs.shape[2]} columns, expected {9 * (num_joints - 1)}")
        if self.weights.shape != (len(self.v_template), num_joints) or self.J_regressor.shape != (num_joints, len(self.v_template)):
            raise ValueError(f"{path}: weights {self.weights.shape} / J_regressor {self.J_regressor.shape} do not match "
                             f"{len(self.v_template)} vertices and {num_joints} joints")

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    @property
    def num_betas(self) -> int:
        return self.shapedirs.shape[2]

    def generate(self, betas, pose) -> np.ndarray:
        """Meshes for ``betas (M, B')`` (``B' <= B``, the leading shape components) and ``pose (M, 3 J)``
        axis-angle (radians). Returns ``(M, V, 3)`` float32, centred per mesh (SMAL's units)."""
        betas = np.asarray(betas, dtype=np.float64)
        m = len(betas)
        R = rodrigues(np.asarray(pose, dtype=np.float64).reshape(m, self.num_joints, 3))  # (M, J, 3, 3)
        v = self.v_template + np.einsum("vkb,mb->mvk", self.shapedirs[:, :, : betas.shape[1]], betas)
        joints = np.einsum("jv,mvk->mjk", self.J_regressor, v)
        if self.posedirs is not None:
            feature = (R[:, 1:] - np.eye(3)).reshape(m, -1)
            v = v + np.einsum("vkp,mp->mvk", self.posedirs, feature)
        out = linear_blend_skinning(v, joints, R, self.parents, self.weights)
        out -= out.mean(axis=1, keepdims=True)
        return out.astype(np.float32)


def load_family_clusters(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Family means ``(5, B)`` and covariances ``(5, B, B)`` (or ``None``) from ``smal_CVPR2017_data.pkl``."""
    d = load_smal_pickle(path)
    if "cluster_means" not in d:
        raise ValueError(f"{path}: no 'cluster_means' (expected SMAL's {DATA_FILE})")
    means = np.stack([np.asarray(m, dtype=np.float64).ravel() for m in d["cluster_means"]])
    cov = d.get("cluster_cov")
    cov = None if cov is None else np.stack([np.asarray(c, dtype=np.float64) for c in cov])
    return means, cov
