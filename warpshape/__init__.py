"""warpshape: unsupervised shape and pose disentanglement for registered 3D meshes.

An implementation of Zhou, Bhatnagar and Pons-Moll, "Unsupervised Shape and Pose Disentanglement for
3D Meshes" (ECCV 2020), with its hot loops (spiral gather, ARAP local/global steps) as NVIDIA Warp kernels.
"""

__version__ = "0.1.0"


def __getattr__(name):
    # Lazy, so that ``import warpshape.kernels`` does not pull in torch and the model.
    if name == "load_model":
        from .model import load_model

        return load_model
    raise AttributeError(f"module 'warpshape' has no attribute {name!r}")
