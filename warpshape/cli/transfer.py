"""``warpshape-transfer``: the shape of one mesh in the pose of another, or of every mesh of a motion
(:func:`warpshape.applications.transfer`).

Results in the template's topology are written centred, in the model's units (metres); a transfer onto
a shape source of another topology is carried back onto that mesh's own vertices and faces, in its own
frame and units.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .common import (add_registration_arguments, check_axis, check_mesh_output, check_outputs, checkpoint_files,
                     load_trained, mesh_inputs, model_parser, read_mesh, registration_options, run, wrote_png)


def build_parser() -> argparse.ArgumentParser:
    p = model_parser("warpshape-transfer", "Write the shape of one mesh in the pose of another; with several pose "
                     "meshes (or a folder: a motion) a numbered sequence OUT_0000.obj, OUT_0001.obj, ...", [
                         "warpshape-transfer --checkpoint runs/smal/checkpoint.pt --shape A.obj --pose B.obj -o out.obj",
                         "warpshape-transfer --checkpoint runs/smal --shape A.obj --pose motion/ -o seq/out.obj --png seq.png",
                         "warpshape-transfer --checkpoint runs/smal --shape scan_mm.ply --scale 0.001 --pose B.obj -o posed.ply"])
    p.add_argument("--shape", required=True, help="mesh giving the shape (any topology: another one is registered "
                   "first, and the result is that mesh itself, in the new pose)")
    p.add_argument("--pose", required=True, nargs="+", help="mesh(es) or folder(s) giving the pose(s), any topology")
    p.add_argument("-o", "--output", required=True, help="output mesh (.obj, .ply or .off)")
    add_registration_arguments(p)
    p.add_argument("--png", default=None, help="also draw shape, poses and results (template topology) to this PNG")
    return p


def numbered(out: Path, count: int) -> list[Path]:
    """``out`` itself for one result, else ``OUT_0000.EXT``, ``OUT_0001.EXT``, ... beside it."""
    if count == 1:
        return [out]
    return [out.with_name(f"{out.stem}_{i:04d}{out.suffix}") for i in range(count)]


def main(argv=None) -> int:
    """``warpshape-transfer --checkpoint CK --shape A.obj --pose B.obj [more or a folder] -o OUT.obj``."""

    def body(args):
        from ..applications import transfer
        from ..inputs import as_model_mesh, warn_if_out_of_scale
        from ..mesh import load_mesh, save_mesh

        out = check_mesh_output(args.output)
        check_axis(args)
        pose_paths = mesh_inputs(args.pose)
        outputs = numbered(out, len(pose_paths))
        check_outputs([("-o", path) for path in outputs] + [("--png", args.png)],
                      [args.shape, *pose_paths, *checkpoint_files(args)])
        trained = load_trained(args)
        model = trained.model
        own_v, own_f = load_mesh(args.shape)
        shape, shape_reg = as_model_mesh(own_v, own_f, model, name=args.shape, **registration_options(args, trained))
        poses = np.stack([read_mesh(q, trained, args)[0] for q in pose_paths])
        warn_if_out_of_scale(model, np.concatenate([shape[None], poses]), [args.shape, *pose_paths], args.scale)
        results = transfer(model, shape, poses)
        faces = model.faces.cpu().numpy()
        if shape_reg is None:
            written = [(mesh, faces) for mesh in results]
        else:
            from ..register import carry_displacement

            # The shape source's own mesh, moved as its registered template moved.
            written = [(carry_displacement(shape_reg, own_v, mesh), own_f) for mesh in results]
        for path, (mesh, mesh_faces) in zip(outputs, written):
            save_mesh(path, mesh, mesh_faces)
        print(f"wrote {len(results)} mesh{'es' if len(results) > 1 else ''}: shape of {args.shape} in the pose of "
              f"{len(pose_paths)} mesh{'es' if len(pose_paths) > 1 else ''} -> {outputs[0]}"
              + (" ..." if len(results) > 1 else "")
              + ("" if shape_reg is None else f" ({len(written[0][0])} vertices, the shape mesh's own, in its frame)"))
        if args.png:
            from ..render import pose_transfer_grid

            wrote_png(args.png, lambda path: pose_transfer_grid(shape[None], poses, results[None], faces, path,
                                                                 view=trained.view))

    return run(build_parser(), body, argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
