"""Meshes to try a model on: held-out meshes of a dataset, or a shipped model's own held-out samples, as
mesh files that every other command reads (the ``warpshape-export`` command: :mod:`warpshape.cli.export`).

Each mesh is in the dataset's topology (the template's), in metres, centred: ``warpshape-transfer``,
``-interpolate``, ``-retrieve`` and ``-register`` take them as they are.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["export_meshes", "pick_meshes"]


def pick_meshes(subjects: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """``count`` rows of a split, each from another subject while subjects last (then a second mesh of
    each, and so on), so that any two make a pose transfer between subjects.

    Args:
        subjects: ``(N,)`` int, the subject of each row; count: rows wanted (at most ``N``); seed: which.

    Returns:
        ``(min(count, N),)`` int64 rows, no row twice.
    """
    subjects = np.asarray(subjects)
    rng = np.random.default_rng(seed)
    order = [rng.permutation(np.flatnonzero(subjects == s)) for s in rng.permutation(np.unique(subjects))]
    rows, depth = [], 0
    while len(rows) < min(count, len(subjects)):
        for rows_of in order:
            if depth < len(rows_of) and len(rows) < count:
                rows.append(int(rows_of[depth]))
        depth += 1
    return np.array(rows, dtype=np.int64)


def export_meshes(vertices, faces, out, name: str, fmt: str = "obj", overwrite: bool = False) -> list[Path]:
    """Write meshes ``(K, V, 3)`` (metres) with ``faces (F, 3)`` as ``out/<name>_<k>.<fmt>``, atomically.

    Raises:
        ValueError: before anything is written, if a file of those names exists and ``overwrite`` is off.
    """
    from .mesh import save_mesh

    out = Path(out)
    paths = [out / f"{name}_{k}.{fmt}" for k in range(len(vertices))]
    there = [p for p in paths if p.exists()]
    if there and not overwrite:
        more = f" (and {len(there) - 1} more)" if len(there) > 1 else ""
        raise ValueError(f"--out {out}: {there[0].name}{more} exists; pass --overwrite to replace it")
    for path, v in zip(paths, vertices):
        save_mesh(path, v, faces)
    return paths
