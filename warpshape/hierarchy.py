"""COMA-style mesh hierarchy: quadric-error edge collapses, selection down-sampling, barycentric up-sampling.

Level 0 is the template itself. Level ``k + 1`` keeps ``ceil(n_k / factor_k)`` of level ``k``'s vertices:
fast-simplification's quadric-error decimation proposes the collapse order, and exactly
``n_k - ceil(n_k / factor_k)`` of its collapses are replayed, so every coarse vertex *is* a fine vertex
(``D`` selects it) and the coarse faces are the fine faces after the collapses. ``U`` maps each fine
vertex to the barycentric coordinates of its nearest point on the coarse surface (as COMA does).

The result is deterministic and cached under ``cache_dir("hierarchy")``, keyed by the vertices, faces
and factors that made it. :func:`to_arrays` / :func:`from_arrays` turn it into plain arrays and back (the
cache entries and the checkpoints hold those); :func:`from_arrays` checks every array first, so a
corrupt entry or an edited checkpoint is a ``ValueError`` naming the array, never an index out of bounds
in a kernel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .cache import cache_dir, hash_key, load_npz, save_npz
from .checks import check_csr, check_faces, check_index, check_vertices
from .geometry import face_areas

_CACHE_VERSION = "hierarchy-v1"


@dataclass(frozen=True)
class Level:
    """One level of the hierarchy.

    Attributes:
        vertices: ``(n, 3)`` float64 positions of this level's vertices on the template.
        faces: ``(f, 3)`` int64.
        down: ``(n, n_prev)`` CSR selection from the previous (finer) level, ``None`` on level 0.
        up: ``(n_prev, n)`` CSR barycentric up-sampling to the previous level (rows sum to 1),
            ``None`` on level 0.
        kept: ``(n,)`` int64 index, in the previous level, of the vertex each coarse vertex keeps
            (``down`` as an index array), ``None`` on level 0.
    """

    vertices: np.ndarray
    faces: np.ndarray
    down: sp.csr_matrix | None
    up: sp.csr_matrix | None
    kept: np.ndarray | None

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])


def level_sizes(num_vertices: int, factors) -> list[int]:
    """Vertex counts per level: ``[n, ceil(n / f0), ceil(ceil(n / f0) / f1), ...]``."""
    sizes = [int(num_vertices)]
    for f in factors:
        sizes.append(math.ceil(sizes[-1] / f))
    return sizes


def build_hierarchy(vertices, faces, factors=(4, 4, 4, 4), use_cache: bool = True) -> list[Level]:
    """Build the down/up-sampling hierarchy of a template mesh.

    Args:
        vertices: ``(V, 3)`` float template positions (any units).
        faces: ``(F, 3)`` int triangles; every vertex must be used by a face.
        factors: down-sampling factor per level (each ``>= 1``); level ``k + 1`` has
            ``ceil(n_k / factors[k])`` vertices.
        use_cache: read and write the on-disk cache.

    Returns:
        ``len(factors) + 1`` :class:`Level` objects, finest first.

    Raises:
        ValueError: for bad vertices/faces/factors, unreferenced vertices, or a level too small to
            remain a surface (fewer than 4 vertices).
    """
    v = np.asarray(vertices, dtype=np.float64)
    check_vertices(v, name="vertices")
    if v.ndim != 2:
        raise ValueError(f"vertices: expected one mesh (V, 3), got {v.shape}")
    f = check_faces(faces, len(v))
    factors = tuple(int(x) if float(x).is_integer() else float(x) for x in factors)
    if any(x < 1 for x in factors):
        raise ValueError(f"factors must all be >= 1, got {factors}")
    if len(np.unique(f)) != len(v):
        raise ValueError("vertices: every vertex must belong to a face to build a hierarchy")
    extent = float(np.ptp(v, axis=0).max())
    if not extent > 0:
        raise ValueError(f"vertices: all {len(v)} vertices are at one point; a mesh hierarchy needs a surface")
    area = face_areas(v, f)
    if not area.sum() > 1e-12 * extent**2:
        raise ValueError(f"faces: all {len(f)} faces have zero area; a mesh hierarchy needs a surface")
    sizes = level_sizes(len(v), factors)
    if sizes[-1] < 4:
        raise ValueError(f"a mesh of {len(v)} vertices is too small for factors {factors} (levels {sizes})")

    if use_cache:
        path = cache_dir("hierarchy") / f"{hash_key(_CACHE_VERSION, v, f, list(factors))}.npz"
        cached = load_npz(path)
        if cached is not None:
            try:
                return from_arrays(cached, len(factors))
            except ValueError:  # a damaged entry: rebuilt below
                path.unlink(missing_ok=True)

    levels = [Level(v, f, None, None, None)]
    for target in sizes[1:]:
        levels.append(_coarsen(levels[-1], target))
    if use_cache:
        save_npz(path, **to_arrays(levels))
    return levels


def _coarsen(fine: Level, target: int) -> Level:
    """Collapse ``fine`` to exactly ``target`` vertices and build ``D`` and ``U``."""
    n = fine.num_vertices
    needed = n - target
    if needed == 0:
        kept = np.arange(n)
        faces = fine.faces.copy()
    else:
        kept, faces = None, None
        # Decimation runs differ with their aggressiveness; on small meshes one collapse can strand two
        # vertices at once and skip the exact count, so a few runs are tried before giving up.
        for agg in (7, 5, 9, 3):
            found = _replay_to_count(fine, target, agg)
            if found is not None:
                kept, faces = found
                break
        if kept is None:
            raise ValueError(f"quadric simplification of {n} vertices could not reach exactly {target} vertices")
    coarse_vertices = fine.vertices[kept]
    m = len(kept)
    down = sp.csr_matrix((np.ones(m), (np.arange(m), kept)), shape=(m, n))
    up = _barycentric_upsampling(fine.vertices, coarse_vertices, faces)
    return Level(coarse_vertices, faces, down, up, kept)


def _replay_to_count(fine: Level, target: int, agg: float):
    """Replay a prefix of one decimation run's collapses that leaves exactly ``target`` vertices."""
    import fast_simplification

    n = fine.num_vertices
    # Ask the decimator for more than needed (it targets faces, not vertices; a closed surface has
    # about two faces per vertex), then replay just enough of its collapses.
    target_faces = max(4, int(2 * target * 0.9) - 4)
    try:
        _, _, collapses = fast_simplification.simplify(
            fine.vertices, fine.faces.astype(np.int32), target_count=target_faces, return_collapses=True, agg=agg
        )
    except Exception as exc:  # the decimator's own errors, in one type for the callers
        raise ValueError(f"quadric simplification of {n} vertices failed ({type(exc).__name__}: {exc})") from exc
    collapses = np.asarray(collapses, dtype=np.int64)
    # A vertex whose faces all degenerate (a collapsed cap) drops out of the surface, so fewer
    # collapses than n - target may be needed; the count of survivors falls monotonically with them.
    lo, hi = 0, len(collapses)
    while lo < hi:  # smallest prefix leaving <= target vertices
        mid = (lo + hi) // 2
        if len(_replay(n, fine.faces, collapses[:mid])[0]) <= target:
            hi = mid
        else:
            lo = mid + 1
    kept, faces = _replay(n, fine.faces, collapses[:lo])
    return (kept, faces) if len(kept) == target else None


def _replay(n: int, faces: np.ndarray, collapses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply collapses ``[keep, remove]`` in order; return the surviving vertices and coarse faces."""
    parent = np.arange(n)
    for keep, remove in collapses:
        parent[remove] = keep
    # Follow chains (a survivor of one collapse may be removed by a later one) to their ends.
    root = parent.copy()
    while True:
        nxt = parent[root]
        if np.array_equal(nxt, root):
            break
        root = nxt
    mapped = root[faces]
    ok = (mapped[:, 0] != mapped[:, 1]) & (mapped[:, 1] != mapped[:, 2]) & (mapped[:, 0] != mapped[:, 2])
    mapped = mapped[ok]
    # Two faces on the same three vertices: copies are kept once; a back-to-back pair (opposite
    # orientation) is a zero-volume fin, and both go.
    canon = np.sort(mapped, axis=1)
    _, inverse, counts = np.unique(canon, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    keep = np.ones(len(mapped), dtype=bool)
    for group in np.flatnonzero(counts > 1):
        members = np.flatnonzero(inverse == group)
        parity = [_is_even_rotation(mapped[i], canon[i]) for i in members]
        keep[members] = False
        if len(set(parity)) == 1:
            keep[members[0]] = True
    mapped = mapped[keep]
    # Survivors that kept no face (their cap degenerated) leave the surface.
    kept = np.unique(mapped)
    new_index = np.full(n, -1, dtype=np.int64)
    new_index[kept] = np.arange(len(kept))
    return kept, new_index[mapped]


def _is_even_rotation(face: np.ndarray, sorted_face: np.ndarray) -> bool:
    """Whether ``face`` is a cyclic rotation of ``sorted_face`` (same orientation)."""
    return any(np.array_equal(np.roll(face, r), sorted_face) for r in range(3))


def _closest_point_barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Barycentric coordinates ``(..., 3)`` of the closest point on triangles ``abc`` to points ``p``.

    Vectorised Ericson (Real-Time Collision Detection, 5.1.5); all inputs broadcast to ``(..., 3)``.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("...i,...i", ab, ap)
    d2 = np.einsum("...i,...i", ac, ap)
    bp = p - b
    d3 = np.einsum("...i,...i", ab, bp)
    d4 = np.einsum("...i,...i", ac, bp)
    cp = p - c
    d5 = np.einsum("...i,...i", ab, cp)
    d6 = np.einsum("...i,...i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    shape = np.broadcast(d1, d2).shape
    out = np.zeros(shape + (3,))
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v_in = vb / denom
        w_in = vc / denom
        out[..., 0] = 1 - v_in - w_in
        out[..., 1] = v_in
        out[..., 2] = w_in
        # edge regions, then vertex regions (later assignments take precedence, as in Ericson's order)
        t = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[m] = np.stack([1 - t, t, np.zeros_like(t)], -1)[m]
        t = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[m] = np.stack([1 - t, np.zeros_like(t), t], -1)[m]
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        out[m] = np.stack([np.zeros_like(t), 1 - t, t], -1)[m]
    out[(d6 >= 0) & (d5 <= d6)] = (0, 0, 1)
    out[(d3 >= 0) & (d4 <= d3)] = (0, 1, 0)
    out[(d1 <= 0) & (d2 <= 0)] = (1, 0, 0)
    return np.nan_to_num(out, nan=1.0 / 3.0)


def _barycentric_upsampling(fine: np.ndarray, coarse: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """``(n_fine, n_coarse)`` matrix whose row ``i`` holds the barycentric weights of fine vertex ``i``'s
    nearest point on the coarse surface (exact nearest triangle; rows sum to 1, weights >= 0)."""
    tri = coarse[faces]  # (f, 3, 3)
    centroid = tri.mean(axis=1)
    radius = np.linalg.norm(tri - centroid[:, None], axis=2).max(axis=1)
    # Any coarse vertex bounds the distance to the surface from above, so only triangles whose
    # bounding sphere comes within that bound can hold the nearest point: an exact pruning.
    bound, _ = cKDTree(coarse).query(fine)
    tree = cKDTree(centroid)
    candidates = tree.query_ball_point(fine, bound + radius.max() + 1e-12)
    rows, cols, vals = [], [], []
    for i, cand in enumerate(candidates):
        cand = np.asarray(cand, dtype=np.int64)
        t = tri[cand]
        w = _closest_point_barycentric(fine[i][None], t[:, 0], t[:, 1], t[:, 2])
        q = np.einsum("kj,kjd->kd", w, t)
        d = np.einsum("kd,kd->k", q - fine[i], q - fine[i])
        k = int(np.argmin(d))
        wk = np.clip(w[k], 0.0, None)
        wk = wk / wk.sum()
        rows += [i, i, i]
        cols += list(faces[cand[k]])
        vals += list(wk)
    up = sp.csr_matrix((vals, (rows, cols)), shape=(len(fine), len(coarse)))
    up.eliminate_zeros()
    return up


def to_arrays(levels: list[Level]) -> dict[str, np.ndarray]:
    """The hierarchy as flat named arrays (``v{k}``, ``f{k}``, ``kept{k}``, ``up_indptr{k}``,
    ``up_indices{k}``, ``up_data{k}``), as the cache and the checkpoints store it."""
    out = {}
    for k, lv in enumerate(levels):
        out[f"v{k}"] = lv.vertices
        out[f"f{k}"] = lv.faces
        if k:
            out[f"kept{k}"] = lv.kept
            up = lv.up.tocsr()
            out[f"up_indptr{k}"], out[f"up_indices{k}"], out[f"up_data{k}"] = up.indptr, up.indices, up.data
    return out


def from_arrays(a: dict[str, np.ndarray], num_factors: int, name: str = "hierarchy") -> list[Level]:
    """The levels of :func:`to_arrays`' arrays, every array checked first.

    Raises:
        ValueError: naming the array (``"{name} up_indices2"``, ...), for a missing one, another shape or
            dtype, an index out of range, a CSR row pointer that is not monotone from 0 to ``nnz``, or
            NaN/inf.
    """

    def get(key):
        if key not in a:
            raise ValueError(f"{name}: missing array {key!r}")
        return np.asarray(a[key])

    def vertices(key):
        v = get(key)
        if v.ndim != 2 or v.shape[1] != 3 or not np.issubdtype(v.dtype, np.floating) or not len(v):
            raise ValueError(f"{name} {key}: expected (n, 3) float vertices, got {v.shape} {v.dtype}")
        if not np.isfinite(v).all():
            raise ValueError(f"{name} {key}: contains NaN or inf")
        return v

    def faces(key, n):
        f = get(key)
        if f.ndim != 2 or f.shape[1] != 3 or not len(f):
            raise ValueError(f"{name} {key}: expected (f, 3) triangles, got {f.shape}")
        return check_index(f, n, f"{name} {key}", f.shape)

    v0 = vertices("v0")
    levels = [Level(v0, faces("f0", len(v0)), None, None, None)]
    for k in range(1, num_factors + 1):
        n_prev = levels[-1].num_vertices
        vk = vertices(f"v{k}")
        m = len(vk)
        kept = check_index(get(f"kept{k}"), n_prev, f"{name} kept{k}", (m,))
        if len(np.unique(kept)) != m:
            raise ValueError(f"{name} kept{k}: repeats a vertex")
        indptr, indices, data = get(f"up_indptr{k}"), get(f"up_indices{k}"), get(f"up_data{k}")
        check_csr(indptr, indices, data, (n_prev, m), tuple(f"{name} up_{x}{k}" for x in ("indptr", "indices", "data")))
        down = sp.csr_matrix((np.ones(m), (np.arange(m), kept)), shape=(m, n_prev))
        up = sp.csr_matrix((data, indices, indptr), shape=(n_prev, m))
        levels.append(Level(vk, faces(f"f{k}", m), down, up, kept))
    return levels
