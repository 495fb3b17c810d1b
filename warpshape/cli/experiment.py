"""``warpshape-experiment``: the paper's tables, reproduced on data warpshape can make
(:mod:`warpshape.experiments`): ``table1``, ``table2`` and ``extrapolation``, their runs in one folder."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..checks import best_device, check_writable, int_at_least, non_negative_float, parse_device, seed_number
from ..experiments import DEFAULT_OUT
from .common import DEVICE_HELP, ArgumentParser


def build_parser() -> argparse.ArgumentParser:
    from ..datasets import add_dataset_arguments
    from ..train.config import PRESETS, VARIANTS

    p = ArgumentParser(
        prog="warpshape-experiment",
        description="The paper's tables, reproduced on data warpshape can make: table1 trains and evaluates the "
                    "four variants of Table 1, table2 retrieves by shape and pose code from table1's full run, "
                    "extrapolation runs COMA's leave-one-expression-class-out protocol (12 folds). All three "
                    "share one folder (--out); finished runs are not trained again, stopped ones continue.",
        examples=["warpshape-experiment table1 --dataset smal",
                  "warpshape-experiment table2 --dataset smal",
                  "warpshape-experiment extrapolation --dataset faces --jobs 2",
                  "warpshape-experiment table1 --dataset smal --preset long --jobs 2 --seed 1 --variant full "
                  "--variant no-arap --out experiments/table1-long-seed1"])
    p.add_argument("experiment", choices=("table1", "table2", "extrapolation"), help="which table to reproduce")
    add_dataset_arguments(p)
    p.add_argument("--preset", choices=sorted(PRESETS), default="quick",
                   help="training schedule per run, as warpshape-train's --preset (quick, long, or paper: the "
                        "release's, with smal's paper-sized data unless --data-preset says otherwise)")
    p.add_argument("--epochs", type=int_at_least(1), default=None, help="epochs per run (default: the preset's)")
    p.add_argument("--batch-size", type=int_at_least(1), default=None, help="batch size (default: the preset's)")
    p.add_argument("--noise", type=non_negative_float, default=None, metavar="METRES",
                   help="amplitude of the pose encoder's uniform input noise, metres (default 0.01, the release's; "
                        "0.001 for data with expression classes, e.g. faces)")
    p.add_argument("--seed", type=seed_number, default=0, help="one seed for every run")
    p.add_argument("--out", default=None,
                   help=f"folder of the runs and tables, shared by the experiments (default {DEFAULT_OUT}/<dataset>)")
    p.add_argument("--device", default=None, help=DEVICE_HELP)
    p.add_argument("--pairs", type=int_at_least(2), default=256, help="pose-transfer pairs for evaluation")
    p.add_argument("--val-pairs", type=int_at_least(0), default=64, help="pairs for the per-epoch validation")
    p.add_argument("--jobs", type=int_at_least(1), default=1,
                   help="table1 and extrapolation: train this many variants (folds) at once, each in its own "
                        "process with its share of the CPU threads (default 1; on a small CPU, one-thread runs "
                        "side by side do more work than one run on every thread: benchmarks/RESULTS.md)")
    p.add_argument("--variant", choices=VARIANTS, action="append", default=None,
                   help="table1: a variant to train and tabulate, repeat for several (default all four); "
                        "extrapolation: the one variant to train per fold (default full)")
    return p


def main(argv=None) -> int:
    from ..cache import cache_dir
    from ..datasets import check_dataset_arguments, dataset_options, load
    from ..experiments import extrapolation, table1, table2
    from ..train.config import config_from_preset, preset_data_options
    from ..train.jobs import JobFailed
    from ..train.trainer import TrainingDiverged

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.variant and args.experiment == "table2":
        parser.error("--variant applies to table1 and extrapolation; table2 always evaluates the full run")
    if args.experiment == "extrapolation" and args.variant and len(set(args.variant)) > 1:
        parser.error("extrapolation trains one variant per fold; give --variant once")
    options = preset_data_options(args.preset, args.dataset, dataset_options(args))
    out = Path(args.out or Path(DEFAULT_OUT) / Path(str(args.dataset)).name)
    try:
        device = parse_device(args.device) if args.device else best_device()
        check_writable(out, "--out", folder=True)
        check_dataset_arguments(args)
        cache_dir()  # made now: an unusable cache folder is refused before any data is made
    except ValueError as exc:
        parser.error(str(exc))
    info = {"name": str(args.dataset), "options": {k: v for k, v in options.items() if k != "cache"}}
    # A run made when the preset had other epochs is another schedule; an explicit --epochs extends runs.
    epochs = "given" if args.epochs is not None else "exact"
    runs = dict(out=out, epochs=epochs)

    def configs(dataset, variant: str = "full"):
        return config_from_preset(args.preset, dataset, epochs=args.epochs, batch_size=args.batch_size,
                                  noise=args.noise, variant=variant, seed=args.seed, val_pairs=args.val_pairs)

    try:
        if args.experiment == "extrapolation":
            all_set = load(args.dataset, split="all", quiet=True, **options)
            config, model_config = configs(all_set, (args.variant or ["full"])[0])
            result = extrapolation(all_set, info, config, model_config, device, print, data_options=options,
                                   jobs=args.jobs, **runs)
        else:
            train_set = load(args.dataset, split="train", quiet=True, **options)
            val_set = load(args.dataset, split="test", quiet=True, **options)
            config, model_config = configs(train_set)
            if args.experiment == "table1":
                result = table1(train_set, val_set, info, config, model_config, device, print, data_options=options,
                                variants=args.variant, pairs=args.pairs, jobs=args.jobs, **runs)
            else:
                result = table2(train_set, val_set, info, config, model_config, device, print, pairs=args.pairs,
                                **runs)
    except (ValueError, ImportError) as exc:
        parser.error(str(exc))
    except (TrainingDiverged, JobFailed) as exc:
        print(f"{parser.prog}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted; every run keeps its last finished epoch, and the same command "
              "continues from there", file=sys.stderr)
        return 130
    print(result["markdown"])
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
