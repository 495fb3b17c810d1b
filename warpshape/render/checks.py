"""Input checks of the picture functions: arrays or tensors in, float64 arrays out, one clear
``ValueError`` naming the argument otherwise."""

from __future__ import annotations

import numpy as np

from ..mesh import check_vertices


def as_array(x, name: str) -> np.ndarray:
    """``x`` (array, list or tensor on any device) as a float64 array."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric array ({exc})") from None
    return a


def check_meshes(x, name: str, lead: tuple, num_vertices: int | None = None) -> np.ndarray:
    """Check ``x`` is ``(*lead, V, 3)`` (``None`` in ``lead``: any size) with finite values."""
    a = as_array(x, name)
    want = "(" + ", ".join("?" if n is None else str(n) for n in lead) + (", " if lead else "") + "V, 3)"
    if a.ndim != len(lead) + 2 or a.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    for have, need in zip(a.shape, lead):
        if need is not None and have != need:
            raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    if a.shape[-2] == 0 or any(n == 0 for n in a.shape[:-2]):
        raise ValueError(f"{name}: empty, shape {a.shape}")
    check_vertices(a, num_vertices, name=name)
    return a


def check_titles(titles, n: int, name: str, default) -> list[str]:
    """``n`` captions: ``titles`` as strings, or ``default(i)`` for each ``i`` when ``titles`` is None."""
    if titles is None:
        return [default(i) for i in range(n)]
    titles = [str(t) for t in titles]
    if len(titles) != n:
        raise ValueError(f"{name}: expected {n} titles, got {len(titles)}")
    return titles
