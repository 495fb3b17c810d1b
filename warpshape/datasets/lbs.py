"""Linear blend skinning along a kinematic tree, shared by the quadruped and the real SMAL model.

With per-joint rotations ``R_j`` (in the rest frame), rest joint positions ``J_j`` and parents ``p(j)``
listed before their children, the chain composes each joint's global transform from its parent's:

    G_R_0 = R_0,                 G_t_0 = J_0
    G_R_j = G_R_p(j) R_j,         G_t_j = G_t_p(j) + G_R_p(j) (J_j - J_p(j))

and joint ``j`` moves a rest point ``x`` to ``A_j(x) = G_R_j (x - J_j) + G_t_j``. A vertex blends the
joints' transforms with its skinning weights ``w_vj`` (rows summing to 1) before applying them:
``x'_v = (sum_j w_vj A_j)(x_v)``. Everything is NumPy float64, vectorised over ``M`` meshes.
"""

from __future__ import annotations

import numpy as np


def rodrigues(aa: np.ndarray) -> np.ndarray:
    """Axis-angle ``(..., 3)`` (radians) -> rotation matrices ``(..., 3, 3)`` (float64)."""
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    axis = aa / np.maximum(angle, 1e-12)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    K = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(aa.shape[:-1] + (3, 3))
    s, c = np.sin(angle)[..., None], np.cos(angle)[..., None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def joint_transforms(rotations: np.ndarray, joints: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Each joint's skinning transform ``A_j = [G_R_j | G_t_j - G_R_j J_j]`` along the kinematic tree.

    Args:
        rotations: ``(M, J, 3, 3)`` per-joint rotations in the rest frame.
        joints: ``(M, J, 3)`` rest joint positions.
        parents: ``(J,)`` parent index per joint, ``-1`` (or anything) for the root at 0; every
            parent comes before its children.

    Returns:
        ``(M, J, 3, 4)`` float64: rotation and translation of the rest-to-posed map of each joint.
    """
    G_R = np.empty_like(rotations)
    G_t = np.empty_like(joints)
    G_R[:, 0], G_t[:, 0] = rotations[:, 0], joints[:, 0]
    for j in range(1, joints.shape[1]):
        p = parents[j]
        G_R[:, j] = G_R[:, p] @ rotations[:, j]
        G_t[:, j] = G_t[:, p] + np.einsum("mab,mb->ma", G_R[:, p], joints[:, j] - joints[:, p])
    return np.concatenate([G_R, (G_t - np.einsum("mjab,mjb->mja", G_R, joints))[..., None]], axis=-1)


def linear_blend_skinning(vertices: np.ndarray, joints: np.ndarray, rotations: np.ndarray,
                          parents: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Pose rest meshes by linear blend skinning.

    Args:
        vertices: ``(M, V, 3)`` rest vertices (any corrective blend shapes already added).
        joints: ``(M, J, 3)`` rest joint positions.
        rotations: ``(M, J, 3, 3)`` per-joint rotations in the rest frame (e.g. :func:`rodrigues`).
        parents: ``(J,)`` parent index per joint, parents before children.
        weights: ``(V, J)`` skinning weights, rows summing to 1.

    Returns:
        ``(M, V, 3)`` float64 posed vertices, not centred.
    """
    A = joint_transforms(rotations, joints, parents)  # (M, J, 3, 4)
    T = np.einsum("vj,mjab->mvab", weights, A)  # (M, V, 3, 4) blended per vertex
    return np.einsum("mvab,mvb->mva", T[..., :3], vertices) + T[..., 3]
