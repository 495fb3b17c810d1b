"""Training triplets: (anchor, same subject in another pose, another subject), re-drawn every epoch.

For every anchor mesh ``i1``: ``i2`` is drawn uniformly among the other meshes of ``i1``'s subject and
``i3`` uniformly among the meshes of all other subjects. Draws depend only on ``(seed, epoch)``.
Vectorised: one sort of the subject ids, then O(N) array arithmetic per epoch (the authors' release
searched every pair in Python, quadratic in the dataset size).
"""

from __future__ import annotations

import numpy as np


class TripletSampler:
    """Triplets of mesh indices for the paper's training step.

    Args:
        subjects: ``(N,)`` integer subject id per mesh. Every subject needs at least 2 meshes and there
            must be at least 2 subjects.
        seed: base seed; epoch ``e`` uses ``numpy.random.default_rng([seed, e])``.

    Raises:
        ValueError: naming the offending subject, if the conditions above do not hold.
    """

    def __init__(self, subjects, seed: int = 0):
        subjects = np.asarray(subjects)
        if subjects.ndim != 1 or not np.issubdtype(subjects.dtype, np.integer):
            raise ValueError(f"subjects must be a 1-D integer array, got {subjects.shape} {subjects.dtype}")
        self.subjects = subjects.astype(np.int64)
        self.seed = int(seed)
        # meshes grouped by subject: order[start[g] : start[g] + count[g]] are subject g's meshes
        self._order = np.argsort(self.subjects, kind="stable")
        ids, self._start, self._count = np.unique(self.subjects[self._order], return_index=True, return_counts=True)
        if len(ids) < 2:
            raise ValueError(f"triplets need at least 2 subjects, got {len(ids)}")
        if np.any(self._count < 2):
            raise ValueError(f"subject {int(ids[np.argmax(self._count < 2)])} has a single mesh; it cannot form a pair")
        group = np.repeat(np.arange(len(ids)), self._count)  # group of each sorted position
        self._group_of = np.empty(len(subjects), dtype=np.int64)
        self._group_of[self._order] = group
        self._pos_of = np.empty(len(subjects), dtype=np.int64)  # position of each mesh within its group
        self._pos_of[self._order] = np.arange(len(subjects)) - self._start[group]

    def __len__(self) -> int:
        return len(self.subjects)

    def triplets(self, epoch: int) -> np.ndarray:
        """``(N, 3)`` int64 rows ``(i1, i2, i3)``, one per anchor ``i1 = 0 .. N-1``."""
        rng = np.random.default_rng([self.seed, int(epoch)])
        n = len(self.subjects)
        g = self._group_of
        start, count = self._start[g], self._count[g]
        # i2: skip ahead 1 .. count-1 places, cyclically within the group (never the anchor itself)
        step = 1 + np.floor(rng.random(n) * (count - 1)).astype(np.int64)
        i2 = self._order[start + (self._pos_of + step) % count]
        # i3: a uniform position among the n - count meshes outside the group, skipping the group
        r = np.floor(rng.random(n) * (n - count)).astype(np.int64)
        r = np.where(r >= start, r + count, r)
        i3 = self._order[r]
        return np.stack([np.arange(n, dtype=np.int64), i2, i3], axis=1)

    def batches(self, epoch: int, batch_size: int, drop_last: bool = False):
        """The epoch's triplets in a random order (same ``(seed, epoch)`` stream), as ``(B, 3)`` arrays."""
        t = self.triplets(epoch)
        perm = np.random.default_rng([self.seed, int(epoch), 1]).permutation(len(t))
        end = len(t) - len(t) % batch_size if drop_last else len(t)
        for s in range(0, end, batch_size):
            yield t[perm[s : s + batch_size]]


def sample_triplets(subjects, epoch: int, seed: int = 0) -> np.ndarray:
    """Shorthand for ``TripletSampler(subjects, seed).triplets(epoch)``: ``(N, 3)`` int64."""
    return TripletSampler(subjects, seed).triplets(epoch)
