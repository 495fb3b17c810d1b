"""Spiral gather: the feature-collection step of a spiral convolution (SpiralNet++).

``out[b, v, l*C + c] = x[b, spirals[v, l], c]``, where an index equal to ``V`` (the padding of spirals
that ran out of vertices) gathers a zero row. Its adjoint, the gradient with respect to ``x``, is a sum
over the inverse index and runs as :func:`warpshape.kernels.sparse.spmm` with the transposed gather in
CSR form, so it is deterministic and free of atomics.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .sparse import _VECTORS


@wp.kernel(enable_backward=False)
def gather_spiral(
    x: wp.array(dtype=Any),
    spirals: wp.array2d(dtype=wp.int32),
    num_channels: int,
    out: wp.array(dtype=Any),
):
    """Dims ``(B, V, L)``; flat views of ``x (B, V, C)`` and ``out (B, V, L*C)``; ``spirals (V, L)``."""
    b, v, l = wp.tid()
    num_vertices = spirals.shape[0]
    length = spirals.shape[1]
    src = spirals[v, l]
    o = ((b * num_vertices + v) * length + l) * num_channels
    # One thread copies a whole channel row, contiguous on both sides: on Warp's single-threaded CPU
    # backend this measured 3.5x faster than one thread per element.
    if src < num_vertices:
        i = (b * num_vertices + src) * num_channels
        for c in range(num_channels):
            out[o + c] = x[i + c]
    else:
        for c in range(num_channels):
            out[o + c] = out.dtype(0.0)


for _feature in _VECTORS.values():  # scalars and vec2/vec4 of them (see kernels/sparse.py)
    wp.overload(
        gather_spiral,
        {
            "x": wp.array(dtype=_feature),
            "spirals": wp.array2d(dtype=wp.int32),
            "num_channels": int,
            "out": wp.array(dtype=_feature),
        },
    )


def gather(x: wp.array, spirals: wp.array, out: wp.array, batch: int, num_channels: int, stream=None) -> None:
    """Launch :func:`gather_spiral`.

    Args:
        x: flat ``(B * V * C / w,)`` view of the contiguous input features, elements of
            :func:`warpshape.kernels.sparse.feature_dtype` of width ``w``.
        spirals: ``(V, L)`` int32, entries in ``[0, V]`` (``V`` gathers zeros).
        out: flat ``(B * V * L * C / w,)`` view of the contiguous output, fully overwritten.
        batch, num_channels: ``B`` and ``C / w``.
        stream: Warp stream (the torch stream on CUDA) or ``None``.
    """
    wp.launch(
        gather_spiral,
        dim=(batch, spirals.shape[0], spirals.shape[1]),
        inputs=[x, spirals, num_channels],
        outputs=[out],
        device=x.device,
        stream=stream,
    )
