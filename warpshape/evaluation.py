"""Evaluation metrics of the paper (pose transfer against a parametric model's ground truth)."""

from __future__ import annotations

import numpy as np
import torch


def pose_transfer_pairs(subjects, num_pairs: int, seed: int = 0) -> np.ndarray:
    """A fixed, seeded set of ``(A, B)`` mesh-index pairs from different subjects.

    Args:
        subjects: ``(N,)`` subject id per mesh (at least two subjects).
        num_pairs: number of pairs ``M``.
        seed: the draw depends on nothing else.

    Returns:
        ``(M, 2)`` int64; ``subjects[A] != subjects[B]`` for every row.
    """
    subjects = np.asarray(subjects)
    if np.unique(subjects).size < 2:
        raise ValueError("pose transfer needs meshes of at least two subjects")
    rng = np.random.default_rng([seed, 7])
    out = np.empty((0, 2), dtype=np.int64)
    while len(out) < num_pairs:
        cand = rng.integers(0, len(subjects), size=(2 * num_pairs, 2))
        cand = cand[subjects[cand[:, 0]] != subjects[cand[:, 1]]]
        out = np.concatenate([out, cand])
    return out[:num_pairs]


def centred(x: torch.Tensor) -> torch.Tensor:
    """``(..., V, 3)`` with each mesh's vertex mean subtracted."""
    return x - x.mean(dim=-2, keepdim=True)


@torch.no_grad()
def pose_transfer_errors(model, dataset, pairs: np.ndarray, batch_size: int = 32, device=None) -> np.ndarray:
    """Per-pair mean per-vertex Euclidean error (millimetres) of ``decode(beta_A, theta_B)``.

    The ground truth is the dataset's generator run with A's shape parameters and B's pose parameters;
    both meshes are centred, with no other alignment (the paper's Table 1 protocol).

    Args:
        model: a :class:`~warpshape.model.ShapePoseAutoencoder`.
        dataset: a parametric :class:`~warpshape.datasets.MeshDataset` (``dataset.parametric``).
        pairs: ``(M, 2)`` mesh indices into ``dataset``.

    Returns:
        ``(M,)`` float64 errors in mm.
    """
    if not dataset.parametric:
        raise ValueError(f"{dataset.name}: pose-transfer error needs a parametric dataset with generate()")
    device = device or next(model.parameters()).device
    out = []
    for s in range(0, len(pairs), batch_size):
        a, b = pairs[s : s + batch_size, 0], pairs[s : s + batch_size, 1]
        xa = torch.as_tensor(dataset.vertices[a], device=device)
        xb = torch.as_tensor(dataset.vertices[b], device=device)
        pred = centred(model.transfer(xa, xb)).double().cpu()
        truth = centred(torch.as_tensor(dataset.generate(dataset.shape_params[a], dataset.pose_params[b])).double())
        out.append((pred - truth).norm(dim=-1).mean(dim=-1).numpy() * 1000.0)
    return np.concatenate(out)
