"""Preconditioners for the ARAP global step, counted in CG iterations and in Laplacian products (run by hand).

    python benchmarks/bench_preconditioners.py [--vertices 6890 | --mesh smal] [--anchors 0.01 0.05 0.10] [--price]

The system is the one ``ARAPSolver`` solves: the uniform Laplacian restricted to the free vertices of
one mesh with random anchors, the right-hand side of one ARAP step on a bent, twisted guess, the CG warm
started at the guess, relative tolerance 1e-6 on all three coordinates. In NumPy/SciPy float64, so the
counts are the methods', not an implementation's. A preconditioner can only win in milliseconds if it
cuts the Laplacian products (the cost of an iteration on every device), not just the iterations:

* ``jacobi``: what warpshape runs (one product per iteration).
* ``chebyshev k``: a degree-k polynomial in ``D^-1 A`` on ``[0.02, 2]`` (k products per application).
* ``sgs``: symmetric Gauss-Seidel (~2 products' worth of work, and sequential unless multicoloured).
* ``two-level``: Jacobi plus an exact coarse correction on the mesh hierarchy's first prolongation
  ``P`` (``V / 4`` coarse unknowns, Galerkin operator ``P_f^T A_ff P_f`` per anchor set), additive, or
  multiplicative with one damped-Jacobi smoothing before and after. The exact coarse solve is not
  counted: this is the best such a method could do.
* ``plain aggregation, k rings``: the same aggregates with the piecewise-constant prolongation as it is,
  and its exact Galerkin operator per anchor set (cheap: sums of the Laplacian's entries over pairs of
  aggregates). Restriction and prolongation are then a segment sum and a gather that the CG's own
  kernels could do in passing, so it is the variant whose extra work fuses best.
* ``smoothed aggregation, k rings``: a coarse space from the topology alone (what ``ARAPSolver`` has):
  aggregates of k-ring neighbourhoods, the piecewise-constant prolongation smoothed by one damped
  Jacobi step, and a coarse operator that needs no Galerkin product per anchor set: ``P^T (L + D_a) P``
  with the anchors as springs of their vertex's degree (``D_a``), a fixed ``P^T L P`` plus a low-rank
  update per sample. Its coarse solve is dense, so it costs ``N_c^2`` per coordinate per iteration.

``--price`` then puts milliseconds on the counts, on this machine: the Warp CG's own time per iteration
(``ARAPSolver`` profiled, a batch of 8 meshes at each anchor share, torch's threads) and the extra work
of the smoothed-aggregation correction per iteration done with warpshape's Warp CSR product
(``sparse_matmul``: restriction ``P^T r``, a dense ``N_c x N_c`` product standing for the two triangular
solves of the coarse Cholesky factor, prolongation ``P e``), each a launch of its own.
"""

from __future__ import annotations

import argparse

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as sla
import torch

from warpshape.arap import reference_operators, reference_rhs, reference_rotations
from warpshape.hierarchy import build_hierarchy
from warpshape.synthetic import closed_mesh, deformed_batch, random_anchors


def pcg(a, rhs, x0, precondition, tol=1e-6, max_iter=1000) -> int:
    """Iterations of preconditioned CG on ``a x = rhs`` (all columns) to relative residual ``tol``."""
    x = x0.copy()
    r = rhs - a @ x
    z = precondition(r)
    p = z.copy()
    rz = (r * z).sum(0)
    bb = (rhs * rhs).sum(0)
    for k in range(max_iter):
        if np.all((r * r).sum(0) <= tol * tol * bb):
            return k
        q = a @ p
        alpha = rz / (p * q).sum(0)
        x += alpha * p
        r -= alpha * q
        z = precondition(r)
        rz_new = (r * z).sum(0)
        p = z + rz_new / rz * p
        rz = rz_new
    return max_iter


def aggregates(adj: sp.csr_matrix, rings: int) -> tuple[np.ndarray, int]:
    """``(V,)`` aggregate of every vertex and their number: greedy disjoint k-ring neighbourhoods, then
    each leftover vertex joins a neighbour's aggregate."""
    V = adj.shape[0]
    reach = sp.identity(V, format="csr")
    for _ in range(rings):
        reach = (reach + reach @ adj).tocsr()
    agg, n = -np.ones(V, dtype=np.int64), 0
    for i in range(V):
        ring = reach.indices[reach.indptr[i] : reach.indptr[i + 1]]
        if agg[i] < 0 and np.all(agg[ring] < 0):
            agg[ring] = n
            n += 1
    while np.any(agg < 0):
        for i in np.flatnonzero(agg < 0):
            nb = adj.indices[adj.indptr[i] : adj.indptr[i + 1]]
            if np.any(agg[nb] >= 0):
                agg[i] = agg[nb[agg[nb] >= 0][0]]
    return agg, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vertices", type=int, default=6890)
    ap.add_argument("--mesh", choices=("sphere", "smal"), default="sphere",
                    help="sphere: closed_mesh(--vertices); smal: the default smal data's quadruped template "
                         "(2,500 vertices), its first training mesh as the rest pose")
    ap.add_argument("--anchors", type=float, nargs="+", default=[0.01, 0.05, 0.10])
    ap.add_argument("--price", action="store_true", help="also time the Warp CG and the correction's extra work")
    args = ap.parse_args()
    if args.mesh == "smal":
        from warpshape.datasets import load

        data = load("smal", split="train", quiet=True)
        v, f = data.vertices[0].astype(np.float64), data.faces
    else:
        v, f = closed_mesh(args.vertices)
    V = len(v)
    rest, guess = deformed_batch(v, 1, dtype=torch.float64)
    x, y = rest[0].numpy(), guess[0].numpy()
    adj, src, dst, scatter = reference_operators(f, V)
    deg = np.asarray(adj.sum(1)).ravel()
    lap = (sp.diags(deg) - adj).tocsr()
    prolong = build_hierarchy(v, f, (4,))[1].up.tocsr()  # (V, V/4) barycentric up-sampling
    smoothed, plain = {}, {}
    for rings in (1, 2, 3):
        agg, n = aggregates(adj.tocsr(), rings)
        plain[rings] = sp.csr_matrix((np.ones(V), (np.arange(V), agg)), shape=(V, n))
        smoothed[rings] = ((sp.identity(V) - (2 / 3) * sp.diags(1 / deg) @ lap) @ plain[rings]).tocsr()
    rhs_all = reference_rhs(x, reference_rotations(x, y, src, dst, scatter), src, dst, scatter)
    print(f"V = {V} ({args.mesh}), one mesh, 3 coordinates, tol 1e-6, warm start at the guess")
    print(f"{'anchors':>8s} {'preconditioner':44s} {'iterations':>10s} {'products':>9s}")
    counts = {}
    for frac in args.anchors:
        fixed = np.zeros(V, bool)
        fixed[random_anchors(1, V, frac)[0].numpy()] = True
        free = ~fixed
        a = lap[free][:, free].tocsr()
        rhs = rhs_all[free] + adj[free][:, fixed] @ y[fixed]
        d_inv = 1.0 / deg[free]
        p_f = prolong[free].tocsc()
        p_f = p_f[:, np.diff(p_f.indptr) > 0].tocsr()  # coarse functions living only on anchors drop out
        coarse = sla.factorized((p_f.T @ a @ p_f).tocsc())
        lower, upper, diag = sp.tril(a).tocsr(), sp.triu(a).tocsr(), sp.diags(a.diagonal())

        def jacobi(r):
            return d_inv[:, None] * r

        def correction(r):
            return p_f @ np.stack([coarse(c) for c in (p_f.T @ r).T], 1)

        def chebyshev(r, k, lo=0.02, hi=2.0):
            theta, delta = (hi + lo) / 2, (hi - lo) / 2
            sigma = theta / delta
            rho = 1 / sigma
            d = jacobi(r) / theta
            z = d.copy()
            for _ in range(k - 1):
                rho_new = 1 / (2 * sigma - rho)
                d = rho_new * rho * d + 2 * rho_new / delta * jacobi(r - a @ z)
                rho = rho_new
                z = z + d
            return z

        def multiplicative(r, w=0.6):
            z = w * jacobi(r)
            z = z + correction(r - a @ z)
            return z + w * jacobi(r - a @ z)

        def sgs(r):
            t = sla.spsolve_triangular(lower, r, lower=True)
            return sla.spsolve_triangular(upper, diag @ t, lower=False)

        def aggregation(rings):
            p = smoothed[rings]
            chol = la.cho_factor((p.T @ (lap + sp.diags(deg * fixed)) @ p).toarray())
            p_free = p[free].tocsr()
            return lambda r: jacobi(r) + p_free @ la.cho_solve(chol, p_free.T @ r)

        def plain_aggregation(rings):
            # Exact Galerkin coarse operator of the free vertices: with 0/1 columns it is the sum of
            # A_ff's entries over pairs of aggregates, one pass over the edges per sample.
            p_free = plain[rings][free].tocsr()
            p_free = p_free[:, np.asarray(p_free.sum(0)).ravel() > 0].tocsr()
            chol = la.cho_factor((p_free.T @ a @ p_free).toarray())
            return lambda r: jacobi(r) + p_free @ la.cho_solve(chol, p_free.T @ r)

        for name, m, products in (
            ("jacobi", jacobi, 1),
            ("chebyshev 3", lambda r: chebyshev(r, 3), 3),
            ("chebyshev 5", lambda r: chebyshev(r, 5), 5),
            ("symmetric gauss-seidel", sgs, 3),
            ("two-level additive (exact coarse)", lambda r: jacobi(r) + correction(r), 1),
            ("two-level V(1,1) (exact coarse)", multiplicative, 3),
            *((f"smoothed aggregation, {k} ring{'s' * (k > 1)} (N_c {smoothed[k].shape[1]})", aggregation(k), 1)
              for k in (1, 2, 3)),
            *((f"plain aggregation, {k} ring{'s' * (k > 1)} (N_c {plain[k].shape[1]})", plain_aggregation(k), 1)
              for k in (1, 2, 3)),
        ):
            k = pcg(a, rhs, y[free], m)
            counts[frac, name.split(" (N_c")[0]] = k
            print(f"{frac:8.0%} {name:44s} {k:10d} {k * products:9d}", flush=True)
    if args.price:
        price(v, f, smoothed, counts, args.anchors)


def price(v, f, smoothed, counts, shares, batch: int = 8, repeats: int = 30) -> None:
    """Print the Warp CG's ms per iteration and what the smoothed-aggregation correction would add."""
    import time

    from warpshape.arap import ARAPSolver
    from warpshape.ops import CSR, sparse_matmul

    V = len(v)
    rest, guess = deformed_batch(v, batch, dtype=torch.float32)
    solver = ARAPSolver(f, V, "cpu")
    solver.profile = True
    print(f"\nWarp, B = {batch}, {torch.get_num_threads()} threads, float32, ms")
    per_iteration = {}
    for frac in shares:
        anchors = random_anchors(batch, V, frac, seed=1)
        solver(rest, guess, anchors)
        ms = its = 0.0
        for _ in range(5):
            solver(rest, guess, anchors)
            st = solver.last_stats
            ms += sum(t for k, t in st.phases.items() if k in ("cg: direction + matvec", "cg: update")) * 1000
            # the host checks convergence every check_every iterations, so that many may run past it
            its += min(st.max_iter, -(-int(st.cg_iterations.max()) // solver.check_every) * solver.check_every)
        per_iteration[frac] = ms / its
        print(f"{frac:8.0%} Jacobi CG of the batch: {its / 5:.0f} iterations launched, {ms / 5:.1f} ms, "
              f"{per_iteration[frac]:.3f} ms an iteration")

    def timed(fn) -> float:
        fn()
        t = time.perf_counter()
        for _ in range(repeats):
            fn()
        return (time.perf_counter() - t) / repeats * 1000

    x = torch.randn(batch, V, 3)
    for rings, pm in smoothed.items():
        n = pm.shape[1]
        p, pt = CSR.from_scipy(pm), CSR.from_scipy(pm.T.tocsr())
        dense = CSR.from_scipy(sp.csr_matrix(np.ones((n, n))))
        e = torch.randn(batch, n, 3)
        extra = (timed(lambda: sparse_matmul(x, pt, p)) + timed(lambda: sparse_matmul(e, dense, dense))
                 + timed(lambda: sparse_matmul(e, p, pt)))
        name = f"smoothed aggregation, {rings} ring{'s' * (rings > 1)}"
        row = []
        for frac in shares:
            jac = counts[frac, "jacobi"] * per_iteration[frac]
            two = counts[frac, name] * (per_iteration[frac] + extra)
            even = jac / counts[frac, name] - per_iteration[frac]
            row.append(f"{frac:.0%}: {jac:.1f} -> {two:.1f} ms ({jac / two:.2f}x; break-even at +{even:.3f})")
        print(f"{name} (N_c {n}): +{extra:.3f} ms an iteration in three launches. CG of the batch at the "
              f"one-mesh counts above, Jacobi -> two-level: " + ", ".join(row))


if __name__ == "__main__":
    main()
