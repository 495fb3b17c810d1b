"""Where the time goes, kernel family by kernel family, against torch and NumPy (the ``warpshape-profile``
command: :mod:`warpshape.cli.profile`).

    warpshape-profile [--device cpu|cuda] [--vertices N] [--batch-size B] [--channels C] [--repeat R]
                      [--threads N] [--json OUT.json] [--train-step] [--fresh-cache]

Every Warp kernel family of warpshape is timed next to its counterparts on the same inputs and device:

==========================  =====================================  ============================================
op                          warp                                   torch / numpy counterpart
==========================  =====================================  ============================================
spiral gather fwd           ``kernels/spiral.py`` gather           ``index_select`` (SpiralNet++) / ``np.take``
spiral gather bwd           CSR product with the inverse gather    ``index_add_`` (what autograd of
                                                                   ``index_select`` runs) / SciPy CSR product
spiral gather fwd+bwd       autograd through ``spiral_gather``     autograd through ``index_select``
pool D / pool U             ``kernels/sparse.py`` CSR product      ``torch.sparse.mm`` / SciPy CSR product
edge covariance             ``accumulate_covariances``             gather + outer + ``index_add_`` /
                                                                   the same in NumPy, SciPy scatter
svd rotations               ``fit_rotations`` (``wp.svd3``)        ``torch.linalg.svd`` / ``np.linalg.svd`` on
                                                                   ``(B*V, 3, 3)``, reflection fix included
local step fused            ``fit_rotations_fused``                (no counterpart: warpshape's fusion)
rhs assembly                ``assemble_rhs``                       gather + ``index_add_`` /
                                                                   ``warpshape.arap.reference_rhs`` per mesh
cg iteration                ``cg_direction_matvec`` + ``cg_update``  one Jacobi-PCG iteration, ``torch.sparse``
                                                                   / SciPy matvec, same layout
arap step                   ``ARAPSolver``, one iteration          the torch ops above composed into one ARAP
                                                                   iteration / ``arap(backend="numpy")``
==========================  =====================================  ============================================

Inputs are made in library code: a closed, bumpy genus-0 mesh of exactly ``--vertices`` vertices
(icosphere simplified by quadric collapses), float32 features, a batch of bent and twisted guesses and
5 % random anchors per sample for ARAP. Each op is called once untimed (its first call, reported
separately: Warp compiles a module there, or loads it from the kernel cache; ``--fresh-cache`` points
Warp at an empty cache so the figure is the real compile time), then ``--repeat`` timed calls, each
closed by ``torch.cuda.synchronize`` and ``wp.synchronize_device`` on CUDA. Figures are milliseconds:
median and the p10-p90 spread; ``x warp`` is the counterpart's median over Warp's (above 1: Warp faster).

``--train-step`` adds one training step of :class:`warpshape.train.trainer.Trainer` (the release's
architecture on the same mesh, synthetic subjects x poses) with Warp kernels and with the pure-torch
path, split as :meth:`Trainer.step` splits it: data, forward (encode/decode, proxy and losses), ARAP,
backward, optimiser. The pure-torch path runs ARAP in torch too (``--arap-backend torch``).

Defaults (V = 6890, B = 8, C = 16, 5 repeats) are a quick look on a CPU; the training's batch sizes
(32, 64) are timed by the benchmarks in ``benchmarks/``. ``--json`` writes a list of records
``{op, backend, device, shape, median_ms, p10_ms, p90_ms}``; first calls have backend ``"warp (first call)"``.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
import warnings

import numpy as np
import torch

from .synthetic import closed_mesh, deformed_batch, random_anchors, synthetic_dataset
from .arap import TorchARAP, rotations_from_svd

TIMING_KEYS = ("data", "forward", "arap", "backward", "optimizer")


# --------------------------------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------------------------------
def synchronizer(device: torch.device):
    """A function that waits for all torch and Warp work on ``device`` (no-op on the CPU)."""
    if device.type != "cuda":
        return lambda: None
    import warp as wp

    wdev = wp.device_from_torch(device)

    def sync():
        torch.cuda.synchronize(device)
        wp.synchronize_device(wdev)

    return sync


def measure(fn, repeat: int, sync) -> dict:
    """Time ``fn``: its first call, then ``repeat`` calls; milliseconds.

    Returns:
        ``{"first_ms", "median_ms", "p10_ms", "p90_ms"}`` (p10/p90 interpolated between sorted samples).
    """
    sync()
    t = time.perf_counter()
    fn()
    sync()
    first = (time.perf_counter() - t) * 1e3
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t) * 1e3)
    a = np.asarray(times)
    return {"first_ms": first, "median_ms": float(np.median(a)), "p10_ms": float(np.percentile(a, 10)),
            "p90_ms": float(np.percentile(a, 90))}


class Report:
    """Collects records, prints the table as it goes (one op = a group of rows, Warp first)."""

    HEADER = f"{'op':24s} {'backend':8s} {'shape':38s} {'median ms':>10s} {'p10-p90 ms':>17s} {'x warp':>8s}"

    def __init__(self, device: str, out=sys.stdout):
        self.device = device
        self.records: list[dict] = []
        self.first_calls: list[tuple[str, float, float]] = []
        self.out = out

    def _print(self, line: str) -> None:
        print(line, file=self.out, flush=True)

    def section(self, title: str) -> None:
        self._print(f"\n## {title}\n{self.HEADER}")

    def add(self, op: str, backend: str, shape: dict, t: dict, base: float | None) -> None:
        self.records.append({"op": op, "backend": backend, "device": self.device, "shape": dict(shape),
                             "median_ms": t["median_ms"], "p10_ms": t["p10_ms"], "p90_ms": t["p90_ms"]})
        ratio = "" if base is None else f"{t['median_ms'] / base:7.2f}x"
        shape_s = " ".join(f"{k}={v}" for k, v in shape.items())
        spread = f"{t['p10_ms']:.2f}-{t['p90_ms']:.2f}"
        self._print(f"{op:24s} {backend:8s} {shape_s:38s} {t['median_ms']:10.2f} {spread:>17s} {ratio:>8s}")

    def group(self, op: str, shape: dict, fns: list[tuple[str, object]], repeat: int, sync) -> dict:
        """Time ``[(backend, fn), ...]``; the first entry (Warp) is the base of the ratios."""
        base, out = None, {}
        for backend, fn in fns:
            t = measure(fn, repeat, sync)
            out[backend] = t
            if backend == "warp":
                self.first_calls.append((op, t["first_ms"], t["median_ms"]))
                self.records.append({"op": op, "backend": "warp (first call)", "device": self.device,
                                     "shape": dict(shape), "median_ms": t["first_ms"], "p10_ms": t["first_ms"],
                                     "p90_ms": t["first_ms"]})
            self.add(op, backend, shape, t, base)
            if base is None:
                base = t["median_ms"]
        return out


# --------------------------------------------------------------------------------------------------
# the ops and their counterparts
# --------------------------------------------------------------------------------------------------
def _scipy_batched(a, x: np.ndarray) -> np.ndarray:
    """``A @ x[b]`` for ``x (B, N, C)`` via one SciPy product on ``(N, B*C)``; returns ``(B, R, C)``."""
    b, n, c = x.shape
    flat = np.ascontiguousarray(x.transpose(1, 0, 2)).reshape(n, b * c)
    return np.ascontiguousarray((a @ flat).reshape(a.shape[0], b, c).transpose(1, 0, 2))


def profile_spiral(rep: Report, vertices, faces, batch, channels, repeat, device, sync) -> None:
    """Spiral gather forward, backward and both (autograd) on level 0 with the release's 2-ring spirals."""
    import scipy.sparse as sp

    from warpshape.ops import sparse_matmul, spiral_gather, spiral_index
    from warpshape.spirals import build_spirals, spiral_length

    V = len(vertices)
    L = spiral_length(faces, V, 2)
    spirals = build_spirals(faces, V, L).to(device)
    index = spiral_index(spirals)
    flat = spirals.reshape(-1).long()
    x = torch.randn(batch, V, channels, device=device)
    grad = torch.randn(batch, V, L * channels, device=device)
    x_np, grad_np, flat_np = x.cpu().numpy(), grad.cpu().numpy(), flat.cpu().numpy()
    inv = index.inverse
    inv_sp = sp.csr_matrix((inv.values.cpu().numpy(), inv.indices.cpu().numpy(), inv.indptr.cpu().numpy()),
                           shape=inv.shape)
    shape = {"B": batch, "V": V, "L": L, "C": channels}
    rep.section("spiral gather (level 0, 2-ring spirals)")

    def torch_fwd(x):
        pad = torch.cat([x, x.new_zeros(x.shape[0], 1, x.shape[2])], 1)
        return pad.index_select(1, flat).reshape(x.shape[0], V, -1)

    def numpy_fwd():
        pad = np.concatenate([x_np, np.zeros((batch, 1, channels), np.float32)], 1)
        return np.take(pad, flat_np, axis=1).reshape(batch, V, -1)

    rows = grad.view(batch, V * L, channels)
    rep.group("spiral gather fwd", shape, [
        ("warp", lambda: spiral_gather(x, index)),
        ("torch", lambda: torch_fwd(x)),
        ("numpy", numpy_fwd),
    ], repeat, sync)
    # The backward of each: a sum over the inverse index (Warp: CSR product; torch: index_add_).
    rep.group("spiral gather bwd", shape, [
        ("warp", lambda: sparse_matmul(rows, index.inverse, index.gather)),
        ("torch", lambda: x.new_zeros(batch, V + 1, channels).index_add_(1, flat, rows)[:, :V]),
        ("numpy", lambda: _scipy_batched(inv_sp, grad_np.reshape(batch, V * L, channels))),
    ], repeat, sync)
    xg = x.clone().requires_grad_(True)

    def fwd_bwd(fn):
        def step():
            y = fn(xg)
            y.backward(grad)
            xg.grad = None
        return step

    rep.group("spiral gather fwd+bwd", shape, [
        ("warp", fwd_bwd(lambda t: spiral_gather(t, index))),
        ("torch", fwd_bwd(torch_fwd)),
    ], repeat, sync)


def profile_pooling(rep: Report, vertices, faces, batch, channels, repeat, device, sync) -> None:
    """The hierarchy's down-sampling ``D`` (a selection) and up-sampling ``U`` (barycentric), level 0 <-> 1."""
    from warpshape.hierarchy import build_hierarchy
    from warpshape.ops import CSR, sparse_matmul

    levels = build_hierarchy(vertices, faces, (4,))
    rep.section("pooling (level 0 <-> level 1, factor 4)")
    for op, m in (("pool D (down)", levels[1].down), ("pool U (up)", levels[1].up)):
        m = m.tocsr()
        a = CSR.from_scipy(m, torch.float32, device)
        a_t = a.transpose()
        a_torch = a.to_torch_sparse()  # built once: a peer that pays for conversion per call would be unfair
        x = torch.randn(batch, m.shape[1], channels, device=device)
        x_np = x.cpu().numpy()
        m32 = m.astype(np.float32)

        def torch_mm(x=x, a_torch=a_torch, rows=m.shape[0]):
            b, n, c = x.shape
            out = torch.sparse.mm(a_torch, x.permute(1, 0, 2).reshape(n, b * c))
            return out.reshape(rows, b, c).permute(1, 0, 2).contiguous()

        shape = {"B": batch, "rows": m.shape[0], "cols": m.shape[1], "C": channels, "nnz": m.nnz}
        rep.group(op, shape, [
            ("warp", lambda x=x, a=a, a_t=a_t: sparse_matmul(x, a, a_t)),
            ("torch", torch_mm),
            ("numpy", lambda x_np=x_np, m32=m32: _scipy_batched(m32, x_np)),
        ], repeat, sync)


def profile_arap(rep: Report, vertices, faces, batch, repeat, device, sync) -> None:
    """Each ARAP kernel, one CG iteration and the whole step, Warp vs torch vs NumPy/SciPy.

    The Warp rows run the steps of one :class:`~warpshape.arap.ARAPWorkspace` (what the solver runs),
    one by one.
    """
    import scipy.sparse as sp

    from warpshape.arap import ARAPSolver, arap, reference_operators, reference_rhs

    V = len(vertices)
    rest, guess = deformed_batch(vertices, batch)
    rest, guess = rest.to(device), guess.to(device)
    anchors = random_anchors(batch, V).to(device)
    shape = {"B": batch, "V": V}
    tarap = TorchARAP(faces, V, device)
    adj, src, dst, scatter = reference_operators(np.asarray(faces), V)
    x_np, y_np = rest.cpu().numpy().astype(np.float64), guess.cpu().numpy().astype(np.float64)
    scatter_b = scatter.tocsr()
    # tol = 0 keeps every CG system active, so each timed iteration does the full work.
    solver = ARAPSolver(faces, V, device, fused_local_step=False)
    work = solver.workspace(rest, guess, anchors, tol=1e-30, max_iter=3 * repeat + 3)

    def numpy_cov():
        ex = x_np[:, dst] - x_np[:, src]  # (B, E, 3)
        ey = y_np[:, dst] - y_np[:, src]
        outer = (ex[..., :, None] * ey[..., None, :]).reshape(batch, -1, 9)
        return _scipy_batched(scatter_b, outer).reshape(batch, V, 3, 3)

    rep.section("ARAP local and global step kernels (float32; NumPy in float64 as the reference runs)")
    rep.group("edge covariance", shape, [
        ("warp", work.covariances),
        ("torch", lambda: tarap.covariances(rest, guess)),
        ("numpy", numpy_cov),
    ], repeat, sync)
    cov_t = torch.as_tensor(work.w["covariances"].numpy()).to(device)
    s_np = cov_t.cpu().numpy().reshape(-1, 3, 3).astype(np.float64)

    def numpy_svd():
        u, _, vt = np.linalg.svd(s_np)
        return rotations_from_svd(u, vt, np)

    rep.group("svd rotations", shape, [
        ("warp", work.rotations),
        ("torch", lambda: tarap.rotations(cov_t.reshape(-1, 3, 3))),
        ("numpy", numpy_svd),
    ], repeat, sync)
    solver.fused_local_step = True
    rep.group("local step fused", shape, [("warp", work.local_step)], repeat, sync)
    rot_t = torch.as_tensor(work.w["rotations"].numpy()).to(device)
    rot_np = rot_t.cpu().numpy().astype(np.float64)
    rep.group("rhs assembly", shape, [
        ("warp", work.assemble_rhs),
        ("torch", lambda: tarap.rhs(rest, rot_t)),
        ("numpy", lambda: [reference_rhs(x_np[b], rot_np[b], src, dst, scatter) for b in range(batch)]),
    ], repeat, sync)
    rhs_t = torch.as_tensor(work.w["rhs"].numpy()).to(device)

    work.cg_begin()
    k = [0]

    def warp_cg_iteration():
        work.cg_iteration(k[0])
        k[0] += 1

    state_t = tarap.cg_state(guess, rhs_t, anchors)
    lap_np = (sp.diags(np.asarray(adj.sum(1)).ravel()) - adj).tocsr().astype(np.float32)
    state_np = {key: val.cpu().numpy() for key, val in state_t.items()}

    def numpy_cg_iteration(s=state_np):
        q = s["free"] * (lap_np @ s["p"])
        pq_ = (s["p"] * q).sum(0)
        alpha = np.divide(s["rz"], pq_, out=np.zeros_like(pq_), where=pq_ != 0)
        s["x"] += alpha * s["p"]
        s["r"] -= alpha * q
        s["z"] = s["r"] * s["inv_diag"]
        rz_ = (s["r"] * s["z"]).sum(0)
        beta = np.divide(rz_, s["rz"], out=np.zeros_like(rz_), where=s["rz"] != 0)
        s["p"] = s["z"] + beta * s["p"]
        s["rz"] = rz_

    rep.group("cg iteration", {**shape, "threads/mesh": work.T}, [
        ("warp", warp_cg_iteration),
        ("torch", lambda: tarap.cg_iteration(state_t)),
        ("numpy", numpy_cg_iteration),
    ], repeat, sync)

    faces_np = np.asarray(faces)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # CG caps are reported by the solver, not here
        res = rep.group("arap step (1 iteration)", shape, [
            ("warp", lambda: solver(rest, guess, anchors, iterations=1)),
            ("torch", lambda: tarap.step(rest, guess, anchors)),
            ("numpy", lambda: arap(rest.cpu(), guess.cpu(), faces_np, anchors.cpu(), backend="numpy")),
        ], repeat, sync)
        # Per-phase split of the Warp step (one device synchronisation per phase, so a little slower).
        solver.profile = True
        phases: dict = {}
        for _ in range(repeat):
            solver(rest, guess, anchors, iterations=1)
            for name, sec in solver.last_stats.phases.items():
                phases.setdefault(name, []).append(sec * 1e3)
        solver.profile = False
    its = solver.last_stats.cg_iterations
    print(f"\nwarp ARAP step split, B={batch} V={V} (CG iterations per system min/mean/max "
          f"{its.min()}/{its.mean():.1f}/{its.max()}; step median {res['warp']['median_ms']:.2f} ms, "
          f"{res['warp']['median_ms'] / batch:.3f} ms/mesh):", flush=True)
    for name, ms in phases.items():
        a = np.asarray(ms)
        t_ = {"median_ms": float(np.median(a)), "p10_ms": float(np.percentile(a, 10)),
              "p90_ms": float(np.percentile(a, 90))}
        rep.records.append({"op": f"arap phase: {name}", "backend": "warp", "device": rep.device, "shape": shape, **t_})
        print(f"  {name:34s} {t_['median_ms']:9.2f} ms", flush=True)


def profile_train_step(rep: Report, vertices, faces, batch, repeat, device, sync) -> None:
    """One :meth:`Trainer.step` (release architecture, synthetic data) with Warp kernels and pure torch."""
    from warpshape.model import ModelConfig, ShapePoseAutoencoder
    from warpshape.train.trainer import TrainConfig, Trainer

    subjects = 4
    data = synthetic_dataset(vertices, faces, subjects, max(2, -(-batch // subjects)))
    shape = {"B": batch, "V": len(vertices)}
    rep.section("training step (Trainer.step, release architecture, synthetic meshes); x warp = torch kernels / warp")
    totals = {}
    with tempfile.TemporaryDirectory() as out:
        for kernels in ("warp", "torch"):
            torch.manual_seed(0)
            model = ShapePoseAutoencoder(data.vertices.mean(0), data.faces, ModelConfig(kernels=kernels))
            # The torch path is torch alone: its ARAP too (TorchARAP, the same CG iterations).
            config = TrainConfig(epochs=1, batch_size=batch, arap_backend=kernels)
            trainer = Trainer(model, data, None, config, out, device=device, quiet=True)
            idx = trainer.sampler.triplets(0)[:batch]
            gen = torch.Generator(device=device).manual_seed(0)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                trainer.step(idx, gen, dict.fromkeys(TIMING_KEYS, 0.0))  # first call: compiles / loads kernels
                runs = []
                for _ in range(repeat):
                    timings = dict.fromkeys(TIMING_KEYS, 0.0)
                    trainer.step(idx, gen, timings)
                    runs.append({k: 1e3 * v for k, v in timings.items()} | {"total": 1e3 * sum(timings.values())})
            totals[kernels] = runs
    for key in TIMING_KEYS + ("total",):
        base = None
        for kernels, runs in totals.items():
            a = np.asarray([r[key] for r in runs])
            t_ = {"median_ms": float(np.median(a)), "p10_ms": float(np.percentile(a, 10)),
                  "p90_ms": float(np.percentile(a, 90))}
            rep.add(f"train step: {key}", kernels, shape, t_, base)
            base = t_["median_ms"] if base is None else base
    for kernels, runs in totals.items():
        share = np.median([r["arap"] / r["total"] for r in runs])
        mps = batch / (np.median([r["total"] for r in runs]) / 1e3)
        print(f"{kernels} kernels: ARAP {100 * share:.1f} % of the step, {mps:.1f} meshes/s", flush=True)
