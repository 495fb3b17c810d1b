"""What the body-model tests share: an obviously-correct skinning to compare the one LBS with, and a
stand-in for chumpy so that tests can write pickles holding chumpy objects, as the released ones do."""

from __future__ import annotations

import sys
import types

import numpy as np


def naive_skinning(arrays: dict, parents, betas, pose, rows=slice(None)) -> np.ndarray:
    """An SMPL-family model posed with per-joint 4 x 4 matrices and a loop over vertices (one mesh).

    Args:
        arrays: a model file's arrays (``v_template (V, 3)``, ``shapedirs (V, 3, B)``, ``posedirs
            (V, 3, 9 (J - 1))``, ``J_regressor (J, V)``, ``weights (V, J)``).
        parents: ``(J,)`` parent per joint, the root's first.
        betas: ``(B',)`` shape coefficients; pose: ``(3 J,)`` axis-angle (radians).
        rows: the vertices to pose (a slice or index array; every vertex by default).

    Returns:
        ``(R, 3)`` float64 posed vertices at ``rows``, not centred.
    """
    from scipy.spatial.transform import Rotation

    v = arrays["v_template"] + arrays["shapedirs"][:, :, : len(betas)] @ betas
    J = arrays["J_regressor"] @ v
    R = Rotation.from_rotvec(np.asarray(pose).reshape(-1, 3)).as_matrix()
    v = v + arrays["posedirs"] @ np.concatenate([(R[j] - np.eye(3)).ravel() for j in range(1, len(R))])
    G = []
    for j in range(len(R)):
        local = np.eye(4)
        local[:3, :3] = R[j]
        local[:3, 3] = J[j] - (J[parents[j]] if j else 0)
        G.append(local if j == 0 else G[parents[j]] @ local)
    idx = np.arange(len(v))[rows]
    out = np.zeros((len(idx), 3))
    for k, i in enumerate(idx):
        for j in range(len(R)):
            out[k] += arrays["weights"][i, j] * (G[j] @ np.append(v[i] - J[j], 1.0))[:3]
    return out


def fake_chumpy(monkeypatch):
    """Install a stand-in ``chumpy`` whose ``Ch`` pickles as chumpy's does (its ``__dict__`` without the
    caches); returns ``Ch``. Remove it from ``sys.modules`` before reading, to show the reader needs none."""
    pkg, mod = types.ModuleType("chumpy"), types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = np.asarray(x)
            self._cache, self._parents = {}, {}

        def __getstate__(self):
            return {k: v for k, v in self.__dict__.items() if k not in ("_cache", "_parents")}

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    mod.Ch, pkg.ch = Ch, mod
    monkeypatch.setitem(sys.modules, "chumpy", pkg)
    monkeypatch.setitem(sys.modules, "chumpy.ch", mod)
    return Ch
