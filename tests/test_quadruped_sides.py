"""The quadruped's ``_l`` / ``_r`` labels name the animal's own sides: in its right-handed frame
(``+x`` forward, ``+y`` up) the animal's right is ``forward x up = +z``."""

from __future__ import annotations

import numpy as np
import pytest

from warpshape.datasets import quadruped as Q


def _joint(name: str) -> np.ndarray:
    return Q.REST_JOINTS[Q.JOINT_NAMES.index(name)]


def test_the_right_side_is_where_forward_cross_up_points_on_the_skeleton():
    # The animal's own axes, read from its skeleton rather than assumed: forward from the pelvis to the
    # head, up from the paws to the spine. Its right is forward x up in a right-handed frame.
    paws = np.stack([_joint(f"{leg}_{s}") for leg in ("f_paw", "h_foot") for s in "lr"])
    forward = _joint("head") - _joint("root")
    up = _joint("spine2") - paws.mean(0)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    assert right @ [0.0, 0.0, 1.0] > 0.9  # the module's documented frame: right is +z
    middle = _joint("root")
    for name in Q.JOINT_NAMES:
        side = (_joint(name) - middle) @ right
        if name.endswith("_r"):
            assert side > 0.02, (name, side)
        elif name.endswith("_l"):
            assert side < -0.02, (name, side)
        else:
            assert abs(side) < 1e-12, (name, side)  # the midline


def test_left_and_right_joints_and_sites_lie_on_their_sides():
    sided = [(name, pos[2]) for name, _, pos, *_ in Q.JOINTS if name.endswith(("_l", "_r"))]
    sided += [(joint, pos[2]) for joint, pos, *_ in Q.SITES if joint.endswith(("_l", "_r"))]
    assert len(sided) == 2 + 16 + 2 + 4  # ears, four legs of four joints, ear tips, toes
    for name, z in sided:
        assert (z > 0) == name.endswith("_r") and z != 0, (name, z)
    for name in Q.JOINT_NAMES:  # each left joint has its mirror image on the right
        if name.endswith("_l"):
            l, r = Q.JOINT_NAMES.index(name), Q.JOINT_NAMES.index(name[:-2] + "_r")
            np.testing.assert_array_equal(Q.REST_JOINTS[l] * [1, 1, -1], Q.REST_JOINTS[r])
            assert Q.PARENTS[l] == Q.PARENTS[r] or Q.JOINT_NAMES[Q.PARENTS[l]].endswith("_l")


def test_the_joint_order_that_pose_parameters_and_caches_rely_on():
    # A pose is (J, 3) angles in joint order and cached datasets store poses: the legs' order (front
    # right, front left, hind right, hind left) and the ears' must not move.
    z = Q.REST_JOINTS[:, 2]
    np.testing.assert_array_equal(z[[8, 9]], [0.045, -0.045])
    np.testing.assert_array_equal(z[15:31], np.repeat([0.085, -0.085, 0.085, -0.085], 4))
    assert Q.JOINT_NAMES[8] == "ear_r" and Q.JOINT_NAMES[15] == "f_shoulder_r" and Q.JOINT_NAMES[27] == "h_hip_l"


@pytest.mark.parametrize("joint", ["f_shoulder_r", "h_hip_l"])
def test_bending_one_leg_moves_that_side_of_the_surface_only(joint):
    """The labels, the skinning weights and the posing agree: swinging one leg moves the legs on that
    side of the animal (its own) and leaves the other side's legs nearly where they were."""
    model = Q.Quadruped(500)
    joints, rest = model.shape(np.zeros((1, len(Q.SHAPE_PARAMS))))
    theta = np.zeros((1, Q.NUM_JOINTS, 3))
    theta[0, Q.JOINT_NAMES.index(joint), 2] = 0.6  # about +z: the leg swings forward
    moved = np.linalg.norm(model.pose(joints, rest, theta) - model.pose(joints, rest, np.zeros_like(theta)), axis=-1)[0]
    z, legs = rest[0, :, 2], rest[0, :, 1] < 0.3  # below the body: the four legs
    right = joint.endswith("_r")
    mine, other = legs & ((z > 0) == right), legs & ((z > 0) != right)
    assert moved[mine].max() > 0.1  # the paw swings by tens of centimetres
    # The other side's legs only follow the torso's skin, which the bone heat spreads a little.
    assert moved[other].max() < 0.05 * moved[mine].max(), (moved[other].max(), moved[mine].max())
