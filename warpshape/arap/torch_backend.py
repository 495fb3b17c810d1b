"""Uniform-weight ARAP in plain torch: the torch counterpart of every ARAP kernel.

:class:`TorchARAP` composes gathers, ``index_add_``, ``torch.linalg.svd`` and a Jacobi-preconditioned
CG on a torch sparse Laplacian, the way one would write ARAP in torch alone. It is
``arap(backend="torch")`` and the trainer's ``--arap-backend torch`` (with ``--kernels torch``, a
training step with no Warp kernel: the pure-torch peer of ``benchmarks/bench_train_step.py``);
``warpshape-profile`` times the Warp kernels against its parts. ``tests/test_torch_arap.py`` and
``tests/test_arap.py`` check it against the NumPy reference. Anchors are Dirichlet vertices held at the
guess, as there.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import torch

from ..mesh import Template
from .common import ARAPStats, cg_report, power_of_two_scale
from .components import Components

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
    """Uniform-weight ARAP iterations in plain torch: the torch counterpart of every ARAP kernel.

    Args:
        faces: ``(F, 3)`` int64; num_vertices: ``V``; device: torch device.

    Edges are the directed one-ring ``(src, dst)``, both directions, ``(E,)`` int64; the Laplacian is a
    coalesced torch sparse COO ``(V, V)`` in the meshes' dtype (float32 built here, float64 on first
    use); CG vectors are ``(V, B*3)`` so one sparse product serves the batch. :meth:`solve` is
    ``arap(backend="torch")``; the other methods are its parts, which the profiler times one by one.
    """

    def __init__(self, faces, num_vertices: int, device):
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
            # COO: torch's CPU sparse product is faster with it than with CSR (benchmarks/RESULTS.md, the
            # profile's torch counterparts), and this is the peer the kernels are timed against.
            self.lap = lap.coalesce()
        self.deg = torch.as_tensor(deg, dtype=torch.float32, device=device)
        self.V = num_vertices
        self.template = t
        self._laps = {torch.float32: self.lap}
        self._components = None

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
        # Vertices no face uses have no equation: they stay at the guess, like anchors.
        free = (self.deg > 0).to(y.dtype).expand(B, -1).clone()
        free.scatter_(1, anchors, 0.0)
        free = free.T.repeat_interleave(3, dim=1)  # (V, B*3), column b*3 + c
        inv_diag = free / self.deg.to(y.dtype).clamp(min=1)[:, None]
        xk = y.permute(1, 0, 2).reshape(self.V, B * 3).clone()
        bk = b.permute(1, 0, 2).reshape(self.V, B * 3)
        lap = self._lap(y.dtype)
        f = free * (bk - torch.sparse.mm(lap, xk * (1 - free)))  # Dirichlet values moved to the right-hand side
        r = free * (bk - torch.sparse.mm(lap, xk))
        z = r * inv_diag
        return {"x": xk, "r": r, "z": z, "p": z.clone(), "rz": (r * z).sum(0), "ff": (f * f).sum(0),
                "free": free, "inv_diag": inv_diag}

    def cg_iteration(self, s, active=None):
        """One PCG iteration in place: one sparse product, three reductions.

        ``active``: optional ``(B*3,)`` bool, the systems that take the step (the others stay as they are).
        """
        q = s["free"] * torch.sparse.mm(self._lap(s["p"].dtype), s["p"])
        pq = (s["p"] * q).sum(0)
        alpha = torch.where(pq != 0, s["rz"] / pq, torch.zeros_like(pq))
        if active is not None:
            alpha = torch.where(active, alpha, torch.zeros_like(alpha))
        s["x"] += alpha * s["p"]
        s["r"] -= alpha * q
        s["z"] = s["r"] * s["inv_diag"]
        rz = (s["r"] * s["z"]).sum(0)
        beta = torch.where(s["rz"] != 0, rz / s["rz"], torch.zeros_like(rz))
        s["p"] = s["z"] + beta * s["p"]
        s["rz"] = rz

    def solve(self, rest, guess, anchors, iterations: int = 1, tol: float = 1e-6, max_iter: int | None = None,
              check_every: int = 4):
        """:func:`warpshape.arap.arap`'s semantics in torch alone: its ``backend="torch"``.

        Args:
            rest, guess: ``(B, V, 3)`` float32/float64 tensors on this object's device, checked by the caller.
            anchors: ``(B, K)`` int64 tensor of checked, distinct vertex indices per sample, on the same device.
            iterations, tol, max_iter: as :func:`~warpshape.arap.arap` (``max_iter=None``:
                ``max(200, 20 sqrt(V))``), as the Warp CG does them: a system that reaches ``tol`` takes no
                further steps, the batch stops when all have (checked every ``check_every`` iterations),
                and each reports the first iteration it was at or below ``tol`` and its recursive residual.

        Returns:
            ``(y, stats)``: ``y (B, V, 3)`` like ``guess``, equal to it at the anchors bit-exactly, and an
            :class:`~warpshape.arap.ARAPStats`. Unanchored components and far-out-of-range coordinates are
            handled as the Warp backend handles them (a pinned vertex, then a translation; a power-of-two
            scale).
        """
        start = time.perf_counter()
        rest, guess = rest.detach(), guess.detach()
        B, V = rest.shape[0], self.V
        max_iter = max(200, 20 * int(np.sqrt(V))) if max_iter is None else int(max_iter)
        if self._components is None:
            self._components = Components(self.template, rest.device)
        comps = self._components
        loose = comps.unanchored(anchors)
        held = anchors if not bool(loose.any()) else torch.cat([anchors, comps.pins(loose, anchors)], 1)
        scale = power_of_two_scale(rest, guess)
        x = rest * scale if scale != 1.0 else rest
        y = guess * scale if scale != 1.0 else guess
        its, res = [], []
        eye = torch.eye(3, dtype=torch.float64, device=rest.device)
        with torch.no_grad():
            for _ in range(int(iterations)):
                # Rotations fitted in float64 for both dtypes, as the Warp local step does, and the
                # identity where S_i = 0 (a collapsed one-ring) rather than whatever the SVD returns.
                cov = self.covariances(x, y).double()
                rot = torch.where((cov == 0).flatten(-2).all(-1)[..., None, None], eye, self.rotations(cov))
                b = self.rhs(x, rot.to(x.dtype))
                s = self.cg_state(y, b, held)
                hist = [(s["r"] * s["r"]).sum(0)]
                k = 0
                # Converged systems take no further steps, as in the Warp CG.
                while k < max_iter and not (k % check_every == 0 and bool((hist[-1] <= tol * tol * s["ff"]).all())):
                    self.cg_iteration(s, hist[-1] > tol * tol * s["ff"])
                    hist.append((s["r"] * s["r"]).sum(0))
                    k += 1
                y = s["x"].reshape(V, B, 3).permute(1, 0, 2).contiguous()
                first, rel = cg_report(torch.stack(hist).cpu().numpy().reshape(k + 1, B, 3),
                                       s["ff"].cpu().numpy().reshape(B, 3), tol * tol, y)
                its.append(first)
                res.append(rel)
            if bool(loose.any()):
                comps.recentre(y, guess * scale if scale != 1.0 else guess, loose)
            if scale != 1.0:
                y = y / scale
            idx = anchors[..., None].expand(-1, -1, 3)  # scaling back is exact but for subnormals: copy
            y.scatter_(1, idx, torch.gather(guess, 1, idx))
        stats = ARAPStats(np.stack(its), np.stack(res), float(tol), max_iter, time.perf_counter() - start,
                          unanchored_components=loose.sum(1).cpu().numpy().astype(np.int64))
        return y, stats

    def _lap(self, dtype):
        lap = self._laps.get(dtype)
        if lap is None:
            lap = self._laps[dtype] = self.lap.to(dtype)
        return lap

    def step(self, x, y, anchors, tol: float = 1e-6, max_iter: int | None = None, check_every: int = 4):
        """One ARAP iteration of ``(B, V, 3)`` meshes with ``(B, K)`` anchors; returns ``(B, V, 3)``
        (:meth:`solve` without its statistics)."""
        return self.solve(x, y, anchors, 1, tol, max_iter, check_every)[0]
