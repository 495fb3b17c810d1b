"""Registration of remeshed held-out meshes onto trained models' templates, pose transfer from them, and
the time of one large registration. Run by hand; never part of the test suite.

    python benchmarks/bench_register.py --checkpoint runs/smal runs/humans [--meshes 16] [--pairs 64]
                                        [--seed 0] [--timing] [--device cpu|cuda] [--json out.json]

For each checkpoint, on the held-out subjects of the data it was trained on (``split="test"``):

* ``--meshes`` meshes drawn with ``--seed``, each remeshed as the tests do (:func:`warpshape.synthetic.
  remeshed`: quadric simplification to half its faces, vertices shuffled, 1 mm Gaussian noise, remesh
  seed = its rank), registered with the default :class:`~warpshape.register.RegisterConfig`, twice: the
  model's frame searched (``search``, the default) and taken as the input's (``oriented=True``: the
  inputs are in the training data's frame, not moved). The error
  is against the generator's ground truth, the test mesh itself before remeshing, in the input's frame
  (the remeshed input is not moved): the mean over template vertices of the distance to the same
  vertex of the truth (``vertex``), and, for reference, to the truth's surface (``surface``). The
  model's own auto-encoding error of the same meshes (in the template's topology) is the floor a
  model-based fit starts from.
* the same test meshes in the template's topology after a random rigid motion, through the general
  pipeline (``known_correspondence=False``): what it gives where the answer is known exactly.
* pose transfer on pairs of the drawn meshes of different subjects: ``decode(beta_A, theta_B)`` against
  the generator's mesh of A's shape in B's pose, both centred (``warpshape-eval``'s protocol), from the
  meshes in the template's topology and from the registrations of their remeshed versions (their
  registered templates in the model's frame, and that result turned back into A's own frame, as
  ``warpshape-transfer`` writes it); the ratio is the target (``<= 1.2``). The inputs are not moved,
  so the turn each search found between the input and the model's frame is its error.
* ``--timing``: one registration of a 10,000-vertex input (:func:`warpshape.synthetic.subdivided` of the
  first drawn mesh) onto the template, three runs, with the load average beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

import numpy as np
import torch

from warpshape import load_model
from warpshape.checkpoint import load_data, read_checkpoint
from warpshape.evaluation import centred
from warpshape.register import RegisterConfig, register
from warpshape.surface import SurfaceBVH, surface_points
from warpshape.synthetic import remeshed, subdivided


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        return "?"


def surface_distance_mm(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(N,)`` distances (mm) of ``points`` to the surface ``vertices``, ``faces``."""
    bvh = SurfaceBVH(torch.as_tensor(vertices, dtype=torch.float32), faces)
    p = torch.as_tensor(points, dtype=torch.float32)
    fi, bary = bvh.closest(p)
    on = surface_points(bvh.points, bvh.faces, fi, bary)[0]
    return ((on - p).norm(dim=-1) * 1000).numpy()


def _angle(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def bench_checkpoint(path, args) -> dict:
    model = load_model(path, device=args.device)
    info = read_checkpoint(path)["dataset"]
    test = load_data(info, "test", path, quiet=True)
    faces = test.faces
    rng = np.random.default_rng([args.seed, 5])
    idx = np.sort(rng.choice(len(test), min(args.meshes, len(test)), replace=False))
    config = RegisterConfig(seed=args.seed)
    dev = torch.device(args.device)
    with torch.no_grad():
        x = torch.as_tensor(test.vertices[idx], device=dev)
        auto = ((model(x) - x).norm(dim=-1).mean(-1) * 1000).cpu().numpy()
    modes = {"search": {}, "oriented": {}}  # mesh -> Registration, per way of finding the model's frame
    rows = []
    for rank, i in enumerate(idx):
        truth = test.vertices[i]
        v, f = remeshed(truth, faces, seed=rank)
        row = dict(mesh=int(i), input_vertices=len(v), auto_encoding_mm=float(auto[rank]))
        for mode, regs in modes.items():
            reg = register(model, v, f, config=config, oriented=mode == "oriented")
            regs[int(i)] = reg
            row[mode] = dict(vertex_mm=float(np.linalg.norm(reg.vertices - truth, axis=1).mean() * 1000),
                             surface_mm=float(surface_distance_mm(reg.vertices, truth, faces).mean()),
                             residual_mean_mm=reg.residual_mm["mean"], residual_p90_mm=reg.residual_mm["p90"],
                             seconds=reg.seconds, turn_deg=_angle(reg.rotation))
        rows.append(row)
        print(f"  mesh {i:4d}: {len(v)} vertices, auto-encoding {auto[rank]:6.2f} mm; " + "; ".join(
            f"{mode}: error {r['vertex_mm']:6.2f} mm (to the surface {r['surface_mm']:5.2f}), residual "
            f"{r['residual_mean_mm']:.2f} / p90 {r['residual_p90_mm']:.2f} mm, turn {r['turn_deg']:.1f} deg, "
            f"{r['seconds']:.1f} s" for mode, r in ((m, row[m]) for m in modes)), flush=True)
    # The general pipeline where the answer is known: template-topology meshes after a rigid motion.
    from scipy.spatial.transform import Rotation

    general = []
    for rank, i in enumerate(idx[: args.general]):
        truth = test.vertices[i].astype(np.float64)
        rot = Rotation.random(random_state=np.random.default_rng([args.seed, 13, rank])).as_matrix()
        moved = truth @ rot.T + rng.normal(0, 0.2, 3)
        reg = register(model, moved, faces, config=config, known_correspondence=False)
        back = (reg.vertices - moved.mean(0)) @ rot + truth.mean(0)  # undo the known motion
        general.append(float(np.linalg.norm(back - truth, axis=1).mean() * 1000))
    # pose transfer, template topology against registrations of the remeshed meshes
    subjects = test.subjects[idx]
    pairs = [(a, b) for a in range(len(idx)) for b in range(len(idx)) if subjects[a] != subjects[b]]
    pairs = [pairs[k] for k in np.random.default_rng([args.seed, 9]).permutation(len(pairs))[: args.pairs]]
    a, b = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])

    def transfer_mm(xa, xb):
        with torch.no_grad():
            out = centred(model.transfer(torch.as_tensor(xa, device=dev), torch.as_tensor(xb, device=dev)))
        return out.double().cpu(), ((out.double().cpu() - truth).norm(dim=-1).mean(-1) * 1000).numpy()

    truth = centred(torch.as_tensor(test.generate(test.shape_params[idx[a]], test.pose_params[idx[b]])).double())
    _, e_plain = transfer_mm(test.vertices[idx[a]], test.vertices[idx[b]])
    out = dict(checkpoint=str(path), dataset=info.get("name"), template_vertices=model.num_vertices, seed=args.seed,
               meshes=rows, auto_encoding_mm=float(np.mean(auto)), general_same_topology_mm=general,
               transfer_pairs=len(pairs), transfer_template_mm=float(e_plain.mean()))
    print(f"  {info.get('name')}: the model's auto-encoding of the same meshes (template topology) "
          f"{out['auto_encoding_mm']:.2f} mm; same-topology meshes after a random rigid motion through the general "
          f"pipeline: {', '.join(f'{g:.1f}' for g in general)} mm")
    print(f"  pose transfer on {len(pairs)} pairs from the meshes in the template's topology: {e_plain.mean():.2f} mm")
    for mode, regs in modes.items():
        ca = np.stack([regs[int(idx[k])].canonical for k in a])
        cb = np.stack([regs[int(idx[k])].canonical for k in b])
        via, e_via = transfer_mm(ca, cb)
        # as warpshape-transfer writes a result for a shape source of another topology: in its own frame
        own = centred(torch.as_tensor(np.stack([regs[int(idx[k])].to_input(via[n].numpy()) for n, k in enumerate(a)])))
        e_own = ((own - truth).norm(dim=-1).mean(-1) * 1000).numpy()
        vertex = [r[mode]["vertex_mm"] for r in rows]
        out[mode] = dict(vertex_mm=float(np.mean(vertex)), vertex_median_mm=float(np.median(vertex)),
                         surface_mm=float(np.mean([r[mode]["surface_mm"] for r in rows])),
                         turn_deg=float(np.mean([r[mode]["turn_deg"] for r in rows])),
                         seconds=float(np.mean([r[mode]["seconds"] for r in rows])),
                         transfer_mm=float(e_via.mean()), transfer_ratio=float(e_via.mean() / e_plain.mean()),
                         transfer_own_frame_mm=float(e_own.mean()),
                         transfer_own_frame_ratio=float(e_own.mean() / e_plain.mean()))
        o = out[mode]
        print(f"  {mode}: registration error {o['vertex_mm']:.2f} mm mean over {len(rows)} meshes (median "
              f"{o['vertex_median_mm']:.2f}; to the truth's surface {o['surface_mm']:.2f}), turn of the frame "
              f"{o['turn_deg']:.1f} deg, {o['seconds']:.1f} s each; transfer from the registrations "
              f"{o['transfer_mm']:.2f} mm (ratio {o['transfer_ratio']:.3f}), in the shape source's own frame "
              f"{o['transfer_own_frame_mm']:.2f} mm (ratio {o['transfer_own_frame_ratio']:.3f})")
    if args.timing:
        v, f = subdivided(test.vertices[idx[0]], faces, num_vertices=10_000, seed=args.seed)
        times = []
        for _ in range(3):
            start = time.perf_counter()
            reg = register(model, v, f, config=config)
            times.append(time.perf_counter() - start)
        out["timing"] = dict(input_vertices=len(v), seconds=times, load=_load(),
                             vertex_mm=float(np.linalg.norm(reg.vertices - test.vertices[idx[0]], axis=1).mean() * 1000),
                             stages={k: v for k, v in reg.stages.items() if k.endswith("seconds")})
        print(f"  one registration of a {len(v)}-vertex input onto the {model.num_vertices}-vertex template: "
              f"{', '.join(f'{t:.2f}' for t in times)} s (median {np.median(times):.2f}; load {_load()}); "
              f"stages {', '.join(f'{k} {s:.2f}' for k, s in out['timing']['stages'].items())}")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", nargs="+", required=True, help="checkpoints (or run folders) to measure")
    p.add_argument("--meshes", type=int, default=16, help="held-out meshes per checkpoint (default 16)")
    p.add_argument("--general", type=int, default=4, help="of them, through the general pipeline in the "
                   "template's topology (default 4)")
    p.add_argument("--pairs", type=int, default=64, help="pose-transfer pairs (default 64)")
    p.add_argument("--seed", type=int, default=0, help="seed of the draw, the motions and the fit (default 0)")
    p.add_argument("--timing", action="store_true", help="also time a 10,000-vertex registration")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=None, help="write the figures here")
    args = p.parse_args()
    print(f"# {time.strftime('%Y-%m-%d %H:%M')}, commit {_commit()}, load {_load()}, device {args.device}, "
          f"torch threads {torch.get_num_threads()}, seed {args.seed}")
    results = []
    for path in args.checkpoint:
        print(f"{path}:")
        results.append(bench_checkpoint(path, args))
    print(f"# load after {_load()}")
    if args.json:
        from warpshape.files import atomic_write

        with atomic_write(args.json, "w") as fh:
            json.dump(dict(date=time.strftime("%Y-%m-%d %H:%M"), commit=_commit(), results=results), fh, indent=2)


if __name__ == "__main__":
    main()
