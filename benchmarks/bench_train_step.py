"""A full training step, Warp kernels vs torch: meshes per second, step split, peak memory.

    python benchmarks/bench_train_step.py [--batch 64] [--vertices 6890] [--steps 3] [--device cpu] [--threads N]
    python benchmarks/bench_train_step.py --model quick --batch 8 --steps 40     # the default run's step

Three configurations (``--kernels``), each in a fresh subprocess:

* ``warp``: what ``warpshape-train`` runs, Warp kernels in the network and in ARAP;
* ``torch``: ``--kernels torch``, the network's spiral and pooling ops in torch, ARAP still Warp's;
* ``pure-torch``: ``--kernels torch --arap-backend torch``, no Warp kernel at all (ARAP's CG in torch ops,
  :class:`warpshape.arap.TorchARAP`, the same iterations to the same tolerance);
* ``warp-compiled`` (and ``torch-compiled``, ``pure-torch-compiled``): the same with the losses' forward and
  backward through ``torch.compile(fullgraph=True)`` (``warpshape-train --compile``; inductor, which on the
  CPU compiles C++ with the system's compiler). Its first step includes the compile.

    python benchmarks/bench_train_step.py --model quick --batch 8 --steps 40 --kernels warp warp-compiled \
        --interleave --profile 10

``--interleave`` runs the configurations in one process, one step of each in turn, so that a machine
shared with other jobs slows them alike (the column ``CPU ms``, the process's CPU time per step, all its
threads together, is the work a step does: at ``--threads 1`` on a loaded machine it is the figure
closest to an idle machine's wall time); ``--profile N`` then profiles N more steps of each
(``torch.profiler``) and prints the self CPU time per step of the Warp ops, the dense products, the
optimiser, the compiled code and the rest of torch's ops: where the step's time goes, and so what
compiling can reach.

Each process's peak resident memory (``getrusage(RUSAGE_SELF).ru_maxrss``) is its own: read once after
the set-up (data, model, trainer) and once after the steps; the difference is what the training step adds
on top. On CUDA ``torch.cuda.max_memory_allocated`` is reported too.

Inputs: the release's architecture (``ModelConfig()``: 4 levels, 16 + 112 codes) on a closed mesh of
``--vertices`` vertices (default 6,890, the SMPL template of the paper's AMASS model; the ``smal``
dataset's default template has 2,500), and a synthetic training set of 4 subjects x ``ceil(B / 4)``
poses (:func:`warpshape.synthetic.synthetic_dataset`); the step is the paper's full variant with one ARAP
iteration.

``--model quick`` times the step of ``warpshape-train --dataset smal`` instead: the quick preset's model
(``PRESET_MODELS["quick"]``) and schedule on the default ``smal`` training set (2,500 vertices, made or
read from the dataset cache), its first training batches of ``--batch`` triplets (``--vertices`` is
ignored). Five untimed steps first (kernel compile / load, allocator warm-up), then ``--steps`` timed
steps; figures are medians, split as :meth:`Trainer.step` splits them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import warnings

KEYS = ("data", "forward", "arap", "backward", "optimizer")


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


# Categories of the profile (``--profile``): torch ops by name, self CPU time per step.
CATEGORIES = (
    ("Warp ops (spiral gather, CSR products)", lambda k: k.startswith("warpshape::")),
    ("dense products (Linear layers)", lambda k: k in ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")),
    ("optimiser (foreach)", lambda k: k.startswith("aten::_foreach") or k.startswith("Optimizer.")),
    ("compiled code (inductor)", lambda k: "Compiled" in k or k.startswith("cpp_fused") or "inductor" in k),
)


def _configuration(name: str):
    """``(kernels, arap_backend, compiled)`` of a ``--kernels`` name."""
    base = name.removesuffix("-compiled")
    kernels, arap_backend = ("torch", "torch") if base == "pure-torch" else (base, "warp")
    return kernels, arap_backend, name.endswith("-compiled")


def _make_trainer(args, name, device, out):
    """A trainer of configuration ``name`` and the batches it steps through (``warm`` untimed first)."""
    import torch

    from warpshape.model import ModelConfig, ShapePoseAutoencoder
    from warpshape.synthetic import closed_mesh, synthetic_dataset
    from warpshape.train.trainer import TrainConfig, Trainer

    kernels, arap_backend, compiled = _configuration(name)
    if args.model == "quick":
        from warpshape.datasets import load
        from warpshape.model import default_code_sizes
        from warpshape.train.trainer import PRESET_MODELS, PRESETS, build_model

        data = load("smal", split="train", quiet=True)
        shape_dim, pose_dim = default_code_sizes(data)
        config = ModelConfig(**PRESET_MODELS["quick"], shape_dim=shape_dim, pose_dim=pose_dim, kernels=kernels)
        model = build_model(data, config, 0)
        train_config = TrainConfig(**{**PRESETS["quick"], "batch_size": args.batch}, preset="quick",
                                   arap_backend=arap_backend)
        warm = 5
    else:
        v, f = closed_mesh(args.vertices)
        data = synthetic_dataset(v, f, 4, max(2, -(-args.batch // 4)))
        torch.manual_seed(0)
        model = ShapePoseAutoencoder(data.vertices.mean(0), data.faces, ModelConfig(kernels=kernels))
        train_config = TrainConfig(epochs=1, batch_size=args.batch, arap_backend=arap_backend)
        warm = 1
    trainer = Trainer(model, data, None, train_config, out, device=device, quiet=True, compile=compiled)
    steps = warm + args.steps + args.profile
    if args.model == "quick":  # the epoch's own batches, as training draws them
        batches = list(trainer.batches(1))
        batches = [batches[k % len(batches)] for k in range(steps)]
    else:
        batches = [trainer.sampler.triplets(0)[: args.batch]] * steps
    return trainer, batches, warm, data.num_vertices


def _profile(trainer, batches, gen) -> dict:
    """Self CPU time per step by category and the top torch ops, over ``batches`` steps."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    timings = dict.fromkeys(KEYS, 0.0)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t = time.perf_counter()
        for idx in batches:
            trainer.step(idx, gen, timings)
        wall = time.perf_counter() - t
    n = len(batches)
    ops = {e.key: e.self_cpu_time_total / 1e3 / n for e in prof.key_averages()}  # ms per step
    cats = {name: 0.0 for name, _ in CATEGORIES}
    cats["other torch ops (elementwise, reductions, copies, autograd)"] = 0.0
    for key, ms in ops.items():
        name = next((c for c, match in CATEGORIES if match(key)), None)
        cats[name or "other torch ops (elementwise, reductions, copies, autograd)"] += ms
    top = sorted(ops.items(), key=lambda kv: -kv[1])[:15]
    return {"step_ms": 1e3 * wall / n, "arap_ms": 1e3 * timings["arap"] / n, "categories_ms": cats, "top_ms": top,
            "threads": torch.get_num_threads()}


def child(args) -> None:
    """Run the configurations of ``--kernels`` (one, or all of them interleaved step by step with
    ``--interleave``) and print one JSON line of results per configuration."""
    import numpy as np
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    with tempfile.TemporaryDirectory() as out:
        runs = {}
        for name in args.kernels:
            trainer, batches, warm, vertices = _make_trainer(args, name, device, os.path.join(out, name))
            gen = torch.Generator(device=device).manual_seed(0)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                t = time.perf_counter()
                trainer.step(batches[0], gen, dict.fromkeys(KEYS, 0.0))
                first = time.perf_counter() - t
                for idx in batches[1:warm]:
                    trainer.step(idx, gen, dict.fromkeys(KEYS, 0.0))
            runs[name] = {"trainer": trainer, "batches": batches[warm:], "gen": gen, "first": first,
                          "vertices": vertices, "timings": [], "cpu": [], "rss_setup": _rss_mib()}
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            for k in range(args.steps):  # round-robin: the machine's load falls on every configuration alike
                for run in runs.values():
                    timings = dict.fromkeys(KEYS, 0.0)
                    cpu = time.process_time()
                    run["trainer"].step(run["batches"][k], run["gen"], timings)
                    run["cpu"].append(time.process_time() - cpu)
                    run["timings"].append(timings)
            for run in runs.values():
                if args.profile:
                    run["profile"] = _profile(run["trainer"], run["batches"][args.steps:], run["gen"])
    for name, run in runs.items():
        steps = run["timings"]
        med = {k: float(np.median([r[k] for r in steps])) for k in KEYS}
        total = float(np.median([sum(r.values()) for r in steps]))
        result = {
            "kernels": name, "model": args.model, "batch": args.batch, "vertices": run["vertices"],
            "device": str(device), "interleaved": len(runs) > 1,
            "first_step_s": run["first"], "median_s": med, "total_s": total,
            "cpu_s": float(np.median(run["cpu"])),
            "min_total_s": float(min(sum(r.values()) for r in steps)),
            "max_total_s": float(max(sum(r.values()) for r in steps)),
            "meshes_per_s": args.batch / total, "arap_share": med["arap"] / total,
            "rss_setup_mib": run["rss_setup"], "rss_peak_mib": _rss_mib(),
            "cuda_peak_mib": torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None,
            "torch_threads": torch.get_num_threads(), "profile": run.get("profile"),
        }
        print("RESULT " + json.dumps(result), flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--vertices", type=int, default=6890)
    p.add_argument("--steps", type=int, default=3, help="timed steps per configuration (after the untimed ones)")
    p.add_argument("--model", choices=["release", "quick"], default="release",
                   help="release: the release's architecture on a closed mesh of --vertices; quick: the quick "
                        "preset's model on the default smal data (the step of warpshape-train --dataset smal)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--kernels", nargs="+", default=["warp", "torch", "pure-torch"],
                   choices=[k + c for c in ("", "-compiled") for k in ("warp", "torch", "pure-torch")],
                   help="configurations, the first is the base of the ratios (see above)")
    p.add_argument("--threads", type=int, default=0,
                   help="torch intra-op threads (0: torch's default; 1 avoids barrier stalls on a shared machine)")
    p.add_argument("--interleave", action="store_true",
                   help="run every configuration in one process, one step of each in turn, so that other jobs on "
                        "the machine slow them alike (the memory columns are then the process's, not each one's)")
    p.add_argument("--profile", type=int, default=0, metavar="STEPS",
                   help="after the timed steps, profile this many more of each configuration (torch.profiler): "
                        "self CPU time per step by kind of op")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        child(args)
        return
    results = []
    where = "the quick preset's model, smal data" if args.model == "quick" else f"release model, V={args.vertices}"
    print(f"# load {' '.join(f'{x:.2f}' for x in os.getloadavg())}, B={args.batch}, {where}, "
          f"device {args.device}, torch threads {args.threads or 'default'}, {args.steps} timed steps per "
          "configuration", flush=True)
    groups = [args.kernels] if args.interleave else [[k] for k in args.kernels]
    for group in groups:
        cmd = [sys.executable, __file__, "--child", "--kernels", *group, "--model", args.model, "--batch",
               str(args.batch), "--vertices", str(args.vertices), "--steps", str(args.steps), "--device", args.device,
               "--threads", str(args.threads), "--profile", str(args.profile)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
        if proc.returncode != 0 or len(lines) != len(group):
            sys.exit(f"{' '.join(group)}: the benchmark process failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
        results += [json.loads(x[len("RESULT "):]) for x in lines]
    base = results[0]
    print(f"\n{'kernels':20s} " + " ".join(f"{k + ' ms':>12s}" for k in KEYS)
          + f" {'total ms':>10s} {'spread ms':>15s} {'CPU ms':>7s} {'meshes/s':>9s} {'ARAP %':>7s} {'first step s':>13s}")
    for r in results:
        med = r["median_s"]
        spread = f"{1e3 * r['min_total_s']:.0f}-{1e3 * r['max_total_s']:.0f}"
        print(f"{r['kernels']:20s} " + " ".join(f"{1e3 * med[k]:12.0f}" for k in KEYS)
              + f" {1e3 * r['total_s']:10.0f} {spread:>15s} {1e3 * r['cpu_s']:7.0f}"
              f" {r['meshes_per_s']:9.2f} {100 * r['arap_share']:7.1f} {r['first_step_s']:13.1f}")
    for r in results[1:]:
        print(f"\n{base['kernels']} vs {r['kernels']}: {r['total_s'] / base['total_s']:.2f}x the throughput "
              f"({base['meshes_per_s']:.2f} vs {r['meshes_per_s']:.2f} meshes/s)")
    print(f"\n{'kernels':20s} {'RSS after set-up MiB':>21s} {'peak RSS MiB':>13s} {'step adds MiB':>14s}"
          + (f" {'CUDA peak MiB':>14s}" if base["cuda_peak_mib"] is not None else ""))
    for r in results:
        extra = f" {r['cuda_peak_mib']:14.0f}" if r["cuda_peak_mib"] is not None else ""
        print(f"{r['kernels']:20s} {r['rss_setup_mib']:21.0f} {r['rss_peak_mib']:13.0f} "
              f"{r['rss_peak_mib'] - r['rss_setup_mib']:14.0f}{extra}")
    for r in results:
        prof = r.get("profile")
        if not prof:
            continue
        print(f"\nprofile of {r['kernels']} ({args.profile} steps, torch.profiler on: {prof['step_ms']:.0f} ms a step, "
              f"of which ARAP {prof['arap_ms']:.0f} ms), self CPU time per step:")
        for name, ms in prof["categories_ms"].items():
            print(f"  {name:62s} {ms:8.1f} ms")
        print("  top ops: " + ", ".join(f"{k} {ms:.1f}" for k, ms in prof["top_ms"][:10]))
    print(f"# load after {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)


if __name__ == "__main__":
    main()
