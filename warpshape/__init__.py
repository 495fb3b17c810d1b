"""warpshape: unsupervised shape and pose disentanglement for registered 3D meshes.

An implementation of Zhou, Bhatnagar and Pons-Moll, "Unsupervised Shape and Pose Disentanglement for
3D Meshes" (ECCV 2020), with its hot loops (spiral gather, ARAP local/global steps) as NVIDIA Warp kernels.

The package's own namespace holds :func:`load_model` (a trained model from its checkpoint); the parts
are its modules: ``warpshape.model``, ``warpshape.arap``, ``warpshape.datasets``, ``warpshape.register``,
``warpshape.evaluation``, ``warpshape.train``, ``warpshape.cli`` and the others listed in docs/layout.md.
Importing it changes nothing in the environment.
"""

__version__ = "0.2.0"

__all__ = ["__version__", "load_model"]


def __getattr__(name):
    # Lazy, so that ``import warpshape.kernels`` does not pull in torch and the model.
    if name == "load_model":
        from .checkpoint import load_model

        return load_model
    raise AttributeError(f"module 'warpshape' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
