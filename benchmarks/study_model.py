"""``warpshape-train`` with the CPU presets' model changed in one way the CLI does not offer (a study).

    OMP_NUM_THREADS=1 python benchmarks/study_model.py --width 3 --dataset smal --preset long --out runs/long-wide3
    OMP_NUM_THREADS=1 python benchmarks/study_model.py --no-normalize --dataset smal --out runs/quick-no-normalize
    OMP_NUM_THREADS=1 python benchmarks/study_model.py --init he --dataset smal --out runs/quick-init-he

Three options are this script's, wherever they stand on the line; every other argument goes to
``warpshape-train``. They change this process only:

* ``--width W``: the ``quick`` and ``long`` presets' model at the release's encoder and decoder widths
  (``ModelConfig``'s defaults) times ``W`` (default 2, the presets' own).
* ``--no-normalize``: the same presets' model with ``normalize=False``: the encoders see metres and the
  decoder returns metres, where by default they see ``(x - mean) / std`` of the training set
  (SpiralNet++).
* ``--init he``: every spiral convolution's weight drawn by He's rule for LeakyReLU(0.02)
  (``kaiming_uniform_``, fan in) instead of SpiralNet++'s and the release's ``xavier_uniform_``, with
  any preset; biases zero as before. The Linear layers keep torch's default either way.

``--preset paper`` with ``--width`` or ``--no-normalize`` is refused: the paper preset is the release's
model as it is.

The checkpoint records the model it trained (its widths, its normalisation, and the weights, so the
initialisation needs no record), so ``warpshape-eval`` and ``--resume`` (with the same options) work on
the run as on any other. ``docs/learning_curves.md`` has what it measured.
"""

from __future__ import annotations

import argparse
import sys

from torch import nn
from warpshape.model import ModelConfig
from warpshape.layers import SpiralConv
from warpshape.train import config


def he_reset(self: SpiralConv) -> None:
    nn.init.kaiming_uniform_(self.layer.weight, a=0.02, mode="fan_in", nonlinearity="leaky_relu")
    nn.init.zeros_(self.layer.bias)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], add_help=False, allow_abbrev=False,
                                usage="%(prog)s [--width W] [--no-normalize] [--init {xavier,he}] "
                                      "[warpshape-train options]")
    p.add_argument("--width", type=float, default=2.0,
                   help="the quick and long presets' widths as a multiple of the release's (default 2, theirs)")
    p.add_argument("--no-normalize", action="store_true",
                   help="encoders see metres, decoder returns metres (default: the training set's mean/std)")
    p.add_argument("--init", choices=("xavier", "he"), default="xavier",
                   help="spiral convolutions' weights: xavier_uniform_ (default, SpiralNet++'s) or He's rule")
    p.add_argument("--preset", help=argparse.SUPPRESS)  # read, and passed on: the paper preset takes no change
    args, rest = p.parse_known_args()
    if "-h" in rest or "--help" in rest:  # this script's options, then warpshape-train's own help
        p.print_help()
        print()
    if args.preset is not None:
        rest = [*rest, "--preset", args.preset]
    release = ModelConfig()
    change = {k: tuple(int(round(args.width * c)) for c in getattr(release, k))
              for k in ("shape_channels", "pose_channels", "decoder_channels")}
    if min(min(c) for c in change.values()) < 1:
        p.error(f"--width {args.width:g} leaves a layer without channels: {change}")
    if args.preset == "paper" and (args.width != 2.0 or args.no_normalize):
        p.error("--width and --no-normalize change the quick and long presets' model, not the paper preset's")
    if args.no_normalize:
        change["normalize"] = False
    for preset in ("quick", "long"):
        config.PRESET_MODELS[preset] = {**config.CPU_MODEL, **change}
    if args.init == "he":
        SpiralConv.reset_parameters = he_reset
    print(f"study_model: {args.width:g}x the release's widths, normalize={not args.no_normalize}, "
          f"init={args.init}: {change}", flush=True)
    from warpshape.cli.train import main as train

    return train(rest)


if __name__ == "__main__":
    sys.exit(main())
