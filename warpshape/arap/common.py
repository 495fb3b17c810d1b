"""What every ARAP backend shares: the statistics it reports and the result that carries them, the checks
of its inputs and options, the warning for systems that did not converge, the CG report and the
power-of-two scale.

Public so that the three backends (:mod:`.warp_backend`, :mod:`.torch_backend`, :mod:`.reference`)
import one module and no backend imports another.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

__all__ = ["ARAPResult", "ARAPStats", "as_tensor", "check_points", "check_anchors", "check_options", "warn_unconverged",
           "cg_report", "power_of_two_scale"]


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


class ARAPResult(NamedTuple):
    """What :func:`~warpshape.arap.refine` returns, whichever backend solved: the refined meshes and
    what their global steps did (as ``warp.optim.linear.cg`` returns its iterations and residual).

    Attributes:
        vertices: the refined meshes, shaped, typed and placed like the guess; no gradient.
        stats: the :class:`ARAPStats` of the call; :attr:`cg_iterations` and :attr:`residuals` are its.
    """

    vertices: torch.Tensor
    stats: ARAPStats

    @property
    def cg_iterations(self) -> np.ndarray:
        """``(iterations, B, 3)`` int64 CG iterations of every system (0 for the direct ``"numpy"``)."""
        return self.stats.cg_iterations

    @property
    def residuals(self) -> np.ndarray:
        """``(iterations, B, 3)`` float64 final relative residuals of every system."""
        return self.stats.residuals

    @property
    def solved_by_cg(self) -> bool:
        """Whether a conjugate gradient solved the global steps (``"warp"``, ``"torch"``), so that
        :attr:`cg_iterations` counts something; ``False`` for the direct ``"numpy"`` solve."""
        return self.stats.max_iter is not None


def as_tensor(x, name: str) -> torch.Tensor:
    """``x`` as a torch tensor (a NumPy array is wrapped without a copy), else ``ValueError`` naming ``name``."""
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(x)
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch tensor, got {type(x).__name__}")
    return x


def check_points(rest, guess, num_vertices: int | None):
    """``(rest, guess)`` as tensors after checking them: ``(B, V, 3)`` or ``(V, 3)`` float32/float64, same
    shape, dtype and device, ``V = num_vertices`` where given, a non-empty batch, finite coordinates.

    Raises:
        ValueError: naming the argument and the problem.
    """
    rest = as_tensor(rest, "rest")
    guess = as_tensor(guess, "guess")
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


def check_anchors(anchors, batch: int, num_vertices: int, batched: bool) -> np.ndarray:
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



def check_options(iterations, tol, max_iter):
    """``(iterations, tol, max_iter)`` checked: a positive integer, a finite ``tol > 0``, a positive integer
    or ``None``; ``ValueError`` naming the option otherwise."""
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations: expected a positive integer, got {iterations}")
    if not (math.isfinite(tol) and tol > 0):
        raise ValueError(f"tol: expected a positive relative tolerance, got {tol}")
    if max_iter is not None and (int(max_iter) != max_iter or max_iter < 1):
        raise ValueError(f"max_iter: expected a positive integer or None, got {max_iter}")
    return int(iterations), float(tol), None if max_iter is None else int(max_iter)


def warn_unconverged(stats: ARAPStats) -> None:
    """One ``RuntimeWarning`` for an :func:`~warpshape.arap.arap` call whose ``stats`` show a result that is
    not finite or CG systems above the tolerance (naming the worst), else nothing."""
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



def cg_report(hist, bb, tol2: float, y: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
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


def power_of_two_scale(rest: torch.Tensor, guess: torch.Tensor) -> float:
    """``2^-e`` that brings the largest coordinate near 1 where it lies outside ``[2^-16, 2^16]``, else 1.

    ``e`` is clamped so that the scale itself is a normal number of the tensors' dtype.
    """
    m = float(torch.maximum(rest.abs().max(), guess.abs().max()))
    if m == 0.0 or 2.0**-16 <= m <= 2.0**16:
        return 1.0
    limit = 120 if rest.dtype == torch.float32 else 1000
    e = min(max(math.frexp(m)[1], -limit), limit)
    return math.ldexp(1.0, -e)

