"""The Warp backend of ARAP: :class:`ARAPSolver` (one topology, its CSR and work buffers kept between
calls) and :class:`ARAPWorkspace` (the steps of one batched solve).

Per ARAP iteration the local step fits every rotation in one kernel (``kernels/arap.py``), the
right-hand side is assembled, and the global step runs a batched Jacobi-preconditioned conjugate
gradient warm-started from the current iterate (``kernels/cg.py``); on the CPU every launch is split
over ``torch.get_num_threads()`` threads (``kernels/launch.py``), with the same bits at any count.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch
import warp as wp

from .. import warp_runtime as _warp
from ..kernels import cg
from ..kernels.arap import accumulate_covariances, assemble_rhs, fit_rotations, fit_rotations_fused
from ..kernels.launch import START, launch
from ..mesh import Template
from .common import (ARAPStats, cg_report, check_anchors, check_options, check_points, power_of_two_scale,
                     warn_unconverged)
from .components import Components

__all__ = ["ARAPSolver", "ARAPWorkspace"]


class ARAPSolver:
    """Batched ARAP on one topology with Warp kernels; keeps the CSR and work buffers between calls.

    Args:
        faces: ``(F, 3)`` integer tensor or array of the shared topology.
        num_vertices: ``V``.
        device: torch device of the meshes this solver will see (``"cpu"``, ``"cuda:0"``, ...).
        threads_per_mesh: launch width per mesh of the CG kernels (see ``kernels/cg.py``); default: enough
            threads to fill the device for the batch at hand (``2048`` per SM over ``B`` on CUDA), 1 on
            the CPU, where each mesh is cut into row blocks instead (:meth:`row_blocks`) and the launch
            is split over (block, mesh) cells between CPU threads (``kernels/launch.py``).
        check_every: the host looks at the residual history every this many CG iterations to stop
            early; converged systems take zero steps in between, so this only costs idle launches.
        fused_local_step: compute ``S_i`` and ``R_i`` in one kernel without storing ``S`` (faster).
        rows_per_block: rows of a CG row block on the CPU (default ``kernels.cg.ROWS_PER_BLOCK``; at
            least ``V`` gives one block a mesh, the launches then split over meshes only); a launch width,
            the result does not depend on it beyond rounding.

    Call it with ``rest``, ``guess`` ``(B, V, 3)`` (or ``(V, 3)``) and ``anchors`` ``(K,)`` or ``(B, K)``;
    see :func:`arap`. ``last_stats`` holds the :class:`ARAPStats` of the latest call; with
    ``profile = True`` every phase is timed (one device synchronisation per phase) into
    ``last_stats.phases``. CPU launches use ``torch.get_num_threads()`` threads; the result does not
    depend on the thread count. :meth:`workspace` exposes the steps of one call, for profiling.
    """

    def __init__(self, faces, num_vertices: int, device="cpu", threads_per_mesh: int | None = None,
                 check_every: int = 4, fused_local_step: bool = True, rows_per_block: int | None = None):
        _warp.init()  # quietly, before the first launch builds the kernel modules

        self.template = Template.from_faces(faces, num_vertices)
        self.num_vertices = int(num_vertices)
        self.device = torch.empty(0, device=device).device  # "cuda" -> "cuda:0", as tensors report it
        self.threads_per_mesh = threads_per_mesh
        self.check_every = max(1, int(check_every))
        self.fused_local_step = bool(fused_local_step)
        self.rows_per_block = rows_per_block
        self.profile = False
        self.last_stats: ARAPStats | None = None
        t = self.template
        self._indptr_t = torch.as_tensor(t.adj_indptr.astype(np.int32), device=self.device)
        self._indices_t = torch.as_tensor(t.adj_indices.astype(np.int32), device=self.device)
        self.indptr = _warp.to_warp(self._indptr_t)
        self.indices = _warp.to_warp(self._indices_t)
        # The CG's gather runs on a fixed-width copy of the one-ring (kernels/cg.py explains why).
        self._ell_t = [torch.as_tensor(a, device=self.device)
                       for a in cg.ell_adjacency(t.adj_indptr, t.adj_indices, int(cg.ELL_WIDTH))]
        self.ell = [_warp.to_warp(a) for a in self._ell_t]
        deg = t.degrees.astype(np.float64)
        self._inv_deg = torch.as_tensor(np.divide(1.0, deg, out=np.zeros_like(deg), where=deg > 0),
                                        device=self.device)
        self.components = Components(t, self.device)
        self._buffers: dict = {}

    def threads(self, batch: int) -> int:
        """Launch width ``T`` per mesh of the CG kernels for a batch of ``batch`` meshes."""
        if self.threads_per_mesh:
            return max(1, min(self.num_vertices, int(self.threads_per_mesh)))
        props = torch.cuda.get_device_properties(self.device) if self.device.type == "cuda" else None
        concurrent = props.multi_processor_count * 2048 if props is not None else 1
        return max(1, min(self.num_vertices, -(-concurrent // batch)))

    def default_max_iter(self) -> int:
        """CG cap when none is given: generous for a graph Laplacian, whose CG needs O(diameter) steps."""
        return max(200, 20 * math.isqrt(self.num_vertices))

    def row_blocks(self, batch: int) -> int:
        """Row blocks per mesh of the CG launches for a batch of ``batch`` meshes (``kernels/cg.py``)."""
        return cg.row_blocks(self.num_vertices, self.threads(batch), self.rows_per_block)

    def buffers(self, batch: int, dtype: torch.dtype, max_iter: int) -> dict:
        """Work arrays for ``batch`` meshes of ``dtype`` and ``max_iter`` CG iterations, kept between calls."""
        key = (batch, dtype)
        w = self._buffers.get(key)
        if w is None or w["history"] < max_iter + 1:
            vec = wp.vec3d if dtype == torch.float64 else wp.vec3f
            mat = wp.mat33d if dtype == torch.float64 else wp.mat33f
            dev = _warp.device_of(torch.empty(0, device=self.device))
            shape = (batch, self.num_vertices)
            rows = max(max_iter + 1, w["history"] if w else 0)
            blocks = self.row_blocks(batch)
            w = {"history": rows, "covariances": None}  # only the unfused local step stores S
            w.update({k: wp.empty(shape, dtype=mat, device=dev) for k in ("rotations",)})
            w.update({k: wp.empty(shape, dtype=vec, device=dev) for k in ("rhs", "r", "z", "p", "q")})
            # Per-mesh totals of every iteration, and the two alternating slots of per-block partial sums.
            w.update({k: wp.empty((rows, batch), dtype=vec, device=dev) for k in ("rz", "rr")})
            w.update({k: wp.empty((2, batch, blocks), dtype=vec, device=dev) for k in ("rz_part", "rr_part", "pq_part")})
            w["bb_part"] = wp.empty((batch, blocks), dtype=vec, device=dev)
            w["bb"] = wp.empty(batch, dtype=vec, device=dev)
            self._buffers[key] = w
        return w

    def workspace(self, rest, guess, anchors, tol: float = 1e-6, max_iter: int | None = None) -> "ARAPWorkspace":
        """The state of one solve (checked inputs, the iterate, the Dirichlet split, buffers).

        ``rest``, ``guess``: ``(B, V, 3)`` float32/float64 on this solver's device; ``anchors`` ``(B, K)`` or
        ``(K,)``. The iterate starts as a copy of ``guess``; see :class:`ARAPWorkspace` for its steps.
        """
        rest, guess = self.check_points(rest, guess)
        if rest.ndim != 3:
            raise ValueError(f"rest/guess: expected a batch (B, V, 3), got {tuple(rest.shape)}")
        anchors = check_anchors(anchors, rest.shape[0], self.num_vertices, True)
        _, tol, max_iter = check_options(1, tol, max_iter)
        return ARAPWorkspace(self, rest, guess, anchors, tol, max_iter)

    def check_points(self, rest, guess):
        rest, guess = check_points(rest, guess, self.num_vertices)
        if rest.device != self.device:
            raise ValueError(f"rest/guess are on {rest.device}, this solver was built for {self.device}")
        return rest, guess

    def __call__(self, rest, guess, anchors, iterations: int = 1, tol: float = 1e-6, max_iter: int | None = None):
        """:meth:`solve`'s refined meshes, with a ``RuntimeWarning`` for systems that did not converge."""
        out, stats = self.solve(rest, guess, anchors, iterations, tol, max_iter)
        warn_unconverged(stats)
        return out

    def solve(self, rest, guess, anchors, iterations: int = 1, tol: float = 1e-6, max_iter: int | None = None):
        """``(y, stats)``: ``rest`` and ``guess`` ``(B, V, 3)`` or ``(V, 3)`` on this solver's device,
        ``anchors`` ``(K,)`` or ``(B, K)``, refined as :func:`~warpshape.arap.refine` does; ``y`` is shaped
        like ``guess``, ``stats`` the :class:`ARAPStats` (also kept as ``last_stats``). No warning."""
        rest, guess = self.check_points(rest, guess)
        batched = rest.ndim == 3
        r3 = rest if batched else rest[None]
        g3 = guess if batched else guess[None]
        anchors = check_anchors(anchors, r3.shape[0], self.num_vertices, batched)
        iterations, tol, max_iter = check_options(iterations, tol, max_iter)
        with torch.no_grad():
            # Checked above: the workspace itself, not workspace(), which would check everything again.
            work = ARAPWorkspace(self, r3, g3, anchors, tol, max_iter)
            out = work.solve(iterations)
        self.last_stats = work.stats
        return (out if batched else out[0]), work.stats


class ARAPWorkspace:
    """One batched solve of an :class:`ARAPSolver`: the steps of :meth:`solve`, callable one by one.

    ``solve(iterations)`` is, per ARAP iteration: :meth:`local_step` (rotations), :meth:`assemble_rhs`,
    then :meth:`cg_begin` and :meth:`cg_iteration` until :meth:`cg_done`, and :meth:`cg_finish`. Each
    step launches Warp kernels on the whole batch (on the CPU over ``torch.get_num_threads()``
    threads). ``y`` is the iterate ``(B, V, 3)``, updated in place; ``stats`` fills as it runs.

    The pseudo-anchors: a connected component that holds no anchor would leave its translation free
    (the Laplacian is singular there). One vertex of it is held at the guess while solving, then the
    component is translated so that its centroid is the guess's: the answer the NumPy reference gives
    too, reported as ``stats.unanchored_components``.
    """

    def __init__(self, solver: ARAPSolver, rest, guess, anchors: np.ndarray, tol: float, max_iter: int | None):
        self.solver = solver
        B, V = rest.shape[0], rest.shape[1]
        max_iter = solver.default_max_iter() if max_iter is None else max_iter
        self.batch, self.tol, self.max_iter = B, float(tol), int(max_iter)
        # ARAP commutes with scaling; a power of two scales exactly, and keeps float32 squares of far
        # too large (or small) coordinates from overflowing (underflowing) in S_i and its SVD.
        self.scale = power_of_two_scale(rest, guess)
        self.anchors = torch.as_tensor(anchors, device=guess.device)
        self.guess_in = guess.detach()
        if self.scale == 1.0:
            self.rest, self.guess = rest.detach().contiguous(), guess.detach()
            self.y = guess.detach().clone(memory_format=torch.contiguous_format)
        else:
            self.rest = (rest.detach() * self.scale).contiguous()
            self.guess = guess.detach() * self.scale
            self.y = self.guess.clone(memory_format=torch.contiguous_format)
        self.w = solver.buffers(B, self.y.dtype, self.max_iter)
        self.vec = wp.vec3d if self.y.dtype == torch.float64 else wp.vec3f
        self.scalar = wp.float64 if self.y.dtype == torch.float64 else wp.float32
        self.stream = _warp.stream_of(self.y)
        self.dev = _warp.device_of(self.y)
        self.cpu_threads = torch.get_num_threads()
        self.T = solver.threads(B)
        self.blocks = solver.row_blocks(B)
        idx = self.anchors
        comps = solver.components
        # Anchors on vertices no face uses hold nothing, so even a connected mesh can be unanchored.
        self.free = comps.unanchored(idx)
        if not bool(self.free.any()):
            self.free = None
        self.pinned = None if self.free is None else comps.pins(self.free, idx)  # (B, P) pseudo-anchors
        # Dirichlet split as 1/deg on free vertices and exactly 0 on (pseudo-)anchors (see kernels/cg.py).
        inv_diag = solver._inv_deg.to(self.y.dtype).expand(B, V).clone()
        inv_diag.scatter_(1, idx, 0.0)
        if self.pinned is not None:
            inv_diag.scatter_(1, self.pinned, 0.0)
        self.inv_diag = _warp.to_warp(inv_diag)
        self.x_w = _warp.to_warp(self.rest, dtype=self.vec)
        self.y_w = _warp.to_warp(self.y, dtype=self.vec)
        self.tol2 = self.scalar(self.tol * self.tol)
        unanchored = np.zeros(B, dtype=np.int64) if self.free is None else self.free.sum(1).cpu().numpy()
        self.stats = ARAPStats(np.zeros((0, B, 3), dtype=np.int64), np.zeros((0, B, 3)), self.tol, self.max_iter,
                               unanchored_components=unanchored.astype(np.int64))
        self._clock = time.perf_counter()
        self._bb = None

    # -- helpers -------------------------------------------------------------------------------------
    def _launch(self, kernel, dim, inputs, outputs, thread_work: int = 1) -> None:
        launch(kernel, dim, inputs, outputs, device=self.dev, stream=self.stream, threads=self.cpu_threads,
               thread_work=thread_work)

    def _phase(self, name: str) -> None:
        """Close a timed phase when the solver profiles (one device synchronisation)."""
        if self.solver.profile:
            wp.synchronize_device(self.dev)
            now = time.perf_counter()
            self.stats.phases[name] = self.stats.phases.get(name, 0.0) + now - self._clock
            self._clock = now

    # -- steps ---------------------------------------------------------------------------------------
    def covariances(self) -> None:
        """Edge covariances ``S_i`` of every cell into ``w["covariances"]`` (the unfused local step)."""
        s, w = self.solver, self.w
        if w["covariances"] is None:
            w["covariances"] = wp.empty_like(w["rotations"])
        self._launch(accumulate_covariances, self.batch * s.num_vertices,
                     [START, self.x_w, self.y_w, s.indptr, s.indices], [w["covariances"]], 8)
        self._phase("covariances")

    def rotations(self) -> None:
        """Rotations ``R_i`` from the stored covariances (after :meth:`covariances`)."""
        w = self.w
        self._launch(fit_rotations, self.batch * self.solver.num_vertices, [START, w["covariances"]],
                     [w["rotations"]], 64)
        self._phase("svd rotations")

    def local_step(self) -> None:
        """Best rotation ``R_i`` of every cell of every mesh into ``w["rotations"]``: one fused kernel, or
        :meth:`covariances` then :meth:`rotations` when the solver was built with ``fused_local_step=False``."""
        s = self.solver
        if not s.fused_local_step:
            self.covariances()
            self.rotations()
            return
        self._launch(fit_rotations_fused, self.batch * s.num_vertices,
                     [START, self.x_w, self.y_w, s.indptr, s.indices], [self.w["rotations"]], 64)
        self._phase("local step (S and R, fused)")

    def assemble_rhs(self) -> None:
        """The global step's right-hand side ``sum_j 1/2 (R_i + R_j)(x_i - x_j)`` into ``w["rhs"]``."""
        s, w = self.solver, self.w
        self._launch(assemble_rhs, self.batch * s.num_vertices, [START, self.x_w, w["rotations"], s.indptr, s.indices],
                     [w["rhs"]], 8)
        self._phase("rhs")

    def cg_begin(self) -> None:
        """Clear the partial sums; residual of the warm start ``y``; iteration 0 is next."""
        s, w = self.solver, self.w
        for a in (w["rz_part"], w["rr_part"], w["pq_part"], w["bb_part"]):
            a.zero_()
        self._launch(cg.cg_initial_residual, self._cg_dims,
                     [START, self.y_w, w["rhs"], self.inv_diag, s.indptr, s.indices, self.T],
                     [w["r"], w["z"], w["p"], w["q"], w["rz_part"], w["rr_part"], w["bb_part"]], self._sweep)
        self._bb = None
        self._phase("cg: initial residual")

    @property
    def _cg_dims(self) -> tuple[int, int]:
        return (self.blocks * self.batch, self.T)  # cells (row block, mesh) x threads per cell

    @property
    def _sweep(self) -> int:
        return max(1, -(-self.solver.num_vertices // (self.blocks * self.T)))  # vertices one CG kernel thread visits

    def _bb_host(self) -> np.ndarray:
        """``(B, 3)`` float64 ``||f||^2`` of every system, read from the device once per solve."""
        if self._bb is None:
            self._bb = cg.host_block_total(self.w["bb_part"].numpy()).astype(np.float64)
        return self._bb

    def _rr_host(self, k: int) -> np.ndarray:
        """``(B, 3)`` ``||r||^2`` of every system at iteration ``k`` (the next one to run), from its partial
        sums, as the kernels of iteration ``k`` will total them."""
        return cg.host_block_total(self.w["rr_part"].numpy()[k % 2])

    def cg_done(self, k: int) -> bool:
        """Whether every system met the tolerance at iteration ``k`` (reads the residuals on the host)."""
        done = bool(np.all(self._rr_host(k) <= float(self.tol2) * self._bb_host()))
        self._phase("cg: convergence checks (host)")
        return done

    def cg_iteration(self, k: int) -> None:
        """CG iteration ``k`` of every system still active, in two launches (see ``kernels/cg.py``)."""
        w, dims = self.w, self._cg_dims
        parts = [w["rz_part"], w["rr_part"], w["pq_part"]]
        # p = z + beta p, q = L_ff p, p . q
        self._launch(cg.cg_direction_matvec, dims,
                     [START, w["z"], self.inv_diag, *self.solver.ell, w["bb_part"], self.tol2, k, self.T],
                     [w["p"], w["q"], *parts, w["rz"], w["rr"], w["bb"]], self._sweep)
        self._phase("cg: direction + matvec")
        # x += alpha p, r -= alpha q, z = r / deg, r . z, r . r
        self._launch(cg.cg_update, dims,
                     [START, w["p"], w["q"], self.inv_diag, w["rz"], w["rr"], w["bb"], self.tol2, k, self.T],
                     [self.y_w, w["r"], w["z"], *parts], self._sweep)
        self._phase("cg: update")

    def cg_finish(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(B, 3)`` iterations and relative residuals of every system after ``k`` iterations.

        A system's count is the first iteration at which it met the tolerance (it took no steps after);
        a mesh whose iterate is not finite (float32 overflow, say) gets residual ``inf``, never converged.
        """
        hist = np.concatenate([self.w["rr"].numpy()[:k], self._rr_host(k)[None]])  # (k + 1, B, 3)
        return cg_report(hist, self._bb_host(), float(self.tol2), self.y)

    def solve(self, iterations: int = 1) -> torch.Tensor:
        """Run ``iterations`` ARAP iterations on the whole batch; returns the iterate ``y (B, V, 3)``."""
        start = time.perf_counter()
        its, res = [], []
        with wp.ScopedStream(self.stream):  # memsets and host reads too follow torch's stream (no-op on CPU)
            for _ in range(iterations):
                self.local_step()
                self.assemble_rhs()
                self.cg_begin()
                k = 0
                while k < self.max_iter and not (k % self.solver.check_every == 0 and self.cg_done(k)):
                    self.cg_iteration(k)
                    k += 1
                i, r = self.cg_finish(k)
                its.append(i)
                res.append(r)
        if self.free is not None:
            self.solver.components.recentre(self.y, self.guess, self.free)
        if self.scale != 1.0:
            self.y /= self.scale
            # Scaling by 2^-e and back is exact but for values it makes subnormal: copy the anchors.
            idx = self.anchors[..., None].expand(-1, -1, 3)
            self.y.scatter_(1, idx, torch.gather(self.guess_in, 1, idx))
        self.stats.cg_iterations = np.stack(its)
        self.stats.residuals = np.stack(res)
        self.stats.seconds = time.perf_counter() - start
        return self.y

