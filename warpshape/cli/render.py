"""The ``warpshape-render`` command: a row of mesh files, a run's training curves, or a trained
checkpoint's pose-transfer grid (Fig. 5) or interpolation strip (Fig. 6) on its own dataset."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ..checks import check_writable, refuse_overwriting_inputs
from ..render.camera import VIEWS, View, dataset_view, resolve_view
from ..render.curves import training_curves
from ..render.figures import mesh_row
from ..render.model_grid import grid_indices, model_pose_transfer_grid, strip_indices
from .common import ArgumentParser, refuse_option, run

EXAMPLES = (
    "warpshape-render a.obj b.ply c.off -o row.png",
    "warpshape-render a.obj b.ply --panel-scale each --titles A,B -o row.png",
    "warpshape-render --curves runs/smal/metrics.jsonl -o curves.png",
    "warpshape-render --checkpoint runs/smal/checkpoint.pt --grid 4 -o grid.png",
    "warpshape-render --checkpoint runs/smal/checkpoint.pt --strip 6 -o strip.png",
)


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="warpshape-render",
        description="Shaded PNG pictures of meshes (headless): a row of mesh files, a run's training "
                    "curves, or a pose-transfer grid or interpolation strip from a trained checkpoint. Give exactly one of "
                    "MESH files, --curves or --checkpoint.",
        examples=EXAMPLES,
    )
    p.add_argument("meshes", nargs="*", metavar="MESH",
                   help="mesh files (.obj, .ply, .off) to draw side by side at one scale")
    p.add_argument("-o", "--output", required=True, metavar="OUT.png", help="the PNG to write")
    p.add_argument("--curves", metavar="METRICS.jsonl", help="plot the losses of a warpshape-train run")
    p.add_argument("--checkpoint", metavar="CK",
                   help="a warpshape-train checkpoint.pt (or its folder) or a shipped model's name (smal, "
                        "humans, hands, faces): draw a pose-transfer grid")
    p.add_argument("--grid", type=int, default=4, metavar="N",
                   help="with --checkpoint: N shape sources x N pose sources, 1 to 12 (default 4)")
    p.add_argument("--strip", type=int, default=None, metavar="S",
                   help="with --checkpoint: draw the paper's Fig. 6 instead of the grid: S meshes from one "
                        "held-out subject to another, interpolating the shape code (pose kept) in one row and "
                        "the pose code (shape kept) in the other")
    p.add_argument("--split", default="test", choices=("test", "train", "all"),
                   help="with --checkpoint: the split the grid's meshes come from (default test); shape "
                        "rows are topped up from the other split when it has fewer than N subjects")
    p.add_argument("--no-error", action="store_true",
                   help="with --checkpoint: plain colours even where the dataset can build the true meshes "
                        "(default: colour by per-vertex error in mm)")
    p.add_argument("--view", default=None, metavar="PRESET",
                   help=f"camera preset ({', '.join(VIEWS)}); default: the checkpoint's dataset, else smal")
    p.add_argument("--azimuth", type=float, default=None,
                   help="degrees about the up axis: 0 the model's right side, 90 its front")
    p.add_argument("--elevation", type=float, default=None, help="degrees above the ground (-90..90)")
    p.add_argument("--up", default=None, help="the meshes' up axis: x, y, z, -x, -y or -z")
    p.add_argument("--forward", default=None, help="the meshes' forward axis (perpendicular to --up)")
    p.add_argument("--panel-scale", default="shared", choices=("shared", "each"),
                   help="shared (default): all panels at one metric scale, so sizes compare; "
                        "each: every mesh fills its panel")
    refuse_option(p, "--scale", message="is a unit factor in the other warpshape commands; warpshape-render's "
                  "choice of panel scale is --panel-scale shared|each")
    p.add_argument("--titles", default=None, metavar="A,B,...",
                   help="comma-separated captions for the MESH files (default their file names)")
    p.add_argument("--title", default=None, help="a line above the picture")
    return p


def _view_from(args, default) -> View:
    base = resolve_view(args.view or default)
    view = View(
        azimuth=base.azimuth if args.azimuth is None else args.azimuth,
        elevation=base.elevation if args.elevation is None else args.elevation,
        up=base.up if args.up is None else args.up,
        forward=base.forward if args.forward is None else args.forward,
    )
    view.basis()  # reject a bad axis or angle before any work
    return view


def main(argv=None) -> int:
    """``warpshape-render (MESH ... | --curves METRICS.jsonl | --checkpoint CK [--grid N | --strip S]) -o OUT.png``."""
    parser = build_parser()

    def body(args):
        modes = [bool(args.meshes), args.curves is not None, args.checkpoint is not None]
        if sum(modes) != 1:
            parser.error("give exactly one of: MESH files, --curves METRICS.jsonl, --checkpoint CK")
        if not args.output.lower().endswith(".png"):
            parser.error(f"--output must end in .png, got {args.output!r}")
        if args.grid < 1 or args.grid > 12:
            parser.error(f"--grid must be between 1 and 12, got {args.grid}")
        if args.strip is not None and not 2 <= args.strip <= 12:
            parser.error(f"--strip must be between 2 and 12, got {args.strip}")
        if args.strip is not None and args.checkpoint is None:
            parser.error("--strip draws a checkpoint's interpolations: give --checkpoint CK")
        _view_from(args, "smal")  # a bad --view, axis or angle fails here, before any loading
        check_writable(args.output, "--output")
        inputs = list(args.meshes) + [x for x in (args.curves, args.checkpoint) if x is not None]
        refuse_overwriting_inputs([args.output], inputs)
        if args.curves is not None:
            out = training_curves(args.curves, args.output, title=args.title)
        elif args.checkpoint is not None:
            out = _checkpoint_grid(args) if args.strip is None else _checkpoint_strip(args)
        else:
            out = _mesh_files(args)
        print(f"wrote {out}")

    return run(parser, body, argv)


def _mesh_files(args) -> Path:
    from ..mesh import load_mesh

    view = _view_from(args, "smal")
    titles = args.titles.split(",") if args.titles is not None else [Path(m).name for m in args.meshes]
    if len(titles) != len(args.meshes):
        raise ValueError(f"--titles: {len(titles)} titles for {len(args.meshes)} meshes")
    meshes = [load_mesh(m) for m in args.meshes]
    return mesh_row(meshes, args.output, titles, view=view, title=args.title, scale=args.panel_scale)


def _checkpoint_data(args):
    """``(path, trained, dataset, view)`` of ``--checkpoint`` on the split ``--split`` of its dataset, the
    checkpoint read once (:func:`warpshape.checkpoint.load_trained`)."""
    from ..checkpoint import load_trained

    path = Path(args.checkpoint)
    trained = load_trained(path)
    if "name" not in trained.dataset:
        raise ValueError(f"{path}: the checkpoint does not say which dataset it was trained on")
    view = _view_from(args, trained.view)
    ds = trained.data(args.split)
    if ds.num_vertices != trained.model.num_vertices:
        raise ValueError(f"{path}: the model has {trained.model.num_vertices} vertices, the dataset {ds.num_vertices}")
    return path, trained, ds, view


def _checkpoint_strip(args) -> Path:
    """Fig. 6 of a checkpoint: from the first mesh of one subject of ``--split`` to the mesh of the next
    subject least like its own first (:func:`strip_indices`), the shape code interpolated (pose kept) in one
    row, the pose code (shape kept) in the other."""
    from ..applications import interpolate
    from ..render.figures import interpolation_strip

    path, trained, ds, view = _checkpoint_data(args)
    model = trained.model
    try:
        first = strip_indices(ds)
    except ValueError:
        raise ValueError(f"{path}: the {args.split} split has one subject; an interpolation needs two "
                         "(pass --split all)") from None
    a, b = (np.asarray(ds.vertices[i]) for i in first)
    rows = np.stack([interpolate(model, a, b, what, args.strip) for what in ("shape", "pose")])
    title = args.title or (f"{path.parent.name or path.name} ({ds.name}): subject {int(ds.subjects[first[0]])} "
                           f"to subject {int(ds.subjects[first[1]])}")
    return interpolation_strip(rows, model.faces.cpu().numpy(), args.output,
                               label=["shape code (pose kept)", "pose code (shape kept)"], title=title, view=view,
                               scale=args.panel_scale)


def _checkpoint_grid(args) -> Path:
    """The pose-transfer grid of a checkpoint on the split ``--split`` of the dataset it was trained on."""
    path, trained, ds, view = _checkpoint_data(args)
    model = trained.model
    n = args.grid

    # Shape rows: one mesh per subject; pose columns: meshes of the split spread over it.
    first, cols = grid_indices(ds, n)
    rows = [(ds, i) for i in first]
    if len(rows) < n and args.split != "all":
        other_split = "train" if args.split == "test" else "test"
        other = trained.data(other_split)
        extra = grid_indices(other, n - len(rows))[0]
        rows += [(other, i) for i in extra]
        print(f"warpshape-render: the {args.split} split has {len(rows) - len(extra)} subject(s); "
              f"{len(extra)} shape row(s) come from the {other_split} split", file=sys.stderr)
    title = args.title or f"pose transfer, {path.parent.name or path.name} ({ds.name})"
    return model_pose_transfer_grid(model, args.output, rows, ds, cols, error=not args.no_error, title=title,
                                    view=view, scale=args.panel_scale)


if __name__ == "__main__":
    sys.exit(main())
