"""The earlier home of the plain-torch ARAP, kept so that ``from warpshape.torch_arap import TorchARAP``
still works: the code is :mod:`warpshape.arap.torch_backend`, and new code imports it from
:mod:`warpshape.arap` (``from warpshape.arap import TorchARAP``)."""

from .arap.torch_backend import TorchARAP, rotations_from_svd

__all__ = ["TorchARAP", "rotations_from_svd"]
