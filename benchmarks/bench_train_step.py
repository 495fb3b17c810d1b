"""A full training step, Warp kernels vs torch: meshes per second, step split, peak memory.

    python benchmarks/bench_train_step.py [--batch 64] [--vertices 6890] [--steps 3] [--device cpu] [--threads N]
    python benchmarks/bench_train_step.py --model quick --batch 8 --steps 40     # the default run's step

Three configurations (``--kernels``), each in a fresh subprocess:

* ``warp``: what ``warpshape-train`` runs, Warp kernels in the network and in ARAP;
* ``torch``: ``--kernels torch``, the network's spiral and pooling ops in torch, ARAP still Warp's;
* ``pure-torch``: ``--kernels torch --arap-backend torch``, no Warp kernel at all (ARAP's CG in torch ops,
  :class:`warpshape.torch_arap.TorchARAP`, the same iterations to the same tolerance).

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


def child(args) -> None:
    """Run one configuration and print one JSON line of results."""
    import numpy as np

    import torch

    from warpshape.model import ModelConfig, ShapePoseAutoencoder
    from warpshape.synthetic import closed_mesh, synthetic_dataset
    from warpshape.train.trainer import TrainConfig, Trainer

    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    kernels, arap_backend = ("torch", "torch") if args.kernels == "pure-torch" else (args.kernels, "warp")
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
    with tempfile.TemporaryDirectory() as out:
        trainer = Trainer(model, data, None, train_config, out, device=device, quiet=True)
        if args.model == "quick":  # the epoch's own batches, as training draws them
            batches = list(trainer._batches(1))
            batches = [batches[k % len(batches)] for k in range(warm + args.steps)]
        else:
            batches = [trainer.sampler.triplets(0)[: args.batch]] * (warm + args.steps)
        gen = torch.Generator(device=device).manual_seed(0)
        rss_setup = _rss_mib()
        runs = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            t = time.perf_counter()
            trainer.step(batches[0], gen, dict.fromkeys(KEYS, 0.0))
            first = time.perf_counter() - t
            for idx in batches[1:warm]:
                trainer.step(idx, gen, dict.fromkeys(KEYS, 0.0))
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(device)
            for idx in batches[warm:]:
                timings = dict.fromkeys(KEYS, 0.0)
                trainer.step(idx, gen, timings)
                runs.append(timings)
    med = {k: float(np.median([r[k] for r in runs])) for k in KEYS}
    total = float(np.median([sum(r.values()) for r in runs]))
    result = {
        "kernels": args.kernels, "model": args.model, "batch": args.batch, "vertices": data.num_vertices,
        "device": str(device),
        "first_step_s": first, "median_s": med, "total_s": total,
        "min_total_s": float(min(sum(r.values()) for r in runs)), "max_total_s": float(max(sum(r.values()) for r in runs)),
        "meshes_per_s": args.batch / total, "arap_share": med["arap"] / total,
        "rss_setup_mib": rss_setup, "rss_peak_mib": _rss_mib(),
        "cuda_peak_mib": torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None,
        "torch_threads": torch.get_num_threads(),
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
                   choices=["warp", "torch", "pure-torch"],
                   help="configurations, the first is the base of the ratios (see above)")
    p.add_argument("--threads", type=int, default=0,
                   help="torch intra-op threads (0: torch's default; 1 avoids barrier stalls on a shared machine)")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        args.kernels = args.kernels[0]
        child(args)
        return
    results = []
    where = "the quick preset's model, smal data" if args.model == "quick" else f"release model, V={args.vertices}"
    print(f"# load {' '.join(f'{x:.2f}' for x in os.getloadavg())}, B={args.batch}, {where}, "
          f"device {args.device}, torch threads {args.threads or 'default'}, {args.steps} timed steps per "
          "configuration", flush=True)
    for kernels in args.kernels:
        cmd = [sys.executable, __file__, "--child", "--kernels", kernels, "--model", args.model, "--batch", str(args.batch),
               "--vertices", str(args.vertices), "--steps", str(args.steps), "--device", args.device,
               "--threads", str(args.threads)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
        if proc.returncode != 0 or not lines:
            sys.exit(f"{kernels}: the benchmark process failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
        results.append(json.loads(lines[-1][len("RESULT "):]))
    base = results[0]
    print(f"\n{'kernels':10s} " + " ".join(f"{k + ' ms':>12s}" for k in KEYS)
          + f" {'total ms':>10s} {'spread ms':>15s} {'meshes/s':>9s} {'ARAP %':>7s} {'first step s':>13s}")
    for r in results:
        med = r["median_s"]
        spread = f"{1e3 * r['min_total_s']:.0f}-{1e3 * r['max_total_s']:.0f}"
        print(f"{r['kernels']:10s} " + " ".join(f"{1e3 * med[k]:12.0f}" for k in KEYS)
              + f" {1e3 * r['total_s']:10.0f} {spread:>15s}"
              f" {r['meshes_per_s']:9.2f} {100 * r['arap_share']:7.1f} {r['first_step_s']:13.1f}")
    for r in results[1:]:
        print(f"\n{base['kernels']} vs {r['kernels']}: {r['total_s'] / base['total_s']:.2f}x the throughput "
              f"({base['meshes_per_s']:.2f} vs {r['meshes_per_s']:.2f} meshes/s)")
    print(f"\n{'kernels':10s} {'RSS after set-up MiB':>21s} {'peak RSS MiB':>13s} {'step adds MiB':>14s}"
          + (f" {'CUDA peak MiB':>14s}" if base["cuda_peak_mib"] is not None else ""))
    for r in results:
        extra = f" {r['cuda_peak_mib']:14.0f}" if r["cuda_peak_mib"] is not None else ""
        print(f"{r['kernels']:10s} {r['rss_setup_mib']:21.0f} {r['rss_peak_mib']:13.0f} "
              f"{r['rss_peak_mib'] - r['rss_setup_mib']:14.0f}{extra}")
    print(f"# load after {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)


if __name__ == "__main__":
    main()
