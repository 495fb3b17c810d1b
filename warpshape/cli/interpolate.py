"""``warpshape-interpolate``: meshes along a straight line in the shape code (pose of ``--from`` kept) or
in the pose code (shape of ``--from`` kept) (:func:`warpshape.applications.interpolate`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ..applications import MAX_STEPS
from ..checks import int_between
from .common import (add_registration_arguments, check_axis, check_outputs, checkpoint_files, load_trained,
                     model_parser, read_mesh, refuse_option, run, wrote_png)


def build_parser() -> argparse.ArgumentParser:
    p = model_parser("warpshape-interpolate", "Interpolate linearly in the shape code (pose of --from kept) or in "
                     "the pose code (shape of --from kept); writes DIR/step_000.obj ...", [
                         "warpshape-interpolate --checkpoint runs/smal/checkpoint.pt --from A.obj --to B.obj --what "
                         "shape --steps 8 --out interp/",
                         "warpshape-interpolate --checkpoint runs/smal --from A.obj --to B.obj --what pose --out "
                         "interp/ --format ply --png strip.png"])
    p.add_argument("--from", dest="start", required=True, help="start mesh (any topology; another one is registered)")
    p.add_argument("--to", dest="end", required=True, help="end mesh (any topology)")
    p.add_argument("--what", required=True, choices=("shape", "pose"), help="which code to interpolate")
    p.add_argument("--steps", type=int_between(2, MAX_STEPS), default=8, help="meshes including both ends")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (step_000.obj, step_001.obj, ...)")
    refuse_option(p, "-o", "--output", message="names an output file in every warpshape command; warpshape-interpolate "
                  "writes a folder of meshes: give it as --out DIR")
    p.add_argument("--format", default="obj", choices=("obj", "ply", "off"), help="mesh format")
    add_registration_arguments(p)
    p.add_argument("--png", default=None, help="also draw the strip to this PNG")
    return p


def main(argv=None) -> int:
    """``warpshape-interpolate --checkpoint CK --from A.obj --to B.obj --what shape|pose --steps 8 --out DIR``."""

    def body(args):
        from ..applications import interpolate
        from ..inputs import warn_if_out_of_scale
        from ..mesh import save_mesh

        check_axis(args)
        out = Path(args.out)
        steps = [out / f"step_{i:03d}.{args.format}" for i in range(args.steps)]
        check_outputs([*(("--out", path) for path in steps), ("--png", args.png)],
                      [args.start, args.end, *checkpoint_files(args)], folder=("--out", out))
        trained = load_trained(args)
        a = read_mesh(args.start, trained, args)[0]
        b = read_mesh(args.end, trained, args)[0]
        warn_if_out_of_scale(trained.model, np.stack([a, b]), [args.start, args.end], args.scale)
        meshes = interpolate(trained.model, a, b, args.what, args.steps)
        faces = trained.model.faces.cpu().numpy()
        for path, mesh in zip(steps, meshes):
            save_mesh(path, mesh, faces)
        print(f"wrote {len(meshes)} meshes interpolating {args.what} to {out}/")
        if args.png:
            from ..render import interpolation_strip

            wrote_png(args.png, lambda path: interpolation_strip(meshes, faces, path, label=f"{args.what} interpolation",
                                                                  view=trained.view))

    return run(build_parser(), body, argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
