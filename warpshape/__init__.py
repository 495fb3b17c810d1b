"""warpshape: unsupervised shape and pose disentanglement for registered 3D meshes.

An implementation of Zhou, Bhatnagar and Pons-Moll, "Unsupervised Shape and Pose Disentanglement for
3D Meshes" (ECCV 2020), with its hot loops (spiral gather, ARAP local/global steps) as NVIDIA Warp kernels.
"""

import os as _os
import sys as _sys

# Before torch is imported: the OpenMP runtime of torch's CPU threads reads this once, when torch loads
# it. By default GNU OpenMP's idle threads spin for a while after every parallel op, holding the cores
# that warpshape's Warp launches run on (kernels/launch.py); the two then take turns instead of running
# side by side. Passive threads sleep at once. Measured on the 2-core development machine: a training
# step at the default data 160 -> 120 ms, the pure-torch path unchanged (benchmarks/RESULTS.md). A
# policy the user chose (any of these variables) is kept. Imported after torch, warpshape comes too
# late for this process (the trainer says so, once); processes it starts still get the setting.
_USER_POLICY = {"OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME"} & set(_os.environ)
_TORCH_THREADS_SPIN = "torch" in _sys.modules and not _USER_POLICY
if not _USER_POLICY:
    _os.environ["OMP_WAIT_POLICY"] = "PASSIVE"

__version__ = "0.1.0"


def __getattr__(name):
    # Lazy, so that ``import warpshape.kernels`` does not pull in torch and the model.
    if name == "load_model":
        from .model import load_model

        return load_model
    raise AttributeError(f"module 'warpshape' has no attribute {name!r}")
