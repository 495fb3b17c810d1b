"""Linear blend skinning (``warpshape.datasets.lbs``): its properties, and that the quadruped and the
SMAL model, which both pose through it, give the results of the chains each had before, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from warpshape.datasets import quadruped as Q
from warpshape.datasets.lbs import joint_transforms, linear_blend_skinning, rodrigues


def _old_quadruped_pose(weights, joints, rest, theta):
    """``Quadruped.pose`` as it was before ``lbs.py`` (blended 3 x 4 transforms)."""
    R = rodrigues(np.asarray(theta, dtype=np.float64).reshape(len(joints), Q.NUM_JOINTS, 3))
    G_R = np.empty_like(R)
    G_t = np.empty_like(joints)
    G_R[:, 0], G_t[:, 0] = R[:, 0], joints[:, 0]
    for j in range(1, Q.NUM_JOINTS):
        p = Q.PARENTS[j]
        G_R[:, j] = G_R[:, p] @ R[:, j]
        G_t[:, j] = G_t[:, p] + np.einsum("mab,mb->ma", G_R[:, p], joints[:, j] - joints[:, p])
    A = np.concatenate([G_R, (G_t - np.einsum("mjab,mjb->mja", G_R, joints))[..., None]], axis=-1)
    T = np.einsum("vj,mjab->mvab", weights, A)
    return np.einsum("mvab,mvb->mva", T[..., :3], rest) + T[..., 3]


def _old_smal_skinning(weights, parents, joints, v, R):
    """The skinning part of ``SMALModel.generate`` as it was before ``lbs.py`` (rotation and
    translation blended separately)."""
    G_R = np.empty_like(R)
    G_t = np.empty_like(joints)
    G_R[:, 0], G_t[:, 0] = R[:, 0], joints[:, 0]
    for j in range(1, len(parents)):
        p = parents[j]
        G_R[:, j] = G_R[:, p] @ R[:, j]
        G_t[:, j] = G_t[:, p] + np.einsum("mab,mb->ma", G_R[:, p], joints[:, j] - joints[:, p])
    A_t = G_t - np.einsum("mjab,mjb->mja", G_R, joints)
    T_R = np.einsum("vj,mjab->mvab", weights, G_R)
    T_t = np.einsum("vj,mja->mva", weights, A_t)
    return np.einsum("mvab,mvb->mva", T_R, v) + T_t


def _rig(seed=0, m=4, v=200):
    """Random joints on the quadruped's tree, random normalised weights, rest vertices, poses."""
    rng = np.random.default_rng(seed)
    j = Q.NUM_JOINTS
    weights = rng.random((v, j)) ** 4
    weights /= weights.sum(axis=1, keepdims=True)
    joints = Q.REST_JOINTS[None] + 0.05 * rng.standard_normal((m, j, 3))
    rest = rng.standard_normal((m, v, 3)) * 0.3
    theta = 0.4 * rng.standard_normal((m, j, 3))
    return weights, joints, rest, theta


@pytest.fixture(scope="module")
def quadruped():
    return Q.Quadruped(500)


def test_identity_pose_gives_the_rest_mesh():
    weights, joints, rest, theta = _rig()
    out = linear_blend_skinning(rest, joints, rodrigues(np.zeros_like(theta)), Q.PARENTS, weights)
    np.testing.assert_allclose(out, rest, atol=1e-14)
    A = joint_transforms(rodrigues(np.zeros_like(theta)), joints, Q.PARENTS)
    np.testing.assert_allclose(A[..., :3], np.broadcast_to(np.eye(3), A[..., :3].shape), atol=1e-15)
    np.testing.assert_allclose(A[..., 3], 0.0, atol=1e-15)


def test_root_rotation_rotates_everything_about_the_root():
    weights, joints, rest, _ = _rig(1)
    theta = np.zeros((len(joints), Q.NUM_JOINTS, 3))
    theta[:, 0] = [0.3, -1.1, 0.7]
    R0 = rodrigues(theta[:, 0])  # (M, 3, 3)
    out = linear_blend_skinning(rest, joints, rodrigues(theta), Q.PARENTS, weights)
    root = joints[:, :1]
    expect = np.einsum("mab,mvb->mva", R0, rest - root) + root
    np.testing.assert_allclose(out, expect, atol=1e-12)


def test_a_leaf_joint_moves_only_what_it_weighs():
    weights, joints, rest, _ = _rig(2)
    leaf = Q.JOINT_NAMES.index("tail5")
    theta = np.zeros((len(joints), Q.NUM_JOINTS, 3))
    theta[:, leaf] = [0.0, 0.0, 0.9]
    weights = weights.copy()
    weights[:100, leaf] = 0.0
    weights /= weights.sum(axis=1, keepdims=True)
    out = linear_blend_skinning(rest, joints, rodrigues(theta), Q.PARENTS, weights)
    np.testing.assert_allclose(out[:, :100], rest[:, :100], atol=1e-14)
    assert np.abs(out[:, 100:] - rest[:, 100:]).max() > 1e-3


def test_rodrigues_is_a_rotation():
    R = rodrigues(np.random.default_rng(3).standard_normal((50, 3)) * 2)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(rodrigues(np.array([0.0, 0.0, np.pi / 2])) @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-15)


def test_both_callers_give_their_old_results_bit_for_bit(quadruped):
    weights, joints, rest, theta = _rig(4)
    # the SMAL path and the quadruped path on the same inputs: one function now, the same numbers
    smal = _old_smal_skinning(weights, Q.PARENTS, joints, rest, rodrigues(theta))
    quad = _old_quadruped_pose(weights, joints, rest, theta)
    new = linear_blend_skinning(rest, joints, rodrigues(theta), Q.PARENTS, weights)
    np.testing.assert_array_equal(new, quad)
    np.testing.assert_array_equal(new, smal)
    # the quadruped itself
    rng = np.random.default_rng(5)
    beta, _ = Q.Quadruped.sample_shapes(3, rng)
    theta = Q.Quadruped.sample_poses(3, rng)
    shaped_joints, shaped_rest = quadruped.shape(beta)
    np.testing.assert_array_equal(quadruped.pose(shaped_joints, shaped_rest, theta),
                                  _old_quadruped_pose(quadruped.weights, shaped_joints, shaped_rest, theta))


def test_smal_model_poses_through_the_shared_chain(tmp_path):
    """A SMAL-format pickle of a made-up model: ``SMALModel.generate`` equals the old chain."""
    import pickle

    from warpshape.datasets.smal_model import SMALModel

    weights, joints, rest, theta = _rig(6, m=3, v=120)
    j = Q.NUM_JOINTS
    rng = np.random.default_rng(7)
    v_template = rest[0]
    shapedirs = 0.01 * rng.standard_normal((len(v_template), 3, 4))
    J_regressor = rng.random((j, len(v_template)))
    J_regressor /= J_regressor.sum(axis=1, keepdims=True)
    posedirs = 1e-3 * rng.standard_normal((len(v_template), 3, 9 * (j - 1)))
    kintree = np.stack([np.where(Q.PARENTS < 0, 2**32 - 1, Q.PARENTS), np.arange(j)])
    path = tmp_path / "smal_like.pkl"
    with open(path, "wb") as fh:
        pickle.dump(dict(v_template=v_template, f=np.array([[0, 1, 2]]), weights=weights, kintree_table=kintree,
                         J_regressor=J_regressor, shapedirs=shapedirs, posedirs=posedirs), fh, protocol=2)
    model = SMALModel(path)
    betas = rng.standard_normal((3, 4))
    pose = theta.reshape(3, -1)
    # the old generate, step by step
    R = rodrigues(pose.reshape(3, j, 3))
    v = v_template + np.einsum("vkb,mb->mvk", shapedirs, betas)
    J = np.einsum("jv,mvk->mjk", J_regressor, v)
    v = v + np.einsum("vkp,mp->mvk", posedirs, (R[:, 1:] - np.eye(3)).reshape(3, -1))
    old = _old_smal_skinning(weights, model.parents, J, v, R)
    old = (old - old.mean(axis=1, keepdims=True)).astype(np.float32)
    np.testing.assert_array_equal(model.generate(betas, pose), old)
