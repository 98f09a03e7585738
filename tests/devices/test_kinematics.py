"""iiwa kinematics: DH forward kinematics against hand-checked poses, the Jacobian against
finite differences, and inverse kinematics round trips on random reachable poses."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from devices.fri.kinematics import (
    HOME,
    IIWA7,
    IIWA14,
    IiwaKinematics,
    get_model,
    rotation_error,
)

K14 = IiwaKinematics("iiwa14")
K14_TOOL = IiwaKinematics("iiwa14", tool=(0.01, -0.02, 0.15))
LIM = [float(x) for x in IIWA14.q_max]


def joints() -> st.SearchStrategy:
    """In-limit joints, limits included (hypothesis likes the edges: that is the point)."""
    return st.tuples(*(st.floats(-m, m, allow_nan=False) for m in LIM)).map(np.array)


def angle(R1: np.ndarray, R2: np.ndarray) -> float:
    return float(np.linalg.norm(rotation_error(R1, R2)))


# ------------------------------------------------------------------ forward kinematics


@pytest.mark.parametrize("model,height", [("iiwa14", 1.306), ("iiwa7", 1.266)])
def test_zero_pose_is_the_upright_candle(model, height):
    p, R = IiwaKinematics(model).fk(np.zeros(7))
    np.testing.assert_allclose(p, (0.0, 0.0, height), atol=1e-12)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    p, _ = IiwaKinematics(model, tool=(0.0, 0.0, 0.1)).fk(np.zeros(7))
    np.testing.assert_allclose(p, (0.0, 0.0, height + 0.1), atol=1e-12)


def test_joint_axes_match_the_hardware_directions():
    # A1 +z, A2 +y, A3 +z, A4 -y, A5 +z, A6 +y, A7 +z at the zero pose (KUKA's convention)
    J = K14.jacobian(np.zeros(7))
    expected = np.array(
        [[0, 0, 1], [0, 1, 0], [0, 0, 1], [0, -1, 0], [0, 0, 1], [0, 1, 0], [0, 0, 1]], dtype=float
    )
    np.testing.assert_allclose(J[3:].T, expected, atol=1e-12)


def test_hand_checked_poses():
    d = IIWA14.d
    q = np.zeros(7)
    q[1] = math.pi / 2  # A2 +90 deg about +y: the arm lies along +x at shoulder height
    np.testing.assert_allclose(K14.position(q), (d[2] + d[4] + d[6], 0.0, d[0]), atol=1e-12)
    q = np.zeros(7)
    q[3] = math.pi / 2  # A4 +90 deg about -y: the forearm points along -x
    np.testing.assert_allclose(K14.position(q), (-(d[4] + d[6]), 0.0, d[0] + d[2]), atol=1e-12)
    q = np.zeros(7)
    q[0], q[1] = math.pi / 2, math.pi / 2  # and A1 turns that towards +y
    np.testing.assert_allclose(K14.position(q), (0.0, d[2] + d[4] + d[6], d[0]), atol=1e-12)


def test_documented_limits():
    assert IIWA14.q_limit_deg == IIWA7.q_limit_deg == (170, 120, 170, 120, 170, 120, 175)
    assert IIWA14.qd_limit_deg_s == (85, 85, 100, 75, 130, 135, 135)
    assert IIWA7.qd_limit_deg_s == (98, 98, 100, 130, 140, 180, 180)
    assert IIWA7.d == (0.340, 0.0, 0.400, 0.0, 0.400, 0.0, 0.126)
    with pytest.raises(ValueError, match="unknown iiwa model"):
        get_model("iiwa42")


@pytest.mark.parametrize("kin", [K14, K14_TOOL, IiwaKinematics("iiwa7")])
def test_jacobian_matches_finite_differences(kin):
    rng = np.random.default_rng(4)
    for _ in range(20):
        q = rng.uniform(kin.q_min, kin.q_max)
        p, R, J = kin.fk_jacobian(q)
        h = 1e-7
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = h
            p2, R2 = kin.fk(q + dq)
            np.testing.assert_allclose((p2 - p) / h, J[:3, i], atol=1e-6)
            np.testing.assert_allclose(rotation_error(R2, R) / h, J[3:, i], atol=1e-6)


def test_rotation_error_is_a_proper_logarithm():
    for axis in (
        np.array([1.0, 0, 0]),
        np.array([0, 1.0, 1.0]) / math.sqrt(2),
        np.array([1.0, -2.0, 0.5]) / math.sqrt(5.25),
    ):
        for theta in (1e-9, 0.3, 2.0, math.pi - 1e-9, math.pi):
            K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            R = np.eye(3) + math.sin(theta) * K + (1 - math.cos(theta)) * K @ K
            e = rotation_error(R, np.eye(3))
            assert abs(np.linalg.norm(e) - theta) < 1e-7
            if theta < math.pi - 1e-6:
                np.testing.assert_allclose(e, axis * theta, atol=1e-7)
            else:  # at 180 deg the sign of the axis is arbitrary
                assert abs(abs(e @ axis) - theta) < 1e-6


# ------------------------------------------------------------------ inverse kinematics


@settings(max_examples=300, deadline=None)
@given(q_true=joints())
def test_ik_full_pose_round_trip(q_true):
    """FK of random in-limit joints is a reachable pose; the IK from HOME must find joints
    within the limits that reproduce it."""
    p, R = K14_TOOL.fk(q_true)
    r = K14_TOOL.ik(p, HOME, R)
    assert K14_TOOL.within_limits(r.q)
    p2, R2 = K14_TOOL.fk(r.q)
    assert np.linalg.norm(p2 - p) < 1e-6
    assert angle(R2, R) < 1e-6
    # `converged` means 1e-9 m / 1e-9 rad; at the stretched, wrist-aligned singularity the
    # attainable accuracy is a few 1e-9 (float conditioning), still far inside 1e-6
    assert r.converged or (r.position_error < 1e-8 and r.orientation_error < 1e-8), r


@settings(max_examples=200, deadline=None)
@given(q_true=joints())
def test_ik_position_only_round_trip(q_true):
    p = K14.position(q_true)
    r = K14.ik(p, HOME)
    assert K14.within_limits(r.q)
    assert np.linalg.norm(K14.position(r.q) - p) < 1e-6
    assert r.converged or r.position_error < 1e-8, r


def test_ik_iiwa7_and_accuracy():
    kin = IiwaKinematics("iiwa7", tool=(0.0, 0.0, 0.05))
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(100):
        q = rng.uniform(kin.q_min, kin.q_max)
        p, R = kin.fk(q)
        r = kin.ik(p, HOME, R)
        assert r.converged and kin.within_limits(r.q)
        worst = max(worst, float(np.linalg.norm(kin.position(r.q) - p)))
    assert worst < 1e-9


def test_ik_small_step_stays_near_the_start():
    """The driver's per-period use: no restarts, minimum joint motion (no elbow flip)."""
    p, R = K14.fk(HOME)
    r = K14.ik(p + np.array([0.001, -0.002, 0.001]), HOME, R, max_iter=5, restarts=0)
    assert r.converged and r.attempts == 1
    assert np.max(np.abs(r.q - HOME)) < 0.02


def test_ik_unreachable_target_returns_in_limit_joints():
    r = K14.ik((2.0, 0.0, 0.3), HOME)
    assert not r.converged
    assert K14.within_limits(r.q) and np.all(np.isfinite(r.q))
    assert r.position_error > 0.5


def test_ik_respects_narrow_limits():
    lo, hi = HOME - math.radians(10), HOME + math.radians(10)
    kin = IiwaKinematics("iiwa14", q_min=lo, q_max=hi)
    p, R = kin.fk(HOME)
    r = kin.ik(p + np.array([0.3, 0.3, -0.2]), HOME, R, restarts=2)
    assert kin.within_limits(r.q)
    assert np.any(np.isclose(r.q, lo) | np.isclose(r.q, hi))


def test_global_ik_finds_poses_reachable_only_at_a_limit():
    # planar arm with A2 and A4 on their limits: the in-limit solution is isolated
    q = np.array([0.0, LIM[1], 0.0, -LIM[3], 0.0, LIM[5], LIM[6]])
    p, R = K14.fk(q)
    q_g = K14.global_ik(p, R, HOME)
    assert q_g is not None and K14.within_limits(q_g)
    p2, R2 = K14.fk(q_g)
    assert np.linalg.norm(p2 - p) < 1e-6 and angle(R2, R) < 1e-6
    assert K14.global_ik((3.0, 0.0, 0.0), np.eye(3)) is None


@pytest.mark.parametrize("full_pose", [False, True])
def test_ik_near_the_outer_workspace_boundary(full_pose):
    """Targets a few micrometres inside full reach, where the local solver alone crawls
    (found by hypothesis); the closed-form starts fix them."""
    for q2 in (0.0059, 0.0078, 1e-4):
        q = np.array([-1.0, q2, -1.0, q2, 0.0, q2, 0.0])
        p, R = K14.fk(q)
        r = K14.ik(p, HOME, R if full_pose else None)
        assert r.converged and K14.within_limits(r.q)
        assert np.linalg.norm(K14.position(r.q) - p) < 1e-8
