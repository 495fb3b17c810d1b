"""The rigid stage of a registration: the frames the fit starts from, and the rigid motion (and size) of
the mean mesh fitted alone from each of them.

The input's principal axes (area-weighted) are turned onto the template's; their signs are ambiguous,
so the four proper sign choices (and the input's own orientation) are all tried, and the fit decides.
An upright input turns about the vertical only.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from ..surface import SurfaceBVH, surface_points
from .prepare import Prepared

__all__ = ["axis_angle_matrix", "kabsch", "rotation_candidates", "turn", "RigidStarts", "rigid_distance",
           "fit_rigid"]


def axis_angle_matrix(w: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` axis-angle vectors (radians) -> ``(..., 3, 3)`` rotation matrices in ``w``'s dtype
    (Rodrigues), differentiable, including at zero (series expansion below 1e-4 rad)."""
    theta2 = (w * w).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    theta = theta2.clamp_min(1e-16).sqrt()
    small = theta2 < 1e-8
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-16))
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    k = torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(*w.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The proper rotation ``R`` and translation ``t`` minimising ``sum_i w_i ||R x_i + t - y_i||^2``.

    Args:
        source, target: ``(N, 3)`` corresponding points; weights: ``(N,)`` (default uniform).

    Returns:
        ``R (3, 3)``, ``t (3,)`` float64.
    """
    x = np.asarray(source, dtype=np.float64)
    y = np.asarray(target, dtype=np.float64)
    w = np.ones(len(x)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    cx, cy = w @ x, w @ y
    h = (x - cx).T @ ((y - cy) * w[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cy - r @ cx


def _principal_axes(points: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``(3, 3)`` columns: the weighted principal axes of ``points``, largest variance first, det +1."""
    w = weights / weights.sum()
    c = w @ points
    d = points - c
    cov = (d * w[:, None]).T @ d
    _, vecs = np.linalg.eigh(cov)
    axes = vecs[:, ::-1].copy()
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return axes


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation turning unit vector ``a`` onto unit vector ``b`` (about their common normal)."""
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        if c > 0:
            return np.eye(3)
        # a half turn about any axis perpendicular to a
        p = np.eye(3)[np.argmin(np.abs(a))]
        axis = np.cross(a, p)
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    return axis_angle_matrix(torch.as_tensor(axis * angle, dtype=torch.float64)).numpy()


def rotation_candidates(source: np.ndarray, source_w: np.ndarray, target: np.ndarray, target_w: np.ndarray,
                        up: np.ndarray | None = None, target_up: np.ndarray | None = None) -> np.ndarray:
    """``(C, 3, 3)`` rotations that turn ``source`` (centred on its weighted centroid) towards ``target``.

    Without ``up``: the four proper sign choices of the principal axes (largest variance onto largest),
    then the identity. With ``up`` (the source's vertical) and ``target_up``: the rotation taking one
    onto the other, followed by the four quarter turns about the vertical that start from the
    horizontal principal axes' alignment.

    Args:
        source: ``(N, 3)`` float64 points; source_w: ``(N,)`` their weights (areas, any unit).
        target: ``(T, 3)`` float64 points; target_w: ``(T,)`` their weights.
        up, target_up: ``(3,)`` the two verticals, or ``None``.

    Returns:
        ``(5, 3, 3)`` without ``up``, ``(4, 3, 3)`` with it, float64.
    """
    if up is None:
        a_s, a_t = _principal_axes(source, source_w), _principal_axes(target, target_w)
        signs = [(1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)]
        out = [a_t @ np.diag(s) @ a_s.T for s in signs] + [np.eye(3)]
        return np.stack(out)
    r_up = _rotation_between(up / np.linalg.norm(up), target_up / np.linalg.norm(target_up))
    s = source @ r_up.T

    def horizontal(points, weights, vertical):
        w = weights / weights.sum()
        d = points - w @ points
        d = d - np.outer(d @ vertical, vertical)
        cov = (d * w[:, None]).T @ d
        _, vecs = np.linalg.eigh(cov)
        return vecs[:, -1]

    u = target_up / np.linalg.norm(target_up)
    hs, ht = horizontal(s, source_w, u), horizontal(target, target_w, u)
    angle = math.atan2(float(np.cross(hs, ht) @ u), float(hs @ ht))
    return np.stack([_rotation_about(u, angle + k * math.pi / 2) @ r_up for k in range(4)])


def turn(w: torch.Tensor, vertical: torch.Tensor | None) -> torch.Tensor:
    """``(B, 3, 3)`` the fit's correction of each start's rotation (``w``'s dtype), from ``w`` ``(B, 3)``
    (axis-angle, radians) or, with ``vertical`` ``(3,)`` (unit), ``(B, 1)`` (an angle about it, radians)."""
    return axis_angle_matrix(w if vertical is None else w * vertical)


@dataclass
class RigidStarts:
    """The starts of the latent fit, from :func:`fit_rigid`.

    Attributes:
        rotation: ``(B, 3, 3)`` float32, model -> input frame (an input point lies at
            ``rotation^T (x - translation) + centroid``, :meth:`~warpshape.register.prepare.Prepared.to_input`).
        translation: ``(B, 3)`` float32 metres, in the model's frame at the input's size.
        size: ``(B,)`` float32, the size factor of the mean mesh that fitted.
        vertical: ``(3,)`` float32, the model's vertical for an upright input (the fit then turns each
            start about it only, :func:`turn`), or ``None``.
        loss: ``(B,)`` float32, the final distance of each start (template radii squared).
        seconds: wall time of the stage.
    """

    rotation: torch.Tensor
    translation: torch.Tensor
    size: torch.Tensor
    vertical: torch.Tensor | None
    loss: torch.Tensor
    seconds: float

    @property
    def dof(self) -> int:
        """Parameters of a turn: 3 (axis-angle), 1 (an angle about :attr:`vertical`)."""
        return 3 if self.vertical is None else 1


def rigid_distance(prep: Prepared, x0_bvh: SurfaceBVH, x0, x0_sample, r, t, s, max_dist: float):
    """:func:`~warpshape.register.fit.distance` for one fixed mesh ``x0 (V, 3)`` (model frame; its
    vertices ``prep.rigid_t_sample``: ``x0_sample (T, 3)``) under the motions ``r (B, 3, 3)``, ``t (B, 3)``
    and size factors ``s (B,)``: the input's points are moved into the model's frame instead, so that
    one tree of ``x0`` serves every start and no tree is refitted.

    Returns:
        ``(B,)`` in template radii squared, differentiable in ``r``, ``t``, ``s``.
    """
    q = (prep.rigid_sample_p - prep.centroid) @ r.transpose(1, 2) / s[:, None, None] + t[:, None, :]  # model frame
    fi, bary = x0_bvh.closest(q, max_dist / float(s.detach().min()))
    on_x = surface_points(x0[None].expand(len(q), -1, -1), prep.tfaces, fi.clamp_min(0), bary)
    d_in = ((q - on_x) ** 2).sum(-1) * (fi >= 0) * s[:, None] ** 2  # in the input's units
    y = prep.to_input(x0_sample[None].expand(len(q), -1, -1), r, t, s)
    to_input = prep.to_input_distance(y, prep.rigid_t_sample_w, max_dist)
    return ((d_in * prep.rigid_sample_w).sum(-1) + to_input) / prep.radius**2


def fit_rigid(prep: Prepared, up: np.ndarray | None, model_up: np.ndarray, oriented: bool) -> RigidStarts:
    """The rigid motion and size of the mean mesh, fitted (Adam) from every candidate frame.

    Args:
        prep: the prepared input and template (:class:`~warpshape.register.prepare.Prepared`).
        up: ``(3,)`` the input's vertical (unit), or ``None`` for any orientation.
        model_up: ``(3,)`` the template's vertical (unit).
        oriented: the input is in the model's orientation: one start, unturned.

    Returns:
        :class:`RigidStarts`, one per candidate frame.
    """
    cfg, dev = prep.config, prep.device
    clock = time.perf_counter()
    if oriented:
        rotations, vertical = np.eye(3)[None], None
    else:
        rotations = rotation_candidates(prep.p_np - prep.c, prep.areas_np, prep.mean_np - prep.t_centroid,
                                        prep.t_w_np, up, model_up)
        # An upright input turns about the vertical only: one angle per start instead of an axis-angle.
        vertical = None if up is None else torch.as_tensor(model_up, dtype=torch.float32, device=dev)
    B = len(rotations)
    r0 = torch.as_tensor(rotations, dtype=torch.float32, device=dev)
    w = torch.zeros(B, 3 if vertical is None else 1, device=dev, requires_grad=True)
    t = torch.as_tensor(np.tile(prep.t_centroid, (B, 1)), dtype=torch.float32, device=dev).requires_grad_(True)
    # The size of the mean shape is fitted too, in this stage only: the shape code carries size, and
    # the encoders find it once the mean shape, scaled, is projected onto the input.
    log_s = torch.full((B,), math.log(prep.size_ratio), device=dev, requires_grad=True)
    x0 = prep.mean_mesh
    x0_bvh, x0_sample = SurfaceBVH(x0, prep.tfaces), x0[prep.rigid_t_sample]
    opt = torch.optim.Adam([{"params": [w], "lr": cfg.lr_rotation},
                            {"params": [t], "lr": cfg.lr_translation * prep.radius},
                            {"params": [log_s], "lr": cfg.lr_translation}])
    for _ in range(cfg.rigid_iterations):
        r = turn(w, vertical) @ r0
        loss = rigid_distance(prep, x0_bvh, x0, x0_sample, r, t, log_s.exp(), 2.0 * prep.radius)
        opt.zero_grad()
        loss.sum().backward()
        opt.step()
    with torch.no_grad():
        r = turn(w, vertical) @ r0
        loss = rigid_distance(prep, x0_bvh, x0, x0_sample, r, t, log_s.exp(), 2.0 * prep.radius)
    size = log_s.detach().exp()
    return RigidStarts(rotation=r.detach(), translation=t.detach() * size[:, None],  # model frame, input's size
                       size=size, vertical=vertical, loss=loss.detach(), seconds=time.perf_counter() - clock)
