"""Batched sparse-times-dense products, ``out[b] = A @ x[b]``, with ``A`` in CSR form.

One kernel serves every linear map of the autoencoder that is sparse in the vertex dimension: the
backward pass of the spiral gather (``A`` the transposed gather), the gather-sum form of a spiral
convolution, and the pooling matrices ``D`` and ``U`` of the mesh hierarchy. Each output row is owned
by one thread, so the result is deterministic and needs no atomics; a transposed product is run with
the transposed matrix precomputed in CSR, never by scattering.

Features are passed as flat, contiguous 1-D views (``x`` is ``(B, N, C)`` in row-major order): on
Warp's CPU backend, flat offsets measured faster than 3-D indexing, whose per-access stride
arithmetic the compiler cannot hoist. Where ``C`` allows, the views hold short vectors (``vec4``,
``vec3`` or ``vec2`` of the scalar type, see :func:`feature_dtype`) rather than scalars: on the CPU this
measured faster for the product and the spiral gather (``benchmarks/RESULTS.md``), and a 16-byte
access is also the efficient one on CUDA. ``vec3`` serves the layers that read or write xyz (``C = 3``);
its 12-byte accesses are not 16-byte aligned on CUDA, and still fewer than three scalar ones. Index arrays are int32; values
float32 or float64, features the same scalar type.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .launch import GRAIN, START, STOP, launch


VECTOR_WIDTHS = (4, 3, 2, 1)  # preferred first (3: the xyz layers, which would otherwise run as scalars)
# Element types of feature views by (scalar type, vector width); every kernel on features is declared
# for all of them, so the modules build ahead of time (for CUDA too) without a first launch.
FEATURE_TYPES = {
    (wp.float32, 1): wp.float32, (wp.float32, 2): wp.vec2f, (wp.float32, 3): wp.vec3f, (wp.float32, 4): wp.vec4f,
    (wp.float64, 1): wp.float64, (wp.float64, 2): wp.vec2d, (wp.float64, 3): wp.vec3d, (wp.float64, 4): wp.vec4d,
}


def vector_width(num_channels: int) -> int:
    """The widest vector width in :data:`VECTOR_WIDTHS` that divides ``num_channels``."""
    return next(w for w in VECTOR_WIDTHS if num_channels % w == 0)


def feature_dtype(scalar, width: int):
    """Warp element type of a feature view: ``wp.float32``/``wp.float64`` or their vec2/vec3/vec4."""
    return FEATURE_TYPES[(scalar, width)]


@wp.func
def next_item(b: int, i: int, rows: int):
    """``(b, i + 1)``, or ``(b + 1, 0)`` past the last row: the next item of a ``(B, rows)`` grid in a
    kernel thread that takes several in turn (a grain, see kernels/launch.py)."""
    if i + 1 == rows:
        return b + 1, 0
    return b, i + 1


@wp.kernel(enable_backward=False)
def csr_spmm(
    start: int,
    stop: int,
    grain: int,
    indptr: wp.array(dtype=wp.int32),
    cols: wp.array(dtype=wp.int32),
    vals: wp.array(dtype=Any),
    x: wp.array(dtype=Any),
    num_cols: int,
    num_channels: int,
    out: wp.array(dtype=Any),
):
    """``out[b, i, :] = sum_k vals[k] * x[b, cols[k], :]`` over ``k`` in row ``i``, for the ``(b, i)``
    of flat index ``n = b * rows + i`` in ``[start, stop)``; each thread takes ``grain`` of them in
    turn (see kernels/launch.py).

    ``num_channels`` counts elements of ``x``'s type (vectors of channels, or scalars).
    """
    n = start + wp.tid() * grain
    last = wp.min(n + grain, stop)
    num_rows = indptr.shape[0] - 1
    b = n / num_rows
    i = n - b * num_rows
    # The loops are ``while`` loops: Warp's ``range`` iterator allows any step sign, and on the CPU
    # its bookkeeping in every iteration cost a sizeable share of this kernel (benchmarks/RESULTS.md).
    while n < last:
        first = indptr[i]
        end = indptr[i + 1]
        x_base = b * num_cols * num_channels
        o = n * num_channels
        if num_channels == 1:
            # One element per row (C = 1..4): the sum stays in a register.
            acc = out.dtype(0.0)
            k = first
            while k < end:
                acc += vals[k] * x[x_base + cols[k]]
                k += 1
            out[o] = acc
        else:
            # Wider rows: the nonzeros outside, the contiguous channel row inside, accumulating in
            # out's row (a loop over a few nonzeros per channel measured slower on the CPU,
            # benchmarks/RESULTS.md). Every output is still summed over k in order from zero, so both branches give
            # the same bits.
            c = int(0)
            while c < num_channels:
                out[o + c] = out.dtype(0.0)
                c += 1
            k = first
            while k < end:
                v = vals[k]
                src = x_base + cols[k] * num_channels
                c = int(0)
                while c < num_channels:
                    out[o + c] = out[o + c] + v * x[src + c]
                    c += 1
                k += 1
        n += 1
        b, i = next_item(b, i, num_rows)


for (_scalar, _width), _feature in FEATURE_TYPES.items():
    wp.overload(
        csr_spmm,
        {
            "start": int,
            "stop": int,
            "grain": int,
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
    threads: int = 1,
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
        threads: CPU threads (see :func:`warpshape.kernels.launch.launch`); the result does not depend on it.
    """
    rows = indptr.shape[0] - 1
    launch(
        csr_spmm,
        dim=batch * rows,
        inputs=[START, STOP, GRAIN, indptr, cols, vals, x, num_cols, num_channels],
        outputs=[out],
        device=x.device,
        stream=stream,
        threads=threads,
        thread_work=max(1, cols.shape[0] // max(rows, 1)) * num_channels,
    )
