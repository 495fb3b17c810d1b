"""``warpshape-eval``: the paper's metrics of a trained model on a dataset split
(:func:`warpshape.evaluation.evaluate`)."""

from __future__ import annotations

import argparse
import json
import sys

from ..checks import int_at_least, seed_number
from ..datasets.cli import add_data_file_arguments
from .common import check_outputs, checkpoint_files, load_trained, model_parser, run


def build_parser() -> argparse.ArgumentParser:
    p = model_parser("warpshape-eval", "Evaluate a trained model with the paper's protocols (pose transfer, PMD, "
                     "reconstruction, retrieval).", [
                         "warpshape-eval --checkpoint runs/smal/checkpoint.pt --json eval.json",
                         "warpshape-eval --checkpoint runs/amass --split validation"])
    p.add_argument("--dataset", default=None, help="dataset name or path (default: the checkpoint's)")
    p.add_argument("--split", default="test", choices=("train", "test", "all", "validation"),
                   help="split (default test; validation: AMASS's own)")
    add_data_file_arguments(p.add_argument_group("the paper's data files (with --dataset amass or mano)"))
    p.add_argument("--pairs", type=int_at_least(2), default=256, help="pose-transfer pairs, both directions")
    p.add_argument("--seed", type=seed_number, default=0, help="seed of the pair draw")
    p.add_argument("--json", default=None, metavar="OUT.json", help="also write the report as JSON to this file")
    return p


def dataset_of(args, trained, split: str):
    """The dataset named by ``--dataset`` (with its data-file options), else the one ``trained`` was
    trained on, split ``split``."""
    from ..datasets import NAMES, dataset_options, load

    if getattr(args, "dataset", None):
        options = dataset_options(args)
        if args.dataset in NAMES:  # warpshape-retrieve's --scale is its mesh files' (a folder's), no option of these
            options.pop("scale", None)
        return load(args.dataset, split=split, quiet=True, **options)
    return trained.data(split, quiet=True)


def main(argv=None) -> int:
    """``warpshape-eval --checkpoint CK [--dataset D] [--split test] [--json OUT]``."""

    def body(args):
        from ..evaluation import evaluate, format_report
        from ..files import atomic_write

        check_outputs([("--json", args.json)], checkpoint_files(args))
        trained = load_trained(args)
        ds = dataset_of(args, trained, args.split)
        report = evaluate(trained.model, ds, num_pairs=args.pairs, seed=args.seed, device=trained.device)
        report["checkpoint"] = str(args.checkpoint)
        print(format_report(report))
        if args.json:
            with atomic_write(args.json, "w") as fh:
                json.dump(report, fh, indent=2)
            print(f"wrote {args.json}")

    return run(build_parser(), body, argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
