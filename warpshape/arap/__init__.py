"""As-rigid-as-possible refinement of a batch of meshes (paper Eq. 5-7), without gradient.

The self-consistency loss of the paper decodes a proxy mesh (x3's shape in x2's pose) and then makes
it "as rigid as possible" with respect to x3 before encoding it again. With rest mesh ``X``, initial
guess ``Y``, uniform weights ``w_ij = 1`` and the one-ring ``N(i)``, one ARAP iteration is:

* local step: ``S_i = sum_{j in N(i)} (x_j - x_i)(y_j - y_i)^T = U diag(sigma) V^T`` and
  ``R_i = V U^T``, with ``U``'s column of the smallest singular value negated where ``det R_i < 0``;
* global step: for every free vertex ``sum_j (y'_i - y'_j) = sum_j 1/2 (R_i + R_j)(x_i - x_j)``, the
  anchors held at their positions in ``Y`` (Dirichlet values). Its matrix is the uniform graph
  Laplacian restricted to the free vertices, symmetric positive definite.

:func:`refine` is the one entry point: any backend, one result (:class:`ARAPResult`: the refined
meshes and the :class:`ARAPStats` of their global steps); :func:`arap` returns its meshes alone.
Three backends with one signature, :func:`refine`'s ``backend``, each in its own module:

* ``"warp"``, :mod:`.warp_backend` (:class:`ARAPSolver`): Warp kernels, the global step by a batched
  Jacobi-preconditioned conjugate gradient warm-started from the current iterate;
* ``"torch"``, :mod:`.torch_backend` (:class:`TorchARAP`): the same algorithm in plain torch ops, the
  pure-torch peer the kernels are timed against;
* ``"numpy"``, :mod:`.reference`: NumPy/SciPy with a sparse LU factorisation, written independently of
  the kernels, for checking the other two (and :func:`arap_energy`).

What they share (:class:`ARAPResult`, :class:`ARAPStats`, the input checks, the CG report) is in
:mod:`.common`, the components without an anchor in :mod:`.components`; no backend imports another.
Vertices no face uses have no one-ring; every backend keeps them at the guess, like anchors.
"""

from __future__ import annotations

import numpy as np
import torch

from ..checks import check_faces
from ..mesh import Template
from .common import ARAPResult, ARAPStats, check_anchors, check_options, check_points, warn_unconverged
from .components import Components
from .reference import arap_energy, arap_reference, reference_operators, reference_rhs, reference_rotations
from .torch_backend import TorchARAP, rotations_from_svd
from .warp_backend import ARAPSolver, ARAPWorkspace

__all__ = ["arap", "arap_energy", "refine", "ARAPResult", "ARAPSolver", "ARAPStats", "ARAPWorkspace", "TorchARAP",
           "Components", "solver_for", "reference_operators", "reference_rotations", "reference_rhs",
           "rotations_from_svd", "BACKENDS"]

BACKENDS = ("warp", "numpy", "torch")

_SOLVERS: dict = {}


def solver_for(faces: np.ndarray, num_vertices: int, device, backend: str = "warp"):
    """The solver of a backend (``"warp"``: :class:`ARAPSolver`, ``"torch"``: :class:`TorchARAP`) for a
    topology (``faces (F, 3)`` int64, ``num_vertices``) and a torch device, kept between calls (eight at
    most)."""
    key = (backend, Template.from_faces(faces, num_vertices).key, str(device))
    solver = _SOLVERS.get(key)
    if solver is None:
        if len(_SOLVERS) >= 8:
            _SOLVERS.pop(next(iter(_SOLVERS)))
        cls = TorchARAP if backend == "torch" else ARAPSolver
        solver = _SOLVERS[key] = cls(faces, num_vertices, device)
    return solver


def refine(rest, guess, faces, anchors, iterations: int = 1, backend: str = "warp", tol: float = 1e-6,
           max_iter: int | None = None) -> ARAPResult:
    """Make ``guess`` as rigid as possible with respect to ``rest``, anchors held at the guess: the
    refined meshes and the statistics of their global steps, from any backend.

    Args:
        rest: ``(B, V, 3)`` or ``(V, 3)`` float32/float64 tensor, the mesh(es) whose local shape is kept
            (paper: x3), any length unit.
        guess: same shape, dtype and device: the initial guess (paper: the decoded proxy); it gives the
            anchors' positions and warm-starts the solver.
        faces: ``(F, 3)`` integer tensor or array of the shared topology; every index ``< V``.
        anchors: ``(K,)`` vertex indices shared by the batch, or ``(B, K)`` one set per sample; ``K >= 1``,
            no index twice in a set.
        iterations: ARAP iterations (local + global step); the paper uses 1 per training step.
        backend: ``"warp"`` (Warp kernels + conjugate gradient, on the tensors' device, by the
            :class:`ARAPSolver` of the topology, kept between calls), ``"torch"`` (the same
            Jacobi-preconditioned CG in plain torch ops, :class:`TorchARAP`, on the tensors' device: no
            Warp kernel) or ``"numpy"`` (NumPy/SciPy reference with a sparse LU factorisation, on the CPU).
        tol: relative residual ``||f - L_ff y_f|| / ||f||`` at which each CG system (mesh x coordinate)
            stops (``"warp"`` and ``"torch"`` alike). Ignored by ``"numpy"``, which solves directly.
        max_iter: CG iteration cap per global step; default ``max(200, 20 sqrt(V))``. Systems still above
            ``tol`` at the cap are reported with a ``RuntimeWarning``.

    Returns:
        An :class:`ARAPResult`: ``vertices``, a new tensor shaped, typed and placed like ``guess``, equal to
        it at the anchors (bit-exactly), no gradient; ``stats``, the :class:`ARAPStats` of the call (CG
        iterations and residuals: ``result.cg_iterations``, ``result.residuals``).

    Raises:
        ValueError: naming the problem, for mismatched shapes/dtypes/devices, ``V`` smaller than the faces
            need, anchors out of range, repeated, non-integer or empty, NaN/inf coordinates, an unknown
            backend or bad options.
    """
    result = _refine(rest, guess, faces, anchors, iterations, backend, tol, max_iter)
    warn_unconverged(result.stats)  # pointing at the caller's line
    return result


def arap(rest, guess, faces, anchors, iterations: int = 1, backend: str = "warp", tol: float = 1e-6,
         max_iter: int | None = None) -> torch.Tensor:
    """:func:`refine`'s refined meshes alone, for callers that want a tensor: the same arguments, and
    the same tensor, with the call's :class:`ARAPStats` as its attribute ``arap_stats``."""
    result = _refine(rest, guess, faces, anchors, iterations, backend, tol, max_iter)
    warn_unconverged(result.stats)
    result.vertices.arap_stats = result.stats
    return result.vertices


def _refine(rest, guess, faces, anchors, iterations, backend, tol, max_iter) -> ARAPResult:
    """:func:`refine` but for its warning of systems that did not converge."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    rest, guess = check_points(rest, guess, None)
    f = check_faces(faces)
    v = rest.shape[-2]
    if int(f.max()) >= v:
        raise ValueError(f"faces: index {int(f.max())} out of range for {v} vertices in rest/guess")
    if backend == "warp":
        solver = solver_for(f, v, rest.device)
        return ARAPResult(*solver.solve(rest, guess, anchors, iterations, tol, max_iter))
    batched = rest.ndim == 3
    a = check_anchors(anchors, rest.shape[0] if batched else 1, v, batched)
    iterations, tol, max_iter = check_options(iterations, tol, max_iter)
    if backend == "torch":
        r3, g3 = (rest, guess) if batched else (rest[None], guess[None])
        out, stats = solver_for(f, v, rest.device, "torch").solve(
            r3, g3, torch.as_tensor(a, device=rest.device), iterations, tol, max_iter)
        out = out if batched else out[0]
    else:
        with torch.no_grad():
            out, stats = arap_reference(rest, guess, f, a, iterations, tol)
    return ARAPResult(out, stats)
