"""One uniform-weight ARAP iteration in plain torch: the torch counterpart of every ARAP kernel.

:class:`TorchARAP` composes gathers, ``index_add_``, ``torch.linalg.svd`` and a Jacobi-preconditioned
CG on a torch sparse Laplacian, the way one would write ARAP in torch alone. ``warpshape-profile`` and
the benchmarks time the Warp kernels against it; ``tests/test_torch_arap.py`` checks it against
:func:`warpshape.arap.arap`. Anchors are Dirichlet vertices held at the guess, as there.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

__all__ = ["TorchARAP", "rotations_from_svd"]


def rotations_from_svd(u, vt, lib):
    """``R = V U^T`` with U's last column negated where ``det R < 0`` (``lib``: torch or numpy)."""
    if lib is torch:
        r = vt.transpose(-1, -2) @ u.transpose(-1, -2)
        sign = torch.where(torch.linalg.det(r) < 0, -1.0, 1.0).to(u.dtype)
        u = u.clone()
        u[..., :, 2] *= sign[..., None]
        return vt.transpose(-1, -2) @ u.transpose(-1, -2)
    r = np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)
    flip = np.linalg.det(r) < 0
    u[flip, :, 2] *= -1.0
    r[flip] = np.swapaxes(vt[flip], -1, -2) @ np.swapaxes(u[flip], -1, -2)
    return r


class TorchARAP:
    """One uniform-weight ARAP iteration in plain torch: the torch counterpart of every ARAP kernel.

    Args:
        faces: ``(F, 3)`` int64; num_vertices: ``V``; device: torch device.

    Edges are the directed one-ring ``(src, dst)``, both directions, ``(E,)`` int64; the Laplacian is a
    coalesced torch sparse COO ``(V, V)`` float32; CG vectors are ``(V, B*3)`` so one sparse product serves the batch.
    """

    def __init__(self, faces, num_vertices: int, device):
        from warpshape.mesh import Template

        t = Template.from_faces(faces, num_vertices)
        deg = np.diff(t.adj_indptr)
        self.src = torch.as_tensor(np.repeat(np.arange(num_vertices), deg), device=device)
        self.dst = torch.as_tensor(t.adj_indices.astype(np.int64), device=device)
        rows = torch.cat([torch.arange(num_vertices, device=device), self.src])
        cols = torch.cat([torch.arange(num_vertices, device=device), self.dst])
        vals = torch.cat([torch.as_tensor(deg, dtype=torch.float32, device=device),
                          -torch.ones(len(self.src), device=device)])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # torch: "sparse CSR support is in beta"
            lap = torch.sparse_coo_tensor(torch.stack([rows, cols]), vals, (num_vertices,) * 2, check_invariants=False)
            # COO: torch's CPU product with it measured 2x faster than with CSR here (20 vs 45 ms, V = 6890).
            self.lap = lap.coalesce()
        self.deg = torch.as_tensor(deg, dtype=torch.float32, device=device)
        self.V = num_vertices

    def covariances(self, x, y):
        """``S (B, V, 3, 3)`` from rest ``x`` and guess ``y`` ``(B, V, 3)``."""
        ex = x[:, self.dst] - x[:, self.src]
        ey = y[:, self.dst] - y[:, self.src]
        s = x.new_zeros(x.shape[0], self.V, 3, 3)
        return s.index_add_(1, self.src, ex[..., :, None] * ey[..., None, :])

    @staticmethod
    def rotations(s):
        u, _, vt = torch.linalg.svd(s)
        return rotations_from_svd(u, vt, torch)

    def rhs(self, x, rot):
        """``b (B, V, 3)``: ``sum_j 1/2 (R_i + R_j)(x_i - x_j)``."""
        e = 0.5 * ((rot[:, self.src] + rot[:, self.dst]) @ (x[:, self.src] - x[:, self.dst])[..., None])[..., 0]
        return x.new_zeros(x.shape).index_add_(1, self.src, e)

    def cg_state(self, y, b, anchors):
        """Jacobi-PCG state for ``L_ff y_f = b_f + A_fd y_d``, warm-started at ``y``; vectors ``(V, B*3)``."""
        B = y.shape[0]
        free = torch.ones(B, self.V, device=y.device)
        free.scatter_(1, anchors, 0.0)
        free = free.T.repeat_interleave(3, dim=1)  # (V, B*3), column b*3 + c
        inv_diag = free / self.deg.clamp(min=1)[:, None]
        xk = y.permute(1, 0, 2).reshape(self.V, B * 3).clone()
        bk = b.permute(1, 0, 2).reshape(self.V, B * 3)
        f = free * (bk - torch.sparse.mm(self.lap, xk * (1 - free)))  # Dirichlet values moved to the right-hand side
        r = free * (bk - torch.sparse.mm(self.lap, xk))
        z = r * inv_diag
        return {"x": xk, "r": r, "z": z, "p": z.clone(), "rz": (r * z).sum(0), "ff": (f * f).sum(0),
                "free": free, "inv_diag": inv_diag}

    def cg_iteration(self, s):
        """One PCG iteration in place: one sparse product, three reductions."""
        q = s["free"] * torch.sparse.mm(self.lap, s["p"])
        pq = (s["p"] * q).sum(0)
        alpha = torch.where(pq != 0, s["rz"] / pq, torch.zeros_like(pq))
        s["x"] += alpha * s["p"]
        s["r"] -= alpha * q
        s["z"] = s["r"] * s["inv_diag"]
        rz = (s["r"] * s["z"]).sum(0)
        beta = torch.where(s["rz"] != 0, rz / s["rz"], torch.zeros_like(rz))
        s["p"] = s["z"] + beta * s["p"]
        s["rz"] = rz

    def step(self, x, y, anchors, tol: float = 1e-6, max_iter: int = 2000, check_every: int = 4):
        """One ARAP iteration, CG to relative residual ``tol``; returns ``(B, V, 3)``."""
        b = self.rhs(x, self.rotations(self.covariances(x, y)))
        s = self.cg_state(y, b, anchors)
        for k in range(max_iter):
            if k % check_every == 0 and bool(((s["r"] * s["r"]).sum(0) <= tol * tol * s["ff"]).all()):
                break
            self.cg_iteration(s)
        return s["x"].reshape(self.V, x.shape[0], 3).permute(1, 0, 2)
