"""pipeline/frames.py: a pose between two stamps, as tf2 looks one up."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.frames import PoseBuffer, interpolate_pose, pose2d, transform, yaw_of


def test_a_pose_between_two_stamps_is_linear_in_translation_and_slerped_in_rotation():
    T0, T1 = pose2d(0.0, 0.0, math.radians(170.0)), pose2d(1.0, -2.0, math.radians(-170.0))
    T = interpolate_pose(10.0, T0, 10.2, T1, 10.05)
    assert np.allclose(T[:3, 3], [0.25, -0.5, 0.0])
    # the short way round through 180 deg, a quarter of the 20 deg turn
    assert math.degrees(yaw_of(T)) == pytest.approx(175.0, abs=1e-9)
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))


def test_the_ends_give_the_poses_themselves_and_equal_stamps_the_newer():
    T0, T1 = pose2d(1.0, 2.0, 0.3), pose2d(1.5, 2.0, 0.6)
    assert np.array_equal(interpolate_pose(1.0, T0, 2.0, T1, 1.0), T0)
    assert np.array_equal(interpolate_pose(1.0, T0, 2.0, T1, 2.0), T1)
    assert np.array_equal(interpolate_pose(1.0, T0, 1.0, T1, 1.0), T1)


def test_a_3d_rotation_agrees_with_scipys_slerp_and_the_pose_buffer():
    from scipy.spatial.transform import Slerp

    R0, R1 = Rotation.from_euler("xyz", [10, -20, 30], degrees=True), Rotation.from_euler("xyz", [40, 5, -60], degrees=True)
    T0, T1 = transform(R0, [0, 0, 1]), transform(R1, [1, 1, 2])
    for a in (0.1, 0.5, 0.9):
        T = interpolate_pose(0.0, T0, 1.0, T1, a)
        expected = Slerp([0.0, 1.0], Rotation.concatenate([R0, R1]))(a).as_matrix()
        assert np.allclose(T[:3, :3], expected, atol=1e-12)
    buf = PoseBuffer()
    buf.insert(0.0, T0)
    buf.insert(1.0, T1)
    assert np.allclose(buf.at(0.3, max_gap_s=1.0), interpolate_pose(0.0, T0, 1.0, T1, 0.3))
