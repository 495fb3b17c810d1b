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

Scalars live in history arrays ``(max_iter + 1, B)`` of vec3 (row ``k`` = iteration ``k``), zeroed once per
solve, so no launch has to clear an accumulator that another launch is still reading. A system whose
residual is at or below ``tol`` relative to its right-hand side takes zero steps from then on (its
``alpha`` is 0), and a mesh whose three systems have all converged is skipped; the host only looks at
the history every few iterations to stop early.

Reductions: a launch is ``(B, T)`` with ``T`` threads per mesh; thread ``t`` visits vertices
``t, t + T, t + 2T, ...`` (consecutive threads, consecutive vertices: coalesced on CUDA) and adds its
partial sum with a single ``atomic_add``, ``T`` atomics per mesh and launch instead of ``V``. ``T`` is
a launch width, not a semantic choice: enough to fill the device (thousands on a GPU), 1 on the CPU,
where one kernel thread then sweeps a mesh in memory order (measured faster than ``T = 256`` there) and
the launch is split over meshes between CPU threads instead (``kernels/launch.py``). With ``T = 1`` a
mesh's sums have one fixed order, so CPU results do not depend on the thread count; with ``T > 1``
(CUDA) the ``T`` partial sums arrive by ``atomic_add`` in any order and differ in the last bits.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

# Neighbours per vertex held in the fixed-width (unrolled) part of the CG's adjacency: closed triangle
# meshes have mean degree ~6 and few vertices above 8; those spill into an overflow CSR.
ELL_WIDTH = wp.constant(8)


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

    The skipped mesh's history rows stay 0, which keeps it inactive (``0 <= tol^2 ||f||^2``) in every
    later iteration; its iteration count and residual are read at the row where it converged.
    """
    return active[0] == active.dtype(0.0) and active[1] == active.dtype(0.0) and active[2] == active.dtype(0.0)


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
    rz: wp.array2d(dtype=Any),
    rr: wp.array2d(dtype=Any),
    bb: wp.array(dtype=Any),
):
    """Residual ``r = f - L_ff x_f`` of the warm start ``x``, ``z = r / deg``; zeroes ``p`` and ``q``.

    Accumulates into row 0 of ``rz``, ``rr`` and into ``bb = ||f||^2`` with ``f = rhs_f + A_fd x_d``, the
    effective right-hand side against which convergence is judged.
    """
    b, t = wp.tid()
    b = b + start  # the first mesh of this launch chunk (kernels/launch.py)
    zero = x[b, 0] - x[b, 0]
    acc_rz = zero
    acc_rr = zero
    acc_bb = zero
    # ``while`` loops, not ``range`` (whose any-sign step costs on the CPU; kernels/sparse.py).
    i = t
    while i < x.shape[1]:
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
    wp.atomic_add(rz, 0, b, acc_rz)
    wp.atomic_add(rr, 0, b, acc_rr)
    wp.atomic_add(bb, b, acc_bb)


@wp.kernel(enable_backward=False)
def cg_direction_matvec(
    start: int,
    z: wp.array2d(dtype=Any),
    inv_diag: wp.array2d(dtype=Any),
    ell: wp.array2d(dtype=wp.int32),
    ell_diag: wp.array(dtype=wp.int32),
    extra_indptr: wp.array(dtype=wp.int32),
    extra_indices: wp.array(dtype=wp.int32),
    rz: wp.array2d(dtype=Any),
    rr: wp.array2d(dtype=Any),
    bb: wp.array(dtype=Any),
    tol2: Any,
    k: int,
    threads: int,
    p: wp.array2d(dtype=Any),
    q: wp.array2d(dtype=Any),
    pq: wp.array2d(dtype=Any),
):
    """``p = z + beta p`` and ``q = L_ff p = L_ff z + beta q`` in place (``beta = rz[k] / rz[k-1]``, 0 at
    ``k = 0``); ``pq[k] += p . q``.

    Using ``L_ff (z + beta p) = L_ff z + beta q`` needs the neighbours of ``z`` only: one gather per
    iteration instead of two, and ``p``, ``q`` are updated in place (no thread reads another's ``p``).
    Rounding makes ``q`` drift from ``L_ff p`` by ~``k`` ulps, far below ``tol`` in the iteration
    counts seen here (tens).

    The one-ring comes as ELL (see :func:`ell_adjacency`): ``ell (ELL_WIDTH, V)`` holds the first
    ``ELL_WIDTH`` neighbours of each vertex, padded with the vertex itself, and ``ell_diag[i] = deg_i +
    padding`` cancels the padding; the rare neighbours beyond it are in the CSR ``extra_*``. The fixed,
    unrolled gather measured faster than a CSR row loop on the CPU, and ``(ELL_WIDTH, V)`` keeps the
    index loads coalesced on CUDA.
    """
    b, t = wp.tid()
    b = b + start  # the first mesh of this launch chunk (kernels/launch.py)
    active = active_systems(rr[k, b], bb[b], tol2)
    if mesh_converged(active):
        return
    zero = z[b, 0] - z[b, 0]
    beta = zero
    if k > 0:
        beta = guarded_ratio(rz[k, b], rz[k - 1, b], active)
    acc = zero
    i = t
    while i < z.shape[1]:  # ``while``, not ``range``: see cg_initial_residual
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
    wp.atomic_add(pq, k, b, acc)


@wp.kernel(enable_backward=False)
def cg_update(
    start: int,
    p: wp.array2d(dtype=Any),
    q: wp.array2d(dtype=Any),
    inv_diag: wp.array2d(dtype=Any),
    rz: wp.array2d(dtype=Any),
    rr: wp.array2d(dtype=Any),
    pq: wp.array2d(dtype=Any),
    bb: wp.array(dtype=Any),
    tol2: Any,
    k: int,
    threads: int,
    x: wp.array2d(dtype=Any),
    r: wp.array2d(dtype=Any),
    z: wp.array2d(dtype=Any),
):
    """``x += alpha p``, ``r -= alpha q``, ``z = r / deg`` with ``alpha = rz[k] / pq[k]``; fills row ``k + 1``."""
    b, t = wp.tid()
    b = b + start  # the first mesh of this launch chunk (kernels/launch.py)
    active = active_systems(rr[k, b], bb[b], tol2)
    if mesh_converged(active):
        return
    zero = x[b, 0] - x[b, 0]
    alpha = guarded_ratio(rz[k, b], pq[k, b], active)
    acc_rz = zero
    acc_rr = zero
    i = t
    while i < x.shape[1]:  # ``while``, not ``range``: see cg_initial_residual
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
    wp.atomic_add(rz, k + 1, b, acc_rz)
    wp.atomic_add(rr, k + 1, b, acc_rr)


# Both precisions, declared: Warp builds the module without a first launch, and
# ``wp.compile_aot_module`` builds it for CUDA on a machine without a GPU (tests/test_kernels.py).
for _scalar, _vec in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d)):
    _pts, _hist, _diag = wp.array2d(dtype=_vec), wp.array2d(dtype=_vec), wp.array2d(dtype=_scalar)
    _idx = wp.array(dtype=wp.int32)
    wp.overload(cg_initial_residual, {
        "start": int, "x": _pts, "rhs": _pts, "inv_diag": _diag, "indptr": _idx, "indices": _idx,
        "threads": int, "r": _pts, "z": _pts, "p": _pts, "q": _pts, "rz": _hist, "rr": _hist,
        "bb": wp.array(dtype=_vec)})
    wp.overload(cg_direction_matvec, {
        "start": int, "z": _pts, "inv_diag": _diag, "ell": wp.array2d(dtype=wp.int32), "ell_diag": _idx,
        "extra_indptr": _idx, "extra_indices": _idx, "rz": _hist, "rr": _hist, "bb": wp.array(dtype=_vec),
        "tol2": _scalar, "k": int, "threads": int, "p": _pts, "q": _pts, "pq": _hist})
    wp.overload(cg_update, {
        "start": int, "p": _pts, "q": _pts, "inv_diag": _diag, "rz": _hist, "rr": _hist, "pq": _hist,
        "bb": wp.array(dtype=_vec), "tol2": _scalar, "k": int, "threads": int, "x": _pts, "r": _pts,
        "z": _pts})
