"""A trained model's pose-transfer grid on dataset meshes (the paper's Fig. 5, with its numbers).

One path for the grid that ``Trainer.draw`` writes after training and the one ``warpshape-render
--checkpoint`` draws: pick the meshes (:func:`grid_indices`), transfer every shape row to every pose
column and build the generator's ground truth (:func:`transfer_cells`), draw
(:func:`~warpshape.render.figures.pose_transfer_grid`).

Predictions and ground truth are both centred per mesh and compared with no other alignment, exactly
as :func:`warpshape.evaluation.pose_transfer_errors` does, so a cell's mm caption is the pose-transfer
error that ``warpshape-eval`` reports for that pair.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from .figures import pose_transfer_grid


class TransferCells(NamedTuple):
    """The meshes of a pose-transfer grid of ``R`` shape rows and ``C`` pose columns.

    Attributes:
        shapes: ``(R, V, 3)`` float32 shape sources, as stored (centred).
        poses: ``(C, V, 3)`` float32 pose sources.
        results: ``(R, C, V, 3)`` float64 ``decode(beta_r, theta_c)``, centred per mesh.
        truth: ``(R, C, V, 3)`` float64 generator's meshes of row ``r``'s shape parameters in column
            ``c``'s pose parameters, centred per mesh; ``None`` where the data cannot build them.
    """

    shapes: np.ndarray
    poses: np.ndarray
    results: np.ndarray
    truth: np.ndarray | None


def grid_indices(dataset, size: int) -> tuple[list[int], list[int]]:
    """Mesh indices for a ``size x size`` grid on one dataset.

    Returns:
        ``rows``: the first mesh of each of the first ``size`` subjects (in order of first appearance);
        ``cols``: up to ``size`` meshes spread evenly over the dataset, first and last included.
    """
    _, first = np.unique(dataset.subjects, return_index=True)
    rows = [int(i) for i in np.sort(first)[:size]]
    cols = [int(i) for i in np.linspace(0, len(dataset) - 1, min(size, len(dataset))).round().astype(int)]
    return rows, list(dict.fromkeys(cols))


def strip_indices(dataset) -> tuple[int, int]:
    """The two meshes of an interpolation strip (Fig. 6) on one dataset.

    Returns:
        ``(a, b)``: ``a`` the first mesh of the first subject; ``b`` the mesh of the second subject
        (in order of first appearance) farthest from that subject's own first mesh, by the mean
        per-vertex distance of the centred meshes, so that the pose row shows a change of pose even
        where every subject starts at the same rest pose or neutral face. Of a subject with more than
        256 meshes (an AMASS subject made on demand), 256 evenly spaced ones are the candidates.

    Raises:
        ValueError: if the dataset has fewer than two subjects.
    """
    rows, _ = grid_indices(dataset, 2)
    if len(rows) < 2:
        raise ValueError("one subject; an interpolation needs two")
    second = np.flatnonzero(np.asarray(dataset.subjects) == dataset.subjects[rows[1]])
    second = second[np.unique(np.linspace(0, len(second) - 1, min(len(second), 256)).round().astype(int))]
    meshes = np.asarray(dataset.vertices[second], dtype=np.float64)
    meshes = meshes - meshes.mean(axis=1, keepdims=True)
    distance = np.linalg.norm(meshes - meshes[0], axis=-1).mean(axis=-1)
    return rows[0], int(second[int(np.argmax(distance))])


def can_build_truth(shape_rows: Sequence[tuple], poses) -> bool:
    """Whether ``poses.generate`` can rebuild every cell from the rows' shape parameters."""
    return (poses.parametric and poses.pose_params is not None
            and all(d.shape_params is not None and d.parametric for d, _ in shape_rows))


def transfer_cells(model, shape_rows: Sequence[tuple], poses, pose_indices: Sequence[int], *,
                   truth: bool = True, device=None, batch_size: int = 32) -> TransferCells:
    """Transfer every shape row to every pose column, and build the ground truth where possible.

    Args:
        model: a :class:`~warpshape.model.ShapePoseAutoencoder` (run in eval mode, under ``no_grad``;
            its mode is restored afterwards).
        shape_rows: ``R`` ``(dataset, index)`` pairs: the shape sources (they may come from several
            splits of one dataset, e.g. a test split topped up from the training split).
        poses: the :class:`~warpshape.datasets.MeshDataset` of the pose sources; its generator builds
            the ground truth.
        pose_indices: ``C`` mesh indices into ``poses``.
        truth: build the ground truth (when :func:`can_build_truth`); ``False``: never.
        device: where the model runs (default: where its parameters are).
        batch_size: meshes per forward pass.

    Returns:
        :class:`TransferCells`.
    """
    import torch

    from ..evaluation import centred

    if len(shape_rows) == 0 or len(pose_indices) == 0:
        raise ValueError("a pose-transfer grid needs at least one shape row and one pose column")
    device = torch.device(device) if device is not None else next(model.parameters()).device
    shapes = np.stack([d.vertices[i] for d, i in shape_rows]).astype(np.float32)
    cols = np.asarray(pose_indices, dtype=np.int64)
    pose_meshes = np.asarray(poses.vertices[cols], dtype=np.float32)
    R, C = len(shapes), len(pose_meshes)
    a = np.repeat(np.arange(R), C)  # cell (r, c) is pair r * C + c
    b = np.tile(np.arange(C), R)
    was_training = model.training
    model.eval()
    results = []
    try:
        with torch.no_grad():
            for s in range(0, R * C, batch_size):
                xa = torch.as_tensor(shapes[a[s : s + batch_size]], device=device)
                xb = torch.as_tensor(pose_meshes[b[s : s + batch_size]], device=device)
                results.append(centred(model.transfer(xa, xb)).double().cpu().numpy())
    finally:
        model.train(was_training)
    results = np.concatenate(results).reshape(R, C, -1, 3)
    true = None
    if truth and can_build_truth(shape_rows, poses):
        shape_params = np.stack([d.shape_params[i] for d, i in shape_rows])
        meshes = poses.generate(shape_params[a], poses.pose_params[cols][b])
        true = centred(torch.as_tensor(meshes).double()).numpy().reshape(R, C, -1, 3)
    return TransferCells(shapes, pose_meshes, results, true)


def subject_name(dataset, i: int) -> str:
    """A caption for mesh ``i``'s subject: its family and id (animals), its name (folders), or its id."""
    subject = int(dataset.subjects[i])
    if dataset.families is not None and len(dataset.family_names):
        return f"{dataset.family_names[int(dataset.families[i])]} {subject}"
    if dataset.subject_names and subject < len(dataset.subject_names):
        return str(dataset.subject_names[subject])
    return f"subject {subject}"


def model_pose_transfer_grid(model, path, shape_rows: Sequence[tuple], poses, pose_indices: Sequence[int], *,
                             error: bool = True, shape_titles=None, pose_titles=None, title: str | None = None,
                             view=None, scale: str = "shared", device=None) -> Path:
    """Draw a model's pose transfers between dataset meshes, coloured by error where the truth exists.

    Args:
        model: a trained :class:`~warpshape.model.ShapePoseAutoencoder`.
        path: the PNG to write.
        shape_rows, poses, pose_indices, device: as for :func:`transfer_cells`.
        error: colour the cells by per-vertex error in mm against the generator's truth, where the data
            has one (``False``: plain colours).
        shape_titles, pose_titles: captions (default: :func:`subject_name` with the split for rows,
            the subject and mesh index for columns).
        title, view, scale: as for :func:`~warpshape.render.figures.pose_transfer_grid`.

    Returns:
        ``path`` as a ``Path``.
    """
    cells = transfer_cells(model, shape_rows, poses, pose_indices, truth=error, device=device)
    if shape_titles is None:
        shape_titles = [f"{subject_name(d, i)} ({d.split})" for d, i in shape_rows]
    if pose_titles is None:
        pose_titles = [f"{subject_name(poses, i)}, mesh {int(i)}" for i in pose_indices]
    return pose_transfer_grid(cells.shapes, cells.poses, cells.results, poses.faces, path,
                              shape_titles=shape_titles, pose_titles=pose_titles, title=title,
                              ground_truth=cells.truth, view=view, scale=scale)
