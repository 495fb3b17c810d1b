"""Linear blend skinning along a kinematic tree: the one implementation every model poses through (the
quadruped, SMAL, SMPL, SMPL+H, SMPL-X, MANO), on NumPy arrays or on torch tensors on any device.

With per-joint rotations ``R_j`` (in the rest frame), rest joint positions ``J_j`` and parents ``p(j)``
listed before their children, the chain composes each joint's global transform from its parent's:

    G_R_0 = R_0,                 G_t_0 = J_0
    G_R_j = G_R_p(j) R_j,         G_t_j = G_t_p(j) + G_R_p(j) (J_j - J_p(j))

and joint ``j`` moves a rest point ``x`` to ``A_j(x) = G_R_j (x - J_j) + G_t_j``. A vertex blends the
joints' transforms with its skinning weights ``w_vj`` (rows summing to 1) before applying them:
``x'_v = (sum_j w_vj A_j)(x_v)``. Vectorised over ``M`` meshes.

Every function takes either NumPy arrays (computed in their dtype, float64 for the datasets made with
NumPy) or torch tensors (computed on their device and in their dtype, so a training batch is posed where
the model trains); the result is of the same kind. The NumPy path runs exactly the operations it always
ran, so the meshes of the array-backed datasets stay bit for bit what they were.
"""

from __future__ import annotations

import sys

import numpy as np


def _is_torch(x) -> bool:
    torch = sys.modules.get("torch")  # a NumPy caller never needs torch imported
    return torch is not None and isinstance(x, torch.Tensor)


def _eye3(like):
    if _is_torch(like):
        import torch

        return torch.eye(3, dtype=like.dtype, device=like.device)
    return np.eye(3)


def rodrigues(aa):
    """Axis-angle ``(..., 3)`` (radians) -> rotation matrices ``(..., 3, 3)``, NumPy float64 or a
    tensor of ``aa``'s dtype and device."""
    if _is_torch(aa):
        import torch

        angle = torch.linalg.vector_norm(aa, dim=-1, keepdim=True)
        axis = aa / angle.clamp_min(1e-12)
        stack, zeros, s, c = torch.stack, torch.zeros_like, torch.sin(angle)[..., None], torch.cos(angle)[..., None]
    else:
        angle = np.linalg.norm(aa, axis=-1, keepdims=True)
        axis = aa / np.maximum(angle, 1e-12)
        stack, zeros, s, c = np.stack, np.zeros_like, np.sin(angle)[..., None], np.cos(angle)[..., None]
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = zeros(x)
    K = stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(aa.shape[:-1] + (3, 3))
    return _eye3(aa) + s * K + (1.0 - c) * (K @ K)


def joint_transforms(rotations, joints, parents):
    """Each joint's skinning transform ``A_j = [G_R_j | G_t_j - G_R_j J_j]`` along the kinematic tree.

    Args:
        rotations: ``(M, J, 3, 3)`` per-joint rotations in the rest frame.
        joints: ``(M, J, 3)`` rest joint positions.
        parents: ``(J,)`` parent index per joint, ``-1`` (or anything) for the root at 0; every
            parent comes before its children.

    Returns:
        ``(M, J, 3, 4)``: rotation and translation of the rest-to-posed map of each joint (NumPy or
        torch, as the inputs).
    """
    if _is_torch(rotations):
        import torch

        G_R, G_t = [rotations[:, 0]], [joints[:, 0]]
        for j in range(1, joints.shape[1]):
            p = int(parents[j])
            G_R.append(G_R[p] @ rotations[:, j])
            G_t.append(G_t[p] + (G_R[p] @ (joints[:, j] - joints[:, p])[..., None])[..., 0])
        G_R, G_t = torch.stack(G_R, 1), torch.stack(G_t, 1)
        return torch.cat([G_R, (G_t - (G_R @ joints[..., None])[..., 0])[..., None]], dim=-1)
    G_R = np.empty_like(rotations)
    G_t = np.empty_like(joints)
    G_R[:, 0], G_t[:, 0] = rotations[:, 0], joints[:, 0]
    for j in range(1, joints.shape[1]):
        p = parents[j]
        G_R[:, j] = G_R[:, p] @ rotations[:, j]
        G_t[:, j] = G_t[:, p] + np.einsum("mab,mb->ma", G_R[:, p], joints[:, j] - joints[:, p])
    return np.concatenate([G_R, (G_t - np.einsum("mjab,mjb->mja", G_R, joints))[..., None]], axis=-1)


def linear_blend_skinning(vertices, joints, rotations, parents, weights):
    """Pose rest meshes by linear blend skinning.

    Args:
        vertices: ``(M, V, 3)`` rest vertices (any corrective blend shapes already added).
        joints: ``(M, J, 3)`` rest joint positions.
        rotations: ``(M, J, 3, 3)`` per-joint rotations in the rest frame (e.g. :func:`rodrigues`).
        parents: ``(J,)`` parent index per joint, parents before children.
        weights: ``(V, J)`` skinning weights, rows summing to 1.

    Returns:
        ``(M, V, 3)`` posed vertices, not centred (NumPy or torch, as the inputs).
    """
    A = joint_transforms(rotations, joints, parents)  # (M, J, 3, 4)
    if _is_torch(vertices):
        m, j = A.shape[:2]
        T = (weights @ A.reshape(m, j, 12)).reshape(m, -1, 3, 4)  # (M, V, 3, 4): one matmul per mesh
        out = T[..., 3] + T[..., 0] * vertices[..., :1]  # column by column: no (M, V, 3, 3) temporary
        out = out + T[..., 1] * vertices[..., 1:2]
        return out + T[..., 2] * vertices[..., 2:3]
    T = np.einsum("vj,mjab->mvab", weights, A)  # (M, V, 3, 4) blended per vertex
    return np.einsum("mvab,mvb->mva", T[..., :3], vertices) + T[..., 3]


def blend_and_skin(v_template, shapedirs, posedirs, J_regressor, weights, parents, betas, pose):
    """An SMPL-family model's posed vertices: shape blend shapes, joints regressed from the shaped rest
    mesh, pose-corrective blend shapes on ``(R_j - I)`` of the non-root joints, then skinning.

    Args:
        v_template: ``(V, 3)`` rest template.
        shapedirs: ``(V, 3, B)`` shape blend shapes; ``betas`` use the first ``B'`` of them.
        posedirs: ``(V, 3, 9 (J - 1))`` pose correctives, or ``None``.
        J_regressor: ``(J, V)`` joint regressor.
        weights: ``(V, J)`` skinning weights.
        parents: ``(J,)`` parents, before their children.
        betas: ``(M, B')`` shape coefficients, ``B' <= B``.
        pose: ``(M, 3 J)`` axis-angle per joint (radians), the root's first.

    Returns:
        ``(M, V, 3)`` posed vertices in the model's units (metres for the SMPL family), not centred;
        NumPy or torch, as the inputs (all of one kind, one dtype and one device).
    """
    m = betas.shape[0]
    R = rodrigues(pose.reshape(m, len(parents), 3))  # (M, J, 3, 3)
    einsum = _einsum(betas)
    v = v_template + einsum("vkb,mb->mvk", shapedirs[:, :, : betas.shape[1]], betas)
    joints = einsum("jv,mvk->mjk", J_regressor, v)
    if posedirs is not None:
        feature = (R[:, 1:] - _eye3(R)).reshape(m, -1)
        v = v + einsum("vkp,mp->mvk", posedirs, feature)
    return linear_blend_skinning(v, joints, R, parents, weights)


def _einsum(like):
    if _is_torch(like):
        import torch

        return torch.einsum
    return np.einsum
