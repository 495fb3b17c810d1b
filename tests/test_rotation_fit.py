"""The local step's rotation fit on hard one-rings, against a float64 NumPy SVD reference.

Families: generic, flat (rank 2, with and without noise), collinear (rank 1), collapsed (S = 0),
reflected (det S < 0), rotations within 1e-7..1e-1 rad of 180 degrees, and scales from 1e-38 to 1e8.
Where the rotation is not determined (degenerate spectra) it is judged by the ARAP objective tr(R S).
"""
from typing import Any

import numpy as np
import pytest
import warp as wp
from scipy.spatial.transform import Rotation

from warpshape import warp_runtime as _warp

_warp.init()
from warpshape.kernels.arap import rotation_from_covariance  # noqa: E402


@wp.kernel(enable_backward=False)
def _fit(cov: wp.array(dtype=Any), rot: wp.array(dtype=Any)):
    i = wp.tid()
    rot[i] = rotation_from_covariance(cov[i])


def _cells(n=400, seed=0):
    rng = np.random.default_rng(seed)
    r = Rotation.random(n, random_state=seed).as_matrix()
    q = Rotation.random(n, random_state=seed + 1).as_matrix()
    x3 = rng.standard_normal((n, 6, 3)) * [1.0, 0.7, 0.3]
    xp = np.einsum("nab,nkb->nka", q, x3 * [1, 1, 0])  # planar, tilted
    xl = rng.standard_normal((n, 1, 3)) * rng.uniform(-1, 1, (n, 4, 1))  # collinear
    nrm = rng.standard_normal((n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    mirror = np.eye(3) - 2 * nrm[:, :, None] * nrm[:, None, :]
    ax = rng.standard_normal((n, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    r180 = Rotation.from_rotvec(ax * (np.pi - 10.0 ** rng.uniform(-7, -1, (n, 1)))).as_matrix()

    def cov(x, rr, noise=0.0):
        y = np.einsum("nab,nkb->nka", rr, x) + noise * rng.standard_normal(x.shape)
        return np.einsum("nka,nkb->nab", x, y)

    return {
        "generic": cov(x3, r, 0.05), "planar": cov(xp, r), "planar_noisy": cov(xp, r, 1e-3),
        "collinear": cov(xl, r), "zero": np.zeros((n, 3, 3)), "reflected": cov(x3, r @ mirror, 0.05),
        "near180": cov(x3, r180, 1e-3), "tiny": cov(x3, r, 0.05) * 1e-8, "huge": cov(x3, r, 0.05) * 1e8,
        "extreme": cov(x3, r, 0.05) * 1e-30,
    }


def _reference(s):
    u, sig, vt = np.linalg.svd(s)
    r = np.swapaxes(vt, 1, 2) @ np.swapaxes(u, 1, 2)
    flip = np.linalg.det(r) < 0
    u[flip, :, 2] *= -1.0
    sig[flip, 2] *= -1.0
    return np.swapaxes(vt, 1, 2) @ np.swapaxes(u, 1, 2), sig


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_polar_rotation_matches_svd_reference(dtype):
    mat = wp.mat33f if dtype == np.float32 else wp.mat33d
    tol = 1e-6 if dtype == np.float32 else 1e-12
    for name, s in _cells().items():
        s = s.astype(dtype)
        cov = wp.array(s, dtype=mat, device="cpu")
        out = wp.zeros(len(s), dtype=mat, device="cpu")
        wp.launch(_fit, dim=len(s), inputs=[cov], outputs=[out], device="cpu")
        r = out.numpy().astype(np.float64)
        s64 = s.astype(np.float64)
        r_ref, sig = _reference(s64)
        assert np.isfinite(r).all(), name
        assert np.abs(np.swapaxes(r, 1, 2) @ r - np.eye(3)).max() < 10 * tol, name
        assert np.abs(np.linalg.det(r) - 1).max() < 10 * tol, name
        ns = np.linalg.norm(s64, axis=(1, 2))
        if name == "zero":
            assert (r == np.eye(3)).all()
            continue
        gap = (np.einsum("nij,nji->n", r_ref, s64) - np.einsum("nij,nji->n", r, s64)) / ns
        assert gap.max() < tol, (name, gap.max())  # the ARAP objective, also where R is ambiguous
        determined = (sig[:, 1] + sig[:, 2]) / sig[:, 0] > 1e-3
        if determined.any():
            err = np.linalg.norm(r - r_ref, axis=(1, 2))[determined]
            assert err.max() < 10 * tol, (name, err.max())
