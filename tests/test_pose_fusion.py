"""The per-UGV EKF over (x, y, yaw) in map and the keyframe pose graph (pipeline/pose_fusion.py)."""

import math

import numpy as np
import pytest

from pipeline.pose_fusion import FusionParams, PoseEKF, PoseFix, between, compose, correct_trajectory

P = FusionParams()


def _fix(t, x, y, yaw, sigma_m=0.01, sigma_deg=0.5):
    return PoseFix(t, x, y, yaw, np.diag([sigma_m ** 2, sigma_m ** 2, math.radians(sigma_deg) ** 2]))


def _drive(ekf, t0, steps, delta, dt=0.2):
    for i in range(steps):
        ekf.predict(t0 + (i + 1) * dt, delta)
    return t0 + steps * dt


def test_covariance_grows_with_motion_and_shrinks_at_a_fix():
    ekf = PoseEKF(0.0, np.zeros(3), params=P)
    start = np.trace(ekf.covariance[:2, :2])
    ekf.predict(0.2, (0.0, 0.0, 0.0))
    assert np.allclose(ekf.covariance, np.diag([P.initial_sigma_m ** 2] * 2 + [math.radians(P.initial_sigma_deg) ** 2]))
    t = _drive(ekf, 0.2, 20, (0.05, 0.0, 0.0))  # 1 m straight
    straight = ekf.covariance
    assert np.trace(straight[:2, :2]) > start + 0.9 * P.alpha3 * 2  # about alpha3 per metre and axis
    assert straight[2, 2] > math.radians(P.initial_sigma_deg) ** 2
    t = _drive(ekf, t, 10, (0.0, 0.0, 0.3))  # turning on the spot adds heading variance
    assert ekf.covariance[2, 2] > straight[2, 2] + 0.9 * P.alpha1 * 3.0
    b = ekf.belief()
    assert b.fixes == 0 and b.last_fix_s is None and b.driven_since_fix_m == pytest.approx(1.0)
    before = ekf.covariance
    assert ekf.update(_fix(t, b.x + 0.01, b.y, b.yaw)) == ""
    after = ekf.covariance
    assert np.all(np.linalg.eigvalsh(before - after) > 0)  # smaller in every direction
    assert np.trace(after[:2, :2]) < 2 * 0.01 ** 2
    b = ekf.belief()
    assert b.fixes == 1 and b.last_fix_s == t and b.driven_since_fix_m == 0.0


def test_an_outlier_fix_is_rejected_with_its_reason_and_changes_nothing():
    ekf = PoseEKF(0.0, np.zeros(3), params=P)
    t = _drive(ekf, 0.0, 10, (0.05, 0.0, 0.0))
    mean, cov = ekf.mean, ekf.covariance
    reason = ekf.update(_fix(t, 0.5 + 1.0, 0.0, 0.0))  # a metre off after half a metre driven
    assert reason.startswith("outlier: Mahalanobis^2") and "1.000 m" in reason
    assert np.array_equal(ekf.mean, mean) and np.array_equal(ekf.covariance, cov) and ekf.fixes == 0
    # the heading is wrapped: -pi and +pi are the same heading, not an outlier
    ekf = PoseEKF(0.0, np.array([0.0, 0.0, math.pi - 0.001]), params=P)
    assert ekf.update(_fix(0.0, 0.0, 0.0, -math.pi + 0.001)) == ""
    assert abs(math.remainder(ekf.mean[2] - math.pi, math.tau)) < 0.002


def test_a_fix_stamped_in_the_past_goes_back_and_re_applies_the_motion_after_it():
    delta = (0.05, 0.0, 0.02)
    late, now = PoseEKF(0.0, np.zeros(3), params=P), PoseEKF(0.0, np.zeros(3), params=P)
    t = _drive(late, 0.0, 10, delta)
    _drive(now, 0.0, 10, delta)
    truth = late.mean + np.array([0.03, -0.02, 0.01])  # what the robot's pose was at t
    assert now.update(_fix(t, *truth)) == ""  # fused at its own time ...
    t_end = _drive(now, t, 15, delta)
    _drive(late, t, 15, delta)
    assert late.update(_fix(t + 1e-4, *truth)) == ""  # ... or 3 s late, captured at t
    assert np.allclose(late.mean, now.mean, atol=1e-9) and np.allclose(late.covariance, now.covariance, atol=1e-12)
    assert late.belief().driven_since_fix_m == pytest.approx(15 * math.hypot(*delta[:2]))
    # older than the history kept: refused, said why
    short = PoseEKF(0.0, np.zeros(3), params=FusionParams(history_length=5))
    _drive(short, 0.0, 20, delta)
    assert "before the oldest state kept" in short.update(_fix(1.0, 0.0, 0.0, 0.0))
    assert t_end > t


def test_a_bad_fix_is_refused_naming_what_is_wrong():
    with pytest.raises(ValueError, match="positive definite"):
        PoseFix(0.0, 0.0, 0.0, 0.0, np.diag([1e-4, 1e-4, 0.0]))
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        PoseFix(0.0, 0.0, 0.0, 0.0, np.eye(2))
    with pytest.raises(ValueError, match="PoseFix.x"):
        PoseFix(0.0, math.nan, 0.0, 0.0, np.eye(3))


def test_the_pose_graph_bends_a_drifting_trajectory_onto_the_fix_in_proportion():
    n, step, drift = 21, 0.3, math.radians(0.5)  # 6 m, a heading bias of 0.5 deg per keyframe
    truth = np.array([[i * step, 0.0, 0.0] for i in range(n)])
    odom = [truth[0]]
    for i in range(n - 1):
        odom.append(compose(odom[-1], (step, 0.0, drift)))
    odom = np.array(odom)
    k = n - 1
    corrected = correct_trajectory(odom, k, _fix(0.0, *truth[k]), params=P)
    assert np.array_equal(corrected[0], odom[0])  # the anchor holds
    err_before = np.hypot(*(odom[:, :2] - truth[:, :2]).T)
    err_after = np.hypot(*(corrected[:, :2] - truth[:, :2]).T)
    assert err_before[k] > 0.4 and err_after[k] < 0.02
    assert np.all(err_after[2:] < 0.25 * err_before[2:])  # every keyframe closer to the truth (node 1 was right)
    # the correction grows along the trajectory: no jump at the fix, the whole path bends
    moved = np.hypot(*(corrected[:, :2] - odom[:, :2]).T)
    assert np.all(np.diff(moved) > 0)
    assert 0.1 * moved[k] < moved[k // 2] < 0.6 * moved[k]
    # its relative motion stays close to the odometry's (the map's shape is kept)
    steps = np.array([np.hypot(*between(corrected[i], corrected[i + 1])[:2]) for i in range(n - 1)])
    assert np.allclose(steps, step, atol=0.01)
    # keyframes after the fix follow it by their odometry
    tail = correct_trajectory(odom, k // 2, _fix(0.0, *truth[k // 2]), params=P)
    assert np.allclose(between(tail[k // 2], tail[k]), between(odom[k // 2], odom[k]), atol=1e-3)


def test_a_long_trajectory_is_solved_on_a_bounded_graph_and_the_rest_bent_with_it():
    n, step, drift = 61, 0.3, math.radians(0.3)
    odom = [np.zeros(3)]
    for i in range(n - 1):
        odom.append(compose(odom[-1], (step, 0.0, drift)))
    odom = np.array(odom)
    fix = _fix(0.0, step * (n - 1), 0.0, 0.0)
    full = correct_trajectory(odom, n - 1, fix, params=P)
    capped = correct_trajectory(odom, n - 1, fix, params=FusionParams(graph_nodes_max=8))
    assert np.abs(capped[:, :2] - full[:, :2]).max() < 0.02 and np.abs(capped[:, 2] - full[:, 2]).max() < 0.01
    assert np.abs(capped[-1] - fix.xyt).max() < 0.01
