"""Synthetic inputs for benchmarks, profiling and tests: closed meshes of exact size, ARAP batches,
anchors, and a timing-only dataset.

None of this is data to learn from; it makes inputs of controlled size that look like a registered
template (varied valences and edge lengths) and proxies that look like decoded meshes.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["ANCHOR_FRACTION", "closed_mesh", "deformed_batch", "random_anchors", "remeshed", "subdivided",
           "synthetic_dataset"]

ANCHOR_FRACTION = 0.05  # share of anchors per sample in the ARAP inputs (training draws 1-10 %)


# --------------------------------------------------------------------------------------------------
def closed_mesh(num_vertices: int = 6890, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A closed, bumpy genus-0 triangle mesh with exactly ``num_vertices`` vertices.

    An icosphere a little finer than needed, bumped and jittered so valences and edge lengths vary as on
    a registered body template, then simplified by quadric collapses (``fast_simplification``) to
    ``F = 2V - 4`` faces. About 20 ms at 6,890 vertices. The benchmarks use it too.

    Returns:
        vertices ``(V, 3)`` float64, about 1 unit across; faces ``(2V - 4, 3)`` int64.
    """
    import fast_simplification
    import trimesh

    if num_vertices < 12:
        raise ValueError(f"num_vertices: need at least 12, got {num_vertices}")
    level = max(1, math.ceil(math.log(max(num_vertices - 2, 1) / 10, 4)))
    sphere = trimesh.creation.icosphere(subdivisions=level)
    v = np.asarray(sphere.vertices)
    v = v * (1 + 0.05 * np.sin(5 * v[:, :1]) * np.cos(3 * v[:, 1:2]))
    v = v + 0.002 * np.random.default_rng(seed).standard_normal(v.shape)
    target = 2 * num_vertices - 4  # closed genus 0: F = 2V - 4
    if target >= len(sphere.faces):
        return v, np.asarray(sphere.faces, dtype=np.int64)
    vs, fs = fast_simplification.simplify(
        v.astype(np.float32), np.asarray(sphere.faces, np.int32), target_reduction=1.0 - target / len(sphere.faces)
    )
    return vs.astype(np.float64), fs.astype(np.int64)


def deformed_batch(vertices: np.ndarray, batch: int, seed: int = 0,
                   dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """Rest meshes and ARAP guesses: ``(B, V, 3)`` of ``dtype`` each.

    The rest is the mesh itself; each guess is it bent and twisted by a random amount along its height,
    plus noise of 0.5 % of its size: a proxy that is close to, but not, a rigid motion of the rest.
    """
    g = torch.Generator().manual_seed(seed)
    x = torch.as_tensor(vertices, dtype=dtype).expand(batch, -1, -1).contiguous()
    h = (x[..., 2] - x[..., 2].min()) / (x[..., 2].max() - x[..., 2].min())  # 0..1 along z
    twist = 1.5 * (torch.rand(batch, 1, generator=g, dtype=dtype) - 0.5) * h
    bend = 0.8 * (torch.rand(batch, 1, generator=g, dtype=dtype) - 0.5) * h
    y = x.clone()
    c, s = torch.cos(twist), torch.sin(twist)
    y[..., 0], y[..., 1] = c * x[..., 0] - s * x[..., 1], s * x[..., 0] + c * x[..., 1]
    c, s = torch.cos(bend), torch.sin(bend)
    y0, y2 = y[..., 0].clone(), y[..., 2].clone()
    y[..., 0], y[..., 2] = c * y0 + s * y2, -s * y0 + c * y2
    y += 0.005 * torch.randn(y.shape, generator=g, dtype=dtype)
    return x, y


def random_anchors(batch: int, num_vertices: int, fraction: float = ANCHOR_FRACTION, seed: int = 0) -> torch.Tensor:
    """``(B, K)`` int64 anchors, ``K = max(1, round(fraction V))`` distinct vertices per sample."""
    g = torch.Generator().manual_seed(seed)
    k = max(1, int(round(fraction * num_vertices)))
    return torch.rand((batch, num_vertices), generator=g).argsort(dim=1)[:, :k]


def synthetic_dataset(vertices: np.ndarray, faces: np.ndarray, subjects: int, poses: int, seed: int = 0):
    """A :class:`~warpshape.datasets.MeshDataset` of ``subjects x poses`` meshes on one template.

    Subject ``s`` is the template scaled per axis (its "shape"), pose ``p`` a bend and twist along z (as in
    :func:`deformed_batch`). Meshes are float32, centred; enough for timing a training step, not for
    learning anything.
    """
    from warpshape.datasets import MeshDataset

    rng = np.random.default_rng(seed)
    out = np.empty((subjects * poses, len(vertices), 3), dtype=np.float32)
    for s in range(subjects):
        shaped = vertices * rng.uniform(0.8, 1.2, size=3)
        _, posed = deformed_batch(shaped, poses, seed=seed + 1 + s)
        out[s * poses : (s + 1) * poses] = posed.numpy()
    out -= out.mean(axis=1, keepdims=True)
    return MeshDataset(
        name="synthetic",
        description=f"{subjects} scaled copies of a closed {len(vertices)}-vertex mesh x {poses} bends/twists",
        vertices=out,
        faces=np.asarray(faces, dtype=np.int64),
        subjects=np.repeat(np.arange(subjects, dtype=np.int64), poses),
        split="train",
        options={"subjects": subjects, "poses": poses, "vertices": len(vertices), "seed": seed},
    )


def _shuffled_noisy(vertices: np.ndarray, faces: np.ndarray, noise: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Vertices in a random order (faces renumbered to match) plus Gaussian noise of std ``noise``."""
    perm = rng.permutation(len(vertices))
    inverse = np.argsort(perm)
    v = vertices[perm] + rng.normal(0.0, noise, (len(vertices), 3))
    return v, inverse[faces]


def _simplified(vertices: np.ndarray, faces: np.ndarray, target_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric simplification to about ``target_faces`` faces, without the fins it can leave where a thin
    part collapses (a face and its reverse on the same three vertices, or more faces on one edge: edges
    that are not manifold), whose faces are removed as a user would repair them, nor the vertices no
    face uses any more."""
    import fast_simplification

    vs, fs = fast_simplification.simplify(np.asarray(vertices, np.float64), np.asarray(faces, np.int64),
                                          target_count=int(target_faces))
    while True:  # removing a fin can leave another edge with too many faces only where fins touch
        e = np.sort(np.concatenate([fs[:, [0, 1]], fs[:, [1, 2]], fs[:, [2, 0]]]), axis=1)
        _, inverse, counts = np.unique(e, axis=0, return_inverse=True, return_counts=True)
        bad = (counts[inverse.reshape(-1)] > 2).reshape(3, -1).any(axis=0)
        if not bad.any():
            break
        fs = fs[~bad]
    used = np.unique(fs)
    renumber = np.full(len(vs), -1, dtype=np.int64)
    renumber[used] = np.arange(len(used))
    return vs[used], renumber[fs]


def remeshed(vertices: np.ndarray, faces: np.ndarray, seed: int = 0, reduction: float = 0.5,
             noise: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """A mesh of another topology over the same surface: what a registration is tested on.

    Quadric simplification (``fast_simplification``) to ``1 - reduction`` of the faces (the fins it can
    leave removed, see :func:`_simplified`), the vertices shuffled, and Gaussian noise of std ``noise``
    (the vertices' units) added per coordinate.

    Args:
        vertices: ``(V, 3)``; faces: ``(F, 3)`` int, a manifold mesh.

    Returns:
        vertices ``(N, 3)`` float32, faces ``(M, 3)`` int64, a manifold mesh (boundaries where fins were).
    """
    rng = np.random.default_rng([seed, 41])
    v, f = _simplified(vertices, faces, round((1.0 - float(reduction)) * len(faces)))
    v, f = _shuffled_noisy(v, f, noise, rng)
    return v.astype(np.float32), f.astype(np.int64)


def subdivided(vertices: np.ndarray, faces: np.ndarray, num_vertices: int = 10_000, seed: int = 0,
               noise: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """A finer mesh over the same surface, of about ``num_vertices`` vertices: midpoint subdivision (each
    face into four) until it has more, quadric simplification down to ``2 num_vertices - 4`` faces (a
    closed genus-0 mesh of that many vertices), then shuffled, with Gaussian noise of std ``noise``.

    Returns:
        vertices ``(N, 3)`` float32, faces ``(M, 3)`` int64.
    """
    import trimesh

    rng = np.random.default_rng([seed, 43])
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    while len(v) < num_vertices:
        v, f = trimesh.remesh.subdivide(v, f)
    v, f = _simplified(v, f, 2 * num_vertices - 4)
    v, f = _shuffled_noisy(v, f, noise, rng)
    return v.astype(np.float32), f.astype(np.int64)
