"""Tests of the SE(3) position loop (eq. 2) and the SO(3) helpers of wire/geometry.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.agent.se3 import (
    FlatReference,
    PositionGains,
    SE3PositionController,
    attitude_error,
    desired_body_rate,
    desired_rotation,
    limit_tilt,
    rate_error,
)
from formflight.wire.geometry import hat, quat_to_rot, rot_to_quat, vee
from formflight.wire.poly import PiecewisePolynomial
from formflight.wire.vehicle import GRAVITY_MPS2, VehicleParams

P = VehicleParams()
M = P.mass_kg


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=float)


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)


def _axis_angle(n: np.ndarray, a: float) -> np.ndarray:
    n = n / np.linalg.norm(n)
    K = hat(n)
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


unit_quats = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 0.1
)


# ----------------------------------------------------------------------------- SO(3) helpers


def test_hat_vee():
    a, b = np.array([1.0, -2.0, 3.0]), np.array([0.5, 4.0, -1.0])
    np.testing.assert_allclose(hat(a) @ b, np.cross(a, b))
    np.testing.assert_allclose(vee(hat(a)), a)
    np.testing.assert_allclose(hat(a) + hat(a).T, 0.0)
    # batched
    V = np.stack([a, b])
    np.testing.assert_allclose(vee(hat(V)), V)


@pytest.mark.parametrize("theta", [0.0, 0.3, 1.0, 2.0, 3.0])
def test_attitude_error_about_x(theta):
    # R_dᵀR − RᵀR_d = Rx(θ) − Rx(−θ) = hat([2 sin θ, 0, 0]); tr = 1 + 2 cos θ, so
    # e_R = 2 sin θ / (2 √(2 + 2 cos θ)) = sin(θ/2) (θ < π).
    e = attitude_error(_rx(theta), np.eye(3))
    np.testing.assert_allclose(e, [math.sin(theta) / math.sqrt(2 + 2 * math.cos(theta)), 0, 0], atol=1e-12)
    np.testing.assert_allclose(e, [math.sin(theta / 2), 0, 0], atol=1e-12)


def test_attitude_error_general_axis_and_frame():
    n = np.array([0.3, -0.5, 0.8])
    n /= np.linalg.norm(n)
    R_d = _axis_angle(np.array([1.0, 2.0, -0.4]), 0.9)
    # error expressed in the body frame: R = R_d Exp(θ n) gives e_R = sin(θ/2) n, whatever R_d is
    R = R_d @ _axis_angle(n, 1.1)
    np.testing.assert_allclose(attitude_error(R, R_d), math.sin(0.55) * n, atol=1e-12)
    np.testing.assert_allclose(attitude_error(R_d, R), -math.sin(0.55) * n, atol=1e-12)
    np.testing.assert_allclose(attitude_error(R_d, R_d), 0.0, atol=1e-15)


def test_rate_error_hand_case():
    # R = Rz(90°), R_d = I, Ω_d = e1: RᵀR_d Ω_d = Rz(−90°) e1 = −e2, so e_Ω = Ω + e2.
    e = rate_error(_rz(math.pi / 2), np.eye(3), np.zeros(3), np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(e, [0.0, 1.0, 0.0], atol=1e-12)
    e = rate_error(_rz(math.pi / 2), np.eye(3), np.array([0.0, -1.0, 0.5]), np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(e, [0.0, 0.0, 0.5], atol=1e-12)


def test_quat_to_rot_known():
    a = 0.7
    q = np.array([math.cos(a / 2), 0, 0, math.sin(a / 2)])
    np.testing.assert_allclose(quat_to_rot(q), _rz(a), atol=1e-12)
    q = np.array([math.cos(a / 2), math.sin(a / 2), 0, 0])
    np.testing.assert_allclose(quat_to_rot(q), _rx(a), atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(unit_quats)
def test_quaternion_round_trip(v):
    q = np.asarray(v) / np.linalg.norm(v)
    R = quat_to_rot(q)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    q2 = rot_to_quat(R)
    assert q2[0] >= 0.0
    q_pos = q if q[0] >= 0 else -q
    # q and −q are the same rotation; at w = 0 either sign is valid
    assert min(np.linalg.norm(q2 - q_pos), np.linalg.norm(q2 + q_pos)) < 1e-9
    np.testing.assert_allclose(quat_to_rot(q2), R, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.lists(unit_quats, min_size=1, max_size=6))
def test_quaternion_batched_matches_scalar(vs):
    Q = np.asarray(vs) / np.linalg.norm(vs, axis=1, keepdims=True)
    Rs = quat_to_rot(Q)
    Qs = rot_to_quat(Rs)
    for i in range(len(Q)):
        np.testing.assert_allclose(Rs[i], quat_to_rot(Q[i]), atol=1e-14)
        np.testing.assert_allclose(Qs[i], rot_to_quat(Rs[i]), atol=1e-14)


def test_rot_to_quat_near_pi():
    # the trace is −1 here; Shepperd's branch keeps it accurate
    for n in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([1.0, 1.0, -1.0])):
        R = _axis_angle(n, math.pi - 1e-9)
        np.testing.assert_allclose(quat_to_rot(rot_to_quat(R)), R, atol=1e-9)


# ----------------------------------------------------------------------------- R_d construction


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-8, 8), st.floats(-8, 8), st.floats(0.5, 15), st.floats(-math.pi, math.pi)
)
def test_desired_rotation_properties(fx, fy, fz, yaw):
    F = np.array([fx, fy, fz])
    r3 = F / np.linalg.norm(F)
    R_d = desired_rotation(r3, yaw)
    np.testing.assert_allclose(R_d.T @ R_d, np.eye(3), atol=1e-12)
    assert np.linalg.det(R_d) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R_d[:, 2], r3, atol=1e-12)
    # the heading x_c lies in the body x–z plane, in front: r2 ⊥ x_c, r1·x_c > 0; hence the
    # horizontal projection of r2 points along y_c = [−sin ψ, cos ψ, 0]
    x_c = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    assert R_d[:, 1] @ x_c == pytest.approx(0.0, abs=1e-12)
    assert R_d[:, 0] @ x_c > 0.0
    yaw_from_r2 = math.atan2(-R_d[0, 1], R_d[1, 1])
    assert math.remainder(yaw_from_r2 - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_desired_rotation_zero_roll_r1_points_along_yaw():
    # pitch only (r3 in the x_c–e3 plane): the projection of r1 also points along ψ_d
    yaw = 0.6
    r3 = _rz(yaw) @ np.array([math.sin(0.5), 0.0, math.cos(0.5)])
    R_d = desired_rotation(r3, yaw)
    assert math.atan2(R_d[1, 0], R_d[0, 0]) == pytest.approx(yaw, abs=1e-12)


def test_desired_rotation_degenerate_is_guarded():
    R_d = desired_rotation(np.array([1.0, 0.0, 0.0]), 0.0)  # r3 horizontal and along x_c
    assert np.all(np.isfinite(R_d))
    np.testing.assert_allclose(R_d.T @ R_d, np.eye(3), atol=1e-12)
    assert np.linalg.det(R_d) == pytest.approx(1.0)


def test_limit_tilt():
    r3, lim = limit_tilt(np.array([0.0, 0.0, 5.0]), 0.8)
    assert not lim
    np.testing.assert_allclose(r3, [0, 0, 1])
    r3, lim = limit_tilt(np.array([3.0, 4.0, 1.0]), 0.8)
    assert lim
    assert math.acos(r3[2]) == pytest.approx(0.8)
    assert math.atan2(r3[1], r3[0]) == pytest.approx(math.atan2(4, 3))
    r3, lim = limit_tilt(np.array([1.0, 0.0, -2.0]), 0.8)  # pointing down: saturate, keep azimuth
    assert lim and math.acos(r3[2]) == pytest.approx(0.8) and r3[0] > 0
    r3, lim = limit_tilt(np.array([0.0, 0.0, -2.0]), 0.8)  # free fall asked for: stay level
    assert lim
    np.testing.assert_allclose(r3, [0, 0, 1])


# ----------------------------------------------------------------------------- the controller


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_hover_is_equilibrium(yaw):
    ctrl = SE3PositionController(P, PositionGains())
    p = np.array([1.0, -2.0, 1.5])
    q = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
    cmd = ctrl.update(p, np.zeros(3), q, np.zeros(3), FlatReference.hover(p, yaw))
    assert cmd.thrust_n == pytest.approx(M * GRAVITY_MPS2, rel=1e-12)
    np.testing.assert_allclose(cmd.q_d, q, atol=1e-12)
    np.testing.assert_allclose(cmd.w_d, 0.0, atol=1e-12)


def test_thrust_uses_measured_attitude_and_limits():
    ctrl = SE3PositionController(P, PositionGains())
    p = np.zeros(3)
    tilt = 0.4
    q = rot_to_quat(_rx(tilt))
    cmd = ctrl.update(p, np.zeros(3), q, np.zeros(3), FlatReference.hover(p))
    assert cmd.thrust_n == pytest.approx(M * GRAVITY_MPS2 * math.cos(tilt), rel=1e-12)
    # far below the reference: thrust saturates at 4 · thrust_max
    cmd = ctrl.update(np.array([0, 0, -50.0]), np.zeros(3), [1, 0, 0, 0], np.zeros(3), FlatReference.hover(p))
    assert cmd.thrust_n == pytest.approx(4 * P.thrust_max_n)
    # far above it: thrust floors at zero
    cmd = ctrl.update(np.array([0, 0, 50.0]), np.zeros(3), [1, 0, 0, 0], np.zeros(3), FlatReference.hover(p))
    assert cmd.thrust_n == 0.0
    assert ctrl.tilt_limited


def test_position_error_tilts_towards_reference():
    ctrl = SE3PositionController(P, PositionGains())
    cmd = ctrl.update(np.zeros(3), np.zeros(3), [1, 0, 0, 0], np.zeros(3), FlatReference.hover([0.1, 0, 0]))
    R_d = quat_to_rot(cmd.q_d)
    k_r = PositionGains().k_r[0]
    # r3 ∥ F_des = [k_r · 0.1, 0, m g]
    F = np.array([0.1 * k_r, 0, M * GRAVITY_MPS2])
    np.testing.assert_allclose(R_d[:, 2], F / np.linalg.norm(F))


def test_from_derivatives_of_a_plan():
    coeffs = np.zeros((1, 4, 6))
    coeffs[0, :, 1] = [1.0, 2.0, 3.0, 0.5]  # velocity
    coeffs[0, :, 4] = [1.0, 0.0, 0.0, 0.0]  # τ⁴ on x
    plan = PiecewisePolynomial(t0_ns=0, durations_s=np.array([2.0]), coeffs=coeffs)
    ref = FlatReference.from_derivatives(plan.derivatives(1_000_000_000, 4))
    np.testing.assert_allclose(ref.position, [2.0, 2.0, 3.0])
    np.testing.assert_allclose(ref.velocity, [5.0, 2.0, 3.0])
    np.testing.assert_allclose(ref.acceleration, [12.0, 0, 0])
    np.testing.assert_allclose(ref.jerk, [24.0, 0, 0])
    np.testing.assert_allclose(ref.snap, [24.0, 0, 0])
    assert ref.yaw == pytest.approx(0.5) and ref.yaw_rate == pytest.approx(0.5)
    with pytest.raises(ValueError):
        FlatReference.from_derivatives(np.zeros((3, 4)))


def _flat(t: float) -> FlatReference:
    """An aggressive flat trajectory: 1.2 m circle at 2.5 rad/s (7.5 m/s², ~38° tilt), z wave, yaw wave."""
    A, w, B, u = 1.2, 2.5, 0.3, 1.3
    c, s = math.cos(w * t), math.sin(w * t)
    cz, sz = math.cos(u * t), math.sin(u * t)
    return FlatReference(
        position=np.array([A * c, A * s, B * sz]),
        velocity=np.array([-A * w * s, A * w * c, B * u * cz]),
        acceleration=np.array([-A * w**2 * c, -A * w**2 * s, -B * u**2 * sz]),
        jerk=np.array([A * w**3 * s, -A * w**3 * c, -B * u**3 * cz]),
        snap=np.zeros(3),
        yaw=0.5 + 0.8 * math.sin(1.7 * t),
        yaw_rate=0.8 * 1.7 * math.cos(1.7 * t),
    )


def test_body_rate_matches_finite_difference_of_R_d():
    ctrl = SE3PositionController(P, PositionGains())

    def r_d(t):
        ref = _flat(t)  # on the reference: e_r = e_v = 0, so F_des = m (g e3 + r̈_d)
        cmd = ctrl.update(ref.position, ref.velocity, [1, 0, 0, 0], np.zeros(3), ref)
        assert not ctrl.tilt_limited
        return quat_to_rot(cmd.q_d), cmd.w_d

    h = 1e-5
    worst_naive = 0.0
    for t in np.linspace(0.0, 3.0, 13):
        R0, w_d = r_d(t)
        Rp, _ = r_d(t + h)
        Rm, _ = r_d(t - h)
        w_fd = vee(R0.T @ (Rp - Rm) / (2 * h))
        np.testing.assert_allclose(w_d, w_fd, atol=1e-6)
        assert np.linalg.norm(w_d[:2]) > 0.5  # the jerk feed-forward is really exercised
        # Mellinger's yaw-rate shortcut ψ̇ (e3·r3) is not exact for this R_d when tilted
        worst_naive = max(worst_naive, abs(_flat(t).yaw_rate * R0[2, 2] - w_fd[2]))
    assert worst_naive > 0.1


def test_body_rate_pure_yaw_rate_at_hover():
    R_d = desired_rotation(np.array([0, 0, 1.0]), 0.3)
    w = desired_body_rate(R_d, M * GRAVITY_MPS2, np.zeros(3), 0.3, 1.5, M)
    np.testing.assert_allclose(w, [0, 0, 1.5], atol=1e-12)


def test_gains_from_bandwidth_and_validation():
    g = PositionGains.from_bandwidth(0.5, omega_n=5.0, zeta=0.9)
    assert g.k_r == pytest.approx((12.5,) * 3) and g.k_v == pytest.approx((4.5,) * 3)
    d = PositionGains()  # the fleet's: ω_n = 3 rad/s, ζ = 1.1, β = 0.5 (docs/control.md)
    f = PositionGains.from_bandwidth(0.5)
    assert f.k_r == pytest.approx(d.k_r) and f.k_v == pytest.approx(d.k_v) and f.rate_feedback == d.rate_feedback
    with pytest.raises(ValueError):
        PositionGains(max_tilt_rad=1.6)
    with pytest.raises(ValueError):
        PositionGains(rate_feedback=1.5)


def test_disturbance_and_effectiveness_enter_the_force():
    """F_des = (m(−K_p e − K_v ė − d̂ + r̈_d) + m g e3)/κ̂: a hover with d̂ = (0.5, 0, 0) m/s² leans
    against it, and κ̂ = 1.1 asks for 1/1.1 of the thrust."""
    ctrl = SE3PositionController(P, PositionGains())
    ref = FlatReference.hover([0.0, 0.0, 1.0])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    ctrl.update(np.array([0.0, 0.0, 1.0]), np.zeros(3), q, np.zeros(3), ref, disturbance=np.array([0.5, 0.0, 0.0]))
    np.testing.assert_allclose(ctrl.last_force_n, [-M * 0.5, 0.0, M * GRAVITY_MPS2], atol=1e-12)
    cmd = ctrl.update(np.array([0.0, 0.0, 1.0]), np.zeros(3), q, np.zeros(3), ref, effectiveness=1.1)
    assert cmd.thrust_n == pytest.approx(M * GRAVITY_MPS2 / 1.1)
    # The thrust is projected on the axis given (the predicted one), not on the measured attitude.
    tilt = np.array([math.sin(0.2), 0.0, math.cos(0.2)])
    cmd = ctrl.update(np.array([0.0, 0.0, 1.0]), np.zeros(3), q, np.zeros(3), ref, thrust_axis=tilt)
    assert cmd.thrust_n == pytest.approx(M * GRAVITY_MPS2 * math.cos(0.2))


def test_rate_feedback_adds_the_feedback_derivative_to_the_body_rate():
    """With β > 0 the feedback's derivative joins the plan's jerk in Ω_d: moving at 0.2 m/s towards a
    hover point it is −β K_p v (per unit mass) in x, i.e. a pitch rate; with β = 0 there is none."""
    ref = FlatReference.hover([0.0, 0.0, 1.0])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    v = np.array([0.2, 0.0, 0.0])
    still = SE3PositionController(P, PositionGains(rate_feedback=0.0))
    moving = SE3PositionController(P, PositionGains(rate_feedback=0.5))
    w0 = still.update(np.zeros(3) + [0, 0, 1.0], v, q, np.zeros(3), ref, acceleration=np.zeros(3)).w_d
    w1 = moving.update(np.zeros(3) + [0, 0, 1.0], v, q, np.zeros(3), ref, acceleration=np.zeros(3)).w_d
    np.testing.assert_allclose(w0, 0.0, atol=1e-12)
    k_r = PositionGains().k_r[0]
    # d/dt of the feedback per unit mass: −β K_p v_x (K_v's term is zero at zero acceleration error);
    # its part normal to r3 turns r3: Ω_2 = ṙ3·r1 = −β k_r v_x cos(lean)/‖F_des‖ (F_des leans against v).
    F = moving.last_force_n
    R_d = quat_to_rot(moving.update(np.zeros(3) + [0, 0, 1.0], v, q, np.zeros(3), ref,
                                    acceleration=np.zeros(3)).q_d)
    want = desired_body_rate(R_d, float(np.linalg.norm(F)), np.array([-0.5 * k_r * 0.2 / M, 0.0, 0.0]), 0.0, 0.0, M)
    np.testing.assert_allclose(w1, want, atol=1e-12)
    lean = math.atan2(math.hypot(F[0], F[1]), F[2])
    assert w1[1] == pytest.approx(-0.5 * k_r * 0.2 * math.cos(lean) / float(np.linalg.norm(F)), rel=1e-3)


def test_closed_loop_step_is_well_damped():
    """Translational dynamics m r̈ = f R e3 − m g e3 with a first-order attitude (τ = 50 ms) and thrust
    lag beneath the loop: a 1 m step converges with little overshoot (measured 8.3 % at ω_n = 5 rad/s,
    ζ = 0.9: the plans the fleet flies never step)."""
    ctrl = SE3PositionController(P, PositionGains())
    dt, tau = 0.001, 0.05
    p, v = np.zeros(3), np.zeros(3)
    R = np.eye(3)
    f = M * GRAVITY_MPS2
    ref = FlatReference.hover([1.0, -1.0, 1.0], 0.0)
    cmd = None
    xs = []
    for k in range(4000):
        if k % 10 == 0:  # 100 Hz
            cmd = ctrl.update(p, v, rot_to_quat(R), np.zeros(3), ref)
        # attitude and thrust follow the command with a first-order lag (the firmware + motors)
        R_cmd = quat_to_rot(cmd.q_d)
        e = vee(R.T @ R_cmd - R_cmd.T @ R) * 0.5
        ne = np.linalg.norm(e)
        if ne > 0:
            R = R @ _axis_angle(e, ne * dt / tau)
        f += (cmd.thrust_n - f) * dt / tau
        a = f / M * R[:, 2] - GRAVITY_MPS2 * np.array([0, 0, 1.0])
        v = v + a * dt
        p = p + v * dt
        xs.append(p.copy())
    xs = np.array(xs)
    np.testing.assert_allclose(xs[-1], ref.position, atol=2e-3)
    overshoot = np.max(xs[:, 0]) - 1.0
    assert overshoot < 0.125
    # settles within about 2 s (ω_n = 5 rad/s)
    assert np.all(np.abs(xs[2000:] - ref.position) < 0.05)
