"""``warpshape-register``: the template laid over a mesh of any topology (:func:`warpshape.register.register`),
with its trust measure; a registration that fails it exits with code 1 and writes nothing unless asked."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ..checks import seed_number
from .common import (UsageError, add_registration_arguments, check_axis, check_mesh_output, check_outputs,
                     checkpoint_files, load_trained, model_parser, registration_options, run, wrote_png)


def build_parser() -> argparse.ArgumentParser:
    p = model_parser("warpshape-register", "Register a triangle mesh of any topology (a scan, a mesh from another "
                     "source) onto the model's template: writes the template laid over it, in its frame and units, "
                     "and optionally the dense correspondence (each input vertex: a template face and barycentric "
                     "coordinates).", [
                         "warpshape-register --checkpoint runs/smal/checkpoint.pt --mesh scan.ply -o registered.ply "
                         "--correspondence corr.npz --png reg.png",
                         "warpshape-register --checkpoint runs/smal --mesh scan_mm.obj --scale 0.001 --up z -o "
                         "registered.ply"])
    p.add_argument("--mesh", required=True, help="the mesh to register (.obj, .ply or .off)")
    p.add_argument("-o", "--output", required=True, help="the registered template mesh (.obj, .ply or .off)")
    p.add_argument("--correspondence", default=None, help="also write the correspondence here (.npz: faces, bary, "
                   "residual_mm per input vertex; rotation, translation, scale to the model's frame)")
    add_registration_arguments(p)
    p.add_argument("--seed", type=seed_number, default=0, help="seed of the input vertices the fit measures")
    p.add_argument("--png", default=None, help="also draw input, registration and residual colours to this PNG")
    p.add_argument("--keep-failed", action="store_true",
                   help="write the outputs of a registration that fails its trust measure too (exit code 1 still)")
    return p


def main(argv=None) -> int:
    """``warpshape-register --checkpoint CK --mesh scan.ply -o registered.ply [--correspondence out.npz]``."""
    parser = build_parser()

    def body(args):
        from ..files import atomic_write
        from ..mesh import load_mesh, save_mesh
        from ..register import RegisterConfig, register

        out = check_mesh_output(args.output)
        if args.correspondence and Path(args.correspondence).suffix.lower() != ".npz":
            raise UsageError(f"--correspondence {args.correspondence}: must end in .npz")
        check_axis(args)
        check_outputs([("-o", out), ("--correspondence", args.correspondence), ("--png", args.png)],
                      [args.mesh, *checkpoint_files(args)])
        v, f = load_mesh(args.mesh)
        trained = load_trained(args)
        model = trained.model
        try:
            reg = register(model, v, f, **registration_options(args, trained), config=RegisterConfig(seed=args.seed))
        except ValueError as exc:
            raise UsageError(f"{args.mesh}: {exc}") from None
        for note in reg.notes:
            print(f"{args.mesh}: {note}")
        failed = f"{parser.prog}: {args.mesh}: the registration failed: {reg.failed}"
        if reg.failed and not args.keep_failed:
            print(f"{failed}; nothing written (--keep-failed writes it anyway)", file=sys.stderr)
            return 1
        save_mesh(out, reg.vertices, reg.faces)
        if args.correspondence:
            with atomic_write(args.correspondence) as fh:
                np.savez(fh, **reg.correspondence())
        t = reg.trust
        how = "its own registration (the template's topology)" if reg.same_topology else (
            f"residual mean {reg.residual_mm['mean']:.2f} mm, p90 {reg.residual_mm['p90']:.2f} mm; both ways "
            f"{t['input_to_registration_mm']:.1f} / {t['registration_to_input_mm']:.1f} mm, coverage "
            f"{t['coverage_input']:.0%} / {t['coverage_template']:.0%}")
        print(f"registered {args.mesh} ({len(v)} vertices) onto the template ({model.num_vertices} vertices) in "
              f"{reg.seconds:.1f} s: {how} -> {out}" + (f", {args.correspondence}" if args.correspondence else ""))
        if args.png:
            from ..render import registration_figure

            wrote_png(args.png, lambda path: registration_figure(
                (reg.to_model(v)).astype(np.float32), f, reg.canonical, reg.faces, reg.residuals_mm, path,
                view=trained.view))
        if reg.failed:  # kept as asked, still a failure
            print(f"{failed}; written as --keep-failed asks", file=sys.stderr)
            return 1
        return 0

    return run(parser, body, argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
