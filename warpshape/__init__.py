"""warpshape: unsupervised shape and pose disentanglement for registered 3D meshes.

An implementation of Zhou, Bhatnagar and Pons-Moll, "Unsupervised Shape and Pose Disentanglement for
3D Meshes" (ECCV 2020), with its hot loops (spiral gather, ARAP local/global steps) as NVIDIA Warp kernels.
"""

import os as _os

# Before torch is imported: GNU OpenMP (torch's CPU thread pool) reads this once, when torch loads it.
# By default its idle threads spin for a while after every parallel op, holding the cores that
# warpshape's Warp launches run on (kernels/launch.py); the two then take turns instead of running
# side by side. Passive threads sleep at once. Measured on the 2-core development machine: a training
# step at the default data 160 -> 120 ms, the pure-torch path unchanged (benchmarks/RESULTS.md). A
# value set by the user is kept; importing torch before warpshape leaves torch's default in place
# (and the trainer warns about it once).
import sys as _sys

# True where torch came first and nobody chose a policy: its threads spin (the trainer says so, once).
_TORCH_THREADS_SPIN = "torch" in _sys.modules and not {"OMP_WAIT_POLICY", "GOMP_SPINCOUNT"} & set(_os.environ)
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"


def __getattr__(name):
    # Lazy, so that ``import warpshape.kernels`` does not pull in torch and the model.
    if name == "load_model":
        from .model import load_model

        return load_model
    raise AttributeError(f"module 'warpshape' has no attribute {name!r}")
