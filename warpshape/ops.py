"""Torch ops backed by Warp kernels: the spiral gather and batched sparse products (pooling).

Each public op checks its inputs, then calls a ``torch.library`` custom op (``warpshape::spiral_gather``,
``warpshape::sparse_matmul``) that views the tensors as Warp arrays without copying (``wp.from_torch``),
launches on the tensors' device (on the current torch stream on CUDA; on the CPU over
``torch.get_num_threads()`` threads, so ``OMP_NUM_THREADS`` and ``torch.set_num_threads`` govern the Warp
kernels as they govern torch's) and returns torch tensors. ``backend="torch"`` runs the same op with
plain torch (``index_select`` / ``torch.sparse.mm``): the reference in tests and a switch for users.

The custom ops carry a fake (meta) kernel, which gives the output's shape and dtype without running
anything, and their autograd formula (each op's backward is the other op, or itself with the transposed
matrix, so they differentiate twice as well). ``torch.compile`` and ``torch.export`` therefore trace
through a model built of them as through any torch op, without a graph break: the Warp launch stays one
opaque call, and the torch work around it (Linear layers, activations, losses) can be fused. Run eagerly
(not traced: ``torch.compiler.is_compiling()`` is false), the same kernels are called through a plain
``torch.autograd.Function`` with the same formulas instead: a custom op's dispatch (its Python autograd
layer and the dispatcher's round trips) cost more a call than a small kernel runs, and a training step
makes dozens of these calls (benchmarks/RESULTS.md).
"""

# No ``from __future__ import annotations`` here: torch.library.custom_op reads the annotations of the
# ops below as types, and torch 2.4 refuses them as strings.
from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

from . import warp_runtime as _warp
from .checks import OPS_BACKENDS as BACKENDS  # noqa: F401  (warpshape.ops.BACKENDS)
from .checks import check_backend, check_features, check_spirals
from .kernels import sparse, spiral


# --------------------------------------------------------------------------------------------------
# sparse matrices in CSR form, as torch tensors
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CSR:
    """A sparse ``(rows, cols)`` matrix in CSR form held as torch tensors on one device.

    Attributes:
        indptr: ``(rows + 1,)`` int32.
        indices: ``(nnz,)`` int32 column indices, ascending within a row.
        values: ``(nnz,)`` float32 or float64.
        shape: ``(rows, cols)``.
        static: the tensors are long-lived (a module's buffers), so their Warp views are made once and
            cached (:func:`warpshape.warp_runtime.static_view`); a CSR built per call leaves it ``False``.
    """

    indptr: torch.Tensor
    indices: torch.Tensor
    values: torch.Tensor
    shape: tuple[int, int]
    static: bool = False

    @staticmethod
    def from_coo(rows, cols, values, shape, dtype=torch.float32, device="cpu") -> "CSR":
        """Build from coordinate triplets (duplicates are kept as separate entries and so add up)."""
        rows = torch.as_tensor(np.asarray(rows), dtype=torch.int64)
        cols = torch.as_tensor(np.asarray(cols), dtype=torch.int64)
        values = torch.as_tensor(np.asarray(values), dtype=dtype)
        n_rows, n_cols = int(shape[0]), int(shape[1])
        if rows.numel() and (rows.min() < 0 or rows.max() >= n_rows or cols.min() < 0 or cols.max() >= n_cols):
            raise ValueError(f"sparse entries out of range for shape {(n_rows, n_cols)}")
        order = torch.argsort(rows * n_cols + cols, stable=True)
        counts = torch.bincount(rows, minlength=n_rows)
        indptr = torch.zeros(n_rows + 1, dtype=torch.int64)
        indptr[1:] = torch.cumsum(counts, 0)
        return CSR(
            indptr.to(torch.int32).to(device),
            cols[order].to(torch.int32).to(device),
            values[order].to(device),
            (n_rows, n_cols),
        )

    @staticmethod
    def from_scipy(matrix, dtype=torch.float32, device="cpu") -> "CSR":
        coo = matrix.tocoo()
        return CSR.from_coo(coo.row, coo.col, coo.data, coo.shape, dtype, device)

    def to_coo(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(rows, cols, values)`` int64, int64, values dtype."""
        counts = (self.indptr[1:] - self.indptr[:-1]).long()
        rows = torch.repeat_interleave(torch.arange(self.shape[0], device=counts.device), counts)
        return rows, self.indices.long(), self.values

    def transpose(self) -> "CSR":
        rows, cols, vals = self.to_coo()
        t = CSR.from_coo(cols.cpu(), rows.cpu(), vals.cpu(), (self.shape[1], self.shape[0]), vals.dtype)
        return t.to(self.values.device)

    def to(self, device=None, dtype=None) -> "CSR":
        t = (self.indptr.to(device), self.indices.to(device), self.values.to(device=device, dtype=dtype))
        same = all(a is b for a, b in zip(t, (self.indptr, self.indices, self.values)))
        return CSR(*t, self.shape, static=self.static and same)

    def to_torch_sparse(self) -> torch.Tensor:
        rows, cols, vals = self.to_coo()
        return torch.sparse_coo_tensor(torch.stack([rows, cols]), vals, self.shape, check_invariants=False).coalesce()


def _feature_view(t: torch.Tensor, width: int):
    """Zero-copy flat Warp view of contiguous features as scalars or vec2/vec3/vec4 (``width``)."""
    scalar = wp.float64 if t.dtype == torch.float64 else wp.float32
    return _warp.to_warp(t.reshape(-1, width) if width > 1 else t.reshape(-1), dtype=sparse.feature_dtype(scalar, width))


def _spmm_warp(a: CSR, x: torch.Tensor) -> torch.Tensor:
    x = x.contiguous()
    out = torch.empty((x.shape[0], a.shape[0], x.shape[2]), dtype=x.dtype, device=x.device)
    width = sparse.vector_width(x.shape[2])
    view = _warp.static_view if a.static else _warp.to_warp
    sparse.spmm(
        view(a.indptr),
        view(a.indices),
        view(a.values),
        _feature_view(x, width),
        _feature_view(out, width),
        batch=x.shape[0],
        num_cols=x.shape[1],
        num_channels=x.shape[2] // width,
        stream=_warp.stream_of(x),
        threads=torch.get_num_threads(),
    )
    return out


@torch.library.custom_op("warpshape::sparse_matmul", mutates_args=())
def _sparse_matmul_op(x: torch.Tensor, indptr: torch.Tensor, indices: torch.Tensor, values: torch.Tensor,
                      t_indptr: torch.Tensor, t_indices: torch.Tensor, t_values: torch.Tensor,
                      num_cols: int, static: bool) -> torch.Tensor:
    """``A @ x[b]`` by the Warp CSR kernel: ``x (B, N, C)``, ``A (R, N)`` as ``indptr (R + 1,)`` int32,
    ``indices``/``values (nnz,)``; ``A^T (N, R)`` in ``t_*`` (its backward); ``static``: long-lived
    matrices, whose Warp views are cached. Returns ``(B, R, C)``."""
    return _spmm_warp(CSR(indptr, indices, values, (indptr.shape[0] - 1, num_cols), static), x)


@_sparse_matmul_op.register_fake
def _(x, indptr, indices, values, t_indptr, t_indices, t_values, num_cols, static):
    return x.new_empty((x.shape[0], indptr.shape[0] - 1, x.shape[2]))


def _sparse_matmul_context(ctx, inputs, output):
    _, indptr, indices, values, t_indptr, t_indices, t_values, num_cols, static = inputs
    ctx.save_for_backward(indptr, indices, values, t_indptr, t_indices, t_values)
    ctx.num_rows, ctx.static = indptr.shape[0] - 1, static


def _sparse_matmul_backward(ctx, grad_out):
    # d(A x)/dx applied to g is A^T g; the same op with the matrices swapped, so it differentiates again.
    indptr, indices, values, t_indptr, t_indices, t_values = ctx.saved_tensors
    grad_x = _sparse_matmul_op(grad_out.contiguous(), t_indptr, t_indices, t_values, indptr, indices, values,
                               ctx.num_rows, ctx.static)
    return grad_x, None, None, None, None, None, None, None, None


_sparse_matmul_op.register_autograd(_sparse_matmul_backward, setup_context=_sparse_matmul_context)


class _SparseMatmul(torch.autograd.Function):
    """``_sparse_matmul_op``'s eager twin (module docstring): the same kernel and backward."""

    @staticmethod
    def forward(ctx, x, a: CSR, a_t: CSR):
        ctx.a, ctx.a_t = a, a_t
        return _spmm_warp(a, x)

    @staticmethod
    def backward(ctx, grad_out):
        # d(A x)/dx applied to g is A^T g; running it through the same Function keeps double backward.
        return _SparseMatmul.apply(grad_out, ctx.a_t, ctx.a), None, None


def sparse_matmul(x: torch.Tensor, a: CSR, a_t: CSR | None = None, backend: str = "warp") -> torch.Tensor:
    """Batched sparse product ``A @ x[b]``, differentiable in ``x``.

    Args:
        x: ``(B, N, C)`` float32/float64.
        a: ``(R, N)`` :class:`CSR` matrix with ``x``'s dtype and device (the values get no gradient).
        a_t: its transpose, precomputed (it is built here if omitted; pass it in hot loops).
        backend: ``"warp"`` (CSR kernel, deterministic) or ``"torch"`` (``torch.sparse.mm``).

    Returns:
        ``(B, R, C)`` with ``x``'s dtype and device.
    """
    check_backend(backend)
    check_features(x, a.shape[1])
    if a.values.dtype != x.dtype or a.values.device != x.device:
        a = a.to(x.device, x.dtype)
        a_t = None if a_t is None else a_t.to(x.device, x.dtype)
    if backend == "torch":
        b, n, c = x.shape
        flat = x.permute(1, 0, 2).reshape(n, b * c)
        out = torch.sparse.mm(a.to_torch_sparse(), flat)
        return out.reshape(a.shape[0], b, c).permute(1, 0, 2).contiguous()
    if a_t is None:
        a_t = a.transpose()
    if not torch.compiler.is_compiling():
        return _SparseMatmul.apply(x, a, a_t)
    return _sparse_matmul_op(x, a.indptr, a.indices, a.values, a_t.indptr, a_t.indices, a_t.values,
                             a.shape[1], a.static and a_t.static)


# --------------------------------------------------------------------------------------------------
# spiral gather
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SpiralIndex:
    """A spiral table prepared for the Warp gather.

    Attributes:
        spirals: ``(R, L)`` int32, entries in ``[0, V]``; ``V`` is the zero padding row. ``R = V`` for
            the spirals of a whole mesh; a table of fewer rows gathers the spirals of some vertices only
            (those a following selection keeps, see :class:`warpshape.layers.SpiralConv`).
        inverse: the transposed gather as a ``(V, R*L)`` :class:`CSR` matrix (row ``u`` lists the
            flattened output positions ``r*L + l`` that read vertex ``u``), used by the backward pass.
        gather: the gather itself as a ``(R*L, V)`` :class:`CSR` matrix (the backward of the
            backward, for double differentiation).
        static: ``spirals`` is long-lived (a module's buffer): its Warp view is made once (see
            :class:`CSR`).
    """

    spirals: torch.Tensor
    inverse: CSR
    gather: CSR
    static: bool = False

    @property
    def num_vertices(self) -> int:
        """``V``, the vertices of the features the table reads."""
        return int(self.inverse.shape[0])

    @property
    def num_rows(self) -> int:
        """``R``, the vertices whose spirals are gathered."""
        return int(self.spirals.shape[0])

    @property
    def length(self) -> int:
        return int(self.spirals.shape[1])

    def to(self, device=None, dtype=None) -> "SpiralIndex":
        spirals = self.spirals.to(device)
        return SpiralIndex(spirals, self.inverse.to(device, dtype), self.gather.to(device, dtype),
                           static=self.static and spirals is self.spirals)


def spiral_index(spirals, dtype=torch.float32, num_vertices: int | None = None) -> SpiralIndex:
    """Prepare an ``(R, L)`` spiral table for :func:`spiral_gather` (int32 copy plus the inverse CSR).

    Args:
        spirals: ``(R, L)`` integer table, entries in ``[0, V]`` (``V`` gathers zeros).
        dtype: float dtype of the CSR values (the features' dtype).
        num_vertices: ``V``, the vertices of the features it will read; default ``R``. Give it to gather
            the spirals of some vertices only (``R < V`` rows, e.g. ``spirals[keep]``).
    """
    s = check_spirals(spirals, num_vertices, square=num_vertices is None)
    r, length = s.shape
    v = r if num_vertices is None else int(num_vertices)
    flat = s.reshape(-1).cpu()
    keep = flat < v
    positions = torch.arange(r * length)[keep]
    ones = torch.ones(int(keep.sum()), dtype=dtype)
    inverse = CSR.from_coo(flat[keep], positions, ones, (v, r * length), dtype)
    gather = CSR.from_coo(positions, flat[keep], ones, (r * length, v), dtype)
    return SpiralIndex(s.to(torch.int32), inverse.to(s.device), gather.to(s.device))


@torch.library.custom_op("warpshape::spiral_gather", mutates_args=())
def _spiral_gather_op(x: torch.Tensor, spirals: torch.Tensor, inv_indptr: torch.Tensor, inv_indices: torch.Tensor,
                      inv_values: torch.Tensor, g_indptr: torch.Tensor, g_indices: torch.Tensor,
                      g_values: torch.Tensor, static: bool) -> torch.Tensor:
    """The Warp gather: ``x (B, V, C)``, ``spirals (R, L)`` int32 -> ``(B, R, L*C)``. The inverse gather
    ``(V, R*L)`` (``inv_*``) and the gather ``(R*L, V)`` (``g_*``) as CSR are its backward and the
    backward's backward; ``static``: long-lived tables, whose Warp views are cached."""
    return _gather_warp(x, spirals, static)


def _gather_warp(x: torch.Tensor, spirals: torch.Tensor, static: bool) -> torch.Tensor:
    x = x.contiguous()
    b, v, c = x.shape
    out = torch.empty((b, spirals.shape[0], spirals.shape[1] * c), dtype=x.dtype, device=x.device)
    width = sparse.vector_width(c)
    spiral.gather(
        _feature_view(x, width),
        (_warp.static_view if static else _warp.to_warp)(spirals),
        _feature_view(out, width),
        batch=b,
        num_channels=c // width,
        stream=_warp.stream_of(x),
        threads=torch.get_num_threads(),
        num_inputs=v,
    )
    return out


@_spiral_gather_op.register_fake
def _(x, spirals, inv_indptr, inv_indices, inv_values, g_indptr, g_indices, g_values, static):
    return x.new_empty((x.shape[0], spirals.shape[0], spirals.shape[1] * x.shape[2]))


def _spiral_gather_context(ctx, inputs, output):
    x, spirals, *csr, static = inputs
    ctx.save_for_backward(*csr)
    ctx.shape, ctx.length, ctx.static = (x.shape[0], spirals.shape[0], x.shape[2]), spirals.shape[1], static


def _spiral_gather_backward(ctx, grad_out):
    inv_indptr, inv_indices, inv_values, g_indptr, g_indices, g_values = ctx.saved_tensors
    b, r, c = ctx.shape
    rows = grad_out.contiguous().view(b, r * ctx.length, c)
    # The inverse gather is a sparse product with the transposed selection; differentiable again.
    grad_x = _sparse_matmul_op(rows, inv_indptr, inv_indices, inv_values, g_indptr, g_indices, g_values,
                               r * ctx.length, ctx.static)
    return grad_x, None, None, None, None, None, None, None, None


_spiral_gather_op.register_autograd(_spiral_gather_backward, setup_context=_spiral_gather_context)


class _SpiralGather(torch.autograd.Function):
    """``_spiral_gather_op``'s eager twin (module docstring): the same kernel and backward."""

    @staticmethod
    def forward(ctx, x, index: SpiralIndex):
        ctx.index, ctx.channels = index, x.shape[2]
        return _gather_warp(x, index.spirals, index.static)

    @staticmethod
    def backward(ctx, grad_out):
        index = ctx.index
        b, r, _ = grad_out.shape
        rows = grad_out.contiguous().view(b, r * index.length, ctx.channels)
        # The inverse gather is a sparse product with the transposed selection; differentiable again.
        return sparse_matmul(rows, index.inverse, index.gather), None


def spiral_gather(x: torch.Tensor, spirals, backend: str = "warp") -> torch.Tensor:
    """Gather features along spirals: ``out[b, v, l*C + c] = x[b, spirals[v, l], c]``.

    Args:
        x: ``(B, V, C)`` float32/float64 vertex features.
        spirals: ``(V, L)`` integer tensor with entries in ``[0, V]`` (``V`` gathers zeros, for padding),
            or a :class:`SpiralIndex` built once by :func:`spiral_index` (faster in loops: it caches the
            inverse index the backward pass needs). Only a :class:`SpiralIndex` may hold ``R != V`` rows
            (``spiral_index(table, num_vertices=V)``), so a plain table of another mesh is an error.
        backend: ``"warp"`` (default) or ``"torch"`` (``index_select``, the reference).

    Returns:
        ``(B, R, L*C)`` with ``x``'s dtype and device (``R = V`` for a plain table). Differentiable in
        ``x``; padding entries get zero values and pass no gradient.
    """
    check_backend(backend)
    if isinstance(spirals, SpiralIndex):
        check_features(x, spirals.num_vertices)
        index, table = spirals, spirals.spirals
    else:
        # Type, rank and dtype here; the vertex count is checked against the table just below.
        check_features(x, x.shape[1] if isinstance(x, torch.Tensor) and x.dim() == 3 else -1)
        table = check_spirals(spirals, x.shape[1]).to(x.device)
        index = None
    if backend == "torch":
        b, _, c = x.shape
        padded = torch.cat([x, x.new_zeros(b, 1, c)], dim=1)
        return padded.index_select(1, table.to(x.device).long().reshape(-1)).reshape(b, table.shape[0], -1)
    if index is None:
        index = spiral_index(table, x.dtype)
    elif index.spirals.device != x.device or index.inverse.values.dtype != x.dtype:
        index = index.to(x.device, x.dtype)
    if not torch.compiler.is_compiling():
        return _SpiralGather.apply(x, index)
    inv, gat = index.inverse, index.gather
    return _spiral_gather_op(x, index.spirals, inv.indptr, inv.indices, inv.values, gat.indptr, gat.indices,
                             gat.values, index.static and inv.static and gat.static)
