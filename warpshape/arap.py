"""As-rigid-as-possible refinement of a batch of meshes (paper Eq. 5-7), without gradient.

The self-consistency loss of the paper decodes a proxy mesh (x3's shape in x2's pose) and then makes
it "as rigid as possible" with respect to x3 before encoding it again. With rest mesh ``X``, initial
guess ``Y``, uniform weights ``w_ij = 1`` and the one-ring ``N(i)``, one ARAP iteration is:

* local step: ``S_i = sum_{j in N(i)} (x_j - x_i)(y_j - y_i)^T = U diag(sigma) V^T`` and
  ``R_i = V U^T``, with ``U``'s column of the smallest singular value negated where ``det R_i < 0``;
* global step: for every free vertex ``sum_j (y'_i - y'_j) = sum_j 1/2 (R_i + R_j)(x_i - x_j)``, the
  anchors held at their positions in ``Y`` (Dirichlet values). Its matrix is the uniform graph
  Laplacian restricted to the free vertices, symmetric positive definite.

Two backends with one signature: ``"warp"`` (:class:`ARAPSolver`: Warp kernels, the global step by a
batched Jacobi-preconditioned conjugate gradient warm-started from the current iterate) and
``"numpy"`` (a reference in NumPy/SciPy with a sparse LU factorisation, written independently of the
kernels, for checking the Warp path).

Vertices no face uses have no one-ring; both backends keep them at the guess, like anchors.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from . import _warp
from .mesh import Template, check_faces

__all__ = ["arap", "arap_energy", "ARAPSolver", "ARAPStats"]

BACKENDS = ("warp", "numpy")


@dataclass
class ARAPStats:
    """What the global steps of one :func:`arap` call did, for logging.

    Attributes:
        cg_iterations: ``(iterations, B, 3)`` int64 conjugate-gradient iterations of every system
            (ARAP iteration, mesh, coordinate); 0 for the direct ``"numpy"`` backend.
        residuals: ``(iterations, B, 3)`` float64 final relative residuals ``||f - L_ff y_f|| / ||f||``
            (for ``"warp"`` the CG's recursive residual, for ``"numpy"`` recomputed from the solution).
        tol: the requested relative tolerance.
        max_iter: the CG iteration cap used (``None`` for ``"numpy"``).
        seconds: wall time of the call.
        phases: seconds per phase when the solver was asked to profile, else empty.
    """

    cg_iterations: np.ndarray
    residuals: np.ndarray
    tol: float
    max_iter: int | None
    seconds: float = 0.0
    phases: dict = field(default_factory=dict)

    @property
    def converged(self) -> bool:
        return bool(np.all(self.residuals <= self.tol))


# --------------------------------------------------------------------------------------------------
# input checks (shared by both backends)
# --------------------------------------------------------------------------------------------------
def _as_tensor(x, name: str) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(x)
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch tensor, got {type(x).__name__}")
    return x


def _check_points(rest, guess, num_vertices: int | None):
    rest = _as_tensor(rest, "rest")
    guess = _as_tensor(guess, "guess")
    for name, t in (("rest", rest), ("guess", guess)):
        if t.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"{name}: expected float32 or float64, got {t.dtype}")
        if t.ndim not in (2, 3) or t.shape[-1] != 3:
            raise ValueError(f"{name}: expected shape (B, V, 3) or (V, 3), got {tuple(t.shape)}")
    if rest.shape != guess.shape:
        raise ValueError(f"rest and guess differ in shape: {tuple(rest.shape)} vs {tuple(guess.shape)}")
    if rest.dtype != guess.dtype:
        raise ValueError(f"rest and guess differ in dtype: {rest.dtype} vs {guess.dtype}")
    if rest.device != guess.device:
        raise ValueError(f"rest and guess are on different devices: {rest.device} vs {guess.device}")
    if num_vertices is not None and rest.shape[-2] != num_vertices:
        raise ValueError(f"rest/guess have {rest.shape[-2]} vertices, the faces need {num_vertices}")
    if rest.ndim == 3 and rest.shape[0] == 0:
        raise ValueError("rest/guess: empty batch")
    for name, t in (("rest", rest), ("guess", guess)):
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name}: contains NaN or inf coordinates")
    return rest, guess


def _check_anchors(anchors, batch: int, num_vertices: int, batched: bool) -> np.ndarray:
    """``(B, K)`` int64 anchors, validated: integer, in range, no repeats within a sample, ``K >= 1``."""
    a = anchors.detach().cpu().numpy() if isinstance(anchors, torch.Tensor) else np.asarray(anchors)
    if a.dtype == bool or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"anchors: expected integer vertex indices, got dtype {a.dtype}")
    if a.ndim == 1:
        a = np.broadcast_to(a, (batch, a.shape[0]))
    elif a.ndim == 2:
        if a.shape[0] != batch or (not batched and a.shape[0] != 1):
            raise ValueError(f"anchors: shape {a.shape} does not match a batch of {batch} mesh(es)")
    else:
        raise ValueError(f"anchors: expected shape (K,) or (B, K), got {a.shape}")
    if a.shape[1] == 0:
        raise ValueError("anchors: empty anchor set (the global step needs at least one anchor)")
    a = a.astype(np.int64)
    lo, hi = int(a.min()), int(a.max())
    if lo < 0 or hi >= num_vertices:
        raise ValueError(f"anchors: index {lo if lo < 0 else hi} out of range for {num_vertices} vertices")
    s = np.sort(a, axis=1)
    rep = np.nonzero(s[:, 1:] == s[:, :-1])
    if len(rep[0]):
        b, k = int(rep[0][0]), int(rep[1][0])
        raise ValueError(f"anchors: vertex {int(s[b, k])} repeated in the anchor set of sample {b}")
    return np.ascontiguousarray(a)


# --------------------------------------------------------------------------------------------------
# Warp backend
# --------------------------------------------------------------------------------------------------
class ARAPSolver:
    """Batched ARAP on one topology with Warp kernels; keeps the CSR and work buffers between calls.

    Args:
        faces: ``(F, 3)`` integer tensor or array of the shared topology.
        num_vertices: ``V``.
        device: torch device of the meshes this solver will see (``"cpu"``, ``"cuda:0"``, ...).
        threads_per_mesh: launch width per mesh of the CG kernels (see ``kernels/cg.py``); default: enough
            threads to fill the device for the batch at hand (``2048`` per SM over ``B`` on CUDA), 1 on
            Warp's CPU backend, which runs a launch on one thread.
        check_every: the host looks at the residual history every this many CG iterations to stop
            early; converged systems take zero steps in between, so this only costs idle launches.
        fused_local_step: compute ``S_i`` and ``R_i`` in one kernel without storing ``S`` (faster).

    Call it with ``rest``, ``guess`` ``(B, V, 3)`` (or ``(V, 3)``) and ``anchors`` ``(K,)`` or ``(B, K)``;
    see :func:`arap`. ``last_stats`` holds the :class:`ARAPStats` of the latest call; with
    ``profile = True`` every phase is timed (one device synchronisation per phase).
    """

    def __init__(self, faces, num_vertices: int, device="cpu", threads_per_mesh: int | None = None,
                 check_every: int = 4, fused_local_step: bool = True):
        _warp.init()  # before the kernel modules are imported, so Warp starts quietly
        import warpshape.kernels.arap  # noqa: F401
        import warpshape.kernels.cg  # noqa: F401

        self.template = Template.from_faces(faces, num_vertices)
        self.num_vertices = int(num_vertices)
        self.device = torch.empty(0, device=device).device  # "cuda" -> "cuda:0", as tensors report it
        self.threads_per_mesh = threads_per_mesh
        self.check_every = max(1, int(check_every))
        self.fused_local_step = bool(fused_local_step)
        self.profile = False
        self.last_stats: ARAPStats | None = None
        t = self.template
        self._indptr_t = torch.as_tensor(t.adj_indptr.astype(np.int32), device=self.device)
        self._indices_t = torch.as_tensor(t.adj_indices.astype(np.int32), device=self.device)
        self._indptr = _warp.to_warp(self._indptr_t)
        self._indices = _warp.to_warp(self._indices_t)
        from warpshape.kernels.cg import ELL_WIDTH, ell_adjacency

        # The CG's gather runs on a fixed-width copy of the one-ring (kernels/cg.py explains why).
        self._ell_t = [torch.as_tensor(a, device=self.device)
                       for a in ell_adjacency(t.adj_indptr, t.adj_indices, int(ELL_WIDTH))]
        self._ell = [_warp.to_warp(a) for a in self._ell_t]
        deg = t.degrees.astype(np.float64)
        self._inv_deg = torch.as_tensor(np.divide(1.0, deg, out=np.zeros_like(deg), where=deg > 0),
                                        device=self.device)
        self._buffers: dict = {}

    def _threads(self, dev, batch: int) -> int:
        if self.threads_per_mesh:
            return max(1, min(self.num_vertices, int(self.threads_per_mesh)))
        # A launch width from what the hardware runs concurrently (Warp's CPU backend: one thread).
        concurrent = getattr(dev, "sm_count", 0) * 2048 if dev.is_cuda else 1
        return max(1, min(self.num_vertices, -(-concurrent // batch)))

    def default_max_iter(self) -> int:
        """CG cap when none is given: generous for a graph Laplacian, whose CG needs O(diameter) steps."""
        return max(200, 20 * math.isqrt(self.num_vertices))

    def _work(self, batch: int, dtype: torch.dtype, max_iter: int):
        key = (batch, dtype)
        w = self._buffers.get(key)
        if w is None or w["history"] < max_iter + 1:
            import warp as wp

            vec = wp.vec3d if dtype == torch.float64 else wp.vec3f
            mat = wp.mat33d if dtype == torch.float64 else wp.mat33f
            dev = _warp.device_of(torch.empty(0, device=self.device))
            shape = (batch, self.num_vertices)
            rows = max(max_iter + 1, w["history"] if w else 0)
            w = {
                "history": rows,
                "covariances": None,  # only the unfused local step stores S
                "rotations": wp.empty(shape, dtype=mat, device=dev),
                "rhs": wp.empty(shape, dtype=vec, device=dev),
                "r": wp.empty(shape, dtype=vec, device=dev),
                "z": wp.empty(shape, dtype=vec, device=dev),
                "p": wp.empty(shape, dtype=vec, device=dev),
                "q": wp.empty(shape, dtype=vec, device=dev),
                "rz": wp.empty((rows, batch), dtype=vec, device=dev),
                "rr": wp.empty((rows, batch), dtype=vec, device=dev),
                "pq": wp.empty((rows, batch), dtype=vec, device=dev),
                "bb": wp.empty(batch, dtype=vec, device=dev),
            }
            self._buffers[key] = w
        return w

    def __call__(self, rest, guess, anchors, iterations: int = 1, tol: float = 1e-6, max_iter: int | None = None):
        rest, guess = _check_points(rest, guess, self.num_vertices)
        if rest.device != self.device:
            raise ValueError(f"rest/guess are on {rest.device}, this solver was built for {self.device}")
        batched = rest.ndim == 3
        r3 = rest if batched else rest[None]
        g3 = guess if batched else guess[None]
        anchors = _check_anchors(anchors, r3.shape[0], self.num_vertices, batched)
        iterations, tol, max_iter = _check_options(iterations, tol, max_iter)
        out = self._solve(r3, g3, anchors, iterations, tol, max_iter if max_iter is not None else self.default_max_iter())
        return out if batched else out[0]

    @torch.no_grad()
    def _solve(self, rest, guess, anchors: np.ndarray, iterations: int, tol: float, max_iter: int) -> torch.Tensor:
        import warp as wp

        start = time.perf_counter()
        phases: dict = {}
        B, V = rest.shape[0], rest.shape[1]
        rest = rest.detach().contiguous()
        y = guess.detach().clone(memory_format=torch.contiguous_format)
        w = self._work(B, y.dtype, max_iter)
        vec = wp.vec3d if y.dtype == torch.float64 else wp.vec3f
        scalar = wp.float64 if y.dtype == torch.float64 else wp.float32
        stream = _warp.stream_of(y)
        dev = _warp.device_of(y)

        # Dirichlet split as 1/deg on free vertices and exactly 0 on anchors (see kernels/cg.py).
        inv_diag = self._inv_deg.to(y.dtype).expand(B, V).clone()
        inv_diag.scatter_(1, torch.as_tensor(anchors, device=y.device), 0.0)
        inv_diag_w = _warp.to_warp(inv_diag)
        x_w = _warp.to_warp(rest, dtype=vec)
        y_w = _warp.to_warp(y, dtype=vec)
        tol2 = scalar(tol * tol)
        dims, cg_dims = (B, V), (B, self._threads(dev, B))

        def phase(name, t0):
            if self.profile:
                wp.synchronize_device(dev)
                t1 = time.perf_counter()
                phases[name] = phases.get(name, 0.0) + t1 - t0
                return t1
            return t0

        its = np.zeros((iterations, B, 3), dtype=np.int64)
        res = np.zeros((iterations, B, 3), dtype=np.float64)
        with wp.ScopedStream(stream):  # memsets and host reads too follow torch's stream (no-op on CPU)
            for it in range(iterations):
                self._iterate(w, x_w, y_w, inv_diag_w, tol2, max_iter, dims, cg_dims, dev, stream, phase, its, res, it)
        self.last_stats = ARAPStats(its, res, float(tol), max_iter, time.perf_counter() - start, phases)
        _warn_unconverged(self.last_stats)
        return y

    def _iterate(self, w, x_w, y_w, inv_diag_w, tol2, max_iter, dims, cg_dims, dev, stream, phase, its, res, it):
        """One local + global step on the whole batch, ``y_w`` updated in place."""
        import warp as wp

        from warpshape.kernels import arap as K

        ip, ix = self._indptr, self._indices
        t0 = time.perf_counter()
        # Local step: best rotation of every cell.
        if self.fused_local_step:
            wp.launch(K.fit_rotations_fused, dims, inputs=[x_w, y_w, ip, ix], outputs=[w["rotations"]],
                      device=dev, stream=stream)
            t0 = phase("local step (S and R, fused)", t0)
        else:
            if w["covariances"] is None:
                w["covariances"] = wp.empty_like(w["rotations"])
            wp.launch(K.accumulate_covariances, dims, inputs=[x_w, y_w, ip, ix], outputs=[w["covariances"]],
                      device=dev, stream=stream)
            t0 = phase("covariances", t0)
            wp.launch(K.fit_rotations, dims, inputs=[w["covariances"]], outputs=[w["rotations"]],
                      device=dev, stream=stream)
            t0 = phase("svd rotations", t0)
        # Global step: right-hand side, then CG warm-started from the current iterate.
        wp.launch(K.assemble_rhs, dims, inputs=[x_w, w["rotations"], ip, ix], outputs=[w["rhs"]],
                  device=dev, stream=stream)
        t0 = phase("rhs", t0)
        its[it], res[it] = self._cg(w, y_w, inv_diag_w, tol2, max_iter, cg_dims, dev, stream, phase)

    def _cg(self, w, y_w, inv_diag_w, tol2, max_iter, dims, dev, stream, phase):
        import warp as wp

        from warpshape.kernels import cg as C

        t0 = time.perf_counter()
        rz, rr, pq, bb = w["rz"], w["rr"], w["pq"], w["bb"]
        for a in (rz, rr, pq, bb):
            a.zero_()
        p, q = w["p"], w["q"]
        T = dims[1]
        ip, ix = self._indptr, self._indices
        wp.launch(C.cg_initial_residual, dims, inputs=[y_w, w["rhs"], inv_diag_w, ip, ix, T],
                  outputs=[w["r"], w["z"], p, q, rz, rr, bb], device=dev, stream=stream)
        t0 = phase("cg: initial residual", t0)
        bb_h = None
        k = 0
        while True:
            if k % self.check_every == 0 or k == max_iter:
                if bb_h is None:
                    bb_h = bb.numpy().astype(np.float64)
                stop = bool(np.all(rr[k].numpy() <= float(tol2) * bb_h)) or k == max_iter
                t0 = phase("cg: convergence checks (host)", t0)
                if stop:
                    break
            # p = z + beta p, q = L_ff p, p . q
            wp.launch(C.cg_direction_matvec, dims, inputs=[w["z"], inv_diag_w, *self._ell, rz, rr, bb, tol2, k, T],
                      outputs=[p, q, pq], device=dev, stream=stream)
            t0 = phase("cg: direction + matvec", t0)
            # x += alpha p, r -= alpha q, z = r / deg, r . z, r . r
            wp.launch(C.cg_update, dims, inputs=[p, q, inv_diag_w, rz, rr, pq, bb, tol2, k, T],
                      outputs=[y_w, w["r"], w["z"]], device=dev, stream=stream)
            t0 = phase("cg: update", t0)
            k += 1
        # Per system: the first iteration at which it met the tolerance (it took no steps after).
        hist = rr.numpy()[: k + 1].astype(np.float64)  # (k + 1, B, 3)
        done = hist <= float(tol2) * bb_h[None]
        its = np.where(done.any(0), done.argmax(0), k)
        final = np.take_along_axis(hist, its[None], 0)[0]
        rel = np.sqrt(np.divide(final, bb_h, out=np.zeros_like(final), where=bb_h > 0))
        return its, rel


def _check_options(iterations, tol, max_iter):
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations: expected a positive integer, got {iterations}")
    if not (math.isfinite(tol) and tol > 0):
        raise ValueError(f"tol: expected a positive relative tolerance, got {tol}")
    if max_iter is not None and (int(max_iter) != max_iter or max_iter < 1):
        raise ValueError(f"max_iter: expected a positive integer or None, got {max_iter}")
    return int(iterations), float(tol), None if max_iter is None else int(max_iter)


def _warn_unconverged(stats: ARAPStats) -> None:
    bad = stats.residuals > stats.tol
    if bad.any():
        it, b, c = np.unravel_index(int(np.argmax(np.where(bad, stats.residuals, -1.0))), bad.shape)
        warnings.warn(
            f"ARAP: {int(bad.sum())} of {bad.size} conjugate-gradient systems (ARAP iteration x mesh x "
            f"coordinate) did not reach relative residual {stats.tol:g} within {stats.max_iter} iterations; "
            f"worst {stats.residuals[it, b, c]:.3g} (ARAP iteration {it}, mesh {b}, coordinate {'xyz'[c]})",
            RuntimeWarning,
            stacklevel=3,
        )


# --------------------------------------------------------------------------------------------------
# NumPy / SciPy reference
# --------------------------------------------------------------------------------------------------
def _reference_operators(faces: np.ndarray, num_vertices: int):
    """Adjacency ``A`` (V, V) 0/1 CSR, directed edges ``(src, dst)`` and the scatter ``M`` (V, E): src."""
    import scipy.sparse as sp

    f = faces
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    adj = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(num_vertices, num_vertices)).tocsr()
    adj.data[:] = 1.0  # an edge shared by two faces is one edge
    src, dst = adj.nonzero()
    scatter = sp.csr_matrix((np.ones(len(src)), (src, np.arange(len(src)))), shape=(num_vertices, len(src)))
    return adj, src, dst, scatter


def _reference_rotations(x: np.ndarray, y: np.ndarray, src, dst, scatter) -> np.ndarray:
    """``(V, 3, 3)`` R_i of one mesh by NumPy's SVD, reflections fixed as in Sorkine & Alexa."""
    ex = x[dst] - x[src]  # (E, 3) rest edges x_j - x_i
    ey = y[dst] - y[src]
    s = np.asarray(scatter @ (ex[:, :, None] * ey[:, None, :]).reshape(-1, 9)).reshape(-1, 3, 3)
    u, _, vt = np.linalg.svd(s)
    r = np.swapaxes(vt, 1, 2) @ np.swapaxes(u, 1, 2)
    flip = np.linalg.det(r) < 0
    u[flip, :, 2] *= -1.0
    r[flip] = np.swapaxes(vt[flip], 1, 2) @ np.swapaxes(u[flip], 1, 2)
    return r


def _reference_rhs(x: np.ndarray, rot: np.ndarray, src, dst, scatter) -> np.ndarray:
    """``(V, 3)`` b_i = sum_j 1/2 (R_i + R_j)(x_i - x_j)."""
    e = np.einsum("eab,eb->ea", rot[src] + rot[dst], x[src] - x[dst]) * 0.5
    return np.asarray(scatter @ e)


def _arap_numpy(rest, guess, faces, anchors, iterations, tol) -> tuple[torch.Tensor, ARAPStats]:
    import scipy.sparse as sp
    from scipy.sparse.linalg import factorized

    start = time.perf_counter()
    batched = rest.ndim == 3
    x_all = (rest if batched else rest[None]).detach().cpu().numpy().astype(np.float64)
    y_all = (guess if batched else guess[None]).detach().cpu().numpy().astype(np.float64)
    B, V = x_all.shape[:2]
    adj, src, dst, scatter = _reference_operators(faces, V)
    deg = np.asarray(adj.sum(axis=1)).ravel()
    lap = (sp.diags(deg) - adj).tocsr()
    out = y_all.copy()
    res = np.zeros((iterations, B, 3))
    solvers: dict = {}  # one factorisation per distinct anchor set
    for b in range(B):
        fixed = np.zeros(V, dtype=bool)
        fixed[anchors[b]] = True
        fixed |= deg == 0
        free = np.nonzero(~fixed)[0]
        key = fixed.tobytes()
        if key not in solvers:
            l_ff = lap[free][:, free].tocsc()
            solvers[key] = (factorized(l_ff), l_ff, adj[free][:, np.nonzero(fixed)[0]])
        solve, l_ff, a_fd = solvers[key]
        y = out[b]
        for it in range(iterations):
            rot = _reference_rotations(x_all[b], y, src, dst, scatter)
            f = _reference_rhs(x_all[b], rot, src, dst, scatter)[free] + a_fd @ y[fixed]  # (n_free, 3)
            sol = np.stack([solve(f[:, c]) for c in range(3)], axis=1)
            y = y.copy()
            y[free] = sol
            fn = np.linalg.norm(f, axis=0)
            rn = np.linalg.norm(f - l_ff @ sol, axis=0)
            res[it, b] = np.divide(rn, fn, out=np.zeros(3), where=fn > 0)
        out[b] = y
    result = torch.from_numpy(out if batched else out[0]).to(device=guess.device, dtype=guess.dtype)
    # The float64 solution rounded to float32 would move anchors by nothing, but copy them bit-exactly.
    g = guess.detach() if batched else guess.detach()[None]
    r3 = result if batched else result[None]
    idx = torch.as_tensor(anchors, device=guess.device)
    r3.scatter_(1, idx[..., None].expand(-1, -1, 3), torch.gather(g, 1, idx[..., None].expand(-1, -1, 3)))
    stats = ARAPStats(np.zeros((iterations, B, 3), dtype=np.int64), res, float(tol), None,
                      time.perf_counter() - start)
    return result, stats


# --------------------------------------------------------------------------------------------------
# public entry points
# --------------------------------------------------------------------------------------------------
_SOLVERS: dict = {}


def _solver_for(faces: np.ndarray, num_vertices: int, device) -> ARAPSolver:
    key = (Template.from_faces(faces, num_vertices).key, str(device))
    solver = _SOLVERS.get(key)
    if solver is None:
        if len(_SOLVERS) >= 8:
            _SOLVERS.pop(next(iter(_SOLVERS)))
        solver = _SOLVERS[key] = ARAPSolver(faces, num_vertices, device)
    return solver


def arap(rest, guess, faces, anchors, iterations: int = 1, backend: str = "warp", tol: float = 1e-6,
         max_iter: int | None = None) -> torch.Tensor:
    """Make ``guess`` as rigid as possible with respect to ``rest``, anchors held at the guess.

    Args:
        rest: ``(B, V, 3)`` or ``(V, 3)`` float32/float64 tensor, the mesh(es) whose local shape is kept
            (paper: x3), any length unit.
        guess: same shape, dtype and device: the initial guess (paper: the decoded proxy); it gives the
            anchors' positions and warm-starts the solver.
        faces: ``(F, 3)`` integer tensor or array of the shared topology; every index ``< V``.
        anchors: ``(K,)`` vertex indices shared by the batch, or ``(B, K)`` one set per sample; ``K >= 1``,
            no index twice in a set.
        iterations: ARAP iterations (local + global step); the paper uses 1 per training step.
        backend: ``"warp"`` (Warp kernels + conjugate gradient, on the tensors' device) or ``"numpy"``
            (NumPy/SciPy reference with a sparse LU factorisation, on the CPU).
        tol: relative residual ``||f - L_ff y_f|| / ||f||`` at which each CG system (mesh x coordinate)
            stops. Ignored by ``"numpy"``, which solves directly.
        max_iter: CG iteration cap per global step; default ``max(200, 20 sqrt(V))``. Systems still above
            ``tol`` at the cap are reported with a ``RuntimeWarning``.

    Returns:
        A new tensor shaped, typed and placed like ``guess``, equal to it at the anchors (bit-exactly), no
        gradient. Its attribute ``arap_stats`` is an :class:`ARAPStats` (CG iterations and residuals).

    Raises:
        ValueError: naming the problem, for mismatched shapes/dtypes/devices, ``V`` smaller than the faces
            need, anchors out of range, repeated, non-integer or empty, NaN/inf coordinates, an unknown
            backend or bad options.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    rest, guess = _check_points(rest, guess, None)
    f = check_faces(faces)
    v = rest.shape[-2]
    if int(f.max()) >= v:
        raise ValueError(f"faces: index {int(f.max())} out of range for {v} vertices in rest/guess")
    if backend == "warp":
        solver = _solver_for(f, v, rest.device)
        out = solver(rest, guess, anchors, iterations, tol, max_iter)
        out.arap_stats = solver.last_stats
        return out
    batched = rest.ndim == 3
    a = _check_anchors(anchors, rest.shape[0] if batched else 1, v, batched)
    iterations, tol, max_iter = _check_options(iterations, tol, max_iter)
    with torch.no_grad():
        out, stats = _arap_numpy(rest, guess, f, a, iterations, tol)
    out.arap_stats = stats
    return out


def arap_energy(rest, deformed, faces) -> torch.Tensor:
    """ARAP energy ``sum_i min_{R_i} sum_{j in N(i)} ||(y_i - y_j) - R_i (x_i - x_j)||^2`` (uniform weights).

    Args:
        rest: ``(B, V, 3)`` or ``(V, 3)``; deformed: same shape; faces: ``(F, 3)``.

    Returns:
        ``(B,)`` (or scalar) float64 tensor, in squared length units, computed in NumPy (a check, not a loss).
    """
    f = check_faces(faces)
    x = torch.as_tensor(rest).detach().cpu().double().numpy()
    y = torch.as_tensor(deformed).detach().cpu().double().numpy()
    batched = x.ndim == 3
    x, y = (x, y) if batched else (x[None], y[None])
    _, src, dst, scatter = _reference_operators(f, x.shape[1])
    out = []
    for xb, yb in zip(x, y):
        rot = _reference_rotations(xb, yb, src, dst, scatter)
        d = (yb[src] - yb[dst]) - np.einsum("eab,eb->ea", rot[src], xb[src] - xb[dst])
        out.append(float((d * d).sum()))
    e = torch.tensor(out, dtype=torch.float64)
    return e if batched else e[0]
