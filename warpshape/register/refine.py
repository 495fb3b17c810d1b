"""The non-rigid refinement of a registration: a few closest-point iterations with warpshape's ARAP
solver (:func:`~warpshape.arap.arap`).

The latent fit's decoded mesh is the rest shape; each template vertex gets a target from both
directions (its closest point on the input, and the pull of the input points whose closest point lies
on its faces); the confident ones (near, normals agreeing) are hard anchors at their targets, ARAP
places the others.
"""

from __future__ import annotations

import torch

from ..surface import SurfaceBVH, surface_points, vertex_areas, vertex_normals
from .prepare import Prepared

__all__ = ["targets", "refine"]


@torch.no_grad()
def targets(prep: Prepared, y: torch.Tensor, bvh: SurfaceBVH) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each vertex of a template mesh should go, and whether that is sure.

    Args:
        prep: the prepared input and template.
        y: ``(1, V, 3)`` float32, the template mesh in the input's frame (metres).
        bvh: a tree of the template's topology, refitted here to ``y``.

    Returns:
        ``(V, 3)`` float32 targets (metres): the area-weighted mean of each vertex's closest point on the
        input and of the pulls of the input vertices whose closest point lies on its faces; ``(V,)``
        bool, whether each is confident (near, normals agreeing).
    """
    cfg = prep.config
    bvh.update(y)
    fj, bary_j = prep.input_bvh.closest(y, 0.5 * prep.radius)
    hit_j = (fj >= 0)[0]
    on_p = surface_points(prep.p[None], prep.f, fj.clamp_min(0), bary_j)[0]
    normals = vertex_normals(y[0], prep.tfaces)
    agree = (normals * prep.input_normals[fj[0].clamp_min(0)]).sum(-1) >= cfg.confident_normal
    a_t = vertex_areas(y[0].double(), prep.tfaces).float()
    pull = (on_p - y[0]) * a_t[:, None]
    weight = a_t * hit_j
    pull = pull * hit_j[:, None]
    # The input's vertices pull the corners of the face their closest point lies on.
    q = prep.refine_sample_p
    fi, bary = bvh.closest(q, 0.5 * prep.radius)
    hit = (fi >= 0)[0]
    on_y = surface_points(y, prep.tfaces, fi.clamp_min(0), bary)[0]
    a_in = prep.refine_sample_w * hit
    corners = prep.tfaces[fi[0].clamp_min(0)]  # (N, 3)
    ok = ((prep.refine_sample_normals[:, None, :] * normals[corners]).sum(-1)
          >= cfg.confident_normal)  # (N, 3)
    contrib = bary[0] * a_in[:, None] * ok  # (N, 3)
    d = q - on_y  # (N, 3)
    pull.index_add_(0, corners.reshape(-1), (contrib[..., None] * d[:, None, :]).reshape(-1, 3))
    weight = weight.index_add(0, corners.reshape(-1), contrib.reshape(-1))
    move = pull / weight.clamp_min(1e-30)[:, None]
    dist = move.norm(dim=-1)
    has = weight > 0
    floor = 0.002 * prep.radius
    limit = max(floor, cfg.confident_distance * float(dist[has].median())) if bool(has.any()) else floor
    confident = has & (dist <= limit) & (agree | ~hit_j)
    return y[0] + move, confident


@torch.no_grad()
def refine(prep: Prepared, rest: torch.Tensor) -> torch.Tensor:
    """ARAP-regularised closest-point iterations (``config.refine_iterations`` of them).

    Args:
        prep: the prepared input and template.
        rest: ``(1, V, 3)`` float32, the latent fit's mesh in the input's frame (metres): the rest shape.

    Returns:
        ``(1, V, 3)`` float32, the refined mesh (``rest`` itself where no iterations are asked for).
    """
    from ..arap import arap

    cfg = prep.config
    if not cfg.refine_iterations:
        return rest
    y = rest.clone()
    bvh = SurfaceBVH(y, prep.tfaces)
    g = torch.Generator().manual_seed(cfg.seed)
    K = cfg.refine_iterations
    for it in range(K):
        target, confident = targets(prep, y, bvh)
        anchors = torch.nonzero(confident).flatten()
        if len(anchors) == 0:
            break
        # Few anchors first, so that the mesh moves as a whole before every confident vertex is held.
        share = cfg.anchor_share_start * (1.0 / cfg.anchor_share_start) ** (it / max(1, K - 1))
        share = min(1.0, share) if it < K - 1 else 1.0
        n = max(1, int(round(share * len(anchors))))
        anchors = anchors[torch.randperm(len(anchors), generator=g)[:n].to(anchors.device)]
        guess = y.clone()
        guess[0, anchors] = target[anchors]
        y = arap(rest, guess, prep.tfaces, anchors.cpu().numpy(), iterations=cfg.arap_iterations)
    return y
