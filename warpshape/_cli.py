"""What every warpshape command-line tool shares: one-line errors and the checks made before any work.

A bad argument is found before data is loaded or a model is trained: a device this machine does not
have, an output that cannot be written or that is one of the inputs. Each check raises ``ValueError``
with the message the tools print (``parser.error``: one line, exit code 2).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path


class ArgumentParser(argparse.ArgumentParser):
    """argparse that reports a bad argument in one line, not its usage block, and exits with code 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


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


def positive_float(text: str) -> float:
    """An argparse ``type``: a finite number ``> 0``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def non_negative_float(text: str) -> float:
    """An argparse ``type``: a finite number ``>= 0``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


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


def os_error_message(exc: OSError) -> str:
    """One line for a failed read or write: ``PATH: reason``."""
    if exc.filename is not None:
        return f"{exc.filename}: {exc.strerror or exc}"
    return str(exc)
