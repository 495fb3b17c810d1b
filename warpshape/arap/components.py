"""Connected components of a topology that hold no anchor, and the pseudo-anchors that make their
global step solvable.

A component without an anchor leaves its translation free (the Laplacian is singular there). Every
backend holds its lowest vertex at the guess while solving, then translates the component so that its
centroid is the guess's; the NumPy reference finds the same components with SciPy on its own.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.sparse.csgraph import connected_components

from ..mesh import Template

__all__ = ["Components"]


class Components:
    """Connected components of a topology, for the pseudo-anchors of the Warp and torch backends.

    Attributes:
        labels: ``(V,)`` int64 component of every vertex; ``0 .. count - 1`` for the components with
            faces, ``count`` for vertices no face uses (they stay at the guess and are never pinned).
        count: number of components with at least one face.
        first: ``(count,)`` int64 the lowest vertex of each component (the one pinned when unanchored).
        sizes: ``(count,)`` int64 vertices per component.
    """

    def __init__(self, template: Template, device):
        V = template.num_vertices
        _, raw = connected_components(template.adjacency(), directed=False)
        used = template.degrees > 0
        kept, labels = np.unique(raw[used], return_inverse=True)
        self.count = len(kept)
        full = np.full(V, self.count, dtype=np.int64)
        full[used] = labels
        first = np.full(self.count, V, dtype=np.int64)
        np.minimum.at(first, labels, np.nonzero(used)[0])
        self.labels = torch.as_tensor(full, device=device)
        self.first = torch.as_tensor(first, device=device)
        self.sizes = torch.as_tensor(np.bincount(labels, minlength=self.count), device=device)

    def unanchored(self, anchors: torch.Tensor) -> torch.Tensor:
        """``(B, count)`` bool: the components that hold no anchor of each sample ``anchors (B, K)``."""
        hit = torch.zeros(anchors.shape[0], self.count + 1, dtype=torch.bool, device=anchors.device)
        hit.scatter_(1, self.labels[anchors], True)
        return ~hit[:, : self.count]

    def pins(self, free: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """``(B, P)`` the first vertex of every unanchored component (``free (B, count)``), per sample;
        samples with fewer repeat their first anchor, which is held already."""
        P = int(free.sum(1).max())
        pins = anchors[:, :1].expand(-1, P).clone()
        for b in torch.nonzero(free.any(1)).flatten().tolist():
            reps = self.first[free[b]]
            pins[b, : len(reps)] = reps
        return pins

    def recentre(self, y: torch.Tensor, guess: torch.Tensor, free: torch.Tensor) -> None:
        """Translate every unanchored component of ``y (B, V, 3)`` in place so that its centroid is the
        one of ``guess``; ``free (B, count)`` from :meth:`unanchored`."""
        B = y.shape[0]
        lab = self.labels.expand(B, -1)[..., None].expand(-1, -1, 3)  # (B, V, 3)
        sums = torch.zeros(B, self.count + 1, 3, dtype=torch.float64, device=y.device)
        sums.scatter_add_(1, lab, (guess - y).to(torch.float64))
        shift = sums[:, : self.count] / self.sizes[None, :, None]
        shift = torch.where(free[..., None], shift, torch.zeros_like(shift))
        shift = torch.cat([shift, shift.new_zeros(B, 1, 3)], 1)  # isolated vertices: no shift
        y += torch.gather(shift, 1, lab).to(y.dtype)

