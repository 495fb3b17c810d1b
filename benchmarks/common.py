"""Shared inputs for the hand-run benchmarks: a closed template of a requested vertex count."""

from __future__ import annotations

import statistics
import time

import numpy as np


def closed_mesh(num_vertices: int = 6890, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A closed, irregular genus-0 mesh with about ``num_vertices`` vertices (float64, int64).

    A finely subdivided, bumpy icosphere decimated by quadric collapses to the requested size, so its
    vertex order and valences look like a scanned, registered template rather than a regular grid.
    """
    import trimesh

    from warpshape.hierarchy import Level, _coarsen

    subdiv = 3
    while 10 * 4**subdiv + 2 < 2 * num_vertices:
        subdiv += 1
    m = trimesh.creation.icosphere(subdivisions=subdiv)
    rng = np.random.default_rng(seed)
    v = np.asarray(m.vertices) * (1 + 0.05 * np.sin(5 * m.vertices[:, :1]) * np.cos(3 * m.vertices[:, 1:2]))
    v = v + 0.002 * rng.standard_normal(v.shape)
    # Replaying quadric collapses gives exactly the requested count and a closed manifold result.
    coarse = _coarsen(Level(v, np.asarray(m.faces, dtype=np.int64), None, None, None), num_vertices)
    return coarse.vertices, coarse.faces

def timeit(fn, repeat: int = 5, warmup: int = 1, sync=None) -> dict:
    """Median and spread, in milliseconds, of ``repeat`` calls of ``fn`` after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    if sync:
        sync()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        if sync:
            sync()
        times.append((time.perf_counter() - t) * 1e3)
    times.sort()
    return {
        "median_ms": statistics.median(times),
        "p10_ms": times[max(0, int(0.1 * (len(times) - 1)))],
        "p90_ms": times[int(0.9 * (len(times) - 1))],
    }
