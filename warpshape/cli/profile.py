"""``warpshape-profile``: every Warp kernel family of warpshape timed against its torch and NumPy
counterparts on the same inputs (:mod:`warpshape.profiler`)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

from ..checks import int_at_least
from .common import ArgumentParser, add_device_argument, check_outputs, device_from, refuse_option, run


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="warpshape-profile",
        description="Time every Warp kernel family of warpshape against its torch and NumPy counterparts "
                    "(median ms, p10-p90 spread, ratio to Warp). The defaults are a quick look; the "
                    "benchmarks in benchmarks/ time the training's sizes.",
        examples=["warpshape-profile",
                  "warpshape-profile --train-step --threads 1 --json profile.json",
                  "warpshape-profile --device cuda --batch-size 32 --train-step"],
    )
    add_device_argument(p)
    p.add_argument("--vertices", type=int_at_least(200), default=6890,
                   help="mesh size V (default 6890, the SMPL template's; at least 200)")
    p.add_argument("--batch-size", type=int_at_least(1), default=8,
                   help="meshes per batch B (default 8, kept small for the CPU; the paper's training uses 64)")
    p.add_argument("--channels", type=int_at_least(1), default=16,
                   help="feature channels C of the gather and pooling ops (default 16)")
    p.add_argument("--repeat", type=int_at_least(1), default=5,
                   help="timed calls per op after the first (default 5)")
    p.add_argument("--threads", type=int_at_least(1), default=None,
                   help="CPU threads of torch and of the Warp launches (default: torch's choice; 1 avoids stalls "
                        "when other jobs share the cores)")
    p.add_argument("--json", metavar="OUT.json", help="also write the records to this file")
    p.add_argument("--train-step", action="store_true",
                   help="also time Trainer.step split into data/forward/arap/backward/optimizer, Warp vs torch kernels")
    refuse_option(p, "--batch", message="is --batch-size in every warpshape command")
    p.add_argument("--fresh-cache", action="store_true",
                   help="use an empty Warp kernel cache, so first calls show the real compile time")
    return p


def main(argv=None) -> int:
    """``warpshape-profile [--device D] [--vertices N] [--batch-size B] [--train-step] [--json OUT.json]``."""
    parser = build_parser()

    def body(args):
        import torch
        import warp as wp

        from .. import warp_runtime
        from ..files import atomic_write
        from ..profiler import (Report, profile_arap, profile_pooling, profile_spiral, profile_train_step,
                                synchronizer)
        from ..synthetic import closed_mesh

        device = device_from(args.device)
        if device.type == "cuda" and device.index is None:
            device = torch.device("cuda", torch.cuda.current_device())
        if args.json:
            check_outputs([("--json", args.json)], [])
        fresh = tempfile.TemporaryDirectory(prefix="warpshape-kernel-cache-") if args.fresh_cache else None
        if fresh is not None:
            wp.config.kernel_cache_dir = fresh.name  # read when Warp starts, so before init()
        warp_runtime.init()
        if args.threads:
            torch.set_num_threads(args.threads)
        sync = synchronizer(device)
        start = time.perf_counter()
        vertices, faces = closed_mesh(args.vertices)
        rep = Report(str(device))
        load = os.getloadavg()
        name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
        print(f"# warpshape-profile: device {device} ({name}), torch {torch.__version__} "
              f"({torch.get_num_threads()} threads), warp {wp.__version__}, {os.cpu_count()} CPUs, "
              f"load {load[0]:.2f}/{load[1]:.2f}/{load[2]:.2f}")
        print(f"# mesh V={len(vertices)} F={len(faces)}, B={args.batch_size}, C={args.channels}, repeat={args.repeat}; "
              f"kernel cache {wp.config.kernel_cache_dir}{' (fresh)' if fresh else ''}")
        print("# x warp = median / Warp's median: above 1, Warp is faster")
        profile_spiral(rep, vertices, faces, args.batch_size, args.channels, args.repeat, device, sync)
        profile_pooling(rep, vertices, faces, args.batch_size, args.channels, args.repeat, device, sync)
        profile_arap(rep, vertices, faces, args.batch_size, args.repeat, device, sync)
        if args.train_step:
            profile_train_step(rep, vertices, faces, args.batch_size, args.repeat, device, sync)
        print("\n## first call of each Warp op (module compile or kernel-cache load, plus the call itself)")
        print(f"{'op':28s} {'first call ms':>14s} {'steady ms':>10s} {'overhead ms':>12s}")
        for op, first, steady in rep.first_calls:
            print(f"{op:28s} {first:14.1f} {steady:10.2f} {first - steady:12.1f}")
        print(f"\n# total {time.perf_counter() - start:.1f} s")
        if args.json:
            with atomic_write(args.json, "w") as fh:
                json.dump(rep.records, fh, indent=1)
            print(f"# wrote {len(rep.records)} records to {args.json}")
        if fresh is not None:
            fresh.cleanup()

    return run(parser, body, argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
