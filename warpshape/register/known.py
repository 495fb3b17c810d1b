"""A mesh of the template's topology is its own registration: its vertices are the correspondence, so
only its rigid motion from the model's frame is estimated (:func:`known_frame`)."""

from __future__ import annotations

import numpy as np
import torch

from .config import RegisterConfig
from .prepare import rms_radius
from .rigid import axis_angle_matrix, kabsch

__all__ = ["known_frame", "vertex_correspondence"]


def known_frame(model, p: np.ndarray, mean: np.ndarray, config: RegisterConfig,
                oriented: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frame of a mesh of the template's topology in the model's: Kabsch onto the mean mesh, refined
    by fitting the codes and the rigid motion together to its vertices (the correspondence is known: no
    closest points), so that a bent pose is not taken for a turn of the whole body as far as the model
    can tell them apart.

    Args:
        model: the :class:`~warpshape.model.ShapePoseAutoencoder`.
        p: ``(V, 3)`` float64, the mesh's vertices in metres.
        mean: ``(V, 3)`` float64, the model's template (metres).
        config: the :class:`~warpshape.register.config.RegisterConfig` (its ``fit_iterations`` and step
            sizes).
        oriented: the mesh is in the model's orientation: it is only centred.

    Returns:
        ``rotation (3, 3)``, ``translation (3,)`` metres and ``canonical (V, 3)`` metres (the mesh in the
        model's frame, centred), float64, with ``rotation @ (p - translation) = canonical``.
    """
    device = model.data_mean.device
    r = np.eye(3) if oriented else kabsch(p, mean)[0]
    centre = p.mean(0)
    x = torch.as_tensor((p - centre) @ r.T, dtype=torch.float32, device=device)  # Kabsch-aligned, centred
    w = torch.zeros(3, device=device, requires_grad=True)
    shift = torch.zeros(3, device=device, requires_grad=True)
    with torch.no_grad():
        beta, theta = (z.clone() for z in model.encode(x[None]))
    beta.requires_grad_(True)
    theta.requires_grad_(True)
    radius = rms_radius(mean)
    opt = torch.optim.Adam([{"params": [beta, theta], "lr": config.lr_codes}, {"params": [w], "lr": config.lr_rotation},
                            {"params": [shift], "lr": config.lr_translation * radius}])
    for _ in range(0 if oriented else config.fit_iterations):
        y = x @ axis_angle_matrix(w).T + shift
        loss = ((model.decode(beta, theta)[0] - y) ** 2).sum(-1).mean() / radius**2
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        r = axis_angle_matrix(w).double().cpu().numpy() @ r
    canonical = (p - centre) @ r.T
    shift = canonical.mean(0)
    canonical -= shift
    return r, centre + r.T @ shift, canonical


def vertex_correspondence(faces: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Each of ``n`` vertices as a point of the faces ``(F, 3)`` int64 that use it.

    Returns:
        ``(n,)`` int64, a face holding each vertex (``-1`` for one in no face); ``(n, 3)`` float32 its
        barycentric coordinates there (one-hot at the vertex's corner; zeros for one in no face).
    """
    face_of = np.empty(n, dtype=np.int64)
    corner = np.empty(n, dtype=np.int64)
    for c in range(3):
        face_of[faces[:, c]] = np.arange(len(faces))
        corner[faces[:, c]] = c
    bary = np.zeros((n, 3), dtype=np.float32)
    bary[np.arange(n), corner] = 1.0
    used = np.zeros(n, dtype=bool)
    used[faces.reshape(-1)] = True
    face_of[~used] = -1
    bary[~used] = 0.0
    return face_of, bary
