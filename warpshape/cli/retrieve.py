"""``warpshape-retrieve``: the meshes of a dataset split or a folder nearest to a query by shape code or
by pose code (:func:`warpshape.applications.retrieve`); the query itself is no answer."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from ..checks import int_at_least
from ..datasets.cli import add_data_file_arguments
from .common import (UsageError, add_registration_arguments, check_axis, check_outputs, checkpoint_files,
                     load_trained, mesh_inputs, model_parser, read_mesh, run, wrote_png)
from .eval import dataset_of


def build_parser() -> argparse.ArgumentParser:
    p = model_parser("warpshape-retrieve", "List the meshes nearest to a query by shape code or by pose code, over "
                     "a dataset split (default: the checkpoint's dataset, test split) or a folder of meshes.", [
                         "warpshape-retrieve --checkpoint runs/smal/checkpoint.pt --query Q.obj --by pose --k 5",
                         "warpshape-retrieve --checkpoint runs/smal --query scan.ply --by shape --folder meshes/ "
                         "--png near.png"])
    p.add_argument("--query", required=True, help="query mesh (any topology; another one is registered)")
    p.add_argument("--by", required=True, choices=("shape", "pose"), help="which code to compare")
    p.add_argument("--k", type=int_at_least(1), default=5, help="how many neighbours")
    p.add_argument("--dataset", default=None, help="dataset name or path to search (default: the checkpoint's)")
    p.add_argument("--split", default="test", choices=("train", "test", "all", "validation"),
                   help="dataset split (default test; validation: AMASS's own)")
    add_data_file_arguments(p.add_argument_group("the paper's data files (with --dataset amass or mano)"))
    p.add_argument("--folder", default=None, help="search the meshes of this folder (any topology) instead of a dataset")
    add_registration_arguments(p)
    p.add_argument("--png", default=None, help="also draw the query and its neighbours to this PNG")
    return p


# Answers asked for beyond --k, so that copies of the query in the gallery can be left out.
COPIES_OF_THE_QUERY = 8


def main(argv=None) -> int:
    """``warpshape-retrieve --checkpoint CK --query Q.obj --by shape|pose --k 5 [--dataset D | --folder F]``."""

    def body(args):
        from ..applications import retrieve
        from ..inputs import warn_if_out_of_scale

        check_axis(args)
        check_outputs([("--png", args.png)], [args.query, *checkpoint_files(args)])
        trained = load_trained(args)
        model = trained.model
        query = read_mesh(args.query, trained, args)[0]
        warn_if_out_of_scale(model, query[None], [args.query], args.scale)
        if args.folder:
            paths = mesh_inputs([args.folder])
            gallery = np.stack([read_mesh(q, trained, args)[0] for q in paths])
            warn_if_out_of_scale(model, gallery, paths, args.scale)
            names = [str(q) for q in paths]
        else:
            ds = dataset_of(args, trained, args.split)
            gallery = ds.vertices
            names = list(ds.paths) if ds.paths else [f"{ds.name}[{i}] subject {int(s)}" for i, s in enumerate(ds.subjects)]
        # The query is no answer to itself: a gallery mesh with its very vertices (code distance 0, so
        # among the first answers) is left out; only those answers are compared, not the whole gallery.
        idx, dist = retrieve(model, query, gallery, args.by, min(args.k + COPIES_OF_THE_QUERY, len(gallery)))
        itself = np.array([np.abs(np.asarray(gallery[i], dtype=np.float32) - query).max() <= 1e-6 for i in idx])
        if itself.all() and len(idx) == len(gallery):
            raise UsageError(f"{args.query}: the gallery holds only the query itself; give a gallery of other meshes")
        if itself.any():
            print(f"(the query itself, {names[int(idx[np.flatnonzero(itself)[0]])]}, is left out)")
        idx, dist = idx[~itself][: args.k], dist[~itself][: args.k]
        print(f"{'rank':>4s}  {'distance':>10s}  mesh")
        for r, (i, d) in enumerate(zip(idx, dist), 1):
            print(f"{r:4d}  {d:10.4f}  {names[i]}")
        if args.png:
            from ..render import retrieval_rows

            wrote_png(args.png, lambda path: retrieval_rows(query[None], gallery[idx][None], model.faces.cpu().numpy(),
                                                             path, distances=dist[None], view=trained.view))

    return run(build_parser(), body, argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
