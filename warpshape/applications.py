"""The paper's applications of a trained model: pose transfer (Fig. 5), interpolation in one code with
the other held (Fig. 6), and retrieval by shape code or by pose code (Table 2).

Each takes meshes in the model's template topology, in its frame and units (metres), as NumPy arrays,
and returns NumPy arrays; :mod:`warpshape.inputs` turns mesh files of any topology into such meshes.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["MAX_STEPS", "interpolate", "retrieve", "transfer"]

# An interpolation's meshes are held and written together: a bound keeps a typo (100000) from filling
# the memory; a strip wider than this shows nothing more.
MAX_STEPS = 1000


def _device(model) -> torch.device:
    return next(model.parameters()).device


@torch.no_grad()
def transfer(model, shape_mesh: np.ndarray, pose_meshes: np.ndarray) -> np.ndarray:
    """The shape of ``shape_mesh (V, 3)`` in each pose of ``pose_meshes (P, V, 3)`` (metres).

    Returns:
        ``(P, V, 3)`` float32, each mesh centred.
    """
    dev = _device(model)
    pose = torch.as_tensor(np.asarray(pose_meshes, dtype=np.float32), device=dev)
    shape = torch.as_tensor(np.asarray(shape_mesh, dtype=np.float32), device=dev)[None].expand(len(pose), -1, -1)
    out = model.transfer(shape.contiguous(), pose)
    return (out - out.mean(dim=1, keepdim=True)).cpu().numpy()


@torch.no_grad()
def interpolate(model, start: np.ndarray, end: np.ndarray, what: str, steps: int) -> np.ndarray:
    """Meshes along a straight line in one code, the other code held at ``start``'s.

    Args:
        start, end: ``(V, 3)`` meshes (metres).
        what: ``"shape"`` (interpolate beta, keep start's theta) or ``"pose"`` (theta, keep start's beta).
        steps: number of meshes ``S``, from 2 to :data:`MAX_STEPS`, both ends included.

    Returns:
        ``(S, V, 3)`` float32, each mesh centred.
    """
    if what not in ("shape", "pose"):
        raise ValueError(f"what must be 'shape' or 'pose', got {what!r}")
    if not 2 <= steps <= MAX_STEPS:
        raise ValueError(f"steps must be from 2 to {MAX_STEPS}, got {steps}")
    dev = _device(model)
    x = torch.as_tensor(np.stack([start, end]).astype(np.float32), device=dev)
    beta, theta = model.encode(x)
    t = torch.linspace(0, 1, steps, device=dev)[:, None]
    if what == "shape":
        b, th = beta[0] + t * (beta[1] - beta[0]), theta[0].expand(steps, -1)
    else:
        b, th = beta[0].expand(steps, -1), theta[0] + t * (theta[1] - theta[0])
    out = model.decode(b.contiguous(), th.contiguous())
    return (out - out.mean(dim=1, keepdim=True)).cpu().numpy()


@torch.no_grad()
def retrieve(model, query: np.ndarray, gallery: np.ndarray, by: str, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` gallery meshes nearest to ``query`` by the Euclidean distance of their ``"shape"`` or
    ``"pose"`` codes.

    Args:
        query: ``(V, 3)``; gallery: ``(N, V, 3)`` (metres); k: answers wanted (at least 1; at most ``N``
            come back).

    Returns:
        ``(min(k, N),)`` int64 indices into ``gallery``, nearest first, and their float64 code distances.
    """
    from .evaluation import encode_all

    if by not in ("shape", "pose"):
        raise ValueError(f"by must be 'shape' or 'pose', got {by!r}")
    qb, qt = encode_all(model, np.asarray(query, dtype=np.float32)[None])
    gb, gt = encode_all(model, gallery)
    q, g = (qb, gb) if by == "shape" else (qt, gt)
    d = np.linalg.norm(g - q, axis=1)
    order = np.argsort(d, kind="stable")[: max(1, int(k))]
    return order, d[order]
