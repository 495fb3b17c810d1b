"""What the body-model tests share: an obviously-correct skinning and smplx's (the field's reference LBS,
written independently of warpshape) to compare the one LBS with, and a stand-in for chumpy so that tests
can write pickles holding chumpy objects, as the released ones do."""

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


def _float64(a):
    import torch

    return torch.as_tensor(np.asarray(a, dtype=np.float64))


def smplx_skinning(vertices, joints, rotations, parents, weights) -> np.ndarray:
    """Linear blend skinning as ``smplx.lbs.lbs`` does it (its chain, ``batch_rigid_transform``, then
    its blend of 4 x 4 transforms), for joints given per mesh rather than regressed.

    Args:
        vertices: ``(M, V, 3)`` rest vertices; joints: ``(M, J, 3)``; rotations: ``(M, J, 3, 3)``;
        parents: ``(J,)`` (the root's ignored); weights: ``(V, J)``.

    Returns:
        ``(M, V, 3)`` float64 posed vertices.
    """
    import torch
    from smplx.lbs import batch_rigid_transform

    v, rot = _float64(vertices), _float64(rotations)
    m, j = rot.shape[:2]
    _, A = batch_rigid_transform(rot, _float64(joints), torch.as_tensor(np.asarray(parents), dtype=torch.long),
                                 dtype=torch.float64)
    T = torch.matmul(_float64(weights).expand(m, -1, -1), A.reshape(m, j, 16)).reshape(m, -1, 4, 4)
    homogeneous = torch.cat([v, torch.ones(m, v.shape[1], 1, dtype=torch.float64)], dim=2)
    return torch.matmul(T, homogeneous[..., None])[:, :, :3, 0].numpy()


def smplx_body(arrays: dict, parents, betas, pose) -> np.ndarray:
    """An SMPL-family model posed by ``smplx.lbs.lbs`` itself, on rotation matrices from SciPy.

    Args:
        arrays: ``v_template (V, 3)``, ``shapedirs (V, 3, B)``, ``posedirs (V, 3, 9 (J - 1))``,
            ``J_regressor (J, V)``, ``weights (V, J)``; parents: ``(J,)``; betas: ``(M, B)``;
            pose: ``(M, 3 J)`` axis-angle (radians).

    Returns:
        ``(M, V, 3)`` float64 posed vertices, not centred.
    """
    import torch
    from scipy.spatial.transform import Rotation
    from smplx.lbs import lbs

    m, j = len(betas), len(parents)
    rot = Rotation.from_rotvec(np.asarray(pose, dtype=np.float64).reshape(-1, 3)).as_matrix().reshape(m, j, 9)
    posedirs = np.asarray(arrays["posedirs"], dtype=np.float64)
    verts, _ = lbs(_float64(betas), _float64(rot), _float64(arrays["v_template"])[None],
                   _float64(arrays["shapedirs"]), _float64(posedirs.reshape(-1, posedirs.shape[-1]).T),
                   _float64(arrays["J_regressor"]), torch.as_tensor(np.asarray(parents), dtype=torch.long),
                   _float64(arrays["weights"]), pose2rot=False)
    return verts.numpy()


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
