"""The input checks of a registration, and what every later stage measures against, prepared once
(:class:`Prepared`): the input on the model's device with its tree, normals, areas, centroid and
samples, and the template's mean mesh with its areas, radius and samples.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..checks import SCALE_RANGE, check_faces
from ..geometry import clean_faces, face_areas
from ..surface import SurfaceBVH, face_normals, surface_points, vertex_areas
from ..units import SIZE_RATIO_LIMIT, mesh_size, scale_advice
from .config import RegisterConfig

__all__ = ["check_input", "parse_axis", "rms_radius", "Prepared"]


def check_input(vertices, faces, scale: float, template_size: float) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The input mesh, checked, in metres, and without the faces a registration cannot use.

    Args:
        vertices: ``(N, 3)`` float array or tensor, the input's own units.
        faces: ``(M, 3)`` int, as they come.
        scale: factor from the input's units to metres.
        template_size: the template's :func:`~warpshape.units.mesh_size`, metres.

    Returns:
        ``p (N, 3)`` float64 metres, ``f (M', 3)`` int64 (degenerate and repeated faces removed) and the
        notes of what was found, as sentences.

    Raises:
        ValueError: naming the problem (no vertices, no faces, NaN or inf, a bad scale, faces out of
            range or all without area, a size more than :data:`~warpshape.units.SIZE_RATIO_LIMIT`
            times off the template's).
    """
    v = np.asarray(vertices.detach().cpu().numpy() if hasattr(vertices, "detach") else vertices)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices: expected shape (N, 3), got {v.shape}")
    if len(v) == 0:
        raise ValueError("vertices: an empty mesh (no vertices)")
    if faces is None or np.asarray(faces).size == 0:
        raise ValueError(f"faces: the input has {len(v)} vertices and no faces (a point cloud); registration "
                         "measures distances to its surface, so it needs a triangle mesh")
    if not np.issubdtype(v.dtype, np.floating) and not np.issubdtype(v.dtype, np.integer):
        raise ValueError(f"vertices: expected numbers, got {v.dtype}")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices: contain NaN or inf coordinates")
    if not (math.isfinite(scale) and SCALE_RANGE[0] <= scale <= SCALE_RANGE[1]):
        raise ValueError(f"scale: expected a unit factor to metres from {SCALE_RANGE[0]:g} to {SCALE_RANGE[1]:g}, "
                         f"got {scale}")
    f = check_faces(faces, len(v))
    p = v.astype(np.float64) * scale
    f, found = clean_faces(p, f)
    if not len(f):
        raise ValueError("the input's faces have no area (every face is degenerate)")
    size = float(mesh_size(p))
    ratio = size / template_size
    if not (1 / SIZE_RATIO_LIMIT <= ratio <= SIZE_RATIO_LIMIT):
        raise ValueError(
            f"the input is {ratio:.3g} times the size of the model's template (robust radius {size:.3g} against "
            f"{template_size:.3g} m, at scale {scale:g}): {scale_advice(ratio, scale)} (scale= in Python)")
    return p, f, _input_notes(found)


def _input_notes(found: dict) -> list[str]:
    """What :func:`~warpshape.geometry.clean_faces` found in an input, in words (empty for a clean one)."""
    notes = []
    if found["degenerate"] or found["duplicate"]:
        parts = [f"{found[k]} {k} face{'s' if found[k] != 1 else ''}" for k in ("degenerate", "duplicate") if found[k]]
        notes.append(f"removed {' and '.join(parts)}")
    if found["fin_edges"]:
        notes.append(f"{found['fin_edges']} edge{'s' if found['fin_edges'] != 1 else ''} in more than two faces "
                     "(kept: closest points need no manifold)")
    if found["components"] > 1:
        notes.append(f"{found['components']} separate pieces (all fitted)")
    if found["boundary_edges"]:
        notes.append(f"{found['boundary_edges']} boundary edges (holes or an open surface)")
    return notes


def parse_axis(value, what: str) -> np.ndarray:
    """``(3,)`` float64 unit vector of an axis given as ``"y"``, ``"-z"`` or a nonzero 3-vector.

    Raises:
        ValueError: for anything else, naming ``what``.
    """
    if isinstance(value, str):
        from ..render.camera import axis_vector

        return axis_vector(value, what)
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
        raise ValueError(f"{what}: expected an axis such as 'y', '-z' or a nonzero 3-vector, got {value!r}")
    return v / np.linalg.norm(v)


def rms_radius(x: np.ndarray) -> float:
    """The RMS distance of ``(V, 3)`` points from their (unweighted) mean, in their units."""
    return math.sqrt(float(((x - x.mean(0)) ** 2).sum(1).mean()))


def _subset(n: int, k: int, weights: torch.Tensor, seed) -> tuple[torch.Tensor, torch.Tensor]:
    """``k`` of ``n`` indices (all where ``n <= k``), seeded, and their ``weights`` normalised to sum 1."""
    if n > k:
        idx = torch.as_tensor(np.sort(np.random.default_rng(seed).choice(n, k, replace=False)), device=weights.device)
    else:
        idx = torch.arange(n, device=weights.device)
    w = weights[idx]
    return idx, w / w.sum()


class Prepared:
    """The input and the template of one general registration, prepared once for every stage.

    Args:
        model: the :class:`~warpshape.model.ShapePoseAutoencoder` (its device is used).
        p: ``(N, 3)`` float64, the input's vertices in metres; f: ``(M, 3)`` int64 its faces (from
            :func:`check_input`).
        config: the :class:`~warpshape.register.config.RegisterConfig`.

    Attributes (on the model's device unless numpy):
        p, f: ``(N, 3)`` float32 metres, ``(M, 3)`` int64; p_np: ``p`` in numpy float64.
        input_bvh: the input's :class:`~warpshape.surface.SurfaceBVH`.
        input_normals: ``(M, 3)`` float32 unit face normals; input_vertex_normals: ``(N, 3)`` the unit
            sums of each vertex's face normals.
        areas: ``(N,)`` float32 vertex areas (m^2, :func:`~warpshape.surface.vertex_areas`); areas_np:
            ``(N,)`` float64 numpy, the same to more digits.
        c: ``(3,)`` float64 numpy metres, the input's surface centroid (the rigid stage turns the input
            about it); centroid: the same, float32.
        sample, sample_w: ``(S,)`` input vertices the fit measures and their area weights (sum 1);
            rigid_sample, rigid_sample_w: the fewer the rigid stage measures; refine_sample,
            refine_sample_w: the refinement's pulls (weights in m^2, summing to the input's area);
            sample_p, rigid_sample_p, refine_sample_p: ``(S, 3)`` those vertices, refine_sample_normals
            their vertex normals.
        tfaces: ``(F, 3)`` int64, the template's faces.
        z0: the codes ``(1, shape_dim)``, ``(1, pose_dim)`` of the model's mean mesh; mean_mesh: ``(V, 3)``
            float32 its decoding (metres, model frame); mean_np: the same in float64 numpy.
        t_areas: ``(V,)`` float32 the mean mesh's vertex areas (m^2); t_w: the same summing to 1, t_w_np in
            numpy float64; t_sample, t_sample_w and rigid_t_sample, rigid_t_sample_w: as the input's.
        radius: the mean mesh's RMS radius (metres): the unit of every distance the fit minimises.
        t_centroid: ``(3,)`` float64 the mean mesh's area-weighted centroid (metres).
        size_ratio: the input's area-weighted RMS radius over the mean mesh's.
    """

    def __init__(self, model, p: np.ndarray, f: np.ndarray, config: RegisterConfig):
        self.model, self.config = model, config
        self.device = dev = model.data_mean.device
        self.p_np = p
        self.p = torch.as_tensor(p, dtype=torch.float32, device=dev)
        self.f = torch.as_tensor(f, device=dev)
        self.tfaces = model.faces
        self.input_bvh = SurfaceBVH(self.p, self.f)
        self.input_normals = face_normals(self.p, self.f)
        vn = torch.zeros_like(self.p).index_add_(0, self.f.reshape(-1), self.input_normals.repeat_interleave(3, 0))
        self.input_vertex_normals = torch.nn.functional.normalize(vn, dim=-1)
        # The input's areas in the three forms the published figures were measured with: per vertex in
        # float32 (the fit's weights, its size, the trust measure), per vertex in float64 (the principal
        # axes), per face in float64 (the centroid). The fit is chaotic: one float32 ulp in a weight or in
        # the centroid ends it in another minimum, so they are not derived from one another.
        self.areas = vertex_areas(self.p, self.f)
        self.areas_np = vertex_areas(torch.as_tensor(p), torch.as_tensor(f)).numpy()
        fa = face_areas(p, f)
        self.c = (fa[:, None] * p[f].mean(axis=1)).sum(0) / fa.sum()
        self.centroid = torch.as_tensor(self.c, dtype=torch.float32, device=dev)
        # The input vertices the fit measures (all, or a seeded subset of large inputs), and fewer for
        # the rigid stage, which only needs to find the coarse alignment.
        self.sample, self.sample_w = _subset(len(p), config.fit_points, self.areas, [config.seed, 31])
        self.rigid_sample, self.rigid_sample_w = _subset(len(p), config.rigid_points, self.areas, [config.seed, 32])
        # The refinement's pulls from the input: its vertices, or a subset of a large input, each standing
        # for its share of the surface (so the pulls weigh as the template's own closest points do).
        self.refine_sample, share = _subset(len(p), config.refine_points, self.areas, [config.seed, 33])
        self.refine_sample_w = share * self.areas.sum()
        self.sample_p, self.rigid_sample_p = self.p[self.sample], self.p[self.rigid_sample]
        self.refine_sample_p = self.p[self.refine_sample]
        self.refine_sample_normals = self.input_vertex_normals[self.refine_sample]
        with torch.no_grad():
            self.z0 = [z.detach() for z in model.encode(model.template[None])]
            self.mean_mesh = model.decode(*self.z0)[0]
        self.mean_np = mm = self.mean_mesh.double().cpu().numpy()
        self.t_areas = vertex_areas(self.mean_mesh.double(), self.tfaces).float()
        self.t_w = self.t_areas / self.t_areas.sum()
        self.t_w_np = self.t_w.double().cpu().numpy()
        V = model.num_vertices
        self.t_sample, self.t_sample_w = _subset(V, config.template_points, self.t_areas, [config.seed, 37])
        self.rigid_t_sample, self.rigid_t_sample_w = _subset(V, config.rigid_points, self.t_areas, [config.seed, 38])
        self.radius = rms_radius(mm)
        self.t_centroid = self.t_w_np @ mm
        a = self.areas.double().cpu().numpy()
        self.size_ratio = math.sqrt(float((a @ ((p - self.c) ** 2).sum(1)) / a.sum())) / math.sqrt(
            float((self.t_w_np @ ((mm - mm.mean(0)) ** 2).sum(1))))

    def to_input(self, x: torch.Tensor, r: torch.Tensor, t: torch.Tensor,
                 s: torch.Tensor | None = None) -> torch.Tensor:
        """Meshes of the model's frame -> the input's frame: ``s R^T (x - t) + c``.

        Args:
            x: ``(B, V, 3)`` metres; r: ``(B, 3, 3)`` the rotations model -> input; t: ``(B, 3)`` metres;
                s: ``(B,)`` the rigid stage's size factors (default 1).

        Returns:
            ``(B, V, 3)`` in ``x``'s dtype, metres.
        """
        y = (x - t[:, None, :]) @ r
        return (y if s is None else s[:, None, None] * y) + self.centroid

    def to_input_distance(self, y: torch.Tensor, weights: torch.Tensor, max_dist: float) -> torch.Tensor:
        """``(B,)`` the ``weights`` ``(T,)``-weighted sum of the squared distances (m^2) of template points
        ``y (B, T, 3)`` (input's frame, metres) to the input's surface, those farther than ``max_dist``
        (metres) left out; differentiable in ``y`` (the closest points are held fixed)."""
        fj, bary_j = self.input_bvh.closest(y, max_dist)
        on_p = surface_points(self.p[None].expand(len(y), -1, -1), self.f, fj.clamp_min(0), bary_j)
        return (((y - on_p.detach()) ** 2).sum(-1) * (fj >= 0) * weights).sum(-1)
