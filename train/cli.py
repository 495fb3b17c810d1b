"""``warpshape-train``: train the shape/pose autoencoder (also ``python -m warpshape.train``, and
``torchrun --nproc-per-node N -m warpshape.train ...`` for DistributedDataParallel)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from warpshape._cli import ArgumentParser

from .trainer import PRESETS, VARIANTS

DEFAULT_OUT = "runs"


def build_parser() -> argparse.ArgumentParser:
    from warpshape.datasets import add_dataset_arguments

    p = ArgumentParser(
        prog="warpshape-train",
        description="Train the unsupervised shape/pose autoencoder (Zhou et al., ECCV 2020).",
        conflict_handler="resolve",  # the training --preset below also sets the dataset's size preset
    )
    add_dataset_arguments(p)
    t = p.add_argument_group("training")
    t.add_argument("--preset", choices=sorted(PRESETS), default="quick",
                   help="quick (default): a useful model in about 15 min on a 2-core CPU; "
                        "paper: the release's schedule (200 epochs, batch 64) on the paper-sized dataset")
    t.add_argument("--out", default=None, help=f"output folder (default {DEFAULT_OUT}/<dataset>)")
    t.add_argument("--epochs", type=int, default=None, help="epochs (default: the preset's)")
    t.add_argument("--batch-size", type=int, default=None, help="global batch size (default: the preset's)")
    t.add_argument("--lr", type=float, default=None, help="AdamW learning rate (default 1e-3)")
    t.add_argument("--device", default=None, help="cpu, cuda, cuda:1 ... (default: cuda if available)")
    t.add_argument("--seed", type=int, default=0, help="seed of triplets, augmentation, anchors, weights")
    t.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    t.add_argument("--variant", default="full",
                   help=f"Table 1 row: {', '.join(VARIANTS)} (default full)")
    t.add_argument("--arap-backend", default="warp", help="warp (default) or numpy (the reference)")
    t.add_argument("--kernels", default="warp", help="spiral/pooling ops: warp (default) or torch")
    t.add_argument("--shape-dim", type=int, default=None, help="shape code size (default 16; faces 4)")
    t.add_argument("--pose-dim", type=int, default=None, help="pose code size (default 112; faces 4)")
    t.add_argument("--val-pairs", type=int, default=64, help="held-out pose-transfer pairs per epoch")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _fail(parser: argparse.ArgumentParser, message: str):
    parser.exit(2, f"{parser.prog}: error: {message}\n")


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.variant not in VARIANTS:
        _fail(parser, f"unknown variant {args.variant!r} (choose from {', '.join(VARIANTS)})")
    if args.arap_backend not in ("warp", "numpy"):
        _fail(parser, f"unknown ARAP backend {args.arap_backend!r} (choose from warp, numpy)")
    if args.kernels not in ("warp", "torch"):
        _fail(parser, f"unknown kernels {args.kernels!r} (choose from warp, torch)")
    for name in ("epochs", "batch_size", "shape_dim", "pose_dim"):
        value = getattr(args, name)
        if value is not None and value < 1:
            _fail(parser, f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.lr is not None and not args.lr > 0:
        _fail(parser, f"--lr must be > 0, got {args.lr}")
    try:
        return _run(args, parser)
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted; the last epoch's checkpoint is kept", file=sys.stderr)
        return 130


def _run(args, parser) -> int:
    import torch
    import torch.distributed as dist

    from warpshape.datasets import dataset_options, load
    from warpshape.model import ModelConfig

    from .trainer import TrainConfig, Trainer, TrainingDiverged, build_model, default_device

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        use_cuda = (args.device or ("cuda" if torch.cuda.is_available() else "cpu")).startswith("cuda")
        dist.init_process_group("nccl" if use_cuda else "gloo")
    rank = dist.get_rank() if dist.is_initialized() else 0
    try:
        options = dataset_options(args)
        # The training preset picks the dataset's size too: "paper" -> the paper's 100 x 160 animals.
        options.pop("preset", None)
        if args.preset == "paper" and args.dataset == "smal":
            options["preset"] = "paper"
        if args.quiet or rank:
            options.setdefault("quiet", True)
        try:
            train_set = load(args.dataset, split="train", **options)
            val_set = load(args.dataset, split="test", **options)
        except TypeError as exc:
            _fail(parser, f"dataset {args.dataset}: {exc}")
        except ValueError as exc:
            _fail(parser, str(exc))
        except ImportError as exc:
            _fail(parser, str(exc))
        schedule = dict(PRESETS[args.preset])
        for key in ("epochs", "batch_size", "lr"):
            if getattr(args, key) is not None:
                schedule[key] = getattr(args, key)
        try:
            config = TrainConfig(**schedule, variant=args.variant, arap_backend=args.arap_backend,
                                 seed=args.seed, val_pairs=args.val_pairs)
        except ValueError as exc:
            _fail(parser, str(exc))
        if args.device:
            try:
                device = torch.device(args.device)
            except RuntimeError as exc:
                _fail(parser, f"--device {args.device!r}: {exc}")
            if device.type == "cuda" and world > 1:
                device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        else:
            device = default_device()
        out = Path(args.out or Path(DEFAULT_OUT) / Path(str(args.dataset)).name)
        if rank == 0:
            out.mkdir(parents=True, exist_ok=True)
        faces_model = args.dataset == "faces"
        model_config = ModelConfig(
            shape_dim=args.shape_dim or (4 if faces_model else 16),
            pose_dim=args.pose_dim or (4 if faces_model else 112),
            kernels=args.kernels,
        )
        model = build_model(train_set, model_config, args.seed)
        info = {"name": str(args.dataset), "options": {k: v for k, v in options.items() if k != "quiet"}}
        try:
            trainer = Trainer(model, train_set, val_set, config, out, device=device, dataset_info=info,
                              quiet=args.quiet)
        except ValueError as exc:
            _fail(parser, str(exc))
        if args.resume:
            try:
                trainer.resume()
            except ValueError as exc:
                _fail(parser, str(exc))
        if rank == 0:
            print(f"warpshape-train: {train_set.description}; {len(train_set)} training meshes of "
                  f"{train_set.num_vertices} vertices, {len(val_set)} held out; levels "
                  f"{[lv.num_vertices for lv in model.hierarchy]}; device {device}; variant {config.variant}; "
                  f"{config.epochs} epochs, batch {config.batch_size}" + (f" x {world} processes" if world > 1 else ""),
                  flush=True)
        try:
            trainer.fit(log=(lambda s: print(s, flush=True)) if rank == 0 else (lambda s: None))
        except TrainingDiverged as exc:
            print(f"{parser.prog}: {exc}", file=sys.stderr)
            return 1
        if rank == 0:
            print(f"warpshape-train: done; checkpoint {out / 'checkpoint.pt'}, metrics {out / 'metrics.jsonl'}")
        return 0
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
