"""Quiet Warp start-up and the torch <-> Warp device mapping.

Every module of warpshape that launches a kernel imports ``warp`` through :func:`init`, so Warp starts
once, without its banner or per-module load lines (set ``WARPSHAPE_VERBOSE=1`` to see them), and the
device of every launch is the device of the torch tensors it works on.
"""

from __future__ import annotations

import collections
import os
import sys
import tempfile

import warp as wp

_initialised = False

# Printed by Warp's native library (to fd 2, so no Python filter sees it) on every machine without an
# NVIDIA driver; on such a machine it is expected, not news.
_EXPECTED_NATIVE_NOISE = ("Could not find or load the NVIDIA CUDA driver",)


def _verbose() -> bool:
    return os.environ.get("WARPSHAPE_VERBOSE", "") not in ("", "0")


def init() -> None:
    """Initialise Warp once, quietly unless ``WARPSHAPE_VERBOSE`` is set."""
    global _initialised
    if _initialised:
        return
    if _verbose():
        wp.init()
        _initialised = True
        return
    wp.config.log_level = wp.LOG_WARNING
    # Capture fd 2 while the native library starts, then pass on whatever is not the expected notice.
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as capture:
        os.dup2(capture.fileno(), 2)
        try:
            wp.init()
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        capture.seek(0)
        for line in capture.read().decode(errors="replace").splitlines(keepends=True):
            if not any(noise in line for noise in _EXPECTED_NATIVE_NOISE):
                sys.stderr.write(line)
    _initialised = True


def device_of(tensor) -> "wp.Device":
    """The Warp device that holds ``tensor``'s memory (``cuda:N`` for CUDA tensors, else ``cpu``)."""
    init()
    return wp.device_from_torch(tensor.device)


def to_warp(tensor, dtype=None):
    """Zero-copy Warp view of a contiguous torch tensor, never with a gradient buffer."""
    init()
    return wp.from_torch(tensor.detach(), dtype=dtype, requires_grad=False)


_STATIC: collections.OrderedDict = collections.OrderedDict()  # see static_view
MAX_STATIC_VIEWS = 512


def static_view(tensor, dtype=None):
    """:func:`to_warp` of a tensor whose storage outlives many launches (a module buffer), made once.

    Kept in a small LRU keyed by the storage address, shape, strides, dtype and device; the entry holds
    the tensor, so no other tensor can take that address while the view is cached. Building a Warp view
    costs about as much as a small kernel runs, so the operators' constant index and value arrays are
    viewed this way; features, which are new tensors every call, are not.
    """
    key = (tensor.data_ptr(), tuple(tensor.shape), tuple(tensor.stride()), tensor.dtype, str(tensor.device), dtype)
    hit = _STATIC.get(key)
    if hit is not None:
        _STATIC.move_to_end(key)
        return hit[1]
    view = to_warp(tensor, dtype)
    _STATIC[key] = (tensor, view)
    if len(_STATIC) > MAX_STATIC_VIEWS:
        _STATIC.popitem(last=False)
    return view


def stream_of(tensor):
    """The Warp stream that orders launches after torch's work on ``tensor`` (``None`` on CPU)."""
    if tensor.device.type != "cuda":
        return None
    return wp.stream_from_torch(tensor.device)
