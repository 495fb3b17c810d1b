"""Scaling of the Warp kernels with mesh size V and batch B: ARAP (one iteration) and spiral gather fwd+bwd.

    python benchmarks/bench_scaling.py [--vertices 1000 3500 7000 14000 27000] [--batch-at 8]
                                       [--batches 1 8 32 128] [--vertices-at 3500] [--repeat 3] [--device cpu]

Two sweeps: V over ``--vertices`` at ``B = --batch-at``, and B over ``--batches`` at ``V = --vertices-at``.
Each row reports the median milliseconds and the time per unit of work, nanoseconds per (vertex x mesh):
a flat column means linear growth in V x B.

* ARAP: :class:`warpshape.arap.ARAPSolver`, float32, one iteration to ``tol = 1e-6``, 5 % random anchors
  per sample (:func:`warpshape.synthetic.deformed_batch` guesses). The conjugate gradient's iteration
  count follows the hop distance between anchors, which a fixed anchor *fraction* keeps roughly
  constant in V (with a fixed anchor *count* it would grow like sqrt V); the rows give the mean CG
  iterations and the time per CG iteration per unit, so kernel cost and iteration count show apart.
* Spiral gather: :func:`warpshape.ops.spiral_gather` forward + backward (autograd) with ``C = --channels``
  and a fixed spiral length ``L = --length`` (so only V and B change).

Inputs come from :func:`warpshape.synthetic.closed_mesh` (exact vertex counts); one untimed call first.
"""

from __future__ import annotations

import argparse
import os
import warnings

import numpy as np
import torch

from warpshape.arap import ARAPSolver
from warpshape.ops import spiral_gather, spiral_index
from warpshape.profiler import measure, synchronizer
from warpshape.spirals import build_spirals
from warpshape.synthetic import closed_mesh, deformed_batch, random_anchors


def arap_row(v, f, batch, repeat, device, sync) -> dict:
    V = len(v)
    x, y = deformed_batch(v, batch)
    x, y = x.to(device), y.to(device)
    anchors = random_anchors(batch, V).to(device)
    solver = ARAPSolver(f, V, device)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        t = measure(lambda: solver(x, y, anchors, iterations=1), repeat, sync)
    t["cg_iterations"] = float(solver.last_stats.cg_iterations.mean())
    return t


def gather_row(f, V, batch, channels, length, repeat, device, sync) -> dict:
    index = spiral_index(build_spirals(f, V, length).to(device))
    x = torch.randn(batch, V, channels, device=device, requires_grad=True)
    grad = torch.randn(batch, V, length * channels, device=device)

    def step():
        spiral_gather(x, index).backward(grad)
        x.grad = None

    return measure(step, repeat, sync)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vertices", type=int, nargs="+", default=[1000, 3500, 7000, 14000, 27000])
    p.add_argument("--batch-at", type=int, default=8, help="B of the V sweep")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8, 32, 128])
    p.add_argument("--vertices-at", type=int, default=3500, help="V of the B sweep")
    p.add_argument("--channels", type=int, default=16)
    p.add_argument("--length", type=int, default=25, help="spiral length L (default 25)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--device", default="cpu")
    args = p.parse_args()
    device = torch.device(args.device)
    sync = synchronizer(device)
    print(f"# load {' '.join(f'{x:.2f}' for x in os.getloadavg())}, device {device}, torch threads "
          f"{torch.get_num_threads()}, C={args.channels}, L={args.length}, repeat={args.repeat}", flush=True)
    grid = [(V, args.batch_at) for V in args.vertices] + [(args.vertices_at, B) for B in args.batches]
    meshes: dict = {}
    header = (f"{'sweep':6s} {'V':>6s} {'B':>4s} | {'ARAP ms':>9s} {'ns/(V*B)':>9s} {'CG its':>7s} "
              f"{'ns/(V*B*it)':>11s} | {'gather ms':>10s} {'ns/(V*B)':>9s}")
    print(header + "\n" + "-" * len(header), flush=True)
    rows = []
    for n, (V, B) in enumerate(grid):
        if V not in meshes:
            meshes[V] = closed_mesh(V)
        v, f = meshes[V]
        a = arap_row(v, f, B, args.repeat, device, sync)
        g = gather_row(f, len(v), B, args.channels, args.length, args.repeat, device, sync)
        units = len(v) * B
        row = {"V": len(v), "B": B, "arap_ms": a["median_ms"], "arap_ns": 1e6 * a["median_ms"] / units,
               "its": a["cg_iterations"], "gather_ms": g["median_ms"], "gather_ns": 1e6 * g["median_ms"] / units}
        row["arap_ns_it"] = row["arap_ns"] / max(row["its"], 1.0)
        rows.append(row)
        sweep = "V" if n < len(args.vertices) else "B"
        print(f"{sweep:6s} {row['V']:6d} {B:4d} | {row['arap_ms']:9.1f} {row['arap_ns']:9.1f} {row['its']:7.1f} "
              f"{row['arap_ns_it']:11.2f} | {row['gather_ms']:10.1f} {row['gather_ns']:9.1f}", flush=True)
    # Growth exponents from the ends of each sweep: time ~ size^k (k = 1: linear).
    nv = len(args.vertices)
    for name, part, key in (("V", rows[:nv], "V"), ("B", rows[nv:], "B")):
        lo, hi = part[0], part[-1]
        span = np.log(hi[key] / lo[key])
        print(f"# {name} sweep {lo[key]} -> {hi[key]}: ARAP time ~ {name}^{np.log(hi['arap_ms'] / lo['arap_ms']) / span:.2f}, "
              f"CG iterations ~ {name}^{np.log(hi['its'] / lo['its']) / span:.2f}, "
              f"spiral gather ~ {name}^{np.log(hi['gather_ms'] / lo['gather_ms']) / span:.2f}")
    print(f"# load after {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
