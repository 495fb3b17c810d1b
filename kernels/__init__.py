"""Warp kernels of warpshape and the launch helpers that run them on Warp arrays.

Nothing here imports torch: the kernels work on ``wp.array`` views, and ``warpshape.ops`` /
``warpshape.arap`` turn torch tensors into such views without copies.
"""
