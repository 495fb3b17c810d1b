"""``warpshape-train``: train the shape/pose autoencoder (also ``python -m warpshape.train``, and
``torchrun --nproc-per-node N -m warpshape.train ...`` for DistributedDataParallel).

Every refusal (a bad argument, a device this machine lacks, an output folder that cannot be written or
already holds a run, another process training into it, an unusable cache folder, a dataset option the
data does not take, a global batch that the processes cannot share equally) is one line on stderr and
exit code 2, decided before any data is made or any training starts. A folder that holds a run is
continued with ``--resume`` or replaced with ``--overwrite``; see :mod:`warpshape.train.rundir`.

SIGTERM or SIGINT (Ctrl-C) while training stops the run at the next step boundary, after writing the
checkpoint of its exact state, with exit code 143 or 130 (a second Ctrl-C stops at once, keeping the
last checkpoint); ``--resume`` then goes on from that step as if the run had not stopped.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ..checks import (best_device, check_replaceable, check_writable, int_at_least, non_negative_float,
                              parse_device, positive_float, seed_number)

from ..train import distributed
from ..train.config import PRESETS, VARIANTS, config_from_preset, preset_data_options
from ..train.rundir import PICTURES, RUN_FILES, RunLock, RunLocked, clear_run, holds_run
from ..train.trainer import Trainer, TrainingDiverged, TrainingStopped, build_model
from .common import DEVICE_HELP, ArgumentParser, os_error_message

DEFAULT_OUT = "runs"


def build_parser() -> argparse.ArgumentParser:
    from warpshape.datasets import add_dataset_arguments

    p = ArgumentParser(
        prog="warpshape-train",
        description="Train the unsupervised shape/pose autoencoder (Zhou et al., ECCV 2020).",
        examples=["warpshape-train --dataset smal",
                  "warpshape-train --dataset smal --preset long --out runs/smal-long",
                  "warpshape-train --dataset smal --resume",
                  "warpshape-train --dataset ~/data/COMA --out runs/coma",
                  "torchrun --nproc-per-node 2 -m warpshape.train --dataset smal --device cpu"],
    )
    add_dataset_arguments(p)
    t = p.add_argument_group("training")
    t.add_argument("--preset", choices=sorted(PRESETS), default="quick",
                   help=f"training schedule. quick (default): a useful model on a small CPU "
                        f"({PRESETS['quick']['epochs']} epochs); long: the same over {PRESETS['long']['epochs']} "
                        "epochs; paper: the release's (200 epochs, batch 64), with smal's paper-sized data unless "
                        "--data-preset says otherwise (docs/training.md has what each takes and reaches)")
    t.add_argument("--out", default=None, help=f"output folder (default {DEFAULT_OUT}/<dataset>)")
    t.add_argument("--epochs", type=int_at_least(1), default=None,
                   help="epochs (default: the preset's; with --resume, the run's own)")
    t.add_argument("--batch-size", type=int_at_least(1), default=None,
                   help="global batch size (default: the preset's)")
    t.add_argument("--lr", type=positive_float, default=None, help="AdamW learning rate (default 1e-3)")
    t.add_argument("--noise", type=non_negative_float, default=None, metavar="METRES",
                   help="amplitude of the pose encoder's uniform input noise (the augmentation T), metres "
                        "(default 0.01, the release's; 0.001 for data with expression classes, e.g. faces)")
    t.add_argument("--device", default=None, help=DEVICE_HELP)
    t.add_argument("--seed", type=seed_number, default=0, help="seed of triplets, augmentation, anchors, weights")
    run = t.add_mutually_exclusive_group()
    run.add_argument("--resume", action="store_true",
                     help="continue the run in OUT from its checkpoint to the epochs it was started with (same "
                          "settings; a larger --epochs trains on)")
    run.add_argument("--overwrite", action="store_true",
                     help="replace the run in OUT: its checkpoint, metrics, pictures and TensorBoard logs are "
                          "removed first (without this or --resume, a folder holding a run is refused)")
    t.add_argument("--variant", choices=VARIANTS, default="full", help="Table 1 row")
    t.add_argument("--arap-backend", choices=("warp", "torch", "numpy"), default="warp",
                   help="warp (default), torch (the same solver in plain torch ops; with --kernels torch no "
                        "Warp kernel runs) or numpy (the reference)")
    t.add_argument("--kernels", choices=("warp", "torch"), default="warp",
                   help="spiral/pooling ops: warp (default) or torch")
    t.add_argument("--shape-dim", type=int_at_least(1), default=None,
                   help="shape code size (default 16; 4 for data with expression classes, e.g. faces)")
    t.add_argument("--pose-dim", type=int_at_least(1), default=None,
                   help="pose code size (default 112; 4 for data with expression classes, e.g. faces)")
    t.add_argument("--compile", action="store_true",
                   help="run the step's network work (the proxy's decoding, forward and backward of the losses) "
                        "through torch.compile (inductor; on the CPU it needs a C++ compiler) and AdamW's fused "
                        "kernel; a compile of its own at the first step; off by default (benchmarks/RESULTS.md "
                        "has what it measured)")
    t.add_argument("--val-pairs", type=int_at_least(0), default=64, help="held-out pose-transfer pairs per epoch")
    t.add_argument("--checkpoint-every", type=int_at_least(1), default=None, metavar="STEPS",
                   help="also write the checkpoint every STEPS training steps, within epochs (default: at the "
                        "end of each epoch only; SIGTERM and Ctrl-C write one at the next step either way)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return _run(args, parser)
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted before training started; nothing was written", file=sys.stderr)
        return 130


def _out_dir(args, parser) -> Path:
    """The run folder, refused unless it can be written and a run in it is continued or replaced."""
    out = Path(args.out or Path(DEFAULT_OUT) / Path(str(args.dataset)).name)
    try:
        check_writable(out, "--out", folder=True)
    except ValueError as exc:
        parser.error(str(exc))
    problem = _refusal(out, args)
    if problem:
        parser.error(problem)
    if args.resume:  # what the run will replace or append to, before an epoch is spent
        try:
            for name in RUN_FILES:
                check_replaceable(out / name, "--resume:")
        except ValueError as exc:
            parser.error(str(exc))
    return out


def _refusal(out: Path, args) -> str | None:
    """Why a run may not start in ``out`` (``None``: it may)."""
    if args.resume and not (out / "checkpoint.pt").is_file():
        return f"--resume: {out} holds no checkpoint.pt to continue; leave out --resume to start a run there"
    found = holds_run(out)
    if found and not (args.resume or args.overwrite):
        return (f"{out} already holds a run ({', '.join(found)}); pass --resume to continue it or "
                "--overwrite to replace it")
    return None


def _cpp_compiler() -> str | None:
    """The C++ compiler inductor would use on the CPU ($CXX, else g++, c++ or clang++ on PATH), or None."""
    import shutil

    names = [os.environ["CXX"]] if os.environ.get("CXX") else ["g++", "c++", "clang++"]
    return next((shutil.which(n) for n in names if shutil.which(n)), None)


def _check_up_front(args, parser, world: int) -> None:
    """What can be refused before any data is made: dataset options the data does not take, an unusable
    cache folder, a global batch that ``world`` processes cannot share equally."""
    from warpshape.cache import cache_dir
    from warpshape.datasets import check_dataset_arguments

    try:
        check_dataset_arguments(args)
        cache_dir()
    except ValueError as exc:
        parser.error(str(exc))
    batch = args.batch_size or PRESETS[args.preset]["batch_size"]
    if world > 1 and batch % world:
        given = "--batch-size" if args.batch_size else f"the {args.preset} preset's batch size"
        parser.error(f"{given} {batch} does not divide among {world} processes (each trains on an equal share "
                     f"of the global batch); pass a --batch-size that is a multiple of {world}")


def _run(args, parser) -> int:
    import torch
    import torch.distributed as dist

    # Checked first and alike in every process (same arguments, same files): nothing starts if one fails.
    try:
        device = parse_device(args.device) if args.device else None
    except ValueError as exc:
        parser.error(str(exc))
    if args.compile and (device or best_device()).type == "cpu" and not _cpp_compiler():
        parser.error("--compile: torch.compile's CPU code needs a C++ compiler (g++, clang++ or $CXX), and none "
                     "is on PATH; install one or leave out --compile")
    out = _out_dir(args, parser)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    _check_up_front(args, parser, world)
    if world > 1 and not dist.is_initialized():
        use_cuda = device.type == "cuda" if device is not None else torch.cuda.is_available()
        distributed.start("nccl" if use_cuda else "gloo")
    rank = dist.get_rank() if dist.is_initialized() else 0
    opened = [None]  # the trainer, once made: closed before the process group ends
    try:
        if device is None:
            device = best_device()
        elif device.type == "cuda" and world > 1:
            try:
                device = parse_device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}", "--device (per process)")
            except ValueError as exc:
                parser.error(str(exc))
        train_set, val_set, config, model, options = _prepare(args, parser, rank, device)
        # Only process 0 writes, so only it locks the folder; the others learn whether it could.
        lock, problem = None, None
        try:
            if rank == 0:
                try:
                    lock = RunLock(out).acquire()
                    problem = _refusal(out, args)  # again, now that no one else can write there
                except RunLocked as exc:
                    problem = str(exc)
                except OSError as exc:
                    problem = f"--out {out}: {os_error_message(exc)}"
            if not distributed.all_agree(problem is None):
                parser.error(problem or "process 0 could not take the run folder")
            if args.overwrite and rank == 0:
                clear_run(out)
            kept = {k: v for k, v in options.items() if k not in ("quiet", "cache")}  # how, not what, to read
            info = {"name": str(args.dataset), "options": kept}
            try:
                trainer = opened[0] = Trainer(model, train_set, val_set, config, out, device=device,
                                              dataset_info=info, quiet=args.quiet, compile=args.compile)
                trainer.checkpoint_every = args.checkpoint_every
                if args.resume:
                    # Without --epochs a run ends as it was started: a preset that trains longer now
                    # would extend it with a restarted cosine, which no fresh run of the preset has.
                    trainer.resume(epochs="given" if args.epochs is not None else "saved")
            except ValueError as exc:
                parser.error(str(exc))
            return _fit(trainer, parser, rank, world)
        finally:
            if lock is not None:
                lock.release()
    finally:
        if opened[0] is not None:
            opened[0].close()  # its DDP reducer before the group, or the group's end can hang (Trainer.close)
        distributed.end()


def _prepare(args, parser, rank: int, device=None):
    """The data, schedule and fresh model the arguments ask for (each refused in one line; a model too
    large for the device's memory before it is allocated)."""
    from warpshape.datasets import dataset_options, load
    from warpshape.model import training_bytes
    from warpshape.resources import format_bytes, memory_bytes, where

    options = preset_data_options(args.preset, args.dataset, dataset_options(args))
    if args.quiet or rank:
        options["quiet"] = True
    try:
        train_set = load(args.dataset, split="train", **options)
        val_set = _monitored(args.dataset, options)
    except (ValueError, ImportError) as exc:
        parser.error(str(exc))
    try:
        config, model_config = config_from_preset(
            args.preset, train_set, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, noise=args.noise,
            shape_dim=args.shape_dim, pose_dim=args.pose_dim, kernels=args.kernels, variant=args.variant,
            arap_backend=args.arap_backend, seed=args.seed, val_pairs=args.val_pairs)
    except ValueError as exc:
        parser.error(str(exc))
    need, have = training_bytes(model_config, train_set.num_vertices), memory_bytes(device)
    if have is not None and need > have:
        parser.error(f"a model with codes of {model_config.shape_dim} + {model_config.pose_dim} on "
                     f"{train_set.num_vertices} vertices would need {format_bytes(need)} for its code layers alone "
                     f"(weights, gradients, AdamW state), more than {where(device)} ({format_bytes(have)}); "
                     "pass a smaller --pose-dim or --shape-dim")
    try:
        model = build_model(train_set, model_config, args.seed, device=device)
    except ValueError as exc:
        parser.error(f"{train_set.name} ({train_set.num_vertices} vertices): cannot build the model: {exc}")
    return train_set, val_set, config, model, options


def _monitored(dataset, options: dict):
    """The held-out data the trainer reports on every epoch: AMASS's validation sub-datasets where its own
    split is used and the root has them (its test sub-datasets then stay unseen until ``warpshape-eval``),
    else the test split."""
    from warpshape.datasets import load
    from warpshape.datasets.base import EmptySplit

    if dataset == "amass" and options.get("split_by", "amass") == "amass":
        try:
            return load(dataset, split="validation", **options)
        except EmptySplit:
            pass
    return load(dataset, split="test", **options)


def _fit(trainer: Trainer, parser, rank: int, world: int) -> int:
    say = (lambda s: print(s, flush=True)) if rank == 0 else (lambda s: None)
    out, config, ds = trainer.out_dir, trainer.config, trainer.train_set
    if trainer.epoch >= config.epochs:
        done = f"{trainer.epoch} epoch{'s' if trainer.epoch != 1 else ''}"
        has = PICTURES if trainer.val_set is not None and trainer.val_set.num_subjects >= 2 else PICTURES[:1]
        missing = [name for name in has if not (out / name).exists()]
        drawn = trainer.draw() if missing and rank == 0 else []  # a run stopped while drawing them
        also = (f"; drew the pictures it had left undrawn ({', '.join(str(out / n) for n in missing)})"
                if drawn else "")
        say(f"warpshape-train: nothing to train: {out} already holds {done}, all the run asks for; "
            f"pass a larger --epochs to train on{also}")
        return 0
    say(f"warpshape-train: {ds.description}; {len(ds)} training meshes of {ds.num_vertices} vertices, "
        f"{len(trainer.val_set)} held out ({trainer.val_set.split} split); levels {[lv.num_vertices for lv in trainer.model.hierarchy]}; "
        f"device {trainer.device}; variant {config.variant}; {config.epochs} epochs, batch {config.batch_size}"
        + (f" x {world} processes" if world > 1 else "")
        + _resuming(trainer))
    try:
        with distributed.stop_at_a_step_boundary(trainer):
            trainer.fit(log=say)
    except TrainingDiverged as exc:
        print(f"{parser.prog}: {exc}", file=sys.stderr)
        return 1
    except TrainingStopped as exc:
        if rank == 0:
            print(f"{parser.prog}: {exc}; --resume continues from there", file=sys.stderr)
        return 128 + exc.signum if exc.signum else 1
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted; {trainer.kept()}", file=sys.stderr)
        return 130
    except OSError as exc:
        print(f"{parser.prog}: {os_error_message(exc)}; {trainer.kept()}", file=sys.stderr)
        return 1
    pictures = [str(out / name) for name in PICTURES if (out / name).exists()]
    say(f"warpshape-train: done; checkpoint {out / 'checkpoint.pt'}, metrics {out / 'metrics.jsonl'}"
        + (f", pictures {', '.join(pictures)}" if pictures else ""))
    return 0


def _resuming(trainer: Trainer) -> str:
    if trainer.saved_step is not None:
        return f"; resuming at epoch {trainer.epoch + 1}, step {trainer.saved_step} of {trainer.steps_per_epoch}"
    return f"; resuming after epoch {trainer.epoch}" if trainer.epoch else ""
