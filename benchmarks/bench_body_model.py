"""AMASS at the paper's scale, kept as parameters: loading the parameter set, and making meshes per batch
against the training step they feed.

    python benchmarks/bench_body_model.py [--sequences 11112] [--frames 100] [--frame-step 10] [--batch 64]
                                          [--steps 3] [--norm-meshes 2048] [--data DIR] [--json OUT]

1. Loading: a simulated AMASS tree (:func:`warpshape.synthetic.write_amass_sequence`, the SMPL+H release's
   files, stored uncompressed as AMASS's) of ``--sequences`` sequences of ``--frames`` frames under 344
   subjects (the paper's AMASS count) in 15 sub-datasets, taken every ``--frame-step``-th frame of the
   middle 90 %: the defaults select 100,008 frames, the paper's 10^5. (AMASS's own sequences are longer
   and taken every 100th frame; the reader reads only the selected rows of each file, so what costs is
   the number of files and of selected frames, which the simulation matches.) ``load("amass", split="all")``
   runs in a fresh process, twice: with no dataset cache (every sequence read), then from the cache it
   wrote. Each reports its wall time and its peak resident memory (``ru_maxrss``), and that memory less
   the process's resident memory before ``load`` (torch and warpshape imported).
2. Meshes per batch: SMPL+H models of the real size (6,890 vertices, 52 joints, 16 shape components,
   posedirs (6890, 3, 459); :func:`warpshape.synthetic.body_model_arrays`, male and female), and a small
   tree of the same layout for the training set. The training step is :meth:`Trainer.step` of the
   release's architecture (``ModelConfig()``) at ``--batch`` on the CPU, the full variant with ARAP, on
   that training set, where the step's ``data`` time is the making of its ``3 x B`` meshes (x1, x2, x3);
   making ``B`` meshes alone (``ModelMeshes.on("cpu")[index]``, mixed genders) is timed in the same
   process. One untimed step first; medians of ``--steps`` steps (and of 10 makings).
3. The normalisation pass of ``build_model`` (the per-vertex mean and the RMS deviation of the training
   meshes, made on demand): ``ModelMeshes.moments`` (one pass, float64 sums of the coordinates and
   their squares, made on the given device) against its peer, the two-pass NumPy path it replaced
   (:func:`two_pass_moments`: every mesh made twice on the CPU, through indexing), on the first
   ``--norm-meshes`` meshes of the paper-sized set, on the CPU, in one process; each timed once, and
   extrapolated linearly to the whole set (both cost the same per mesh whatever the count).

The simulated tree is written once under ``--data`` (default a temporary folder, removed at the end).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SUB_DATASETS = ("ACCAD", "BMLmovi", "BMLrub", "CMU", "DFaust_67", "EKUT", "Eyes_Japan_Dataset", "HumanEva", "KIT",
                "MPI_HDM05", "MPI_Limits", "MPI_mosh", "SFU", "SSM_synced", "Transitions_mocap")
SUBJECTS = 344


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def _current_rss_mib() -> float:
    with open("/proc/self/status") as fh:
        return next(int(x.split()[1]) for x in fh if x.startswith("VmRSS:")) / 1024


def write_tree(data: Path, sequences: int, frames: int, vertices: int) -> None:
    import numpy as np

    from warpshape.synthetic import body_model_arrays, write_amass_sequence, write_body_model

    for k, g in enumerate(("male", "female")):
        if not (data / "smplh" / g / "model.npz").is_file():
            write_body_model(data / "smplh" / g / "model.npz", body_model_arrays("smplh", vertices, seed=k))
    marker = data / f"tree-{sequences}-{frames}.done"
    if marker.is_file():
        return
    rng = np.random.default_rng(0)
    betas = rng.standard_normal((SUBJECTS, 16))
    for i in range(sequences):
        s = i % SUBJECTS
        sub = SUB_DATASETS[s % len(SUB_DATASETS)]
        write_amass_sequence(data / "amass" / sub / f"subject_{s:03d}" / f"{i:05d}_poses.npz", frames,
                             ("male", "female")[s % 2], seed=i, betas=betas[s])
    # the training set of part 2: a few subjects of the same layout
    for i in range(16):
        write_amass_sequence(data / "small" / "CMU" / f"subject_{i % 8}" / f"{i:02d}_poses.npz", 400,
                             ("male", "female")[i % 2], seed=10_000 + i, betas=betas[i % 8])
    marker.write_text("")


def child_load(args) -> None:
    import torch  # noqa: F401  (what every warpshape process has imported)

    from warpshape.datasets import load

    before = _current_rss_mib()
    t = time.perf_counter()
    ds = load("amass", split="all", root=str(args.data / "amass"), body_model=str(args.data / "smplh"),
              frame_step=args.frame_step, quiet=True)
    seconds = time.perf_counter() - t
    print("RESULT " + json.dumps(dict(seconds=seconds, rss_peak_mib=_rss_mib(), rss_before_mib=before,
                                      frames=len(ds), subjects=ds.num_subjects, vertices=ds.num_vertices,
                                      dense_vertices_gib=len(ds) * ds.num_vertices * 3 * 4 / 2**30)), flush=True)


def child_step(args) -> None:
    import numpy as np

    import torch

    from warpshape.datasets import load
    from warpshape.model import ModelConfig
    from warpshape.train.trainer import TrainConfig, Trainer, build_model

    keys = ("data", "forward", "arap", "backward", "optimizer")
    ds = load("amass", split="all", root=str(args.data / "small"), body_model=str(args.data / "smplh"),
              frame_step=20, quiet=True, cache=False)
    torch.manual_seed(0)
    model = build_model(ds, ModelConfig(), device="cpu")
    meshes = ds.vertices.on("cpu")
    rng = np.random.default_rng(0)
    make = []
    for _ in range(11):
        idx = torch.as_tensor(rng.choice(len(ds), args.batch, replace=False))
        t = time.perf_counter()
        meshes[idx]
        make.append(time.perf_counter() - t)
    with tempfile.TemporaryDirectory() as out:
        trainer = Trainer(model, ds, None, TrainConfig(epochs=1, batch_size=args.batch), out, device="cpu", quiet=True)
        batches = list(trainer.batches(1))
        gen = torch.Generator().manual_seed(0)
        runs = []
        for k in range(1 + args.steps):
            timings = dict.fromkeys(keys, 0.0)
            trainer.step(batches[k % len(batches)], gen, timings)
            if k:
                runs.append(timings)
    step = float(np.median([sum(r.values()) for r in runs]))
    data = float(np.median([r["data"] for r in runs]))
    print("RESULT " + json.dumps(dict(
        batch=args.batch, vertices=ds.num_vertices, genders=sorted({int(g) for g in ds.shape_params[:, -1]}),
        make_batch_s=float(np.median(make[1:])), step_s=step, step_data_s=data,
        step_split_s={k: float(np.median([r[k] for r in runs])) for k in keys},
        make_batch_share=float(np.median(make[1:])) / step, step_data_share=data / step,
        torch_threads=torch.get_num_threads())), flush=True)


def two_pass_moments(meshes):
    """The normalisation pass as it was: the mean in one pass over NumPy chunks of the meshes (made on
    the CPU by indexing), the squared deviations from it in a second."""
    import numpy as np

    from warpshape.datasets.parametric import CHUNK

    mean = np.zeros((meshes.num_vertices, 3))
    for s in range(0, len(meshes), CHUNK):
        mean += meshes[s : s + CHUNK].astype(np.float64).sum(axis=0)
    mean /= max(len(meshes), 1)
    square = 0.0
    for s in range(0, len(meshes), CHUNK):
        square += float(np.square(meshes[s : s + CHUNK].astype(np.float64) - mean).sum())
    return mean, float(np.sqrt(square / max(len(meshes) * meshes.num_vertices * 3, 1)))


def child_norm(args) -> None:
    import numpy as np

    import torch

    from warpshape.datasets import load

    ds = load("amass", split="all", root=str(args.data / "amass"), body_model=str(args.data / "smplh"),
              frame_step=args.frame_step, quiet=True)
    subset = ds.vertices.rows(np.arange(min(args.norm_meshes, len(ds))))
    subset[0:1]  # the models' float32 copies, made once
    t = time.perf_counter()
    old_mean, old_rms = two_pass_moments(subset)
    old = time.perf_counter() - t
    t = time.perf_counter()
    mean, rms = subset.moments("cpu")
    new = time.perf_counter() - t
    scale = len(ds) / len(subset)
    print("RESULT " + json.dumps(dict(
        meshes=len(subset), total_meshes=len(ds), two_pass_s=old, one_pass_s=new, speedup=old / new,
        two_pass_total_min=old * scale / 60, one_pass_total_min=new * scale / 60,
        max_mean_difference=float(np.abs(mean - old_mean).max()), rms_relative_difference=abs(rms / old_rms - 1),
        torch_threads=torch.get_num_threads())), flush=True)


def _child(mode: str, args) -> dict:
    cmd = [sys.executable, __file__, "--child", mode, "--data", str(args.data), "--frame-step", str(args.frame_step),
           "--batch", str(args.batch), "--steps", str(args.steps), "--norm-meshes", str(args.norm_meshes)]
    r = subprocess.run(cmd, capture_output=True, text=True)  # warpshape needs no environment (kernels/launch.py)
    line = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")]
    if r.returncode or not line:
        raise SystemExit(f"{mode} failed:\n{r.stderr[-3000:]}")
    return json.loads(line[0][len("RESULT "):])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sequences", type=int, default=11112)
    p.add_argument("--frames", type=int, default=100, help="frames per simulated sequence")
    p.add_argument("--frame-step", type=int, default=10)
    p.add_argument("--vertices", type=int, default=6890)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--norm-meshes", type=int, default=2048, help="meshes of the normalisation pass's timing")
    p.add_argument("--data", type=Path, default=None, help="where the simulated tree goes (kept if given)")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--child", choices=["load", "step", "norm"], help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        return {"load": child_load, "step": child_step, "norm": child_norm}[args.child](args)
    keep = args.data is not None
    args.data = args.data or Path(tempfile.mkdtemp(prefix="bench-amass-"))
    cache = tempfile.mkdtemp(prefix="bench-amass-cache-")
    os.environ["WARPSHAPE_CACHE"] = cache
    try:
        t = time.perf_counter()
        write_tree(args.data, args.sequences, args.frames, args.vertices)
        print(f"simulated tree under {args.data} ({time.perf_counter() - t:.0f} s to write or find)", flush=True)
        cold, warm = _child("load", args), _child("load", args)
        for name, r in (("no cache", cold), ("from the cache", warm)):
            print(f"load {name}: {r['frames']} frames of {r['subjects']} subjects in {r['seconds']:.1f} s; peak RSS "
                  f"{r['rss_peak_mib']:.0f} MiB ({r['rss_peak_mib'] - r['rss_before_mib']:.0f} MiB over the imports; "
                  f"the vertices would take {r['dense_vertices_gib']:.1f} GiB)")
        step = _child("step", args)
        print(f"B={step['batch']}, {step['vertices']} vertices, CPU ({step['torch_threads']} torch threads): making "
              f"{step['batch']} meshes {1000 * step['make_batch_s']:.0f} ms = {100 * step['make_batch_share']:.1f} % of "
              f"a training step ({step['step_s']:.2f} s); the step's own data time (3 x {step['batch']} meshes) "
              f"{1000 * step['step_data_s']:.0f} ms = {100 * step['step_data_share']:.1f} %")
        norm = _child("norm", args)
        print(f"normalisation pass over {norm['meshes']} meshes on the CPU ({norm['torch_threads']} torch threads): "
              f"one pass {norm['one_pass_s']:.1f} s, the two-pass peer {norm['two_pass_s']:.1f} s "
              f"({norm['speedup']:.2f}x); for all {norm['total_meshes']} meshes {norm['one_pass_total_min']:.1f} min "
              f"against {norm['two_pass_total_min']:.1f} min; largest mean difference {norm['max_mean_difference']:.1e} m, "
              f"rms relative difference {norm['rms_relative_difference']:.1e}")
        print("load average: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
        if args.json:
            Path(args.json).write_text(json.dumps(dict(load_cold=cold, load_cached=warm, step=step, norm=norm,
                                                       loadavg=os.getloadavg()), indent=2))
    finally:
        shutil.rmtree(cache, ignore_errors=True)
        if not keep:
            shutil.rmtree(args.data, ignore_errors=True)


if __name__ == "__main__":
    main()
