"""warpshape: unsupervised shape and pose disentanglement for registered 3D meshes.

An implementation of Zhou, Bhatnagar and Pons-Moll, "Unsupervised Shape and Pose Disentanglement for
3D Meshes" (ECCV 2020), with its hot loops (spiral gather, ARAP local/global steps) as NVIDIA Warp kernels.
"""

__version__ = "0.1.0"
