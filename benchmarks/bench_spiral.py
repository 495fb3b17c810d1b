"""Spiral gather and spiral convolution, forward + backward, Warp vs torch peers (run by hand).

    python benchmarks/bench_spiral.py [--batch 32] [--vertices 6890] [--lengths 9 25] [--channels 16 32 64]

Peers, on the same device and inputs:
- ``torch index_select``: SpiralNet++'s gather (``x.index_select(1, spirals.view(-1))``) + Linear.
- ``release indexing``: the authors' release, advanced indexing ``x[:, spirals]`` + Linear.
Rows also compare the two forms of ``warpshape.layers.SpiralConv`` (gather then Linear, and Linear then
Warp gather-sum) for a few channel pairs of the release's architecture.
"""

from __future__ import annotations

import argparse

import torch

from warpshape.layers import SpiralConv
from warpshape.ops import spiral_gather, spiral_index
from warpshape.profiler import measure, synchronizer
from warpshape.spirals import build_spirals
from warpshape.synthetic import closed_mesh


def fwd_bwd(fn, x):
    def step():
        y = fn(x)
        y.backward(torch.ones_like(y))
        x.grad = None

    return step


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--vertices", type=int, default=6890)
    p.add_argument("--lengths", type=int, nargs="+", default=[9, 25])
    p.add_argument("--channels", type=int, nargs="+", default=[16, 32, 64])
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--device", default="cpu")
    args = p.parse_args()
    dev = torch.device(args.device)
    sync = synchronizer(dev)
    verts, faces = closed_mesh(args.vertices)
    v = len(verts)
    print(f"# device {dev}, torch threads {torch.get_num_threads()}, B={args.batch}, V={v}")
    print(f"{'op':44s} {'L':>3s} {'C':>4s} {'median ms':>10s} {'vs warp':>8s}")
    for length in args.lengths:
        spirals = build_spirals(faces, v, length).to(dev)
        index = spiral_index(spirals)
        flat = spirals.reshape(-1)
        for c in args.channels:
            x = torch.randn(args.batch, v, c, device=dev, requires_grad=True)
            lin = torch.nn.Linear(length * c, c).to(dev)

            def torch_gather(x):
                pad = torch.cat([x, x.new_zeros(x.shape[0], 1, x.shape[2])], 1)
                return pad.index_select(1, flat).reshape(x.shape[0], v, -1)

            def release_gather(x):
                pad = torch.cat([x, x.new_zeros(x.shape[0], 1, x.shape[2])], 1)
                return pad[:, spirals].reshape(x.shape[0], v, -1)

            rows = [
                ("warp gather fwd+bwd", lambda x: spiral_gather(x, index)),
                ("torch index_select fwd+bwd", torch_gather),
                ("release indexing fwd+bwd", release_gather),
                ("warp gather + Linear fwd+bwd", lambda x: lin(spiral_gather(x, index))),
                ("torch index_select + Linear fwd+bwd", lambda x: lin(torch_gather(x))),
            ]
            base = None
            for name, fn in rows:
                t = measure(fwd_bwd(fn, x), args.repeat, sync)["median_ms"]
                if name.startswith("warp"):
                    base = t
                print(f"{name:44s} {length:3d} {c:4d} {t:10.1f} {t / base:8.2f}x")
    # The two forms of SpiralConv on the release's channel pairs (level-0 sizes).
    length = args.lengths[0]
    spirals = build_spirals(faces, v, length).to(dev)
    print(f"\n{'SpiralConv form':44s} {'Cin->Cout':>10s} {'median ms':>10s}")
    for c_in, c_out in [(3, 12), (12, 24), (32, 16), (16, 3)]:
        x = torch.randn(args.batch, v, c_in, device=dev, requires_grad=True)
        for form in ("gather", "gather-sum"):
            conv = SpiralConv(c_in, c_out, spirals, form=form).to(dev)
            t = measure(fwd_bwd(conv, x), args.repeat, sync)["median_ms"]
            print(f"{'warp ' + form:44s} {f'{c_in}->{c_out}':>10s} {t:10.1f}")
        conv = SpiralConv(c_in, c_out, spirals, backend="torch").to(dev)
        t = measure(fwd_bwd(conv, x), args.repeat, sync)["median_ms"]
        print(f"{'torch index_select':44s} {f'{c_in}->{c_out}':>10s} {t:10.1f}")


if __name__ == "__main__":
    main()
