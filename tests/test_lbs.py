"""Linear blend skinning (``warpshape.datasets.lbs``): its properties, and that the quadruped and the
SMAL model, which both pose through it, give the meshes of smplx's LBS (the field's reference
implementation, written apart from warpshape: ``tests/reference_models.py``)."""

from __future__ import annotations

import numpy as np
import pytest
from reference_models import smplx_body, smplx_skinning
from scipy.spatial.transform import Rotation

from warpshape.datasets import quadruped as Q
from warpshape.datasets.lbs import joint_transforms, linear_blend_skinning, rodrigues


def _rotations(theta):
    """``(M, J, 3)`` axis-angle -> ``(M, J, 3, 3)`` by SciPy, not by the ``rodrigues`` under test."""
    theta = np.asarray(theta, dtype=np.float64)
    return Rotation.from_rotvec(theta.reshape(-1, 3)).as_matrix().reshape(theta.shape + (3,))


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


def test_both_callers_pose_as_the_reference_lbs(quadruped):
    weights, joints, rest, theta = _rig(4)
    reference = smplx_skinning(rest, joints, _rotations(theta), Q.PARENTS, weights)
    np.testing.assert_allclose(linear_blend_skinning(rest, joints, rodrigues(theta), Q.PARENTS, weights),
                               reference, rtol=0, atol=1e-12)
    # the quadruped itself, and through the shared function (the SMAL path's), bit for bit
    rng = np.random.default_rng(5)
    beta, _ = Q.Quadruped.sample_shapes(3, rng)
    theta = Q.Quadruped.sample_poses(3, rng)
    shaped_joints, shaped_rest = quadruped.shape(beta)
    posed = quadruped.pose(shaped_joints, shaped_rest, theta)
    np.testing.assert_allclose(posed, smplx_skinning(shaped_rest, shaped_joints,
                                                     _rotations(np.reshape(theta, (3, Q.NUM_JOINTS, 3))),
                                                     Q.PARENTS, quadruped.weights), rtol=0, atol=1e-12)
    R = rodrigues(np.asarray(theta, dtype=np.float64).reshape(3, Q.NUM_JOINTS, 3))
    np.testing.assert_array_equal(posed, linear_blend_skinning(shaped_rest, shaped_joints, R, Q.PARENTS,
                                                               quadruped.weights))


def test_smal_model_poses_through_the_shared_chain(tmp_path):
    """A SMAL-format pickle of a made-up model: ``SMALModel`` poses it as smplx's ``lbs`` does."""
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
    arrays = dict(v_template=v_template, f=np.array([[0, 1, 2]]), weights=weights, kintree_table=kintree,
                  J_regressor=J_regressor, shapedirs=shapedirs, posedirs=posedirs)
    path = tmp_path / "smal_like.pkl"
    with open(path, "wb") as fh:
        pickle.dump(arrays, fh, protocol=2)
    model = SMALModel(path)
    np.testing.assert_array_equal(model.parents[1:], Q.PARENTS[1:])  # the kinematic tree read from the file
    betas = rng.standard_normal((3, 4))
    pose = theta.reshape(3, -1)
    reference = smplx_body(arrays, Q.PARENTS, betas, pose)
    np.testing.assert_allclose(model.pose(betas, pose), reference, rtol=0, atol=1e-12)
    # generate: the same meshes, centred, in float32 (within float32's rounding of them)
    centred = reference - reference.mean(axis=1, keepdims=True)
    out = model.generate(betas, pose)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, centred, rtol=0, atol=4 * np.finfo(np.float32).eps * np.abs(centred).max())
