"""Spiral sequences (Lim et al. 2018; SpiralNet++, Gong et al. 2019) on a triangle mesh.

A vertex's spiral is the vertex itself, then its one-ring in circulator order (counter-clockwise about
the outward normal for consistently oriented faces, starting at the lowest-index neighbour, or at the
boundary on an open fan), then each next ring in the order in which the previous ring's vertices reach
it, until the requested length. Where the mesh runs out of vertices the spiral is padded with ``V``,
the index of the zero row that :func:`warpshape.ops.spiral_gather` appends.
"""

from __future__ import annotations

import numpy as np
import torch

from .checks import check_faces
from .mesh import Template


def one_ring_cycles(faces: np.ndarray, num_vertices: int) -> list[list[int]]:
    """Each vertex's one-ring in circulator order.

    Args:
        faces: ``(F, 3)`` int64, consistently oriented.
        num_vertices: ``V``.

    Returns:
        ``V`` lists of neighbour indices. For face ``(i, a, b)`` the ring of ``i`` visits ``a`` just
        before ``b``. Non-manifold fans are walked piece by piece, each from its lowest index.
    """
    f = np.asarray(faces, dtype=np.int64)
    # For every face corner i: the directed edge a -> b opposite to it.
    centre = f.reshape(-1)
    a = f[:, [1, 2, 0]].reshape(-1)
    b = f[:, [2, 0, 1]].reshape(-1)
    order = np.argsort(centre, kind="stable")
    centre, a, b = centre[order], a[order], b[order]
    bounds = np.searchsorted(centre, np.arange(num_vertices + 1))
    rings: list[list[int]] = []
    for i in range(num_vertices):
        lo, hi = bounds[i], bounds[i + 1]
        nxt = dict(zip(a[lo:hi].tolist(), b[lo:hi].tolist()))
        has_prev = set(nxt.values())
        ring: list[int] = []
        seen: set[int] = set()
        # Boundary fans start where no face leads in; closed fans at their lowest neighbour.
        for start in sorted(k for k in nxt if k not in has_prev) + sorted(nxt):
            cur = start
            while cur is not None and cur not in seen:
                ring.append(cur)
                seen.add(cur)
                cur = nxt.get(cur)
        rings.append(ring)
    return rings


def build_spirals(faces, num_vertices: int, seq_length: int, dilation: int = 1) -> torch.Tensor:
    """Spiral index table of a mesh.

    Args:
        faces: ``(F, 3)`` integer triangles (array or tensor), consistently oriented.
        num_vertices: ``V``.
        seq_length: spiral length ``L`` (>= 1), including the vertex itself.
        dilation: keep every ``dilation``-th entry of a spiral ``L * dilation`` long (SpiralNet++'s
            dilated spirals); 1 keeps all.

    Returns:
        ``(V, L)`` int64 tensor. Row ``v`` starts with ``v``; entries equal to ``V`` are padding.
    """
    if seq_length < 1 or dilation < 1:
        raise ValueError(f"seq_length and dilation must be >= 1, got {seq_length} and {dilation}")
    f = check_faces(faces, num_vertices)
    rings = one_ring_cycles(f, num_vertices)
    full = seq_length * dilation
    out = np.full((num_vertices, full), num_vertices, dtype=np.int64)
    for v in range(num_vertices):
        spiral = [v]
        seen = {v}
        frontier = [v]
        while len(spiral) < full and frontier:
            nxt = []
            for u in frontier:
                for w in rings[u]:
                    if w not in seen:
                        seen.add(w)
                        nxt.append(w)
            spiral.extend(nxt)
            frontier = nxt
        spiral = spiral[:full]
        out[v, : len(spiral)] = spiral
    return torch.from_numpy(np.ascontiguousarray(out[:, ::dilation]))


def ring_sizes(faces, num_vertices: int, hops: int) -> np.ndarray:
    """``(V,)`` number of vertices within ``hops`` rings of each vertex, the vertex included."""
    import scipy.sparse as sp

    adj = Template.from_faces(check_faces(faces, num_vertices), num_vertices).adjacency(np.int32)
    reach = sp.identity(num_vertices, dtype=np.int32, format="csr")
    step = reach + adj
    for _ in range(hops):
        reach = ((reach @ step) > 0).astype(np.int32)
    return np.asarray(reach.sum(axis=1)).reshape(-1)


def spiral_length(faces, num_vertices: int, hops: int) -> int:
    """The authors' spiral length for ``hops`` rings: ``int(mean + 2 * std)`` of :func:`ring_sizes`."""
    sizes = ring_sizes(faces, num_vertices, hops)
    return int(sizes.mean() + 2 * sizes.std())
