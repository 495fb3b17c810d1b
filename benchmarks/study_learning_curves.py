"""Learning curves of the default run: held-out error against training minutes, one setting per run.

    python benchmarks/study_learning_curves.py --setting baseline [--steps 2160] [--threads 1] [--out DIR]
    python benchmarks/study_learning_curves.py --setting s160-hops1-wide --steps 3240 --eval-every 324 --eval-set new
    python benchmarks/study_learning_curves.py --plot DIR [DIR ...] -o docs/learning_curves.png [--x steps]

Each run trains the paper's full method (cross- and self-consistency, one ARAP step per batch) on
``smal`` data and evaluates every ``--eval-every`` steps: pose-transfer error (the eval's protocol: 64
pairs of different subjects, centred, no alignment) and reconstruction error (64 meshes), on the
training data's held-out subjects (``--eval-set test``, the first block of settings) or on 20 subjects
no setting trains on (``--eval-set new``, the later blocks). ``DIR/<setting>.jsonl`` gets one line per evaluation: ``step``,
``train_seconds`` (wall time of the training steps only, evaluations excluded), ``pose_transfer_mm``,
``reconstruction_mm``, ``lr``, ``batch``. :data:`SETTINGS` holds three blocks, each varying one lever
at a time from a base: the first (``--steps 2160``) from ``baseline``, the quick preset of commit
3bb3eaa: 40 x 24 meshes (864 for training), batch 8, AdamW 1e-3 in one cosine cycle, 4 levels; the
second (``--steps 3240 --eval-set new``) from the first's outcome; the third from the second's. Every setting names its data size, so a rerun trains on what the
recorded one did whatever the dataset's default is now. Runs are independent processes; two can share
the 2-core machine with ``--threads 1`` each (their minutes then come from the same contention).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

# name -> overrides: "data" (smal options), "model" (ModelConfig fields), "train" (TrainConfig fields),
# "batch", "lr", "warmup" (linear warm-up steps before the cosine), "steps_scale" (of --steps).
OLD_DATA = {"num_shapes": 40}  # the smal size of the first two blocks' base (the default is now 160 subjects)
SETTINGS = {
    "baseline": {"data": OLD_DATA},
    "fresh-poses": {"data": {**OLD_DATA, "num_poses": 240}},  # ~8,600 training meshes: each seen about twice
    "lr3e-3-warmup": {"data": OLD_DATA, "lr": 3e-3, "warmup": 200},
    "lr3e-3": {"data": OLD_DATA, "lr": 3e-3},
    "levels3": {"data": OLD_DATA, "model": {"factors": (4, 4, 4)}},
    "batch16": {"data": OLD_DATA, "batch": 16, "lr": 2e-3, "steps_scale": 0.5},
    "proxy-unaugmented": {"data": OLD_DATA, "train": {"augment_proxy": False}},
    "no-normalize": {"data": OLD_DATA, "model": {"normalize": False}},
    "levels2": {"data": OLD_DATA, "model": {"factors": (4, 4)}},
    "levels3-proxy-unaugmented": {"data": OLD_DATA, "model": {"factors": (4, 4, 4)}, "train": {"augment_proxy": False}},
    "levels3-fresh-poses": {"model": {"factors": (4, 4, 4)}, "data": {**OLD_DATA, "num_poses": 240}},
    "levels1": {"data": OLD_DATA, "model": {"factors": (4,)}},
    "levels2-proxy-unaugmented": {"data": OLD_DATA, "model": {"factors": (4, 4)}, "train": {"augment_proxy": False}},
    "levels2-lr2e-3": {"data": OLD_DATA, "model": {"factors": (4, 4)}, "lr": 2e-3},
    # twice the widths at the two levels kept (decoder: its last two entries, 32 and 16, doubled)
    "levels2-wide": {"data": OLD_DATA, "model": {"factors": (4, 4), "shape_channels": (8, 16), "pose_channels": (24, 48),
                               "decoder_channels": (64, 32)}},
    "levels2-long": {"data": OLD_DATA, "model": {"factors": (4, 4)}, "steps_scale": 2.0},
    # The second block (the quick preset of 16dff71 as the base: two levels, 3,240 steps), scored on --eval-set new
    "quick": {"data": OLD_DATA, "model": {"min_coarse_vertices": 100}},
    "quick-shapes160": {"model": {"min_coarse_vertices": 100}, "data": {"num_shapes": 160}},
    # one-ring spirals on the finest level: on 2,500 vertices a one-ring covers about the surface share
    # of a two-ring on SMPL's 6,890, which the release's hops were chosen for
    "s160-hops1": {"model": {"min_coarse_vertices": 100, "hops": (1, 1, 1, 1)}, "data": {"num_shapes": 160}},
    "s160-hops1-lr5e-4": {"model": {"min_coarse_vertices": 100, "hops": (1, 1, 1, 1)}, "data": {"num_shapes": 160},
                          "lr": 5e-4},
    "s160-hops1-wide4": {"model": {"min_coarse_vertices": 100, "hops": (1, 1, 1, 1), "shape_channels": (16, 32, 64, 128),
                                   "pose_channels": (48, 96, 192, 384), "decoder_channels": (512, 256, 128, 64)},
                         "data": {"num_shapes": 160}},
    "s160-hops1-wide-b16": {"model": {"min_coarse_vertices": 100, "hops": (1, 1, 1, 1), "shape_channels": (8, 16, 32, 64),
                                      "pose_channels": (24, 48, 96, 192), "decoder_channels": (256, 128, 64, 32)},
                            "data": {"num_shapes": 160}, "batch": 16, "steps_scale": 0.5},
    "s160-hops1-wide": {"model": {"min_coarse_vertices": 100, "hops": (1, 1, 1, 1), "shape_channels": (8, 16, 32, 64),
                                  "pose_channels": (24, 48, 96, 192), "decoder_channels": (256, 128, 64, 32)},
                        "data": {"num_shapes": 160}},
}
# The third block (the quick preset of de8de9e, ``s160-hops1-wide``, as the base; --steps 3240 --eval-set new):
# the scale of T. The animals span 10x in size, the release's T only +-30 %, so the pose encoder can
# read the size; "size" gives every mesh the size of a random training mesh (+-30 %). Two more settings
# ran at commit f2e252c and are gone with the option they used: sizes log-uniform over the training
# range (+-30 %), alone and with a four-times-wider shape encoder (docs/learning_curves.md).
SETTINGS["sizeT"] = {**SETTINGS["s160-hops1-wide"], "train": {"scale_augmentation": "size"}}

EVAL_SEED = 1000  # --eval-set new: 20 subjects x 8 poses from this seed


def lr_lambda(total: int, warmup: int, floor: float):
    """Multiplier of the base learning rate at a step: linear warm-up, then one cosine to ``floor``."""
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        t = min(1.0, (step - warmup) / max(1, total - warmup))
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * t))
    return f


def run(args) -> None:
    from warpshape.datasets import load
    from warpshape.evaluation import pose_transfer_errors, pose_transfer_pairs, reconstruction_errors
    from warpshape.model import ModelConfig
    from warpshape.train.trainer import TrainConfig, Trainer, build_model

    torch.set_num_threads(args.threads)
    s = SETTINGS[args.setting]
    data = dict(quiet=True, **s.get("data", {}))
    train_set, val_set = load("smal", split="train", **data), load("smal", split="test", **data)
    if args.eval_set == "new":
        # subjects no setting trains on (shapes drawn from another seed), four of each family, so that
        # settings with other training subjects are scored on the same meshes
        val_set = load("smal", split="all", num_shapes=20, num_poses=8, seed=EVAL_SEED, quiet=True)
    batch = s.get("batch", 8)
    lr = s.get("lr", 1e-3)
    steps = int(round(args.steps * s.get("steps_scale", 1.0)))
    per_epoch = len(train_set) // batch
    epochs = max(1, math.ceil(steps / per_epoch))
    model = build_model(train_set, ModelConfig(**s.get("model", {})), args.seed)
    config = TrainConfig(epochs=epochs, batch_size=batch, lr=lr, seed=args.seed, val_pairs=0, **s.get("train", {}))
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(model, train_set, None, config, tmp, device="cpu", quiet=True)
    trainer.scheduler = torch.optim.lr_scheduler.LambdaLR(
        trainer.optimizer, lr_lambda(steps, s.get("warmup", 0), 1e-5 / lr))
    pairs = pose_transfer_pairs(val_set.subjects, 64, seed=0)
    recon = val_set.vertices[np.random.default_rng(0).permutation(len(val_set))[:64]]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / f"{args.setting}.jsonl"
    log.write_text("")

    def evaluate(step: int, seconds: float) -> None:
        model.eval()
        rec = {"setting": args.setting, "step": step, "train_seconds": seconds,
               "pose_transfer_mm": float(pose_transfer_errors(model, val_set, pairs).mean()),
               "reconstruction_mm": float(reconstruction_errors(model, recon).mean()),
               "lr": trainer.optimizer.param_groups[0]["lr"], "threads": args.threads,
               "train_meshes": len(train_set), "batch": batch, "eval_set": args.eval_set,
               "seed": args.seed}
        model.train()
        with open(log, "a") as fh:
            fh.write(json.dumps(rec) + "\n")
        print(json.dumps(rec), flush=True)

    timings = dict.fromkeys(("data", "forward", "arap", "backward", "optimizer"), 0.0)
    done, seconds = 0, 0.0
    evaluate(0, 0.0)
    for epoch in range(1, epochs + 1):
        generator = torch.Generator().manual_seed(1000 * args.seed + epoch)
        for idx in trainer.sampler.batches(epoch, batch, drop_last=True):
            t = time.perf_counter()
            trainer.step(idx, generator, timings)
            seconds += time.perf_counter() - t
            done += 1
            if done % args.eval_every == 0 or done == steps:
                evaluate(done, seconds)
            if done == steps:
                return


def plot(dirs, out_png: str, x_axis: str = "minutes") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs: dict = {}
    for d in dirs:
        for f in sorted(Path(d).glob("*.jsonl")):
            recs = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
            if recs:  # the same setting with another seed is another curve
                seed = recs[0].get("seed", 0)
                runs[f.stem + (f" (seed {seed})" if seed else "")] = recs
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for name, recs in sorted(runs.items()):
        xs = [r["train_seconds"] / 60 if x_axis == "minutes" else r["step"] * r.get("batch", 8) / 8 for r in recs]
        for ax, key in zip(axes, ("pose_transfer_mm", "reconstruction_mm")):
            ax.plot(xs, [r[key] for r in recs], marker=".", label=name)
    for ax, title in zip(axes, ("held-out pose transfer (mm)", "held-out reconstruction (mm)")):
        ax.set_xlabel("training minutes (one thread each; two runs shared the 2 cores)" if x_axis == "minutes"
                      else "meshes seen / 8 (steps of batch 8)")
        ax.set_title(title)
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    for name, recs in sorted(runs.items()):
        last = recs[-1]
        best = min(r["pose_transfer_mm"] for r in recs)
        print(f"{name:22s} steps {last['step']:5d}  {last['train_seconds'] / 60:5.1f} min  pose transfer "
              f"{last['pose_transfer_mm']:6.1f} mm (best {best:6.1f})  reconstruction {last['reconstruction_mm']:6.1f} mm")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--setting", choices=sorted(SETTINGS))
    p.add_argument("--steps", type=int, default=2160, help="training steps of batch 8 (the first block: 2160; the others: 3240)")
    p.add_argument("--eval-every", type=int, default=180)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-set", choices=("test", "new"), default="test",
                   help="test: the training data's held-out subjects; new: 20 unseen subjects shared by all settings")
    p.add_argument("--out", default=os.path.join("experiments", "study"))
    p.add_argument("--plot", nargs="+", help="draw the curves of these run folders instead of training")
    p.add_argument("-o", "--output", default="learning_curves.png")
    p.add_argument("--x", choices=("minutes", "steps"), default="minutes", help="the plot's x axis")
    args = p.parse_args()
    if args.plot:
        plot(args.plot, args.output, args.x)
    elif args.setting:
        run(args)
    else:
        p.error("give --setting or --plot")


if __name__ == "__main__":
    sys.exit(main())
