"""Torch modules of the spiral autoencoder: spiral convolution and hierarchy pooling.

Operators (spirals, pooling matrices) are registered as buffers, so they follow ``.to(device)`` and
are saved with the model's ``state_dict``.
"""

from __future__ import annotations

import torch
from torch import nn

from .checks import check_backend, check_index, check_spirals
from .ops import CSR, SpiralIndex, sparse_matmul, spiral_gather, spiral_index

FORMS = ("auto", "gather", "gather-sum")


def _register_csr(module: nn.Module, prefix: str, csr: CSR, persistent: bool) -> None:
    module.register_buffer(f"{prefix}_indptr", csr.indptr, persistent=persistent)
    module.register_buffer(f"{prefix}_indices", csr.indices, persistent=persistent)
    module.register_buffer(f"{prefix}_values", csr.values, persistent=persistent)


def _csr_buffer(module: nn.Module, prefix: str, shape, dtype: torch.dtype | None = None) -> CSR:
    """The CSR held in ``module``'s buffers, its values in ``dtype``: a cast is made once and kept until
    the buffer changes (``load_state_dict``, ``.to``), not in every forward pass."""
    values = getattr(module, f"{prefix}_values")
    if dtype is not None and values.dtype != dtype and (torch.compiler.is_compiling() or values.is_inference()):
        # Inference tensors have no version counter to key a cache on; a compiled graph casts in the graph.
        values = values.to(dtype)
    elif dtype is not None and values.dtype != dtype:
        cache = module.__dict__.setdefault("_cast_values", {})
        hit = cache.get((prefix, dtype))
        if hit is None or hit[0] is not values or hit[1] != values._version:
            hit = cache[(prefix, dtype)] = (values, values._version, values.to(dtype))
        values = hit[2]
    return CSR(getattr(module, f"{prefix}_indptr"), getattr(module, f"{prefix}_indices"), values, tuple(shape),
               static=True)


def _gather_sum_csr(spirals: torch.Tensor, num_vertices: int) -> CSR:
    """``(R, V*L)`` matrix summing row ``spirals[r, l] * L + l`` of ``Z (B, V*L, C)`` into ``r``, for an
    ``(R, L)`` table with entries in ``[0, V]`` (``V``: padding, summed as nothing)."""
    r, length = spirals.shape
    flat = spirals.reshape(-1)
    keep = flat < num_vertices
    rows = torch.arange(r).repeat_interleave(length)[keep]
    cols = (flat * length + torch.arange(length).repeat(r))[keep]
    return CSR.from_coo(rows, cols, torch.ones(int(keep.sum())), (r, num_vertices * length))


def _check_rows(rows, num_vertices: int) -> torch.Tensor:
    r = torch.as_tensor(rows).cpu()
    if r.dim() != 1:
        raise ValueError(f"rows: expected a 1-D tensor of vertex indices, got shape {tuple(r.shape)}")
    return torch.from_numpy(check_index(r.numpy(), num_vertices, "rows"))


def selected_rows(matrix: CSR) -> torch.Tensor | None:
    """The kept columns of a selection matrix (every row one entry equal to 1), else ``None``.

    Shapes: ``matrix`` ``(R, N)``; returns ``(R,)`` int64, ``rows[i]`` the column row ``i`` selects.
    """
    indptr = matrix.indptr.cpu().long()
    if not torch.equal(indptr, torch.arange(matrix.shape[0] + 1)) or not bool((matrix.values.cpu() == 1).all()):
        return None
    return matrix.indices.cpu().long()


class SpiralConv(nn.Module):
    """Spiral convolution (SpiralNet++): gather each vertex's spiral, then one Linear over ``L * C_in``.

    ``y[b, v] = W @ concat_l x[b, spirals[v, l]] + bias``, with zeros where the spiral is padded.

    Two forms compute the same map. ``"gather"`` materialises the gathered ``(B, R, L*C_in)`` tensor, then
    multiplies. ``"gather-sum"`` first multiplies every input vertex by each of the ``L`` weight blocks,
    ``Z (B, V, L*C_out)``, then sums ``Z`` along the spiral with a Warp sparse product; it moves
    ``L*C_out`` instead of ``L*C_in`` numbers per vertex. ``"auto"`` takes the form that moves fewer
    (``gather-sum`` when ``V * C_out < R * C_in``, that is ``C_out < C_in`` for a whole mesh), which is
    also the one that measured faster on every pair of the release's widths (``benchmarks/bench_spiral.py``;
    figures in ``benchmarks/RESULTS.md``).

    ``rows`` computes the outputs of those ``R`` vertices only, ``y[:, rows]``: an encoder level whose
    down-sampling is a selection keeps a quarter of the vertices, so in the gather form the other three
    quarters of the gather, the Linear and their gradients are not computed (the output is the same
    numbers). The gather-sum form still multiplies all ``V`` input vertices and saves only in its sum,
    which is why ``"auto"`` weighs ``R`` against ``V``.

    Args:
        in_channels: ``C_in``.
        out_channels: ``C_out``.
        spirals: ``(V, L)`` integer spiral table (entries in ``[0, V]``, ``V`` = padding).
        backend: ``"warp"`` or ``"torch"`` (``index_select`` reference; always the gather form).
        form: ``"auto"``, ``"gather"`` or ``"gather-sum"``.
        rows: optional ``(R,)`` integer vertex indices in ``[0, V)``: the vertices whose outputs are
            computed, in this order (default: all ``V``).

    Shapes: input ``(B, V, C_in)``, output ``(B, R, C_out)`` (``R = V`` without ``rows``), float32 or
    float64.
    """

    def __init__(self, in_channels: int, out_channels: int, spirals, backend: str = "warp", form: str = "auto",
                 rows=None):
        super().__init__()
        check_backend(backend)
        if form not in FORMS:
            raise ValueError(f"unknown form {form!r}; expected one of {FORMS}")
        s = check_spirals(spirals).cpu()
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.num_vertices, self.seq_length = int(s.shape[0]), int(s.shape[1])
        self.rows = None if rows is None else _check_rows(rows, self.num_vertices)
        table = s if self.rows is None else s[self.rows]
        self.num_rows = int(table.shape[0])
        self.backend = backend
        if backend == "torch":
            form = "gather"  # the reference is SpiralNet++'s index_select + Linear
        elif form == "auto":
            form = "gather-sum" if self.num_vertices * out_channels < self.num_rows * in_channels else "gather"
        self.form = form
        self.layer = nn.Linear(in_channels * self.seq_length, out_channels)
        self.register_buffer("spirals", s)  # the whole table: saved, and checked on load (model.py)
        # The table gathered, spirals[rows]. The kernels read int32; converting once here keeps the cast
        # out of every forward pass.
        self.register_buffer("spirals_int32", table.to(torch.int32), persistent=False)
        if form == "gather" and (backend == "warp" or self.rows is not None):
            # The inverse gather, the backward of the Warp gather (the torch reference needs only the
            # table, but spiral_gather takes a table of fewer rows as a SpiralIndex alone).
            index = spiral_index(table, num_vertices=self.num_vertices)
            _register_csr(self, "inverse", index.inverse, persistent=False)
            _register_csr(self, "gather", index.gather, persistent=False)
        elif form == "gather-sum":
            a = _gather_sum_csr(table, self.num_vertices)
            _register_csr(self, "gsum", a, persistent=False)
            _register_csr(self, "gsum_t", a.transpose(), persistent=False)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.xavier_uniform_(self.layer.weight)
        nn.init.zeros_(self.layer.bias)

    def _index(self) -> SpiralIndex:
        v, r, length = self.num_vertices, self.num_rows, self.seq_length
        return SpiralIndex(
            self.spirals_int32,
            _csr_buffer(self, "inverse", (v, r * length)),
            _csr_buffer(self, "gather", (r * length, v)),
            static=True,
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 3 or x.shape[1] != self.num_vertices or x.shape[2] != self.in_channels:
            raise ValueError(
                f"SpiralConv: expected input (B, {self.num_vertices}, {self.in_channels}), got {tuple(x.shape)}"
            )
        if self.backend == "torch":
            table = self.spirals if self.rows is None else self._index()
            return self.layer(spiral_gather(x, table, backend="torch"))
        if self.form == "gather":
            return self.layer(spiral_gather(x, self._index()))
        b, v, c_in = x.shape
        r, length, c_out = self.num_rows, self.seq_length, self.out_channels
        # W (C_out, L*C_in) -> (C_in, L*C_out): block l maps x[u] to its contribution at spiral slot l.
        w = self.layer.weight.reshape(c_out, length, c_in).permute(2, 1, 0).reshape(c_in, length * c_out)
        z = (x @ w).reshape(b, v * length, c_out)
        a = _csr_buffer(self, "gsum", (r, v * length), z.dtype)
        a_t = _csr_buffer(self, "gsum_t", (v * length, r), z.dtype)
        return sparse_matmul(z, a, a_t) + self.layer.bias

    def extra_repr(self) -> str:
        rows = "" if self.rows is None else f", rows={self.num_rows} of {self.num_vertices}"
        return (
            f"{self.in_channels}, {self.out_channels}, seq_length={self.seq_length}, "
            f"form={self.form!r}, backend={self.backend!r}{rows}"
        )


class Pool(nn.Module):
    """Apply a fixed sparse ``(R, N)`` matrix to every batch entry: ``(B, N, C) -> (B, R, C)``.

    Used with the hierarchy's ``D`` (down-sampling, a selection) and ``U`` (barycentric up-sampling).

    The Warp CSR kernel is the default: it measured faster than ``torch.sparse.mm`` for ``D`` and on par
    for ``U`` (``warpshape-profile``; figures in ``benchmarks/RESULTS.md``), and it is deterministic (no
    atomics) and needs no dense transposes of the features.

    Args:
        matrix: scipy sparse matrix or :class:`~warpshape.ops.CSR`.
        backend: ``"warp"`` (CSR kernel; deterministic, no atomics) or ``"torch"`` (``torch.sparse.mm``).
    """

    def __init__(self, matrix, backend: str = "warp"):
        super().__init__()
        check_backend(backend)
        # float64 weights: a float32 model casts them once with .float(); a float64 one keeps them exact.
        a = matrix if isinstance(matrix, CSR) else CSR.from_scipy(matrix, torch.float64)
        self.shape = a.shape
        self.backend = backend
        _register_csr(self, "a", a, persistent=True)
        _register_csr(self, "a_t", a.transpose(), persistent=False)

    @property
    def matrix(self) -> CSR:
        """The ``(R, N)`` matrix, as held in the buffers (float64 values unless the module was cast)."""
        return _csr_buffer(self, "a", self.shape)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = _csr_buffer(self, "a", self.shape, x.dtype)
        a_t = _csr_buffer(self, "a_t", self.shape[::-1], x.dtype)
        return sparse_matmul(x, a, a_t, backend=self.backend)

    def extra_repr(self) -> str:
        return f"{self.shape[1]} -> {self.shape[0]}, backend={self.backend!r}"

