"""The Warp kernels' CPU speed, whichever of torch and warpshape a program imports first (run by hand).

    python benchmarks/bench_import_order.py [--batch 8] [--vertices 10242] [--rounds 3] [--threads 2]
    python benchmarks/bench_import_order.py --batch 64 --vertices 6890

Every measurement runs in a fresh Python process, started three ways: as a script (``python file.py``),
as ``python -c "..."`` and as a test under ``python -m pytest``. The program imports ``torch`` then
``warpshape``, or ``warpshape`` then ``torch``, and then times, with torch at ``--threads`` threads:

* ``arap``: one ARAP iteration of ``warpshape.arap.ARAPSolver`` (float32, tol 1e-6) on the bent, twisted
  and noisy batch of ``benchmarks/bench_arap.py`` (B meshes of V vertices, 5 % anchors per sample),
  ms per mesh, best of ``--repeats`` calls made back to back;
* ``arap after torch``: the same, each call right after a torch op of a training step's size (a Linear
  layer on (B, V, 64) features), which leaves torch's OpenMP workers idle, and spinning by default,
  just as the Warp launches start: the case of a training step;
* ``gather``: ``spiral_gather`` forward and backward at B = 32, V = 6,890, L = 9, C = 32 (the figures of
  ``bench_spiral.py``), each call after the same torch op, ms;
* ``spin``: the CPU time the process's other threads burn in a 30 ms pause after a small parallel torch
  op, ms per op, read after the runs (milliseconds where torch's workers spin, ~0.1 where they sleep).

Two more rows show what the launches' handling of the OpenMP runtime (``kernels/launch.py``) is worth,
torch imported first as a script: with it switched off (``quiet_openmp`` replaced by a no-op, so torch's
idle OpenMP threads spin as they do by default), and with ``OMP_WAIT_POLICY=PASSIVE`` in the environment
(the variable a user could set instead, before Python starts).

The configurations run ``--rounds`` times in turn, and each figure is the median of its rounds, so the
load of other jobs on a shared machine falls on all of them alike; the line ``ratio`` divides every row
by the row ``script, warpshape first``. Prints the 1-minute load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

# The measurement every process runs after its two imports (its own code, not this module's).
BODY = '''
def measure(batch, vertices, repeats, threads, quiet_openmp=True):
    import json, math, time, warnings
    import numpy as np
    import torch
    from warpshape.arap import ARAPSolver
    from warpshape.kernels import launch
    from warpshape.ops import spiral_gather, spiral_index
    from warpshape.spirals import build_spirals
    from warpshape.synthetic import closed_mesh, deformed_batch, random_anchors

    if not quiet_openmp:
        launch.quiet_openmp = lambda threads: None
    torch.set_num_threads(threads)
    v, f = closed_mesh(vertices)
    v = v * np.array([0.25, 0.15, 0.85])  # bench_arap.make_mesh
    rest, guess = deformed_batch(v, batch, 0, dtype=torch.float32)
    anchors = random_anchors(batch, len(v), 0.05, 0)
    solver = ARAPSolver(f, len(v))
    layer = torch.nn.Linear(64, 64)
    feats = torch.randn(batch, len(v), 64)

    def torch_work():
        with torch.no_grad():
            layer(feats)

    def best(fn, before=None):
        out = math.inf
        for _ in range(repeats):
            if before is not None:
                before()
            t = time.perf_counter()
            fn()
            out = min(out, time.perf_counter() - t)
        return out

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        solver(rest[:2], guess[:2], anchors[:2])  # builds the kernels
        solve = lambda: solver(rest, guess, anchors)
        solve()
        arap = best(solve) / batch
        arap_after = best(solve, torch_work) / batch
    gv, gf = closed_mesh(6890)
    index = spiral_index(build_spirals(gf, len(gv), 9))
    x = torch.randn(32, len(gv), 32, requires_grad=True)
    def gather():
        spiral_gather(x, index).backward(torch.ones(32, len(gv), 9 * 32))
    gather()
    gather_ms = best(gather, torch_work)
    y = torch.randn(1 << 20)
    y.add_(1)
    t0 = time.process_time() - time.thread_time()
    for _ in range(10):
        y.add_(1)
        time.sleep(0.03)
    spin = (time.process_time() - time.thread_time() - t0) / 10
    print("RESULT " + json.dumps({"arap": 1e3 * arap, "arap after torch": 1e3 * arap_after,
                                  "gather": 1e3 * gather_ms, "spin": 1e3 * spin}), flush=True)
'''

COLUMNS = ("arap", "arap after torch", "gather", "spin")


def program(first: str, call: str) -> str:
    """A program that imports ``first`` before the other of torch and warpshape, then runs ``call``."""
    second = "warpshape" if first == "torch" else "torch"
    return f"import {first}\nimport {second}\n{BODY}\n{call}\n"


def run(way: str, first: str, args, env_extra=None, quiet_openmp=True) -> dict:
    call = f"measure({args.batch}, {args.vertices}, {args.repeats}, {args.threads}, {quiet_openmp})"
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")}
    env.update(env_extra or {})
    with tempfile.TemporaryDirectory() as tmp:
        if way == "script":
            path = os.path.join(tmp, "probe.py")
            with open(path, "w") as fh:
                fh.write(program(first, call))
            cmd = [sys.executable, path]
        elif way == "python -c":
            cmd = [sys.executable, "-c", program(first, call)]
        else:  # a test in a pytest run
            path = os.path.join(tmp, "test_probe.py")
            with open(path, "w") as fh:
                fh.write(program(first, "") + f"\n\ndef test_probe():\n    {call}\n")
            cmd = [sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", path]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp)
    lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        sys.exit(f"{way}, {first} first: the process failed (exit {proc.returncode}):\n"
                 f"{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--vertices", type=int, default=10242)
    p.add_argument("--repeats", type=int, default=5, help="calls per figure in each process (the best counts)")
    p.add_argument("--rounds", type=int, default=3, help="times every configuration runs (the median counts)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (the Warp launches use as many)")
    p.add_argument("--json", help="write every round's figures here")
    args = p.parse_args(argv)
    configs = [(f"{way}, {first} first", (way, first), {}) for way in ("script", "python -c", "pytest")
               for first in ("torch", "warpshape")]
    configs += [("script, torch first, OpenMP left spinning", ("script", "torch"), {"quiet_openmp": False}),
                ("script, torch first, OMP_WAIT_POLICY=PASSIVE", ("script", "torch"),
                 {"env_extra": {"OMP_WAIT_POLICY": "PASSIVE"}})]
    print(f"# load {' '.join(f'{x:.2f}' for x in os.getloadavg())}; B={args.batch}, V~{args.vertices}, torch threads "
          f"{args.threads}, {args.rounds} rounds, best of {args.repeats} calls per process", flush=True)
    rounds = {name: [] for name, _, _ in configs}
    for r in range(args.rounds):
        for name, (way, first), kw in configs:
            rounds[name].append(run(way, first, args, **kw))
        print(f"# round {r + 1} done, load {os.getloadavg()[0]:.2f}", flush=True)
    med = {name: {c: statistics.median(x[c] for x in res) for c in COLUMNS} for name, res in rounds.items()}
    base = med["script, warpshape first"]
    print(f"\n{'':48s} {'arap ms/mesh':>13s} {'after torch':>12s} {'gather ms':>10s} {'spin ms/op':>11s}"
          f"   ratio to 'script, warpshape first' (arap, after torch, gather)")
    for name, m in med.items():
        ratio = " ".join(f"{m[c] / base[c]:5.2f}x" for c in COLUMNS[:3])
        print(f"{name:48s} {m['arap']:13.2f} {m['arap after torch']:12.2f} {m['gather']:10.1f} {m['spin']:11.2f}"
              f"   {ratio}")
    print(f"# load after {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "rounds": rounds, "median": med}, fh, indent=1)


if __name__ == "__main__":
    main()
