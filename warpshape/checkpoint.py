"""Reading the checkpoints that ``warpshape-train`` writes (``DIR/checkpoint.pt``).

A checkpoint holds tensors and plain values only (the template and hierarchy as tensors), so it loads
with ``torch.load(weights_only=True)``: opening one never runs code from the file.
"""

from __future__ import annotations

from pathlib import Path

import torch

CHECKPOINT_FORMAT = "warpshape-checkpoint-1"


def read_checkpoint(path) -> dict:
    """Load a training checkpoint (a ``checkpoint.pt`` file, or the run folder holding one) on the CPU.

    Raises:
        ValueError: if it is missing, unreadable (truncated, corrupt) or not a warpshape checkpoint.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.is_file():
        raise ValueError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a warpshape training checkpoint")
    return ckpt
