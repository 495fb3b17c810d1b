"""The on-disk cache (datasets, mesh hierarchies) and atomic file writes.

The cache lives in ``$WARPSHAPE_CACHE`` if set, else in the user's cache folder
(``$XDG_CACHE_HOME/warpshape`` or ``~/.cache/warpshape``). Every entry is keyed by a hash of everything
that produced it, written to a temporary file and renamed into place, so a reader never sees a
half-written entry and a killed writer leaves only a stray temporary file.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np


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


def _umask() -> int:
    """The process's umask (read without changing it where ``/proc`` tells it)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: the classic set-and-restore
    os.umask(mask)
    return mask


def _file_mode(path) -> int:
    """The permission bits a new file at ``path`` gets: an existing file's own, else ``0o666 & ~umask``
    (what ``open(path, "w")`` gives)."""
    try:
        return os.stat(path).st_mode & 0o777
    except OSError:
        return 0o666 & ~_umask()


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb"):
    """Open a temporary file beside ``path``; on success fsync and rename it over ``path``.

    On any exception the temporary file is removed and ``path`` is left as it was. The file gets the
    permissions of an ordinary write (the file it replaces keeps its mode; a new one follows the umask),
    not the ``0600`` of the temporary file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as fh:
            os.chmod(tmp, _file_mode(path))
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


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
