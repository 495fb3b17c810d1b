"""One ARAP iteration on a training batch: warpshape (Warp) against the NumPy reference, the authors'
release style and libigl. Run by hand; never part of the test suite.

    pip install libigl        # benchmark only, not a warpshape dependency
    python benchmarks/bench_arap.py [--batch 64] [--vertices 6890] [--anchors 0.05] [--repeats 3]
                                    [--threads 1 2] [--device cpu|cuda] [--skip-slow]

Inputs: a closed mesh of about 6,900 vertices made on the spot (an icosphere, simplified by quadric
edge collapse and stretched into a body-sized ellipsoid, 1.7 units tall), a batch of guesses that are
bent, twisted and noisy versions of it, and 5 % random anchors drawn per sample (as in training, where
they change every batch). Every peer solves the same problem from the same inputs:

* ``warpshape``: :class:`warpshape.arap.ARAPSolver`, float32 (the trainer's dtype) and float64, CG to
  the default ``tol = 1e-6``; also ``tol = 1e-4`` to show what accuracy costs.
* ``numpy reference``: ``arap(..., backend="numpy")``: NumPy SVD, SciPy sparse LU (SuperLU via
  ``factorized``), one factorisation per distinct anchor set, so per sample here.
* ``release style``: what the authors' release does per training step (docs/method.md): per mesh, NumPy
  SVDs and a fresh factorisation of the Dirichlet-restricted Laplacian, in a Python loop. The release
  used CHOLMOD; SciPy's ``splu`` stands in (scikit-sparse is not installed here), so its factorisation
  time is SuperLU's, not CHOLMOD's.
* ``libigl``: ``igl.arap_precomputation`` + ``igl.arap_solve`` with ``max_iter = 1``, precomputed per
  sample (the anchors change per sample), and the variant that reuses one precomputation (fixed
  anchors, not what training needs), timed two ways: with its one precomputation inside the timing
  (spread over the batch, an eighth of one per mesh at B = 8) and with it outside, as a user with fixed
  anchors pays it once ("precomputation not timed"). libigl uses cotangent weights, so its result
  differs from the uniform-weight ARAP of the paper; only its time is compared.

Prints milliseconds per mesh, ratios, the per-kernel split of the Warp step and the CG iterations.
warpshape's float32 rows run at 1 thread and at torch's default thread count (``--threads`` to
choose), so the line ``threads 1 -> N`` is the CPU scaling of the solver; NumPy/SciPy/libigl do not
thread these operations. On the CPU each of those rows runs twice: with the CG's row blocks (the
default: a launch splits over (row block, mesh) cells, ``kernels/cg.py``) and with one block a mesh
("split over meshes", the layout before the row blocks), in turn, call by call, so that both meet the
same load. ``--device cuda`` runs the warpshape rows on a GPU (the peers stay on the CPU).
"""

from __future__ import annotations

import argparse
import math
import time
import warnings

import numpy as np
import torch

from warpshape.synthetic import closed_mesh, deformed_batch, random_anchors


def make_mesh(num_vertices: int):
    """A closed, limb-like ellipsoid of ``num_vertices`` vertices: ``(V, 3)`` float64, ``(F, 3)`` int64.

    warpshape.synthetic's bumpy sphere stretched to 0.5 x 0.3 x 1.7, so the bend and twist of
    :func:`make_batch` act along a long axis, as they would on a limb or a body.
    """
    v, f = closed_mesh(num_vertices)
    return v * np.array([0.25, 0.15, 0.85]), f


def make_batch(v: np.ndarray, batch: int, anchor_fraction: float, seed: int = 0):
    """Rest, guesses (random bend + twist + noise) and per-sample anchors, as float64 tensors."""
    rest, guess = deformed_batch(v, batch, seed, dtype=torch.float64)
    return rest, guess, random_anchors(batch, v.shape[0], anchor_fraction, seed)


def release_style(rest: np.ndarray, guess: np.ndarray, faces: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """The release's per-step loop: per mesh, NumPy SVDs and a fresh sparse factorisation."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    V = rest.shape[1]
    i = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    j = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    adj = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(V, V))
    adj = ((adj + adj.T) > 0).astype(np.float64).tocsr()
    src, dst = adj.nonzero()
    lap = (sp.diags(np.asarray(adj.sum(1)).ravel()) - adj).tocsr()
    out = guess.copy()
    for b in range(rest.shape[0]):
        x, y = rest[b], guess[b]
        cov = np.zeros((V, 3, 3))
        np.add.at(cov, src, (x[dst] - x[src])[:, :, None] * (y[dst] - y[src])[:, None, :])
        u, _, vt = np.linalg.svd(cov)
        rot = np.swapaxes(vt, 1, 2) @ np.swapaxes(u, 1, 2)
        neg = np.linalg.det(rot) < 0
        u[neg, :, 2] *= -1
        rot[neg] = np.swapaxes(vt[neg], 1, 2) @ np.swapaxes(u[neg], 1, 2)
        rhs = np.zeros((V, 3))
        np.add.at(rhs, src, 0.5 * np.einsum("eab,eb->ea", rot[src] + rot[dst], x[src] - x[dst]))
        fixed = np.zeros(V, dtype=bool)
        fixed[anchors[b]] = True
        free = ~fixed
        lu = splu(lap[free][:, free].tocsc())  # CHOLMOD in the release
        out[b, free] = lu.solve(rhs[free] - lap[free][:, fixed] @ y[fixed])
    return out


def libigl_per_sample(rest, guess, faces, anchors):
    import igl

    out = np.empty_like(guess)
    for b in range(rest.shape[0]):
        data = igl.ARAPData()
        data.max_iter = 1
        a = np.ascontiguousarray(anchors[b], dtype=np.int32)
        igl.arap_precomputation(rest[b], faces, 3, a, data)
        out[b] = igl.arap_solve(np.ascontiguousarray(guess[b, a]), data, guess[b])
    return out


def libigl_reuse(rest, guess, faces, anchors):
    import igl

    data = igl.ARAPData()
    data.max_iter = 1
    a = np.ascontiguousarray(anchors[0], dtype=np.int32)
    igl.arap_precomputation(rest[0], faces, 3, a, data)
    out = np.empty_like(guess)
    for b in range(rest.shape[0]):
        out[b] = igl.arap_solve(np.ascontiguousarray(guess[b, a]), data, guess[b])
    return out


def libigl_prepared(rest, faces, anchors):
    """libigl's precomputation for the first sample's anchors, made once (outside any timing)."""
    import igl

    data = igl.ARAPData()
    data.max_iter = 1
    a = np.ascontiguousarray(anchors[0], dtype=np.int32)
    igl.arap_precomputation(rest[0], faces, 3, a, data)
    return data, a


def libigl_solves(guess, prepared):
    """One ``igl.arap_solve`` per mesh on a precomputation made beforehand: what a user with fixed
    anchors pays per batch once the precomputation is paid."""
    import igl

    data, a = prepared
    out = np.empty_like(guess)
    for b in range(guess.shape[0]):
        out[b] = igl.arap_solve(np.ascontiguousarray(guess[b, a]), data, guess[b])
    return out


def warp_optim_cg(rest, guess, faces, anchors, meshes: int = 2):
    """``warp.optim.linear.cg`` (Jacobi) on the same global-step systems, per mesh and coordinate.

    Only the CG is timed (the right-hand sides come from the reference); a few meshes suffice, it is slow
    on the CPU. Returns (seconds per mesh, iteration counts).
    """
    import scipy.sparse as sp
    import warp as wp
    import warp.sparse as wsp
    from warp.optim.linear import cg, preconditioner

    from warpshape import warp_runtime as _warp
    from warpshape.arap import reference_operators, reference_rhs, reference_rotations

    _warp.init()
    adj, src, dst, scatter = reference_operators(faces, rest.shape[1])
    lap = (sp.diags(np.asarray(adj.sum(1)).ravel()) - adj).tocsr()
    total, iterations = 0.0, []
    for b in range(meshes):
        fixed = np.zeros(rest.shape[1], dtype=bool)
        fixed[anchors[b]] = True
        free = ~fixed
        x, y = rest[b], guess[b]
        rhs = reference_rhs(x, reference_rotations(x, y, src, dst, scatter), src, dst, scatter)[free]
        rhs = rhs - lap[free][:, fixed] @ y[fixed]
        m = lap[free][:, free].tocoo()
        A = wsp.bsr_zeros(m.shape[0], m.shape[1], block_type=wp.float32)
        wsp.bsr_set_from_triplets(A, wp.array(m.row.astype(np.int32)), wp.array(m.col.astype(np.int32)),
                                  wp.array(m.data.astype(np.float32)))
        M = preconditioner(A, "diag")
        for c in range(3):
            b_w = wp.array(np.ascontiguousarray(rhs[:, c], dtype=np.float32))
            if b == 0 and c == 0:
                cg(A, b_w, wp.array(np.ascontiguousarray(y[free, c], dtype=np.float32)), tol=1e-6, M=M)  # compile
            x_w = wp.array(np.ascontiguousarray(y[free, c], dtype=np.float32))
            t = time.perf_counter()
            it, _, _ = cg(A, b_w, x_w, tol=1e-6, maxiter=2000, M=M)
            total += time.perf_counter() - t
            iterations.append(int(it))
    return total / meshes, iterations


def timed(fn, repeats: int):
    """Best of ``repeats`` wall times (seconds) and the last result: every peer gets the same number of
    tries and its best, which filters out other processes on a shared machine alike for all."""
    best, out = math.inf, None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--vertices", type=int, default=6890)
    parser.add_argument("--anchors", type=float, default=0.05, help="anchor fraction per sample")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--skip-slow", action="store_true", help="skip the release-style and libigl peers")
    parser.add_argument("--device", default="cpu", help="device of the warpshape rows (the peers run on the CPU)")
    parser.add_argument("--threads", type=int, nargs="+", default=None,
                        help="CPU thread counts of the warpshape float32 rows (default: 1 and torch's default)")
    args = parser.parse_args(argv)
    default_threads = torch.get_num_threads()
    thread_counts = args.threads or sorted({1, default_threads})

    from warpshape.arap import ARAPSolver, arap

    v, f = make_mesh(args.vertices)
    B, V = args.batch, v.shape[0]
    rest, guess, anchors = make_batch(v, B, args.anchors)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    print(f"mesh: V = {V}, F = {len(f)}, batch B = {B}, anchors {anchors.shape[1]} per sample "
          f"({100 * anchors.shape[1] / V:.1f} %), one ARAP iteration, warpshape on {args.device}; "
          f"peers on the CPU with {default_threads} torch threads")

    rows: list[tuple[str, float]] = []
    warp_runs = {}
    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    # (dtype, tol, threads, rows per CG block): the default row blocks, and on the CPU one block a mesh
    # (the launches split over meshes only, as before the row blocks) beside it.
    layouts = [None, 10**9] if dev.type == "cpu" else [None]
    configs = [(torch.float32, 1e-6, n, block) for n in thread_counts for block in layouts]
    configs += [(torch.float64, 1e-6, default_threads, None), (torch.float32, 1e-4, default_threads, None)]
    solvers = []
    for dtype, tol, threads, block in configs:
        torch.set_num_threads(threads)
        solver = ARAPSolver(f, V, dev, rows_per_block=block)
        x, y, a = rest.to(dev, dtype), guess.to(dev, dtype), anchors.to(dev)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the warm-up is a 2-mesh batch (compiles the kernels)
            solver(x[:2], y[:2], a[:2], tol=tol)
        name = f"warpshape warp {str(dtype).split('.')[-1]} tol={tol:g} threads={threads}"
        solvers.append((name + (", split over meshes" if block else ""), threads, solver, (x, y, a, tol)))
    # In turn, round by round: every configuration meets the machine's load alike; the best of each counts.
    best: dict = {}
    for _ in range(args.repeats):
        for name, threads, solver, (x, y, a, tol) in solvers:
            torch.set_num_threads(threads)
            t = time.perf_counter()
            out = solver(x, y, a, tol=tol)
            sync()
            sec = time.perf_counter() - t
            if sec < best.get(name, (math.inf,))[0]:
                best[name] = (sec, out.cpu(), solver.last_stats)
    for name, (sec, out, stats) in best.items():
        rows.append((name, sec))
        warp_runs[name] = (out, stats)
    torch.set_num_threads(default_threads)
    if len(thread_counts) > 1 and dev.type == "cpu":
        one = dict(rows)[f"warpshape warp float32 tol=1e-06 threads={thread_counts[0]}"]
        by_mesh = dict(rows)[f"warpshape warp float32 tol=1e-06 threads={thread_counts[0]}, split over meshes"]
        for n in thread_counts[1:]:
            print(f"threads {thread_counts[0]} -> {n}: "
                  f"{one / dict(rows)[f'warpshape warp float32 tol=1e-06 threads={n}']:.2f}x (float32, tol 1e-6); "
                  f"split over meshes only: "
                  f"{by_mesh / dict(rows)[f'warpshape warp float32 tol=1e-06 threads={n}, split over meshes']:.2f}x")

    # Per-kernel split of the default configuration (float32, tol 1e-6), unfused local step.
    solver = ARAPSolver(f, V, dev, fused_local_step=False)
    x32, y32, anchors_d = rest.to(dev, torch.float32), guess.to(dev, torch.float32), anchors.to(dev)
    solver(x32[:2], y32[:2], anchors_d[:2])
    solver.profile = True
    split: dict = {}
    for _ in range(args.repeats):  # per phase, the best of the repeats
        solver(x32, y32, anchors_d)
        for k, sec in solver.last_stats.phases.items():
            split[k] = min(split.get(k, math.inf), sec)

    sec, ref = timed(lambda: arap(rest, guess, f, anchors, backend="numpy"), args.repeats)
    rows.append(("numpy reference (SciPy LU per anchor set)", sec))
    ref_shared_sec, _ = timed(lambda: arap(rest, guess, f, anchors[0], backend="numpy"), args.repeats)
    rows.append(("numpy reference, shared anchors (one LU)", ref_shared_sec))
    if not args.skip_slow:
        r_np, g_np, a_np = rest.numpy(), guess.numpy(), anchors.numpy()
        sec, rel = timed(lambda: release_style(r_np, g_np, f, a_np), args.repeats)
        rows.append(("release style (NumPy SVD + splu per mesh)", sec))
        assert np.abs(rel - ref.numpy()).max() < 1e-8 * diag, "release-style loop disagrees with the reference"
        try:
            import igl  # noqa: F401

            sec, _ = timed(lambda: libigl_per_sample(r_np, g_np, f, a_np), args.repeats)
            rows.append(("libigl, precomputation per sample", sec))
            sec, _ = timed(lambda: libigl_reuse(r_np, g_np, f, a_np), args.repeats)
            rows.append(("libigl, one precomputation reused", sec))
            prepared = libigl_prepared(r_np, f, a_np)
            sec, _ = timed(lambda: libigl_solves(g_np, prepared), args.repeats)
            rows.append(("libigl, reused, precomputation not timed", sec))
        except ImportError:
            print("libigl not installed (pip install libigl): skipped")
        optim_sec, optim_its = warp_optim_cg(r_np, g_np, f, a_np)

    per_mesh = {name: 1e3 * sec / B for name, sec in rows}
    print(f"\n{'peer':68s} {'ms/mesh':>9s}")
    for name, ms in per_mesh.items():
        print(f"{name:68s} {ms:9.2f}")
    print("\nratios (peer time / warpshape time, per mesh):")
    peers = [n for n in per_mesh if not n.startswith("warpshape")]
    ours = [n for n in per_mesh if n.startswith("warpshape")]
    # One line per warpshape row: a table of several such columns would not fit a terminal.
    for o in ours:
        print(f"  against {o.split('warp ')[1]}: " + ", ".join(f"{p} {per_mesh[p] / per_mesh[o]:.2f}x" for p in peers))

    print("\nwarpshape accuracy against the reference (max vertex distance / bbox diagonal) and CG iterations:")
    for name, (out, st) in warp_runs.items():
        err = float((out.double() - ref).norm(dim=-1).max()) / diag
        it = st.cg_iterations
        print(f"  {name:66s} err {err:.2e}   CG iterations min/mean/max {it.min()}/{it.mean():.1f}/{it.max()}"
              f"   worst residual {st.residuals.max():.2e}")

    if not args.skip_slow:
        cg_ours = sum(v for k, v in split.items() if k.startswith("cg")) / B
        print(f"\nwarp.optim.linear.cg (Jacobi, float32, per mesh and coordinate, CG only, 2 meshes): "
              f"{1e3 * optim_sec:.1f} ms/mesh, iterations {min(optim_its)}-{max(optim_its)}; "
              f"warpshape's batched CG: {1e3 * cg_ours:.2f} ms/mesh ({optim_sec / cg_ours:.0f}x faster)")

    total = sum(split.values())
    print(f"\nwarp step split (float32, tol 1e-6, unfused local step, synchronised per launch, best of "
          f"{args.repeats} per phase), B = {B}:")
    for k, sec in split.items():
        print(f"  {k:34s} {1e3 * sec:8.1f} ms  {1e3 * sec / B:6.2f} ms/mesh  {100 * sec / total:5.1f} %")


if __name__ == "__main__":
    main()
