"""Batched Jacobi-preconditioned conjugate gradient on the uniform graph Laplacian with Dirichlet vertices.

Solves, for every mesh ``b`` of a batch and every coordinate ``c``, the system ``L_ff x_f = rhs_f + A_fd x_d``
(``L = D - A`` the uniform Laplacian of the one-ring, ``f`` the free and ``d`` the Dirichlet vertices,
whose values stay as they are in ``x``). That is ``3 B`` independent SPD systems sharing one sparsity
pattern; the three coordinates of a mesh share also the matrix, so a "system scalar" is a ``vec3`` per
mesh and all updates are componentwise.

Matrix-free, from the one-ring (CSR once per solve, ELL + overflow in every iteration). The free/Dirichlet split is carried by ``inv_diag (B, V)``: ``1 / deg_i`` on free
vertices and exactly 0 on Dirichlet (and isolated) ones, so the preconditioned residual, the search
direction and the update vanish there by construction and ``x`` is never written at a Dirichlet vertex.

One CG iteration is two launches over the whole batch, with no host round trip:

* :func:`cg_direction_matvec` forms ``p = z + beta p`` *and* ``q = L_ff p = L_ff z + beta q`` in one
  pass (gathering only ``z`` over the one-ring), and accumulates ``p . q``;
* :func:`cg_update` takes the step ``alpha = (r . z) / (p . q)``, updates ``x``, ``r``, ``z`` and
  accumulates ``r . z`` and ``r . r`` for the next iteration.

**Layout.** A launch is ``(B * blocks, T)``: each mesh's vertices are cut into ``blocks`` contiguous row
blocks (a number that depends on ``V`` only, see :func:`row_blocks`), cell ``c = b * blocks + block``, so
a contiguous range of cells, which is what a CPU thread gets (``kernels/launch.py``), is a run of whole
meshes and at most two partial ones, in memory order. A split over meshes alone left threads idle where
the batch is smaller than the thread count, or not a multiple of it (a single mesh ran on one core);
split over cells, every thread gets an equal share down to ``B = 1``. (Block first, ``c = block * B +
b``, would also give every thread its share of each mesh still iterating, but the meshes of a batch
converge within a few iterations of each other, and the jumps between meshes cost more than that
gained: ``benchmarks/RESULTS.md``.) Within a cell, ``T`` threads visit its rows ``lo + t, lo + t + T,
...`` (consecutive threads, consecutive vertices: coalesced on CUDA). ``T`` and ``blocks`` are launch
widths, not semantic choices: on the CPU ``T = 1`` and one kernel thread sweeps a block in memory order;
on CUDA ``blocks = 1`` and ``T`` fills the device (thousands of threads per mesh).

**Reductions.** Every cell adds its partial sums of ``r . z``, ``r . r``, ``p . q`` (and ``||f||^2``) by
``atomic_add`` into its own slot of a ``(2, B, blocks)`` array, and the launch that needs a mesh's total
sums its ``blocks`` slots in block order (:func:`block_total`); the host sums them the same way, so it
sees the same bits (``||f||^2``, which does not change during a solve, is totalled once, in the first
iteration). A mesh's totals of each iteration are kept in history arrays ``(max_iter + 1, B)``
(written, by the mesh's first cell, in :func:`cg_direction_matvec`), for the host's reports and for
``beta``. The partial arrays alternate between two slots, iteration ``k`` in slot ``k % 2``; each launch
clears the slot that the next one fills (no launch clears a slot that another cell of the same launch
still reads), so nothing is zeroed per iteration from the host. With ``T = 1`` (the CPU) each slot
receives exactly one sum, computed by one kernel thread in row order, and the totals are summed in
block order: the results do not depend on how many CPU threads share the launch. With ``T > 1``
(CUDA) the ``T`` partial sums of a cell arrive by ``atomic_add`` in any order and differ in the last
bits.

A system whose residual is at or below ``tol`` relative to its right-hand side takes zero steps from
then on (its ``alpha`` is 0), and a mesh whose three systems have all converged is skipped (its slots
stay 0, so its totals stay 0 and keep it inactive); the host only looks at the residuals every few
iterations to stop early.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

# Neighbours per vertex held in the fixed-width (unrolled) part of the CG's adjacency: closed triangle
# meshes have mean degree ~6 and few vertices above 8; those spill into an overflow CSR.
ELL_WIDTH = wp.constant(8)


# Rows of a CPU row block: small enough that a chunk boundary inside a mesh leaves the threads' shares
# within a block of each other, large enough that summing a mesh's block totals stays a small share of a
# cell's work. At most MAX_ROW_BLOCKS blocks a mesh, for the same reason.
ROWS_PER_BLOCK = 256
MAX_ROW_BLOCKS = 16


def row_blocks(num_vertices: int, threads_per_mesh: int, rows_per_block: int | None = None) -> int:
    """Row blocks per mesh of the CG launches: ``ceil(V / rows_per_block)`` (default
    :data:`ROWS_PER_BLOCK`) up to :data:`MAX_ROW_BLOCKS` where one kernel thread sweeps a block
    (``threads_per_mesh == 1``, the CPU), else 1 (the ``T`` threads of a mesh spread its rows already, and
    each would sum every block's partials)."""
    if threads_per_mesh > 1:
        return 1
    rows = ROWS_PER_BLOCK if rows_per_block is None else max(1, int(rows_per_block))
    return max(1, min(MAX_ROW_BLOCKS, -(-int(num_vertices) // rows)))


def ell_adjacency(indptr: np.ndarray, indices: np.ndarray, width: int = int(ELL_WIDTH)):
    """Split a CSR one-ring into ELL + overflow CSR for :func:`cg_direction_matvec`.

    Returns ``ell (width, V)``, ``ell_diag (V,)`` (degree + number of self-padded slots) and the overflow
    ``extra_indptr (V + 1,)``, ``extra_indices`` (int32 numpy arrays).
    """
    V = len(indptr) - 1
    deg = np.diff(indptr)
    ell = np.tile(np.arange(V, dtype=np.int32), (width, 1))
    slot = np.arange(len(indices)) - np.repeat(indptr[:-1], deg)  # position of each entry in its row
    row = np.repeat(np.arange(V), deg)
    head = slot < width
    ell[slot[head], row[head]] = indices[head]
    extra_count = np.maximum(deg - width, 0)
    extra_indptr = np.concatenate([[0], np.cumsum(extra_count)]).astype(np.int32)
    extra_indices = np.ascontiguousarray(indices[~head], dtype=np.int32)
    if len(extra_indices) == 0:
        extra_indices = np.zeros(1, dtype=np.int32)  # Warp arrays must not be empty to be indexed
    ell_diag = (deg + np.maximum(width - deg, 0)).astype(np.int32)
    return ell, ell_diag, extra_indptr, extra_indices


@wp.func
def guarded_ratio(num: Any, den: Any, active: Any):
    """Componentwise ``num / den`` where ``active`` is nonzero and ``den`` is not 0, else 0."""
    out = num - num
    for c in range(3):
        if active[c] != num.dtype(0.0) and den[c] != num.dtype(0.0):
            out[c] = num[c] / den[c]
    return out


@wp.func
def active_systems(rr: Any, bb: Any, tol2: Any):
    """Componentwise 1 where ``||r||^2 > tol^2 ||f||^2`` (the system still iterates), else 0."""
    out = rr - rr
    for c in range(3):
        if rr[c] > tol2 * bb[c]:
            out[c] = rr.dtype(1.0)
    return out


@wp.func
def mesh_converged(active: Any):
    """True when all three systems of a mesh have converged: its threads then skip the iteration.

    A skipped mesh's partial sums stay 0, which keeps it inactive (``0 <= tol^2 ||f||^2``) in every
    later iteration; its iteration count and residual are read at the row where it converged.
    """
    return active[0] == active.dtype(0.0) and active[1] == active.dtype(0.0) and active[2] == active.dtype(0.0)


@wp.func
def block_total(part: wp.array3d(dtype=Any), slot: int, b: int):
    """Mesh ``b``'s total of slot ``slot``: its ``blocks`` partial sums added in block order."""
    acc = part[slot, b, 0]
    j = int(1)
    while j < part.shape[2]:
        acc += part[slot, b, j]
        j += 1
    return acc


@wp.func
def block_total_2d(part: wp.array2d(dtype=Any), b: int):
    """:func:`block_total` of a ``(B, blocks)`` array (``||f||^2``, one slot)."""
    acc = part[b, 0]
    j = int(1)
    while j < part.shape[1]:
        acc += part[b, j]
        j += 1
    return acc


@wp.func
def block_cell(c: int, blocks: int, num_vertices: int):
    """``(b, block, lo, hi)`` of cell ``c = b * blocks + block``: rows ``lo .. hi - 1`` of mesh ``b``."""
    b = c / blocks
    blk = c - b * blocks
    return b, blk, (blk * num_vertices) / blocks, ((blk + 1) * num_vertices) / blocks


@wp.kernel(enable_backward=False)
def cg_initial_residual(
    start: int,
    x: wp.array2d(dtype=Any),
    rhs: wp.array2d(dtype=Any),
    inv_diag: wp.array2d(dtype=Any),
    indptr: wp.array(dtype=wp.int32),
    indices: wp.array(dtype=wp.int32),
    threads: int,
    r: wp.array2d(dtype=Any),
    z: wp.array2d(dtype=Any),
    p: wp.array2d(dtype=Any),
    q: wp.array2d(dtype=Any),
    rz_part: wp.array3d(dtype=Any),
    rr_part: wp.array3d(dtype=Any),
    bb_part: wp.array2d(dtype=Any),
):
    """Residual ``r = f - L_ff x_f`` of the warm start ``x``, ``z = r / deg``; zeroes ``p`` and ``q``.

    Accumulates into slot 0 of ``rz_part``, ``rr_part`` and into ``bb_part = ||f||^2`` with ``f = rhs_f +
    A_fd x_d``, the effective right-hand side against which convergence is judged (all zero before).
    """
    c, t = wp.tid()
    b, blk, lo, hi = block_cell(c + start, rz_part.shape[2], x.shape[1])  # kernels/launch.py: start
    zero = x[b, 0] - x[b, 0]
    acc_rz = zero
    acc_rr = zero
    acc_bb = zero
    # ``while`` loops, not ``range`` (whose any-sign step costs on the CPU; kernels/sparse.py).
    i = lo + t
    while i < hi:
        # Zero everywhere, anchors included: iteration 0 reads beta * p and beta * q with beta = 0.
        p[b, i] = zero
        q[b, i] = zero
        d = inv_diag[b, i]
        if d == inv_diag.dtype(0.0):
            r[b, i] = zero
            z[b, i] = zero
        else:
            xi = x[b, i]
            f = rhs[b, i]
            lap = zero
            e = indptr[i]
            while e < indptr[i + 1]:
                j = indices[e]
                xj = x[b, j]
                lap += xi - xj
                if inv_diag[b, j] == inv_diag.dtype(0.0):
                    f += xj
                e += 1
            ri = rhs[b, i] - lap
            zi = ri * d
            r[b, i] = ri
            z[b, i] = zi
            acc_rz += wp.cw_mul(ri, zi)
            acc_rr += wp.cw_mul(ri, ri)
            acc_bb += wp.cw_mul(f, f)
        i += threads
    wp.atomic_add(rz_part, 0, b, blk, acc_rz)
    wp.atomic_add(rr_part, 0, b, blk, acc_rr)
    wp.atomic_add(bb_part, b, blk, acc_bb)


@wp.kernel(enable_backward=False)
def cg_direction_matvec(
    start: int,
    z: wp.array2d(dtype=Any),
    inv_diag: wp.array2d(dtype=Any),
    ell: wp.array2d(dtype=wp.int32),
    ell_diag: wp.array(dtype=wp.int32),
    extra_indptr: wp.array(dtype=wp.int32),
    extra_indices: wp.array(dtype=wp.int32),
    bb_part: wp.array2d(dtype=Any),
    tol2: Any,
    k: int,
    threads: int,
    p: wp.array2d(dtype=Any),
    q: wp.array2d(dtype=Any),
    rz_part: wp.array3d(dtype=Any),
    rr_part: wp.array3d(dtype=Any),
    pq_part: wp.array3d(dtype=Any),
    rz_hist: wp.array2d(dtype=Any),
    rr_hist: wp.array2d(dtype=Any),
    bb: wp.array(dtype=Any),
):
    """``p = z + beta p`` and ``q = L_ff p = L_ff z + beta q`` in place (``beta = rz[k] / rz[k-1]``, 0 at
    ``k = 0``); ``pq_part[k % 2] += p . q``.

    Sums the mesh's ``r . z`` and ``r . r`` of iteration ``k`` from ``rz_part``, ``rr_part`` slot ``k % 2``
    into ``rz_hist[k]``, ``rr_hist[k]`` and clears the other slot, which :func:`cg_update` fills next; at
    ``k = 0`` also ``||f||^2`` from ``bb_part`` into ``bb``, which later launches read (it stays).

    Using ``L_ff (z + beta p) = L_ff z + beta q`` needs the neighbours of ``z`` only: one gather per
    iteration instead of two, and ``p``, ``q`` are updated in place (no thread reads another's ``p``).
    Rounding makes ``q`` drift from ``L_ff p`` by ~``k`` ulps, far below ``tol`` in the iteration
    counts seen here (tens).

    The one-ring comes as ELL (see :func:`ell_adjacency`): ``ell (ELL_WIDTH, V)`` holds the first
    ``ELL_WIDTH`` neighbours of each vertex, padded with the vertex itself, and ``ell_diag[i] = deg_i +
    padding`` cancels the padding; the rare neighbours beyond it are in the CSR ``extra_*``. The fixed,
    unrolled gather measured faster than a CSR row loop on the CPU (``benchmarks/RESULTS.md``), and ``(ELL_WIDTH, V)`` keeps the
    index loads coalesced on CUDA.
    """
    c, t = wp.tid()
    b, blk, lo, hi = block_cell(c + start, pq_part.shape[2], z.shape[1])  # kernels/launch.py: start
    slot = k % 2
    rz = block_total(rz_part, slot, b)
    rr = block_total(rr_part, slot, b)
    ff = rz
    if k == 0:
        ff = block_total_2d(bb_part, b)
    else:
        ff = bb[b]
    zero = type(rz)()  # not rz - rz, which is NaN where a sum overflowed
    if t == 0:
        # The other slot was last read by the previous launch; cg_update accumulates into it next.
        rz_part[1 - slot, b, blk] = zero
        rr_part[1 - slot, b, blk] = zero
        if blk == 0:
            rz_hist[k, b] = rz
            rr_hist[k, b] = rr
            if k == 0:
                bb[b] = ff
    active = active_systems(rr, ff, tol2)
    if mesh_converged(active):
        return
    beta = zero
    if k > 0:
        beta = guarded_ratio(rz, rz_hist[k - 1, b], active)
    acc = zero
    i = lo + t
    while i < hi:  # ``while``, not ``range``: see cg_initial_residual
        if inv_diag[b, i] != inv_diag.dtype(0.0):
            zi = z[b, i]
            # Dirichlet neighbours have z = 0, so the sum runs over free neighbours only.
            nsum = zero
            for e in range(ELL_WIDTH):
                nsum += z[b, ell[e, i]]
            # Not ``e`` again: a ``for`` variable reused as a ``while`` counter miscompiled in Warp
            # (NVIDIA/warp#1534).
            m = extra_indptr[i]
            while m < extra_indptr[i + 1]:
                nsum += z[b, extra_indices[m]]
                m += 1
            pi = zi + wp.cw_mul(beta, p[b, i])
            qi = zi * inv_diag.dtype(ell_diag[i]) - nsum + wp.cw_mul(beta, q[b, i])
            p[b, i] = pi
            q[b, i] = qi
            acc += wp.cw_mul(pi, qi)
        i += threads
    wp.atomic_add(pq_part, slot, b, blk, acc)


@wp.kernel(enable_backward=False)
def cg_update(
    start: int,
    p: wp.array2d(dtype=Any),
    q: wp.array2d(dtype=Any),
    inv_diag: wp.array2d(dtype=Any),
    rz_hist: wp.array2d(dtype=Any),
    rr_hist: wp.array2d(dtype=Any),
    bb: wp.array(dtype=Any),
    tol2: Any,
    k: int,
    threads: int,
    x: wp.array2d(dtype=Any),
    r: wp.array2d(dtype=Any),
    z: wp.array2d(dtype=Any),
    rz_part: wp.array3d(dtype=Any),
    rr_part: wp.array3d(dtype=Any),
    pq_part: wp.array3d(dtype=Any),
):
    """``x += alpha p``, ``r -= alpha q``, ``z = r / deg`` with ``alpha = rz[k] / pq[k]``; accumulates
    ``r . z`` and ``r . r`` of iteration ``k + 1`` into slot ``(k + 1) % 2``, and clears that slot of
    ``pq_part``, which :func:`cg_direction_matvec` fills next."""
    c, t = wp.tid()
    b, blk, lo, hi = block_cell(c + start, pq_part.shape[2], x.shape[1])  # kernels/launch.py: start
    slot = k % 2
    pq = block_total(pq_part, slot, b)
    zero = type(pq)()
    if t == 0:
        pq_part[1 - slot, b, blk] = zero
    rz = rz_hist[k, b]
    active = active_systems(rr_hist[k, b], bb[b], tol2)
    if mesh_converged(active):
        return
    alpha = guarded_ratio(rz, pq, active)
    acc_rz = zero
    acc_rr = zero
    i = lo + t
    while i < hi:  # ``while``, not ``range``: see cg_initial_residual
        d = inv_diag[b, i]
        if d != inv_diag.dtype(0.0):
            x[b, i] = x[b, i] + wp.cw_mul(alpha, p[b, i])
            ri = r[b, i] - wp.cw_mul(alpha, q[b, i])
            zi = ri * d
            r[b, i] = ri
            z[b, i] = zi
            acc_rz += wp.cw_mul(ri, zi)
            acc_rr += wp.cw_mul(ri, ri)
        i += threads
    wp.atomic_add(rz_part, 1 - slot, b, blk, acc_rz)
    wp.atomic_add(rr_part, 1 - slot, b, blk, acc_rr)


# Both precisions, declared: Warp builds the module without a first launch, and
# ``wp.compile_aot_module`` builds it for CUDA on a machine without a GPU (tests/test_kernels.py).
for _scalar, _vec in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d)):
    _pts, _hist, _diag = wp.array2d(dtype=_vec), wp.array2d(dtype=_vec), wp.array2d(dtype=_scalar)
    _part, _bb = wp.array3d(dtype=_vec), wp.array2d(dtype=_vec)
    _idx = wp.array(dtype=wp.int32)
    wp.overload(cg_initial_residual, {
        "start": int, "x": _pts, "rhs": _pts, "inv_diag": _diag, "indptr": _idx, "indices": _idx,
        "threads": int, "r": _pts, "z": _pts, "p": _pts, "q": _pts, "rz_part": _part, "rr_part": _part,
        "bb_part": _bb})
    wp.overload(cg_direction_matvec, {
        "start": int, "z": _pts, "inv_diag": _diag, "ell": wp.array2d(dtype=wp.int32), "ell_diag": _idx,
        "extra_indptr": _idx, "extra_indices": _idx, "bb_part": _bb, "tol2": _scalar, "k": int, "threads": int,
        "p": _pts, "q": _pts, "rz_part": _part, "rr_part": _part, "pq_part": _part, "rz_hist": _hist,
        "rr_hist": _hist, "bb": wp.array(dtype=_vec)})
    wp.overload(cg_update, {
        "start": int, "p": _pts, "q": _pts, "inv_diag": _diag, "rz_hist": _hist, "rr_hist": _hist,
        "bb": wp.array(dtype=_vec), "tol2": _scalar, "k": int, "threads": int, "x": _pts, "r": _pts, "z": _pts,
        "rz_part": _part, "rr_part": _part, "pq_part": _part})


def host_block_total(part) -> "np.ndarray":
    """:func:`block_total` on the host: ``(..., blocks, 3)`` partial sums -> ``(..., 3)``, added in block
    order in their own dtype, so the host's totals are the kernels' bits."""
    part = np.asarray(part)
    acc = part[..., 0, :].copy()
    for j in range(1, part.shape[-2]):
        acc += part[..., j, :]
    return acc
