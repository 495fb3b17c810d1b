"""How close is the self-consistency proxy to the truth, before and after ARAP?

    python benchmarks/study_proxy_quality.py CHECKPOINT [CHECKPOINT ...] [--pairs 64] [--split test]

For pairs (x2, x3) of meshes of different subjects of the checkpoint's data, the proxy is
``decode(f_beta(x3), f_theta(x2))`` (without ``T``), the truth is the generator's mesh of x3's shape in
x2's pose, and ARAP refines the proxy with x3 as the rest mesh. Per anchor share (1, 5 and 10 % of the
vertices) it tries:

* one iteration with random per-sample anchors (the training's refinement), and five with the same set;
* ``k`` iterations with fresh random anchors each, held at the previous iterate (``fresh 2/3/5/10``);
* the mean of eight one-iteration refinements with independent anchor sets (``mean of 8``);
* anchors on the extremities: the vertices farthest from the centroid of the pairs' mean rest mesh
  (feet, head, tail), one set for all samples;
* the true mesh itself refined as the proxy is, one iteration: how far ARAP's own answer lies from the
  truth when it starts there (the generator's skinning is not as rigid as possible).

Prints the mean per-vertex distance to the truth in mm, both meshes centred: what the self-consistency
loss's proxy is worth, and what ARAP, run one way or another, adds to it.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def main() -> None:
    from warpshape import load_model
    from warpshape.arap import arap
    from warpshape.checkpoint import load_data, read_checkpoint
    from warpshape.synthetic import random_anchors

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--pairs", type=int, default=64)
    p.add_argument("--split", default="test")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    for path in args.checkpoints:
        ds = load_data(read_checkpoint(path)["dataset"], args.split, path, quiet=True)
        model = load_model(path).eval()
        rng = np.random.default_rng(0)
        i2, i3 = rng.integers(len(ds), size=(2, args.pairs))
        keep = ds.subjects[i2] != ds.subjects[i3]
        i2, i3 = i2[keep], i3[keep]
        x2, x3 = torch.as_tensor(ds.vertices[i2]), torch.as_tensor(ds.vertices[i3])
        truth = torch.as_tensor(ds.generate(ds.shape_params[i3], ds.pose_params[i2]), dtype=torch.float32)

        def mm(a: torch.Tensor) -> float:
            a, b = a - a.mean(1, keepdim=True), truth - truth.mean(1, keepdim=True)
            return float((a - b).norm(dim=-1).mean() * 1000)

        with torch.no_grad():
            proxy = model.decode(model.encode_shape(x3), model.encode_pose(x2))
        print(f"{path}: {len(i2)} pairs of the {args.split} split; proxy {mm(proxy):.1f} mm from the truth")
        v, b = ds.num_vertices, len(i2)
        rest = ds.vertices[i3].mean(0)
        farthest = np.argsort(-np.linalg.norm(rest - rest.mean(0), axis=1))
        for share in (0.01, 0.05, 0.10):
            anchors = random_anchors(b, v, share, seed=1)
            one = mm(arap(x3, proxy, ds.faces, anchors, iterations=1))
            five = mm(arap(x3, proxy, ds.faces, anchors, iterations=5))
            fresh, y = [], proxy
            for k in range(1, 11):
                y = arap(x3, y, ds.faces, random_anchors(b, v, share, seed=10 + k))
                if k in (2, 3, 5, 10):
                    fresh.append(f"{k}: {mm(y):.1f}")
            mean8 = mm(torch.stack([arap(x3, proxy, ds.faces, random_anchors(b, v, share, seed=20 + k))
                                    for k in range(8)]).mean(0))
            tips = torch.as_tensor(farthest[: max(1, round(share * v))].copy())
            ends = mm(arap(x3, proxy, ds.faces, tips))
            itself = mm(arap(x3, truth, ds.faces, anchors))
            print(f"  anchors {share:4.0%}: after one ARAP iteration {one:.1f} mm, after five {five:.1f} mm; "
                  f"fresh anchors {', '.join(fresh)} mm; mean of 8 {mean8:.1f} mm; on the extremities {ends:.1f} mm; "
                  f"the truth itself after one iteration {itself:.1f} mm")


if __name__ == "__main__":
    main()
