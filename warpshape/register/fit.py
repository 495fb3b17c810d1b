"""The latent fit of a registration: from the rigid stage's starts, the shape and pose codes and a rigid
motion optimised (Adam) so that the decoded mesh matches the input.

The measure is the symmetric point-to-surface distance, from Warp BVH closest-point queries in both
directions (the correspondences held fixed within an iteration and the distances differentiated in
torch through the decoded vertices), area-weighted, plus a Gaussian prior pulling the codes towards
those of the training set's mean mesh.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from ..surface import SurfaceBVH, surface_points
from .prepare import Prepared
from .rigid import RigidStarts, turn

__all__ = ["distance", "encode_projections", "LatentFit", "fit_latent"]


def distance(prep: Prepared, y: torch.Tensor, bvh: SurfaceBVH, max_dist: float) -> torch.Tensor:
    """The symmetric distance of meshes ``y`` to the input.

    Args:
        prep: the prepared input and template.
        y: ``(B, V, 3)`` float32 meshes of the template's topology, in the input's frame (metres).
        bvh: a tree of ``y``'s topology, refitted here to ``y``.
        max_dist: closest points farther than this (metres) are left out.

    Returns:
        ``(B,)`` area-weighted mean squared distances (template radii squared): the sampled input points
        to ``y`` and the sampled vertices of ``y`` to the input, correspondences fixed (no gradient
        through the queries), differentiable in ``y``.
    """
    bvh.update(y)
    q = prep.sample_p
    fi, bary = bvh.closest(q, max_dist)
    on_y = surface_points(y, prep.tfaces, fi.clamp_min(0), bary)
    d_in = ((q[None] - on_y) ** 2).sum(-1) * (fi >= 0)  # (B, S)
    to_input = prep.to_input_distance(y[:, prep.t_sample], prep.t_sample_w, max_dist)
    return ((d_in * prep.sample_w).sum(-1) + to_input) / prep.radius**2


@torch.no_grad()
def encode_projections(prep: Prepared, beta, theta, r, t, s=None):
    """Codes from the encoders, several times: decode, move every vertex to its closest point on the
    input, take the result back to the model's frame and encode it. The encoders were trained on the
    template's meshes; a projection is one, with the input's pose and shape (and size: the first
    decoding is scaled by the rigid stage's ``s``, the projection is not) where the decoded mesh
    lay near the right part of the input.

    Args:
        prep: the prepared input and template.
        beta, theta: ``(B, shape_dim)``, ``(B, pose_dim)`` float32 codes to start from.
        r, t: ``(B, 3, 3)``, ``(B, 3)`` metres, each start's motion (:class:`~warpshape.register.rigid.RigidStarts`).
        s: ``(B,)`` the size factors of the first decoding, or ``None``.

    Returns:
        ``beta``, ``theta`` ``(D * B, dim)``: the codes after each of the ``D`` depths of
        ``config.encode_depths``, depth-major (the mean mesh's codes, ``D = 1``, if there are none).
    """
    depths = prep.config.encode_depths
    betas, thetas = ([beta], [theta]) if not depths else ([], [])
    for k in range(max(depths, default=0)):
        y = prep.to_input(prep.model.decode(beta, theta), r, t, s if k == 0 else None)
        fj, bary = prep.input_bvh.closest(y)
        on_p = surface_points(prep.p[None].expand(len(y), -1, -1), prep.f, fj, bary)
        x = (on_p - prep.centroid) @ r.transpose(1, 2) + t[:, None, :]
        beta, theta = prep.model.encode(x - x.mean(dim=1, keepdim=True))
        if k + 1 in depths:
            betas.append(beta)
            thetas.append(theta)
    return torch.cat(betas), torch.cat(thetas)


@dataclass
class LatentFit:
    """The best start of :func:`fit_latent`.

    Attributes:
        rotation: ``(3, 3)`` float64, model -> input frame; translation: ``(3,)`` float64 metres (an input
            point lies at ``rotation^T (x - translation) + c``).
        rest: ``(1, V, 3)`` float32, its decoded mesh in the input's frame (metres).
        beta, theta: ``(shape_dim,)``, ``(pose_dim,)`` float32 its codes.
        loss: its final distance (template radii squared).
        projected_loss: ``(D * B,)`` the distances of every projected start, by which the starts were kept;
            losses: ``(K,)`` the final distances of the kept ones.
        seconds: wall time of the fit proper (the projections not counted).
    """

    rotation: np.ndarray
    translation: np.ndarray
    rest: torch.Tensor
    beta: torch.Tensor
    theta: torch.Tensor
    loss: float
    projected_loss: list
    losses: list
    seconds: float


def fit_latent(prep: Prepared, starts: RigidStarts) -> LatentFit:
    """The codes and the rigid motion fitted together from the best of ``starts``.

    Args:
        prep: the prepared input and template.
        starts: the rigid stage's :class:`~warpshape.register.rigid.RigidStarts`.

    Returns:
        :class:`LatentFit`, the best kept start by distance.
    """
    cfg, model, dev = prep.config, prep.model, prep.device
    B = len(starts.rotation)
    # Codes for every start from the encoders; the starts are ranked with them, since the mean shape
    # alone tells a turned body from the right one less well than a shape in the input's pose does.
    r, t = starts.rotation, starts.translation
    beta, theta = encode_projections(prep, prep.z0[0].expand(B, -1), prep.z0[1].expand(B, -1), r, t, starts.size)
    D = len(beta) // B  # every rigid start once per depth
    r, t = r.repeat(D, 1, 1), t.repeat(D, 1)
    B = len(r)
    with torch.no_grad():
        x = model.decode(beta, theta)
        ranked = distance(prep, prep.to_input(x, r, t), SurfaceBVH(x, prep.tfaces), 2.0 * prep.radius)
    keep = torch.argsort(ranked)[: min(cfg.keep, B)]
    # Codes and rigid motion together, from the best starts.
    K = len(keep)
    r_keep = r[keep].clone()
    w = torch.zeros(K, starts.dof, device=dev, requires_grad=True)
    t = t[keep].clone().requires_grad_(True)
    beta, theta = beta[keep].clone().requires_grad_(True), theta[keep].clone().requires_grad_(True)
    bvh = SurfaceBVH(x[keep], prep.tfaces)
    opt = torch.optim.Adam([{"params": [beta, theta], "lr": cfg.lr_codes},
                            {"params": [w], "lr": cfg.lr_rotation},
                            {"params": [t], "lr": cfg.lr_translation * prep.radius}])
    b0, th0 = prep.z0
    clock = time.perf_counter()
    max_dist = 2.0 * prep.radius
    for _ in range(cfg.fit_iterations):
        x = model.decode(beta, theta)
        r = turn(w, starts.vertical) @ r_keep
        dist = distance(prep, prep.to_input(x, r, t), bvh, max_dist)
        prior = ((beta - b0) ** 2).mean(-1) + ((theta - th0) ** 2).mean(-1)
        loss = dist + cfg.prior_weight * prior
        opt.zero_grad()
        loss.sum().backward()
        opt.step()
        # Bound the queries as the fit closes in: far fewer BVH nodes to visit per query.
        max_dist = max(0.1 * prep.radius, min(max_dist, 8.0 * math.sqrt(float(dist.detach().min())) * prep.radius))
    with torch.no_grad():
        x = model.decode(beta, theta)
        r = turn(w, starts.vertical) @ r_keep
        dist = distance(prep, prep.to_input(x, r, t), bvh, 2.0 * prep.radius)
    seconds = time.perf_counter() - clock
    best = int(torch.argmin(dist))
    rest = prep.to_input(x[best : best + 1].detach(), r[best : best + 1].detach(), t[best : best + 1].detach())
    return LatentFit(rotation=r[best].detach().double().cpu().numpy(),
                     translation=t[best].detach().double().cpu().numpy(),
                     rest=rest, beta=beta[best].detach(), theta=theta[best].detach(), loss=float(dist[best]),
                     projected_loss=ranked.cpu().numpy().tolist(), losses=dist.cpu().numpy().tolist(),
                     seconds=seconds)
