"""Closest points between triangle surfaces, and the surface quantities the registration weighs them by.

:class:`SurfaceBVH` holds Warp BVHs (``wp.Mesh``) of a batch of meshes that share one face array, on
the device of their torch tensors; :meth:`SurfaceBVH.update` moves their vertices and refits the
trees (the topology stays, so a refit suffices). :meth:`SurfaceBVH.closest` answers, for every query
point, the face and the barycentric coordinates of the closest point (``kernels/closest.py``); the
positions come back through :func:`surface_points`, in torch, so that a loss on them is
differentiable in the vertices while the correspondence is held fixed.

Conventions: vertices ``(B, V, 3)`` or ``(V, 3)`` float32 tensors, any length unit; faces ``(F, 3)``
int64; barycentric coordinates weigh a face's corners in the order of its index triple.
"""

from __future__ import annotations

import numpy as np
import torch

import warp as wp

from . import warp_runtime as _warp
from .checks import check_faces
from .kernels.closest import closest_points
from .kernels.launch import START, launch

__all__ = ["SurfaceBVH", "surface_points", "vertex_areas", "vertex_normals", "face_normals"]


class SurfaceBVH:
    """BVHs of ``B`` triangle meshes of one topology, for closest-point queries on the CPU or CUDA.

    Args:
        vertices: ``(B, V, 3)`` or ``(V, 3)`` float tensor (copied into float32 buffers the trees read;
            later changes of the tensor do not move the trees, :meth:`update` does).
        faces: ``(F, 3)`` integer tensor or array, indices ``< V``.

    Raises:
        ValueError: for malformed faces, vertices that are not ``(B, V, 3)`` or not finite.
    """

    def __init__(self, vertices: torch.Tensor, faces):
        _warp.init()  # quietly, before the first launch builds the kernel module

        v = self._check(vertices, None)
        f = check_faces(faces, v.shape[1])
        self.num_vertices = int(v.shape[1])
        self.faces = torch.as_tensor(f, device=v.device)
        self.points = v.detach().to(torch.float32).clone(memory_format=torch.contiguous_format)
        self._indices = torch.as_tensor(f.astype(np.int32).reshape(-1), device=v.device)
        indices = _warp.to_warp(self._indices)
        # Each tree reads its mesh's row of ``points`` in place (zero-copy views); the tensors stay
        # alive as long as this object, so no tree reads freed memory.
        # Built and refitted on torch's stream (a no-op on the CPU), after the copy above and before the
        # queries, which run there too.
        self.stream = _warp.stream_of(self.points)
        with wp.ScopedStream(self.stream):
            self.meshes = [wp.Mesh(points=_warp.to_warp(self.points[b], dtype=wp.vec3f), indices=indices)
                           for b in range(self.points.shape[0])]
        self._ids = torch.as_tensor(np.array([m.id for m in self.meshes], dtype=np.uint64).view(np.int64),
                                    device=v.device)

    @property
    def batch(self) -> int:
        return len(self.meshes)

    @property
    def device(self) -> torch.device:
        return self.points.device

    def _check(self, vertices, num_vertices):
        if not isinstance(vertices, torch.Tensor):
            raise ValueError(f"vertices: expected a torch tensor, got {type(vertices).__name__}")
        v = vertices[None] if vertices.dim() == 2 else vertices
        if v.dim() != 3 or v.shape[-1] != 3 or v.shape[0] == 0 or v.shape[1] == 0:
            raise ValueError(f"vertices: expected shape (B, V, 3) or (V, 3), got {tuple(vertices.shape)}")
        if num_vertices is not None and v.shape[1] != num_vertices:
            raise ValueError(f"vertices: have {v.shape[1]} vertices, the trees {num_vertices}")
        if not bool(torch.isfinite(v).all()):
            raise ValueError("vertices: contain NaN or inf coordinates")
        return v

    def update(self, vertices: torch.Tensor) -> None:
        """Move the meshes to ``vertices`` (``(B, V, 3)``, this batch and vertex count) and refit the trees."""
        v = self._check(vertices, self.num_vertices)
        if v.shape[0] != self.batch:
            raise ValueError(f"vertices: a batch of {v.shape[0]}, the trees hold {self.batch}")
        import warp as wp

        self.points.copy_(v.detach())
        with wp.ScopedStream(self.stream):
            for m in self.meshes:
                m.refit()

    def closest(self, points: torch.Tensor, max_dist: float = float("inf")) -> tuple[torch.Tensor, torch.Tensor]:
        """The closest point on mesh ``b`` to every ``points[b, i]``, as a face and barycentric coordinates.

        Args:
            points: ``(B, N, 3)`` (row ``b`` on mesh ``b``; any ``B`` where this object holds one mesh, every
                row on it) or ``(N, 3)`` (the same points on every mesh), on this object's device; float
                (queried in float32).
            max_dist: points farther than this from every face get no answer (face ``-1``).

        Returns:
            ``faces (B, N)`` int64 (``-1``: none within ``max_dist``) and ``bary (B, N, 3)`` float32, no
            gradient; :func:`surface_points` turns them into positions.
        """
        if not isinstance(points, torch.Tensor) or points.shape[-1:] != (3,) or points.dim() not in (2, 3):
            raise ValueError(f"points: expected shape (B, N, 3) or (N, 3), got {tuple(getattr(points, 'shape', ()))}")
        if points.device != self.device:
            raise ValueError(f"points: are on {points.device}, the trees on {self.device}")
        q = points.detach().to(torch.float32)
        q = q.expand(self.batch, -1, -1) if q.dim() == 2 else q
        if q.shape[0] != self.batch and self.batch != 1:
            raise ValueError(f"points: {q.shape[0]} rows, the trees hold {self.batch} meshes")
        if not bool(torch.isfinite(q).all()):
            raise ValueError("points: contain NaN or inf coordinates")
        q = q.contiguous()
        B, N = q.shape[:2]
        faces = torch.empty(B, N, dtype=torch.int32, device=self.device)
        bary = torch.empty(B, N, 3, dtype=torch.float32, device=self.device)
        if N:
            import warp as wp

            ids = _warp.to_warp(self._ids.expand(B).contiguous(), dtype=wp.uint64)
            # A BVH query walks tens of nodes: far more work per thread than the kernels MIN_CHUNK_WORK
            # counts in, so even small batches are split over the CPU threads.
            launch(closest_points, B * N,
                   [START, ids, _warp.to_warp(q, dtype=wp.vec3f), float(min(max_dist, 3.0e38))],
                   [_warp.to_warp(faces), _warp.to_warp(bary, dtype=wp.vec3f)],
                   device=_warp.device_of(q), stream=_warp.stream_of(q), threads=torch.get_num_threads(),
                   thread_work=256)
        return faces.to(torch.int64), bary


def surface_points(vertices: torch.Tensor, faces: torch.Tensor, face_index: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
    """Positions ``sum_c bary[..., c] * vertices[b, faces[face_index, c]]``, differentiable in ``vertices``.

    Args:
        vertices: ``(B, V, 3)``; faces: ``(F, 3)`` int64; face_index: ``(B, N)`` int64, every entry
            ``>= 0`` (filter out the ``-1`` of a bounded query first); bary: ``(B, N, 3)``.

    Returns:
        ``(B, N, 3)`` in ``vertices``' dtype.
    """
    corners = faces[face_index]  # (B, N, 3) vertex indices
    B, N = face_index.shape
    flat = corners.reshape(B, N * 3, 1).expand(-1, -1, 3)
    x = torch.gather(vertices, 1, flat).reshape(B, N, 3, 3)  # (B, N, corner, xyz)
    return (bary.to(vertices.dtype)[..., None] * x).sum(dim=2)


def face_normals(vertices: torch.Tensor, faces: torch.Tensor, unit: bool = True) -> torch.Tensor:
    """``(..., F, 3)`` face normals (right-handed in the index order) of ``(..., V, 3)`` vertices;
    ``unit=False`` returns twice the area times the unit normal."""
    a, b, c = (vertices[..., faces[:, k], :] for k in range(3))
    n = torch.linalg.cross(b - a, c - a, dim=-1)
    return torch.nn.functional.normalize(n, dim=-1) if unit else n


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """``(..., V, 3)`` unit vertex normals: the area-weighted mean of the adjacent faces' normals."""
    n = face_normals(vertices, faces, unit=False)
    out = torch.zeros_like(vertices)
    for k in range(3):
        out.index_add_(-2, faces[:, k], n)
    return torch.nn.functional.normalize(out, dim=-1)


def vertex_areas(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """``(..., V)`` a third of the area of the faces around each vertex (squared length units); their sum
    is the surface's area, so that sums over vertices weighted by it approximate surface integrals."""
    area = face_normals(vertices, faces, unit=False).norm(dim=-1) / 2  # (..., F)
    out = torch.zeros(vertices.shape[:-1], dtype=vertices.dtype, device=vertices.device)
    for k in range(3):
        out.index_add_(-1, faces[:, k], area / 3)
    return out
