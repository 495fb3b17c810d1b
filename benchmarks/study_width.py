"""``warpshape-train`` with the CPU presets' model at another multiple of the release's widths (a study).

    WIDTH=3 OMP_NUM_THREADS=1 python benchmarks/study_width.py --dataset smal --preset long --out runs/long-wide3

Every argument goes to ``warpshape-train``; ``WIDTH`` (default 2, the ``quick`` and ``long`` presets'
own) scales the release's encoder and decoder widths (``ModelConfig``'s defaults) for the ``quick`` and
``long`` presets of this process only. The checkpoint records the model it trained, so
``warpshape-eval`` and ``--resume`` (with the same ``WIDTH``) work on the run as on any other.
``docs/learning_curves.md`` has what it measured.
"""

from __future__ import annotations

import os
import sys

import warpshape  # noqa: F401  (before torch: it sets torch's OpenMP wait policy)
from warpshape.model import ModelConfig
from warpshape.train import trainer as T


def main() -> int:
    width = float(os.environ.get("WIDTH", "2"))
    release = ModelConfig()
    widths = {k: tuple(int(round(width * c)) for c in getattr(release, k))
              for k in ("shape_channels", "pose_channels", "decoder_channels")}
    for preset in ("quick", "long"):
        T.PRESET_MODELS[preset] = {**T._CPU_MODEL, **widths}
    print(f"study_width: {width:g}x the release's widths: {widths}", flush=True)
    from warpshape.train.cli import main as train

    return train()


if __name__ == "__main__":
    sys.exit(main())
