"""Spiral gather: the feature-collection step of a spiral convolution (SpiralNet++).

``out[b, v, l*C + c] = x[b, spirals[v, l], c]``, where an index equal to ``V`` (the padding of spirals
that ran out of vertices) gathers a zero row. Its adjoint, the gradient with respect to ``x``, is a sum
over the inverse index and runs as :func:`warpshape.kernels.sparse.spmm` with the transposed gather in
CSR form, so it is deterministic and free of atomics.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .launch import GRAIN, START, STOP, launch
from .sparse import FEATURE_TYPES, next_item


@wp.kernel(enable_backward=False)
def gather_spiral(
    start: int,
    stop: int,
    grain: int,
    x: wp.array(dtype=Any),
    spirals: wp.array2d(dtype=wp.int32),
    num_inputs: int,
    num_channels: int,
    out: wp.array(dtype=Any),
):
    """Flat views of ``x (B, V, C)`` and ``out (B, R, L*C)``, ``spirals (R, L)`` with entries in ``[0, V]``
    (``V = num_inputs``; ``R`` is ``V`` for a whole mesh, fewer where only some vertices' outputs are
    wanted); the ``(b, r)`` of flat index ``n = b * R + r`` in ``[start, stop)``, ``grain`` of them per
    thread in turn (kernels/launch.py).

    Each ``(b, r)`` writes its whole ``L * C`` output row, contiguous: on the CPU, where a launch
    chunk runs its threads one after the other, this streams through ``out`` in memory order
    (measured faster than a thread per ``(b, r, l)`` or one per element; ``benchmarks/RESULTS.md``); on CUDA (grain 1) consecutive threads still write consecutive rows.
    """
    n = start + wp.tid() * grain
    last = wp.min(n + grain, stop)
    num_rows = spirals.shape[0]
    length = spirals.shape[1]
    b = n / num_rows
    r = n - b * num_rows
    o = n * length * num_channels
    # ``while``, not ``range``: see csr_spmm in kernels/sparse.py.
    while n < last:
        base = b * num_inputs * num_channels
        l = int(0)
        if num_channels == 1:
            # One element a vertex (C = 1..4, the xyz layers among them): no channel loop to run.
            while l < length:
                src = spirals[r, l]
                if src < num_inputs:
                    out[o] = x[base + src]
                else:
                    out[o] = out.dtype(0.0)
                o += 1
                l += 1
        else:
            while l < length:
                src = spirals[r, l]
                c = int(0)
                if src < num_inputs:
                    i = base + src * num_channels
                    while c < num_channels:
                        out[o + c] = x[i + c]
                        c += 1
                else:
                    while c < num_channels:
                        out[o + c] = out.dtype(0.0)
                        c += 1
                o += num_channels
                l += 1
        n += 1
        b, r = next_item(b, r, num_rows)


for _feature in FEATURE_TYPES.values():  # scalars and vec2/vec3/vec4 of them (see kernels/sparse.py)
    wp.overload(
        gather_spiral,
        {
            "start": int,
            "stop": int,
            "grain": int,
            "x": wp.array(dtype=_feature),
            "spirals": wp.array2d(dtype=wp.int32),
            "num_inputs": int,
            "num_channels": int,
            "out": wp.array(dtype=_feature),
        },
    )


def gather(x: wp.array, spirals: wp.array, out: wp.array, batch: int, num_channels: int, stream=None,
           threads: int = 1, num_inputs: int | None = None) -> None:
    """Launch :func:`gather_spiral` over the whole batch.

    Args:
        x: flat ``(B * V * C / w,)`` view of the contiguous input features, elements of
            :func:`warpshape.kernels.sparse.feature_dtype` of width ``w``.
        spirals: ``(R, L)`` int32, entries in ``[0, V]`` (``V`` gathers zeros).
        out: flat ``(B * R * L * C / w,)`` view of the contiguous output, fully overwritten.
        batch, num_channels: ``B`` and ``C / w``.
        num_inputs: ``V``, the vertices of ``x`` (default ``R``: the spirals of a whole mesh).
        stream: Warp stream (the torch stream on CUDA) or ``None``.
        threads: CPU threads (see :func:`warpshape.kernels.launch.launch`); the result does not depend on it.
    """
    launch(
        gather_spiral,
        dim=batch * spirals.shape[0],
        inputs=[START, STOP, GRAIN, x, spirals, spirals.shape[0] if num_inputs is None else num_inputs, num_channels],
        outputs=[out],
        device=x.device,
        stream=stream,
        threads=threads,
        thread_work=spirals.shape[1] * num_channels,
    )
