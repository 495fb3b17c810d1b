"""Batched sparse-times-dense products, ``out[b] = A @ x[b]``, with ``A`` in CSR form.

One kernel serves every linear map of the autoencoder that is sparse in the vertex dimension: the
backward pass of the spiral gather (``A`` the transposed gather), the gather-sum form of a spiral
convolution, and the pooling matrices ``D`` and ``U`` of the mesh hierarchy. Each output row is owned
by one thread, so the result is deterministic and needs no atomics; a transposed product is run with
the transposed matrix precomputed in CSR, never by scattering.

Features are passed as flat, contiguous 1-D views (``x`` is ``(B, N, C)`` in row-major order): on
Warp's CPU backend, flat offsets measured 1.3-2x faster than 3-D indexing, whose per-access stride
arithmetic the compiler cannot hoist. Where ``C`` allows, the views hold short vectors (``vec4`` or
``vec2`` of the scalar type, see :func:`feature_dtype`) rather than scalars: at ``B = 32``,
``V = 6890``, ``C = 32`` on the CPU this measured 2.3x faster for the product and 2.9x for the spiral
gather, and a 16-byte access is also the efficient one on CUDA. Index arrays are int32; values
float32 or float64, features the same scalar type.
"""

from __future__ import annotations

from typing import Any

import warp as wp


VECTOR_WIDTHS = (4, 2, 1)  # preferred first
_VECTORS = {
    (wp.float32, 1): wp.float32, (wp.float32, 2): wp.vec2f, (wp.float32, 4): wp.vec4f,
    (wp.float64, 1): wp.float64, (wp.float64, 2): wp.vec2d, (wp.float64, 4): wp.vec4d,
}


def vector_width(num_channels: int) -> int:
    """The widest vector width in :data:`VECTOR_WIDTHS` that divides ``num_channels``."""
    return next(w for w in VECTOR_WIDTHS if num_channels % w == 0)


def feature_dtype(scalar, width: int):
    """Warp element type of a feature view: ``wp.float32``/``wp.float64`` or their vec2/vec4."""
    return _VECTORS[(scalar, width)]


@wp.kernel(enable_backward=False)
def csr_spmm(
    indptr: wp.array(dtype=wp.int32),
    cols: wp.array(dtype=wp.int32),
    vals: wp.array(dtype=Any),
    x: wp.array(dtype=Any),
    num_cols: int,
    num_channels: int,
    out: wp.array(dtype=Any),
):
    """``out[b, i, :] = sum_k vals[k] * x[b, cols[k], :]`` over ``k`` in row ``i``; dims ``(B, rows)``.

    ``num_channels`` counts elements of ``x``'s type (vectors of channels, or scalars).
    """
    b, i = wp.tid()
    num_rows = indptr.shape[0] - 1
    start = indptr[i]
    end = indptr[i + 1]
    x_base = b * num_cols * num_channels
    o = (b * num_rows + i) * num_channels
    # The channel loop stays inside the thread: Warp's CPU backend runs a launch on one thread, and
    # one thread per (row, channel) measured 3.5x slower there than one per row.
    for c in range(num_channels):
        acc = out.dtype(0.0)
        for k in range(start, end):
            acc += vals[k] * x[x_base + cols[k] * num_channels + c]
        out[o + c] = acc


for (_scalar, _width), _feature in _VECTORS.items():
    wp.overload(
        csr_spmm,
        {
            "indptr": wp.array(dtype=wp.int32),
            "cols": wp.array(dtype=wp.int32),
            "vals": wp.array(dtype=_scalar),
            "x": wp.array(dtype=_feature),
            "num_cols": int,
            "num_channels": int,
            "out": wp.array(dtype=_feature),
        },
    )


def spmm(
    indptr: wp.array,
    cols: wp.array,
    vals: wp.array,
    x: wp.array,
    out: wp.array,
    batch: int,
    num_cols: int,
    num_channels: int,
    stream=None,
) -> None:
    """Launch :func:`csr_spmm`: ``out (B, R, C) = A (R, N) @ x (B, N, C)`` for every batch entry.

    Args:
        indptr: ``(R + 1,)`` int32 row pointer of ``A``.
        cols: ``(nnz,)`` int32 column indices of ``A``, each in ``[0, N)``.
        vals: ``(nnz,)`` values of ``A``, of ``x``'s scalar type.
        x: flat ``(B * N * C / w,)`` view of the contiguous input, elements of
            ``feature_dtype(scalar, w)``.
        out: flat ``(B * R * C / w,)`` view of the contiguous output, fully overwritten.
        batch, num_cols, num_channels: ``B``, ``N`` and ``C / w``.
        stream: Warp stream to launch on (the torch stream on CUDA), or ``None``.
    """
    wp.launch(
        csr_spmm,
        dim=(batch, indptr.shape[0] - 1),
        inputs=[indptr, cols, vals, x, num_cols, num_channels],
        outputs=[out],
        device=x.device,
        stream=stream,
    )
