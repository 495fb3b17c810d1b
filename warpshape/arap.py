"""As-rigid-as-possible refinement of a batch of meshes (paper Eq. 5-7), without gradient.

The self-consistency loss of the paper decodes a proxy mesh (x3's shape in x2's pose) and then makes
it "as rigid as possible" with respect to x3 before encoding it again. With rest mesh ``X``, initial
guess ``Y``, uniform weights ``w_ij = 1`` and the one-ring ``N(i)``, one ARAP iteration is:

* local step: ``S_i = sum_{j in N(i)} (x_j - x_i)(y_j - y_i)^T = U diag(sigma) V^T`` and
  ``R_i = V U^T``, with ``U``'s column of the smallest singular value negated where ``det R_i < 0``;
* global step: for every free vertex ``sum_j (y'_i - y'_j) = sum_j 1/2 (R_i + R_j)(x_i - x_j)``, the
  anchors held at their positions in ``Y`` (Dirichlet values). Its matrix is the uniform graph
  Laplacian restricted to the free vertices, symmetric positive definite.

Three backends with one signature: ``"warp"`` (:class:`ARAPSolver`: Warp kernels, the global step by a
batched Jacobi-preconditioned conjugate gradient warm-started from the current iterate), ``"torch"``
(the same algorithm in plain torch ops, :class:`warpshape.torch_arap.TorchARAP`: the pure-torch peer
the kernels are timed against) and ``"numpy"`` (a reference in NumPy/SciPy with a sparse LU
factorisation, written independently of the kernels, for checking the Warp path).

Vertices no face uses have no one-ring; every backend keeps them at the guess, like anchors.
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

__all__ = ["arap", "arap_energy", "ARAPSolver", "ARAPStats", "ARAPWorkspace", "reference_operators",
           "reference_rotations", "reference_rhs"]

BACKENDS = ("warp", "numpy", "torch")


@dataclass
class ARAPStats:
    """What the global steps of one :func:`arap` call did, for logging.

    Attributes:
        cg_iterations: ``(iterations, B, 3)`` int64 conjugate-gradient iterations of every system
            (ARAP iteration, mesh, coordinate); 0 for the direct ``"numpy"`` backend.
        residuals: ``(iterations, B, 3)`` float64 final relative residuals ``||f - L_ff y_f|| / ||f||``
            (for ``"warp"`` and ``"torch"`` the CG's recursive residual, for ``"numpy"`` recomputed from the
            solution).
            A mesh whose result is not finite (float32 overflow, say) has ``inf``: never converged.
        tol: the requested relative tolerance.
        max_iter: the CG iteration cap used (``None`` for ``"numpy"``).
        seconds: wall time of the call.
        phases: seconds per phase when the solver was asked to profile, else empty.
        unanchored_components: ``(B,)`` int64 connected components of each mesh that held no anchor; each
            was solved with its lowest vertex held, then translated so its centroid is the guess's.
    """

    cg_iterations: np.ndarray
    residuals: np.ndarray
    tol: float
    max_iter: int | None
    seconds: float = 0.0
    phases: dict = field(default_factory=dict)
    unanchored_components: np.ndarray | None = None

    @property
    def converged(self) -> bool:
        """Every system met ``tol`` and every result is finite."""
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
        _warp.init()  # before the kernel modules are imported, so Warp starts quietly
        import warpshape.kernels.arap  # noqa: F401
        import warpshape.kernels.cg  # noqa: F401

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
        from warpshape.kernels.cg import ELL_WIDTH, ell_adjacency

        # The CG's gather runs on a fixed-width copy of the one-ring (kernels/cg.py explains why).
        self._ell_t = [torch.as_tensor(a, device=self.device)
                       for a in ell_adjacency(t.adj_indptr, t.adj_indices, int(ELL_WIDTH))]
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
        from warpshape.kernels.cg import row_blocks

        return row_blocks(self.num_vertices, self.threads(batch), self.rows_per_block)

    def buffers(self, batch: int, dtype: torch.dtype, max_iter: int) -> dict:
        """Work arrays for ``batch`` meshes of ``dtype`` and ``max_iter`` CG iterations, kept between calls."""
        key = (batch, dtype)
        w = self._buffers.get(key)
        if w is None or w["history"] < max_iter + 1:
            import warp as wp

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
        rest, guess = self._check_points(rest, guess)
        if rest.ndim != 3:
            raise ValueError(f"rest/guess: expected a batch (B, V, 3), got {tuple(rest.shape)}")
        anchors = _check_anchors(anchors, rest.shape[0], self.num_vertices, True)
        _, tol, max_iter = _check_options(1, tol, max_iter)
        return ARAPWorkspace(self, rest, guess, anchors, tol, max_iter)

    def _check_points(self, rest, guess):
        rest, guess = _check_points(rest, guess, self.num_vertices)
        if rest.device != self.device:
            raise ValueError(f"rest/guess are on {rest.device}, this solver was built for {self.device}")
        return rest, guess

    def __call__(self, rest, guess, anchors, iterations: int = 1, tol: float = 1e-6, max_iter: int | None = None):
        rest, guess = self._check_points(rest, guess)
        batched = rest.ndim == 3
        r3 = rest if batched else rest[None]
        g3 = guess if batched else guess[None]
        anchors = _check_anchors(anchors, r3.shape[0], self.num_vertices, batched)
        iterations, tol, max_iter = _check_options(iterations, tol, max_iter)
        with torch.no_grad():
            # Checked above: the workspace itself, not workspace(), which would check everything again.
            work = ARAPWorkspace(self, r3, g3, anchors, tol, max_iter)
            out = work.solve(iterations)
        self.last_stats = work.stats
        _warn_unconverged(self.last_stats)
        return out if batched else out[0]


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
        import warp as wp

        self.solver = solver
        B, V = rest.shape[0], rest.shape[1]
        max_iter = solver.default_max_iter() if max_iter is None else max_iter
        self.batch, self.tol, self.max_iter = B, float(tol), int(max_iter)
        # ARAP commutes with scaling; a power of two scales exactly, and keeps float32 squares of far
        # too large (or small) coordinates from overflowing (underflowing) in S_i and its SVD.
        self.scale = _power_of_two_scale(rest, guess)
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
        from warpshape.kernels.launch import launch

        launch(kernel, dim, inputs, outputs, device=self.dev, stream=self.stream, threads=self.cpu_threads,
               thread_work=thread_work)

    def _phase(self, name: str) -> None:
        """Close a timed phase when the solver profiles (one device synchronisation)."""
        if self.solver.profile:
            import warp as wp

            wp.synchronize_device(self.dev)
            now = time.perf_counter()
            self.stats.phases[name] = self.stats.phases.get(name, 0.0) + now - self._clock
            self._clock = now

    # -- steps ---------------------------------------------------------------------------------------
    def covariances(self) -> None:
        """Edge covariances ``S_i`` of every cell into ``w["covariances"]`` (the unfused local step)."""
        from warpshape.kernels import arap as K
        from warpshape.kernels.launch import START

        s, w = self.solver, self.w
        if w["covariances"] is None:
            import warp as wp

            w["covariances"] = wp.empty_like(w["rotations"])
        self._launch(K.accumulate_covariances, self.batch * s.num_vertices,
                     [START, self.x_w, self.y_w, s.indptr, s.indices], [w["covariances"]], 8)
        self._phase("covariances")

    def rotations(self) -> None:
        """Rotations ``R_i`` from the stored covariances (after :meth:`covariances`)."""
        from warpshape.kernels import arap as K
        from warpshape.kernels.launch import START

        w = self.w
        self._launch(K.fit_rotations, self.batch * self.solver.num_vertices, [START, w["covariances"]],
                     [w["rotations"]], 64)
        self._phase("svd rotations")

    def local_step(self) -> None:
        """Best rotation ``R_i`` of every cell of every mesh into ``w["rotations"]``: one fused kernel, or
        :meth:`covariances` then :meth:`rotations` when the solver was built with ``fused_local_step=False``."""
        from warpshape.kernels import arap as K
        from warpshape.kernels.launch import START

        s = self.solver
        if not s.fused_local_step:
            self.covariances()
            self.rotations()
            return
        self._launch(K.fit_rotations_fused, self.batch * s.num_vertices,
                     [START, self.x_w, self.y_w, s.indptr, s.indices], [self.w["rotations"]], 64)
        self._phase("local step (S and R, fused)")

    def assemble_rhs(self) -> None:
        """The global step's right-hand side ``sum_j 1/2 (R_i + R_j)(x_i - x_j)`` into ``w["rhs"]``."""
        from warpshape.kernels import arap as K
        from warpshape.kernels.launch import START

        s, w = self.solver, self.w
        self._launch(K.assemble_rhs, self.batch * s.num_vertices, [START, self.x_w, w["rotations"], s.indptr, s.indices],
                     [w["rhs"]], 8)
        self._phase("rhs")

    def cg_begin(self) -> None:
        """Clear the partial sums; residual of the warm start ``y``; iteration 0 is next."""
        from warpshape.kernels import cg as C
        from warpshape.kernels.launch import START

        s, w = self.solver, self.w
        for a in (w["rz_part"], w["rr_part"], w["pq_part"], w["bb_part"]):
            a.zero_()
        self._launch(C.cg_initial_residual, self._cg_dims,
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
            from warpshape.kernels.cg import host_block_total

            self._bb = host_block_total(self.w["bb_part"].numpy()).astype(np.float64)
        return self._bb

    def _rr_host(self, k: int) -> np.ndarray:
        """``(B, 3)`` ``||r||^2`` of every system at iteration ``k`` (the next one to run), from its partial
        sums, as the kernels of iteration ``k`` will total them."""
        from warpshape.kernels.cg import host_block_total

        return host_block_total(self.w["rr_part"].numpy()[k % 2])

    def cg_done(self, k: int) -> bool:
        """Whether every system met the tolerance at iteration ``k`` (reads the residuals on the host)."""
        done = bool(np.all(self._rr_host(k) <= float(self.tol2) * self._bb_host()))
        self._phase("cg: convergence checks (host)")
        return done

    def cg_iteration(self, k: int) -> None:
        """CG iteration ``k`` of every system still active, in two launches (see ``kernels/cg.py``)."""
        from warpshape.kernels import cg as C
        from warpshape.kernels.launch import START

        w, dims = self.w, self._cg_dims
        parts = [w["rz_part"], w["rr_part"], w["pq_part"]]
        # p = z + beta p, q = L_ff p, p . q
        self._launch(C.cg_direction_matvec, dims,
                     [START, w["z"], self.inv_diag, *self.solver.ell, w["bb_part"], self.tol2, k, self.T],
                     [w["p"], w["q"], *parts, w["rz"], w["rr"], w["bb"]], self._sweep)
        self._phase("cg: direction + matvec")
        # x += alpha p, r -= alpha q, z = r / deg, r . z, r . r
        self._launch(C.cg_update, dims,
                     [START, w["p"], w["q"], self.inv_diag, w["rz"], w["rr"], w["bb"], self.tol2, k, self.T],
                     [self.y_w, w["r"], w["z"], *parts], self._sweep)
        self._phase("cg: update")

    def cg_finish(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(B, 3)`` iterations and relative residuals of every system after ``k`` iterations.

        A system's count is the first iteration at which it met the tolerance (it took no steps after);
        a mesh whose iterate is not finite (float32 overflow, say) gets residual ``inf``, never converged.
        """
        hist = np.concatenate([self.w["rr"].numpy()[:k], self._rr_host(k)[None]])  # (k + 1, B, 3)
        return _cg_report(hist, self._bb_host(), float(self.tol2), self.y)

    def solve(self, iterations: int = 1) -> torch.Tensor:
        """Run ``iterations`` ARAP iterations on the whole batch; returns the iterate ``y (B, V, 3)``."""
        start = time.perf_counter()
        its, res = [], []
        import warp as wp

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


def _cg_report(hist, bb, tol2: float, y: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """``(B, 3)`` int64 iterations and float64 relative residuals of every CG system, from its history.

    Args:
        hist: ``(k + 1, B, 3)`` ``||r||^2`` of every system after each of ``k`` iterations (row 0: start).
        bb: ``(B, 3)`` ``||f||^2`` of every system; tol2: the squared relative tolerance the CG used.
        y: ``(B, V, 3)`` the iterate; a mesh whose iterate is not finite (float32 overflow, say) gets
            residual ``inf``, never converged.

    A system's count is the first iteration at which it met the tolerance (it took no steps after), else
    ``k``; its residual is the one at that iteration. Shared by the Warp and torch CG backends.
    """
    hist = np.asarray(hist, dtype=np.float64)
    bb = np.asarray(bb, dtype=np.float64)
    k = hist.shape[0] - 1
    done = hist <= tol2 * bb[None]
    its = np.where(done.any(0), done.argmax(0), k)
    final = np.take_along_axis(hist, its[None], 0)[0]
    rel = np.sqrt(np.divide(final, bb, out=np.zeros_like(final), where=bb > 0))
    finite = torch.isfinite(y).flatten(1).all(1).cpu().numpy()
    rel[~(finite & np.isfinite(rel).all(1))] = np.inf
    return its.astype(np.int64), rel


def _power_of_two_scale(rest: torch.Tensor, guess: torch.Tensor) -> float:
    """``2^-e`` that brings the largest coordinate near 1 where it lies outside ``[2^-16, 2^16]``, else 1.

    ``e`` is clamped so that the scale itself is a normal number of the tensors' dtype.
    """
    m = float(torch.maximum(rest.abs().max(), guess.abs().max()))
    if m == 0.0 or 2.0**-16 <= m <= 2.0**16:
        return 1.0
    limit = 120 if rest.dtype == torch.float32 else 1000
    e = min(max(math.frexp(m)[1], -limit), limit)
    return math.ldexp(1.0, -e)


class Components:
    """Connected components of a topology, for the pseudo-anchors of :class:`ARAPWorkspace`.

    Attributes:
        labels: ``(V,)`` int64 component of every vertex; ``0 .. count - 1`` for the components with
            faces, ``count`` for vertices no face uses (they stay at the guess and are never pinned).
        count: number of components with at least one face.
        first: ``(count,)`` int64 the lowest vertex of each component (the one pinned when unanchored).
        sizes: ``(count,)`` int64 vertices per component.
    """

    def __init__(self, template: Template, device):
        from scipy.sparse.csgraph import connected_components

        V = template.num_vertices
        _, raw = connected_components(template.adjacency(), directed=False)
        used = template.degrees > 0
        kept, labels = np.unique(raw[used], return_inverse=True)
        self.count = len(kept)
        full = np.full(V, self.count, dtype=np.int64)
        full[used] = labels
        first = np.full(self.count, V, dtype=np.int64)
        np.minimum.at(first, labels, np.nonzero(used)[0])
        self.labels = torch.as_tensor(full, device=device)
        self.first = torch.as_tensor(first, device=device)
        self.sizes = torch.as_tensor(np.bincount(labels, minlength=self.count), device=device)

    def unanchored(self, anchors: torch.Tensor) -> torch.Tensor:
        """``(B, count)`` bool: the components that hold no anchor of each sample ``anchors (B, K)``."""
        hit = torch.zeros(anchors.shape[0], self.count + 1, dtype=torch.bool, device=anchors.device)
        hit.scatter_(1, self.labels[anchors], True)
        return ~hit[:, : self.count]

    def pins(self, free: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """``(B, P)`` the first vertex of every unanchored component (``free (B, count)``), per sample;
        samples with fewer repeat their first anchor, which is held already."""
        P = int(free.sum(1).max())
        pins = anchors[:, :1].expand(-1, P).clone()
        for b in torch.nonzero(free.any(1)).flatten().tolist():
            reps = self.first[free[b]]
            pins[b, : len(reps)] = reps
        return pins

    def recentre(self, y: torch.Tensor, guess: torch.Tensor, free: torch.Tensor) -> None:
        """Translate every unanchored component of ``y (B, V, 3)`` in place so that its centroid is the
        one of ``guess``; ``free (B, count)`` from :meth:`unanchored`."""
        B = y.shape[0]
        lab = self.labels.expand(B, -1)[..., None].expand(-1, -1, 3)  # (B, V, 3)
        sums = torch.zeros(B, self.count + 1, 3, dtype=torch.float64, device=y.device)
        sums.scatter_add_(1, lab, (guess - y).to(torch.float64))
        shift = sums[:, : self.count] / self.sizes[None, :, None]
        shift = torch.where(free[..., None], shift, torch.zeros_like(shift))
        shift = torch.cat([shift, shift.new_zeros(B, 1, 3)], 1)  # isolated vertices: no shift
        y += torch.gather(shift, 1, lab).to(y.dtype)


def _check_options(iterations, tol, max_iter):
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations: expected a positive integer, got {iterations}")
    if not (math.isfinite(tol) and tol > 0):
        raise ValueError(f"tol: expected a positive relative tolerance, got {tol}")
    if max_iter is not None and (int(max_iter) != max_iter or max_iter < 1):
        raise ValueError(f"max_iter: expected a positive integer or None, got {max_iter}")
    return int(iterations), float(tol), None if max_iter is None else int(max_iter)


def _warn_unconverged(stats: ARAPStats) -> None:
    bad = ~(stats.residuals <= stats.tol)
    if np.isinf(stats.residuals).any():
        meshes = np.nonzero(np.isinf(stats.residuals).any(axis=(0, 2)))[0]
        warnings.warn(
            f"ARAP: the result of {len(meshes)} mesh(es) (first: {int(meshes[0])}) is not finite: the "
            "coordinates overflow the floating-point type; pass float64 or rescale the meshes",
            RuntimeWarning,
            stacklevel=3,
        )
    elif bad.any():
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
def reference_operators(faces: np.ndarray, num_vertices: int):
    """Adjacency ``A`` (V, V) 0/1 CSR, directed edges ``(src, dst)`` and the scatter ``M`` (V, E): src.

    Built from the faces here rather than taken from :class:`~warpshape.mesh.Template`, which the Warp
    backend uses: the reference shares no code with what it checks.
    """
    import scipy.sparse as sp

    f = faces
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    adj = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(num_vertices, num_vertices)).tocsr()
    adj.data[:] = 1.0  # an edge shared by two faces is one edge
    src, dst = adj.nonzero()
    scatter = sp.csr_matrix((np.ones(len(src)), (src, np.arange(len(src)))), shape=(num_vertices, len(src)))
    return adj, src, dst, scatter


def reference_rotations(x: np.ndarray, y: np.ndarray, src, dst, scatter) -> np.ndarray:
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


def reference_rhs(x: np.ndarray, rot: np.ndarray, src, dst, scatter) -> np.ndarray:
    """``(V, 3)`` b_i = sum_j 1/2 (R_i + R_j)(x_i - x_j)."""
    e = np.einsum("eab,eb->ea", rot[src] + rot[dst], x[src] - x[dst]) * 0.5
    return np.asarray(scatter @ e)


def _arap_numpy(rest, guess, faces, anchors, iterations, tol) -> tuple[torch.Tensor, ARAPStats]:
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    from scipy.sparse.linalg import factorized

    start = time.perf_counter()
    batched = rest.ndim == 3
    x_all = (rest if batched else rest[None]).detach().cpu().numpy().astype(np.float64)
    y_all = (guess if batched else guess[None]).detach().cpu().numpy().astype(np.float64)
    B, V = x_all.shape[:2]
    adj, src, dst, scatter = reference_operators(faces, V)
    deg = np.asarray(adj.sum(axis=1)).ravel()
    lap = (sp.diags(deg) - adj).tocsr()
    _, comp = connected_components(adj, directed=False)
    out = y_all.copy()
    res = np.zeros((iterations, B, 3))
    unanchored = np.zeros(B, dtype=np.int64)
    solvers: dict = {}  # one factorisation per distinct anchor set
    for b in range(B):
        fixed = np.zeros(V, dtype=bool)
        fixed[anchors[b]] = True
        fixed |= deg == 0
        # A component without an anchor has a free translation: hold its lowest vertex while solving,
        # then move the component so that its centroid is the guess's.
        loose = np.setdiff1d(np.unique(comp[deg > 0]), comp[anchors[b]])
        unanchored[b] = len(loose)
        members = [np.nonzero(comp == c)[0] for c in loose]
        for m in members:
            fixed[m[0]] = True
        free = np.nonzero(~fixed)[0]
        key = fixed.tobytes()
        if key not in solvers:
            l_ff = lap[free][:, free].tocsc()
            solvers[key] = (factorized(l_ff), l_ff, adj[free][:, np.nonzero(fixed)[0]])
        solve, l_ff, a_fd = solvers[key]
        y = out[b]
        for it in range(iterations):
            rot = reference_rotations(x_all[b], y, src, dst, scatter)
            f = reference_rhs(x_all[b], rot, src, dst, scatter)[free] + a_fd @ y[fixed]  # (n_free, 3)
            sol = np.stack([solve(f[:, c]) for c in range(3)], axis=1)
            y = y.copy()
            y[free] = sol
            fn = np.linalg.norm(f, axis=0)
            rn = np.linalg.norm(f - l_ff @ sol, axis=0)
            res[it, b] = np.divide(rn, fn, out=np.zeros(3), where=fn > 0)
        for m in members:
            y[m] += (y_all[b, m] - y[m]).mean(axis=0)
        out[b] = y
    result = torch.from_numpy(out if batched else out[0]).to(device=guess.device, dtype=guess.dtype)
    # The float64 solution rounded to float32 would move anchors by nothing, but copy them bit-exactly.
    g = guess.detach() if batched else guess.detach()[None]
    r3 = result if batched else result[None]
    idx = torch.as_tensor(anchors, device=guess.device)
    r3.scatter_(1, idx[..., None].expand(-1, -1, 3), torch.gather(g, 1, idx[..., None].expand(-1, -1, 3)))
    finite = torch.isfinite(r3).flatten(1).all(1).cpu().numpy()
    res[:, ~finite] = np.inf
    stats = ARAPStats(np.zeros((iterations, B, 3), dtype=np.int64), res, float(tol), None,
                      time.perf_counter() - start, unanchored_components=unanchored)
    return result, stats


# --------------------------------------------------------------------------------------------------
# public entry points
# --------------------------------------------------------------------------------------------------
_SOLVERS: dict = {}


def _solver_for(faces: np.ndarray, num_vertices: int, device, backend: str = "warp"):
    """The solver of a backend (``"warp"``: :class:`ARAPSolver`, ``"torch"``:
    :class:`~warpshape.torch_arap.TorchARAP`) for a topology and device, kept between calls (eight at most)."""
    key = (backend, Template.from_faces(faces, num_vertices).key, str(device))
    solver = _SOLVERS.get(key)
    if solver is None:
        if len(_SOLVERS) >= 8:
            _SOLVERS.pop(next(iter(_SOLVERS)))
        if backend == "torch":
            from .torch_arap import TorchARAP as cls
        else:
            cls = ARAPSolver
        solver = _SOLVERS[key] = cls(faces, num_vertices, device)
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
        backend: ``"warp"`` (Warp kernels + conjugate gradient, on the tensors' device), ``"torch"`` (the
            same Jacobi-preconditioned CG in plain torch ops, :class:`~warpshape.torch_arap.TorchARAP`, on
            the tensors' device: no Warp kernel) or ``"numpy"`` (NumPy/SciPy reference with a sparse LU
            factorisation, on the CPU).
        tol: relative residual ``||f - L_ff y_f|| / ||f||`` at which each CG system (mesh x coordinate)
            stops (``"warp"`` and ``"torch"`` alike). Ignored by ``"numpy"``, which solves directly.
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
    if backend == "torch":
        r3, g3 = (rest, guess) if batched else (rest[None], guess[None])
        out, stats = _solver_for(f, v, rest.device, "torch").solve(
            r3, g3, torch.as_tensor(a, device=rest.device), iterations, tol, max_iter)
        out = out if batched else out[0]
    else:
        with torch.no_grad():
            out, stats = _arap_numpy(rest, guess, f, a, iterations, tol)
    _warn_unconverged(stats)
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
    _, src, dst, scatter = reference_operators(f, x.shape[1])
    out = []
    for xb, yb in zip(x, y):
        rot = reference_rotations(xb, yb, src, dst, scatter)
        d = (yb[src] - yb[dst]) - np.einsum("eab,eb->ea", rot[src], xb[src] - xb[dst])
        out.append(float((d * d).sum()))
    e = torch.tensor(out, dtype=torch.float64)
    return e if batched else e[0]
