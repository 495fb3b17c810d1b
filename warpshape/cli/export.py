"""``warpshape-export``: held-out meshes of a dataset, or a shipped model's own held-out samples, written
as mesh files to try the other commands on (:mod:`warpshape.export`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ..checks import int_between, seed_number
from ..mesh import MESH_SUFFIXES
from .common import CHECKPOINT_HELP, ArgumentParser, run


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="warpshape-export",
        description="Write held-out meshes of a dataset (or a shipped model's own held-out samples) as mesh "
                    "files to try the other commands on. Each is in the dataset's topology, in metres, "
                    "centred, and from another subject while subjects last.",
        examples=["warpshape-export --checkpoint smal --count 2 --out meshes/",
                  "warpshape-export --dataset humans --split test --count 4 --out meshes/",
                  "warpshape-export --checkpoint runs/smal --count 8 --format ply --out meshes/"])
    p.add_argument("--dataset", default=None,
                   help="dataset name or path (default: the checkpoint's; a shipped model's own samples are "
                        "written without making its dataset)")
    p.add_argument("--checkpoint", default=None, help=CHECKPOINT_HELP)
    p.add_argument("--split", default="test", choices=("train", "test", "all"), help="split the meshes come from")
    p.add_argument("--count", type=int_between(1, 1000), default=4, help="meshes to write")
    p.add_argument("--seed", type=seed_number, default=0, help="seed of which meshes")
    p.add_argument("--format", default="obj", choices=[s.lstrip(".") for s in MESH_SUFFIXES], help="mesh format")
    p.add_argument("--out", required=True, help="folder to write them to")
    p.add_argument("--overwrite", action="store_true", help="replace files of the same names in --out")
    return p


def main(argv=None) -> int:
    """``warpshape-export (--dataset D | --checkpoint CK) --count N --out DIR``."""
    parser = build_parser()

    def body(args):
        from ..checks import check_writable
        from ..export import export_meshes

        if args.dataset is None and args.checkpoint is None:
            parser.error("give --dataset (a dataset's held-out meshes) or --checkpoint (the data it was trained on)")
        check_writable(args.out, "--out", folder=True)
        vertices, faces, name, where = _meshes(args)
        paths = export_meshes(vertices, faces, args.out, name, args.format, args.overwrite)
        for path, what in zip(paths, where):
            print(f"wrote {path} ({what})")

    return run(parser, body, argv)


def _meshes(args):
    """``(vertices (K, V, 3), faces (F, 3), name, [what each is])`` for the command line's choice."""
    from ..datasets import NAMES, load
    from ..export import pick_meshes

    if args.dataset is None:
        from ..checkpoint import load_data, read_checkpoint
        from ..models import MODEL_FORMAT, samples_of

        ckpt = read_checkpoint(args.checkpoint)  # a path that exists, else a shipped model's name
        if ckpt["format"] == MODEL_FORMAT and args.split == "test":
            s = samples_of(ckpt)
            if args.count > len(s["vertices"]):
                raise ValueError(f"--count {args.count}: the shipped model {args.checkpoint} holds "
                                 f"{len(s['vertices'])} held-out meshes; pass --dataset {ckpt['dataset']['name']} "
                                 "for more")
            faces = ckpt["model_export"]["faces"].numpy()
            rows = pick_meshes(s["subjects"], args.count, args.seed)
            return (s["vertices"][rows], faces, args.checkpoint,
                    [f"held-out mesh {int(s['indices'][r])} of the test split, subject {int(s['subjects'][r])}"
                     for r in rows])
        ds = load_data(ckpt["dataset"], args.split, args.checkpoint, quiet=True)
    else:
        ds = load(args.dataset, split=args.split, quiet=True)
    rows = pick_meshes(ds.subjects, args.count, args.seed)
    name = ds.name if ds.name in NAMES else Path(str(ds.name)).stem
    return (np.asarray(ds.vertices[rows]), ds.faces, name,
            [f"{args.split} mesh {int(r)}, subject {int(ds.subjects[r])}" for r in rows])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
