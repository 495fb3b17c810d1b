"""The quadruped's ``_l`` / ``_r`` labels name the animal's own sides: in its right-handed frame
(``+x`` forward, ``+y`` up) the animal's right is ``forward x up = +z``."""

from __future__ import annotations

import numpy as np

from warpshape.datasets import quadruped as Q


def test_right_is_plus_z_in_the_right_handed_frame():
    forward, up = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    np.testing.assert_array_equal(np.cross(forward, up), [0.0, 0.0, 1.0])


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


def test_relabelling_kept_the_geometry():
    # Rest joints in joint order as they were before the labels were corrected (legs: front +z, front -z,
    # hind +z, hind -z), so caches and pose parameters keep their meaning.
    z = Q.REST_JOINTS[:, 2]
    np.testing.assert_array_equal(z[[8, 9]], [0.045, -0.045])
    np.testing.assert_array_equal(z[15:31], np.repeat([0.085, -0.085, 0.085, -0.085], 4))
    assert Q.JOINT_NAMES[8] == "ear_r" and Q.JOINT_NAMES[15] == "f_shoulder_r" and Q.JOINT_NAMES[27] == "h_hip_l"
    assert abs(Q.REST_JOINTS.sum() - 20.41) < 1e-9
