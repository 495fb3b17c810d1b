"""Every input check of warpshape in one place: meshes, index arrays and sparse matrices, the ops'
tensors, and command-line arguments.

Each check raises ``ValueError`` (``TypeError`` for a wrong kind of object) whose message names the
argument and what is wrong with it; the commands print that message as their one line on stderr (exit
code 2) before any work. The modules that use a check import it from here; ``warpshape.mesh``,
``warpshape.ops`` and ``warpshape.hierarchy`` keep the names they have always offered. NumPy only at
import: the checks of torch tensors import torch when called.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

OPS_BACKENDS = ("warp", "torch")


# --------------------------------------------------------------------------------------------------
# meshes
# --------------------------------------------------------------------------------------------------
def check_faces(faces, num_vertices: int | None = None, name: str = "faces") -> np.ndarray:
    """Validate a face array and return it as contiguous ``(F, 3)`` int64.

    Raises ``ValueError`` for a non-``(F, 3)`` shape, an empty array, non-integer values, or indices
    outside ``[0, num_vertices)``.
    """
    f = np.asarray(faces.detach().cpu().numpy() if hasattr(faces, "detach") else faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"{name}: expected triangles of shape (F, 3), got shape {tuple(f.shape)}")
    if f.shape[0] == 0:
        raise ValueError(f"{name}: no faces")
    if not np.issubdtype(f.dtype, np.integer):
        if f.dtype.kind != "f" or not np.all(np.isfinite(f)) or not np.all(f == np.round(f)):
            raise ValueError(f"{name}: face indices must be integers")
    f = np.ascontiguousarray(f, dtype=np.int64)
    if f.min() < 0 or (num_vertices is not None and f.max() >= num_vertices):
        bad = int(f.min()) if f.min() < 0 else int(f.max())
        raise ValueError(
            f"{name}: face index {bad} out of range for {num_vertices} vertices"
            if num_vertices is not None
            else f"{name}: negative face index {bad}"
        )
    return f


def check_vertices(vertices, num_vertices: int | None = None, name: str = "vertices") -> None:
    """Raise ``ValueError`` unless ``vertices`` is ``(..., V, 3)`` with finite values (and ``V`` as given)."""
    shape = tuple(vertices.shape)
    if len(shape) < 2 or shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (..., V, 3), got {shape}")
    if num_vertices is not None and shape[-2] != num_vertices:
        raise ValueError(f"{name}: has {shape[-2]} vertices, the topology has {num_vertices}")
    finite = vertices.isfinite().all() if hasattr(vertices, "isfinite") else np.isfinite(vertices).all()
    if not bool(finite):
        raise ValueError(f"{name}: contains NaN or inf coordinates")


def check_manifold(faces, name: str = "faces") -> None:
    """Raise ``ValueError`` unless every edge of ``faces`` ``(F, 3)`` lies in at most two faces and no face
    repeats a vertex.

    An edge in three or more faces (a fin, a duplicated face) has no one-sided neighbourhood: surface
    normals, closest-point correspondences and anything interpolated across it are ill defined there.
    Boundary edges (one face) are allowed: scans are open surfaces.
    """
    f = check_faces(faces, name=name)
    bad = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name}: {int(bad.sum())} face(s) repeat a vertex (first: face {k}, {f[k].tolist()}); "
                         "remove degenerate faces")
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    edges, counts = np.unique(e, axis=0, return_counts=True)
    over = counts > 2
    if over.any():
        k = int(np.flatnonzero(over)[0])
        raise ValueError(f"{name}: not a manifold surface: {int(over.sum())} edge(s) lie in more than two faces "
                         f"(first: vertices {int(edges[k, 0])}-{int(edges[k, 1])}, in {int(counts[k])} faces); "
                         "repair the mesh (remove duplicated or fin faces)")


def as_array(x, name: str) -> np.ndarray:
    """``x`` (array, list or tensor on any device) as a float64 array."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric array ({exc})") from None
    return a


def check_meshes(x, name: str, lead: tuple, num_vertices: int | None = None) -> np.ndarray:
    """Check ``x`` is ``(*lead, V, 3)`` (``None`` in ``lead``: any size) with finite values."""
    a = as_array(x, name)
    want = "(" + ", ".join("?" if n is None else str(n) for n in lead) + (", " if lead else "") + "V, 3)"
    if a.ndim != len(lead) + 2 or a.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    for have, need in zip(a.shape, lead):
        if need is not None and have != need:
            raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    if a.shape[-2] == 0 or any(n == 0 for n in a.shape[:-2]):
        raise ValueError(f"{name}: empty, shape {a.shape}")
    check_vertices(a, num_vertices, name=name)
    return a


def check_titles(titles, n: int, name: str, default) -> list[str]:
    """``n`` captions: ``titles`` as strings, or ``default(i)`` for each ``i`` when ``titles`` is None."""
    if titles is None:
        return [default(i) for i in range(n)]
    titles = [str(t) for t in titles]
    if len(titles) != n:
        raise ValueError(f"{name}: expected {n} titles, got {len(titles)}")
    return titles


# --------------------------------------------------------------------------------------------------
# index arrays and sparse matrices
# --------------------------------------------------------------------------------------------------
def check_index(a, high: int, name: str, shape=None) -> np.ndarray:
    """``a`` as int64 after checking it is an integer array (of ``shape``) with values in ``[0, high)``.

    Raises:
        ValueError: naming ``name``, for another dtype or shape, or a value out of range.
    """
    a = np.asarray(a)
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name}: expected integers, got {a.dtype}")
    if shape is not None and a.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {a.shape}")
    a = a.astype(np.int64)
    if a.size and (a.min() < 0 or a.max() >= high):
        bad = int(a.min()) if a.min() < 0 else int(a.max())
        raise ValueError(f"{name}: index {bad} out of range [0, {high})")
    return a


def check_csr(indptr, indices, values, shape, names=("indptr", "indices", "values")) -> None:
    """Raise ``ValueError`` (naming the array by ``names``) unless the arrays are a valid CSR matrix of
    ``shape``: ``indptr`` has ``rows + 1`` integers rising from 0 to ``nnz``, ``indices`` ``nnz``
    integers in ``[0, cols)``, ``values`` ``nnz`` finite numbers."""
    rows, cols = (int(x) for x in shape)
    p_name, i_name, v_name = names
    indptr = check_index(indptr, np.iinfo(np.int64).max, p_name, (rows + 1,))
    nnz = len(np.asarray(indices).reshape(-1))
    if indptr[0] != 0:
        raise ValueError(f"{p_name}: starts at {indptr[0]}, not 0")
    drop = np.flatnonzero(np.diff(indptr) < 0)
    if drop.size:
        raise ValueError(f"{p_name}: decreases at row {int(drop[0])}")
    if indptr[-1] != nnz:
        raise ValueError(f"{p_name}: ends at {indptr[-1]}, but {i_name} holds {nnz} entries")
    check_index(indices, cols, i_name, (nnz,))
    values = np.asarray(values)
    if values.shape != (nnz,) or not np.issubdtype(values.dtype, np.floating):
        raise ValueError(f"{v_name}: expected ({nnz},) floats, got {values.shape} {values.dtype}")
    if not np.isfinite(values).all():
        raise ValueError(f"{v_name}: contains NaN or inf")


# --------------------------------------------------------------------------------------------------
# the ops' tensors
# --------------------------------------------------------------------------------------------------
def check_backend(backend: str) -> None:
    """Raise ``ValueError`` unless ``backend`` is one of the ops' backends (``"warp"``, ``"torch"``)."""
    if backend not in OPS_BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; expected one of {OPS_BACKENDS}")


def check_features(x, num_rows: int, name: str = "x") -> None:
    """Raise ``TypeError`` unless ``x`` is a torch tensor, ``ValueError`` unless it is ``(B, N, C)``
    float32/float64 features with ``N = num_rows`` (the operator's rows)."""
    import torch

    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.dim() != 3:
        raise ValueError(f"{name}: expected shape (B, N, C), got {tuple(x.shape)}")
    if x.shape[1] != num_rows:
        raise ValueError(f"{name}: has {x.shape[1]} rows (vertices), the operator expects {num_rows}")
    if x.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"{name}: dtype must be float32 or float64, got {x.dtype}")


def check_spirals(spirals, num_vertices: int | None = None, square: bool = True):
    """Validate an ``(R, L)`` spiral table (entries in ``[0, V]``, ``V = num_vertices``) and return it as int64.

    ``V`` defaults to ``R``. With ``square`` (the default) the table must have one row per vertex,
    ``R = V``: a table of another mesh then fails here instead of reading the wrong vertices.
    """
    import torch

    s = torch.as_tensor(spirals)
    if s.dim() != 2 or s.shape[1] == 0:
        raise ValueError(f"spirals: expected shape (V, L) with L >= 1, got {tuple(s.shape)}")
    if s.dtype.is_floating_point or s.dtype == torch.bool:
        raise ValueError(f"spirals: expected an integer tensor, got {s.dtype}")
    v = s.shape[0] if num_vertices is None else int(num_vertices)
    if square and s.shape[0] != v:
        raise ValueError(f"spirals: has {s.shape[0]} rows, x has {v} vertices")
    if s.numel() and (int(s.min()) < 0 or int(s.max()) > v):
        raise ValueError(f"spirals: indices must lie in [0, {v}] ({v} is the zero padding), found "
                         f"{int(s.min())}..{int(s.max())}")
    return s.long()


# --------------------------------------------------------------------------------------------------
# command-line arguments (argparse types, and checks made before any work)
# --------------------------------------------------------------------------------------------------
def int_at_least(low: int, why: str = ""):
    """An argparse ``type``: an integer ``>= low`` (the message says what was given, and ``why``)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}{why}, got {value}")
        return value

    parse.__name__ = "integer"  # argparse names the type in its own messages
    return parse


def int_between(low: int, high: int, why: str = ""):
    """An argparse ``type``: an integer from ``low`` to ``high``."""
    at_least = int_at_least(low, why)

    def parse(text: str) -> int:
        value = at_least(text)
        if value > high:
            raise argparse.ArgumentTypeError(f"must be <= {high}{why}, got {value}")
        return value

    parse.__name__ = "integer"
    return parse


def _finite_number(text: str, above_zero: bool) -> float:
    """``text`` as a finite float ``> 0`` (``above_zero``) or ``>= 0``, else an ``ArgumentTypeError``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (0 < value if above_zero else 0 <= value) or not value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number {'>' if above_zero else '>='} 0, got {text}")
    return value


SEED_MAX = 2**32 - 1  # NumPy's legacy seeds and every generator warpshape seeds take this range


def seed_number(text: str) -> int:
    """An argparse ``type``: a seed, an integer from 0 to :data:`SEED_MAX`."""
    value = int_at_least(0)(text)
    if value > SEED_MAX:
        raise argparse.ArgumentTypeError(f"a seed is at most {SEED_MAX} (2**32 - 1), got {text}")
    return value


seed_number.__name__ = "seed"

# A unit factor to metres: files come in metres to millimetres (or micrometres); beyond this range a
# coordinate would overflow float32 or vanish, so no factor outside it is a unit.
SCALE_RANGE = (1e-6, 1e6)


def unit_scale(text: str) -> float:
    """An argparse ``type``: a factor from a file's units to metres, in :data:`SCALE_RANGE`."""
    value = _finite_number(text, above_zero=True)
    lo, hi = SCALE_RANGE
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"a unit factor to metres lies between {lo:g} and {hi:g} (0.001 for "
                                         f"millimetres, 0.01 for centimetres), got {text}")
    return value


unit_scale.__name__ = "scale"


def positive_float(text: str) -> float:
    """An argparse ``type``: a finite number ``> 0``."""
    return _finite_number(text, above_zero=True)


def non_negative_float(text: str) -> float:
    """An argparse ``type``: a finite number ``>= 0``."""
    return _finite_number(text, above_zero=False)


def parse_device(spec: str, option: str = "--device"):
    """``torch.device(spec)``, refused unless this machine has it (warpshape runs on CPU or CUDA).

    Raises:
        ValueError: for a malformed name, another device type, CUDA where torch sees none, or a CUDA
            index past the last device.
    """
    import torch

    try:
        device = torch.device(spec)
    except (RuntimeError, ValueError):
        raise ValueError(f"{option} {spec!r}: not a device name (cpu, cuda, cuda:1, ...)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            why = "torch was built without CUDA" if torch.version.cuda is None else "no CUDA device is visible"
            raise ValueError(f"{option} {spec}: CUDA is not available on this machine ({why}); use --device cpu")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            have = "cuda:0" if count == 1 else f"cuda:0 ... cuda:{count - 1}"
            plural = "s" if count > 1 else ""
            raise ValueError(f"{option} {spec}: this machine has {count} CUDA device{plural} ({have})")
    elif device.type != "cpu":
        raise ValueError(f"{option} {spec}: warpshape runs on cpu or cuda, not {device.type}")
    return device


def best_device():
    """The device warpshape runs on when none is named (a ``torch.device``): this rank's CUDA device
    (``LOCAL_RANK``) in a process group started by ``torchrun``, else ``cuda`` where torch sees a CUDA
    device, else ``cpu``. Every command's ``--device`` default and the trainer's are this one rule."""
    import torch
    import torch.distributed as dist

    if not torch.cuda.is_available():
        return torch.device("cpu")
    if dist.is_available() and dist.is_initialized():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    return torch.device("cuda")


def _nearest_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_writable(path, option: str, folder: bool = False) -> None:
    """Raise ``ValueError`` unless ``path`` can be written: a folder (``folder=True``) that exists or can
    be made, or a file whose folder exists or can be made; checked before any work is done.

    The test is the permission bits (``os.access``) of the folder that would receive the file or the
    new sub-folders, so it also refuses a path under a file.
    """
    path = Path(path)
    if folder and path.exists() and not path.is_dir():
        raise ValueError(f"{option} {path}: is a file, not a folder")
    if not folder and path.is_dir():
        raise ValueError(f"{option} {path}: is a folder, not a file")
    home = path if folder else path.parent
    base = _nearest_existing(home if str(home) else Path("."))
    if not base.is_dir():
        raise ValueError(f"{option} {path}: {base} is a file, not a folder")
    if not os.access(base, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {path}: {base} is not writable")
    # The permission bits do not tell everything (root passes them; /proc, /sys and read-only mounts
    # refuse any new file): make and remove a file where the output would go.
    try:
        fd, probe = tempfile.mkstemp(prefix=".warpshape-probe.", dir=base)
    except OSError as exc:
        raise ValueError(f"{option} {path}: {base} takes no new file ({exc.strerror or type(exc).__name__})") from None
    os.close(fd)
    os.unlink(probe)


def check_replaceable(path, option: str) -> None:
    """Raise ``ValueError`` if ``path`` exists and may not be replaced or appended to: a file without
    write permission (for root too: a read-only file is the user's word), or one that cannot be opened
    for appending (an immutable file, a read-only mount). Checked before any work."""
    path = Path(path)
    if not path.is_file():
        return
    if not path.stat().st_mode & 0o222 or not os.access(path, os.W_OK):
        raise ValueError(f"{option} {path}: is read-only; make it writable or choose another place")
    try:
        open(path, "ab").close()  # appends nothing: the file and its times stay as they are
    except OSError as exc:
        raise ValueError(f"{option} {path}: cannot be written ({exc.strerror or type(exc).__name__})") from None


def refuse_same_outputs(files) -> None:
    """Raise ``ValueError`` if two outputs ``[(option, path), ...]`` of one command name the same file
    (the second would silently replace the first)."""
    seen = {}
    for option, path in files:
        key = os.path.realpath(path)
        if key in seen:
            raise ValueError(f"{seen[key][0]} {seen[key][1]} and {option} {path} name the same file; give each "
                             "output its own path")
        seen[key] = (option, path)


def refuse_overwriting_inputs(outputs, inputs) -> None:
    """Raise ``ValueError`` if any of ``outputs`` is the same file as one of ``inputs`` (links included)."""
    seen = {}
    for p in inputs:
        try:
            st = os.stat(p)
        except OSError:
            continue
        seen[(st.st_dev, st.st_ino)] = p
    for out in outputs:
        try:
            st = os.stat(out)
        except OSError:
            continue
        if (st.st_dev, st.st_ino) in seen:
            raise ValueError(f"{out}: is also an input ({seen[(st.st_dev, st.st_ino)]}); write the result elsewhere")
