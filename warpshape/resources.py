"""What the machine offers, for the bounds that refuse work that cannot fit before it starts.

An option whose cost grows without limit (a code size, a dataset's size) is refused in one line when
the memory it needs exceeds what the device has in total, before anything is allocated, instead of
being found out by the operating system's out-of-memory killer or a swap storm.
"""

from __future__ import annotations

import os


def memory_bytes(device=None) -> int | None:
    """Total memory of ``device`` in bytes: a CUDA device's own, otherwise the machine's RAM.

    Args:
        device: a ``torch.device``, a string such as ``"cuda:0"``, or ``None`` (the CPU).

    Returns:
        bytes (int), or ``None`` where the platform does not say.
    """
    if device is not None and str(device).startswith("cuda"):
        import torch

        return int(torch.cuda.get_device_properties(torch.device(device)).total_memory)
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):  # pragma: no cover - platforms without sysconf
        return None


def format_bytes(n: float) -> str:
    """``n`` bytes in words: ``"812 MB"``, ``"8.1 GB"``, ``"3.0 TB"`` (powers of 1000)."""
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            value = n / size
            return f"{value:.1f} {unit}" if value < 100 else f"{value:.0f} {unit}"
    return f"{int(n)} bytes"


def where(device=None) -> str:
    """``"this machine's memory"`` or ``"the memory of cuda:0"``, for messages."""
    if device is not None and str(device).startswith("cuda"):
        return f"the memory of {device}"
    return "this machine's memory"
