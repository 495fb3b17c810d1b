"""The NumPy / SciPy reference ARAP: a sparse LU factorisation of each system, written independently of
the kernels (its operators come from the faces, not from :class:`~warpshape.mesh.Template`), for
checking the Warp and torch backends; and the ARAP energy, a check rather than a loss.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import factorized

from ..checks import check_faces
from .common import ARAPStats

__all__ = ["reference_operators", "reference_rotations", "reference_rhs", "arap_reference", "arap_energy"]


def reference_operators(faces: np.ndarray, num_vertices: int):
    """Adjacency ``A`` (V, V) 0/1 CSR, directed edges ``(src, dst)`` and the scatter ``M`` (V, E): src.

    Built from the faces here rather than taken from :class:`~warpshape.mesh.Template`, which the Warp
    backend uses: the reference shares no code with what it checks.
    """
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


def arap_reference(rest, guess, faces, anchors, iterations, tol) -> tuple[torch.Tensor, ARAPStats]:
    """:func:`~warpshape.arap.arap`'s ``backend="numpy"``: ``iterations`` ARAP iterations of each mesh in
    float64 with a direct solve of every global step.

    Args:
        rest, guess: ``(B, V, 3)`` or ``(V, 3)`` float32/float64 tensors, checked by the caller.
        faces: ``(F, 3)`` int64 array; anchors: ``(B, K)`` int64 array of checked, distinct indices.
        iterations: ARAP iterations; tol: reported in the statistics (a direct solve needs none).

    Returns:
        ``(y, stats)``: ``y`` shaped, typed and placed like ``guess``, equal to it at the anchors
        bit-exactly, and an :class:`~warpshape.arap.ARAPStats` whose residuals are recomputed from the
        solution.
    """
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