"""The on-disk cache of generated datasets and mesh hierarchies.

The cache lives in ``$WARPSHAPE_CACHE`` if set, else in the user's cache folder
(``$XDG_CACHE_HOME/warpshape`` or ``~/.cache/warpshape``). Every entry is keyed by a hash of everything
that produced it and written by :func:`warpshape.files.atomic_write` (a temporary file renamed into
place), so a reader never sees a half-written entry and a killed writer leaves only a stray temporary
file.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path

import numpy as np

from .files import atomic_write


def cache_root() -> Path:
    """The cache folder as the environment names it (not created)."""
    root = os.environ.get("WARPSHAPE_CACHE")
    if root:
        return Path(root).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")).expanduser() / "warpshape"


def cache_dir(*parts: str) -> Path:
    """The cache folder (created), or a sub-folder of it.

    Raises:
        ValueError: in one line, naming the folder and where it comes from, if it cannot be created
            or is not a folder (``WARPSHAPE_CACHE`` naming a file, a path under a file, no permission).
    """
    base = cache_root()
    path = base.joinpath(*parts)
    try:
        path.mkdir(parents=True, exist_ok=True)
        if not os.access(path, os.W_OK | os.X_OK):
            raise PermissionError(13, "not writable", str(path))
    except OSError as exc:
        source = "WARPSHAPE_CACHE" if os.environ.get("WARPSHAPE_CACHE") else "the cache folder"
        raise ValueError(f"{source} {base}: cannot be used as the cache ({_unusable(path, exc)}); set "
                         "WARPSHAPE_CACHE to a folder that can be written") from None
    return path


def _unusable(path: Path, exc: OSError) -> str:
    """Why ``path`` cannot be made a folder, in words: the file in its way, or the system's reason."""
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                return f"{p} is a file, not a folder"
            break
    return exc.strerror or str(exc)


def hash_key(*items) -> str:
    """A stable hex key for JSON-able items, bytes and NumPy arrays (contents, dtype and shape)."""
    h = hashlib.sha256()
    for item in items:
        if isinstance(item, np.ndarray):
            a = np.ascontiguousarray(item)
            h.update(f"ndarray:{a.dtype.str}:{a.shape}".encode())
            h.update(a.tobytes())
        elif isinstance(item, (bytes, bytearray)):
            h.update(b"bytes:" + bytes(item))
        else:
            h.update(("json:" + json.dumps(item, sort_keys=True, default=str)).encode())
        h.update(b"\x00")
    return h.hexdigest()[:32]


def save_npz(path, **arrays) -> None:
    """Write arrays to ``path`` (``.npz``) atomically."""
    with atomic_write(path) as fh:
        np.savez(fh, **arrays)


def load_npz(path) -> dict[str, np.ndarray] | None:
    """Read a cache entry written by :func:`save_npz`; ``None`` if it is missing or unreadable.

    An unreadable entry (truncated, corrupt) is deleted so that it is rebuilt.
    """
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except Exception:
        with contextlib.suppress(OSError):
            path.unlink()
        return None
