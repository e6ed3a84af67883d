"""World core: MJCF model, vectorised firmware (eq. 2), mocap emulation, the simulation core."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.wire.geometry import quat_exp, quat_log, quat_multiply
from formflight.wire.geometry import quat_to_rot as quat_to_rotmat
from formflight.wire.vehicle import GRAVITY_MPS2, FirmwareGains, VehicleParams, mixer_matrix
from formflight.world.aero import RotorAero
from formflight.world.core import WorldCore, bench_world
from formflight.world.firmware import Firmware, FirmwareConfig, attitude_errors
from formflight.world.mocap import MocapConfig, MocapEmulator
from formflight.world.model import REST_HEIGHT_M, build_mjcf

LEVEL = (1.0, 0.0, 0.0, 0.0)
ZERO3 = (0.0, 0.0, 0.0)


def _roll_pitch(q: np.ndarray) -> tuple[float, float]:
    w, x, y, z = q
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
    return float(roll), float(pitch)


def _airborne(n=1, z=1.0, params=None, spacing=2.0, **kw) -> WorldCore:
    params = params or [VehicleParams()] * n
    starts = np.array([[spacing * i, 0.0, 0.0, 0.0] for i in range(n)])
    core = WorldCore(params, starts, rng=np.random.default_rng(0), **kw)
    for i, p in enumerate(params):
        core.set_state(i, p=(starts[i, 0], 0.0, z), rotor_thrust_n=p.mass_kg * GRAVITY_MPS2 / 4)
    return core


# ---------------------------------------------------------------------------------------------- model


def test_model_rotor_layout_matches_mixer_and_vehicle_rests_on_ground():
    p = VehicleParams(mass_kg=0.6, arm_m=0.2, yaw_coeff_m=0.03)
    m = mujoco.MjModel.from_xml_string(build_mjcf([p], np.array([[1.0, 2.0, 3.0, 0.0]])))
    d = mujoco.MjData(m)
    assert m.opt.timestep == 0.001 and m.opt.gravity[2] == pytest.approx(-9.81)
    assert m.body_mass[1] == pytest.approx(0.6) and m.nu == 0  # the plant applies the rotors' wrench
    np.testing.assert_allclose(m.body_inertia[1], p.inertia_kgm2)
    A = mixer_matrix(p.arm_m, p.yaw_coeff_m)
    k_F = 5.57e-6
    aero = RotorAero(np.array([p.arm_m]), np.full((1, 4), k_F), np.full((1, 4), k_F * p.yaw_coeff_m))
    for k in range(4):
        omega = np.zeros((1, 4))
        omega[0, k] = np.sqrt(1.0 / k_F)  # 1 N on rotor k
        # Body wrench [F, M] of one newton on rotor k = [0, 0, 1] and column k of the mixing matrix.
        np.testing.assert_allclose(aero.body_wrench(omega)[0], [0.0, 0.0, 1.0, *A[1:, k]], atol=1e-12)
    for _ in range(500):
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(d.qpos[:3], [1.0, 2.0, REST_HEIGHT_M], atol=1e-3)
    assert 0.04 <= REST_HEIGHT_M <= 0.05


def test_spawn_yaw_and_start_z_ignored():
    core = WorldCore([VehicleParams()] * 2, np.array([[0, 0, 5.0, 0.7], [3, 0, 2.0, -1.2]]))
    t = core.truth()
    np.testing.assert_allclose(t["p"][:, 2], REST_HEIGHT_M)
    yaw = 2 * np.arctan2(t["q"][:, 3], t["q"][:, 0])
    np.testing.assert_allclose(yaw, [0.7, -1.2], atol=1e-12)
    core.step(200)
    assert core.on_ground.all() and core.ground_contact.all()
    assert np.all(core.truth()["f"] == 0.0)  # no command yet: motors off


# ---------------------------------------------------------------------------------------------- firmware


def test_hover_exact_thrust_from_airborne_start_holds():
    core = _airborne()
    hover = core.firmware.hover_thrust_n[0]
    zs, tilts = [], []
    for k in range(2000):
        if k % 10 == 0:
            core.set_attitude_command(0, hover, LEVEL, ZERO3)
        core.step()
        t = core.truth()
        zs.append(t["p"][0, 2])
        tilts.append(np.hypot(*_roll_pitch(t["q"][0])))
    assert abs(zs[-1] - 1.0) < 0.02
    assert max(abs(z - 1.0) for z in zs) < 0.02
    assert max(tilts) < 1e-6
    np.testing.assert_allclose(core.truth()["f"][0], hover / 4, rtol=1e-9)


def test_hover_with_pd_altitude_loop_holds_within_mm():
    core = WorldCore([VehicleParams()], np.zeros((1, 4)), rng=np.random.default_rng(0))
    m = core.vehicles[0].mass_kg
    z_ref, zs = 1.0, []
    for k in range(8000):  # take off, settle 3 s, then hold for 5 s
        if k % 10 == 0:
            t = core.truth()
            a = 12.0 * (z_ref - t["p"][0, 2]) - 7.0 * t["v"][0, 2]
            core.set_attitude_command(0, m * (GRAVITY_MPS2 + np.clip(a, -5, 5)), LEVEL, ZERO3)
        core.step()
        if k >= 3000:
            zs.append(core.truth()["p"][0, 2])
    err = np.abs(np.array(zs) - z_ref)
    assert err.max() < 3e-3, err.max()


def test_attitude_step_settles():
    core = _airborne(z=10.0)
    hover = core.firmware.hover_thrust_n[0]
    th = 0.3
    q_d = (np.cos(th / 2), np.sin(th / 2), 0.0, 0.0)
    rolls = []
    for k in range(1000):
        if k % 10 == 0:
            core.set_attitude_command(0, hover, q_d, ZERO3)
        core.step()
        rolls.append(_roll_pitch(core.truth()["q"][0])[0])
    rolls = np.array(rolls)
    outside = np.nonzero(np.abs(rolls - th) > 0.02 * th)[0]
    settle_s = (outside[-1] + 1) * 1e-3
    overshoot = rolls.max() / th - 1.0
    # ω_n = 25 rad/s, ζ = 0.8 with the motor-lag lead (rotors at 15 ms): measured 0.125 s to 2 %, 0.9 %
    # overshoot, 90 % at 108 ms (before the retune: 0.436 s and 0.5 %, 90 % at ≈ 190 ms).
    assert 0.08 < settle_s < 0.19, settle_s
    assert overshoot < 0.015, overshoot
    # Pitch stays put while rolling: only the speed lag's nonlinearity (f ∝ ω²) moves the roll pair's sum
    # and so the yaw moment a little, and yaw rate × roll rate couples into pitch (measured 4.3e-5 rad).
    assert abs(_roll_pitch(core.truth()["q"][0])[1]) < 6.5e-5


def _fw(n=1, **kw):
    return Firmware([VehicleParams()] * n, **kw)


def test_saturation_respected_for_huge_commands():
    fw = _fw(3, cmd_timeout_s=10.0)
    f_max = VehicleParams().thrust_max_n
    fw.set_attitude_command(0, 1e3, LEVEL, ZERO3, 0)
    q_big = (np.cos(1.0), np.sin(1.0), 0.0, 0.0)  # 2 rad roll error
    fw.set_attitude_command(1, 1e3, q_big, (50.0, -50.0, 50.0), 0)
    fw.set_rotor_command(2, (100.0, -5.0, 2.0, 3.0), 0)
    R = np.tile(np.eye(3), (3, 1, 1))
    Om = np.array([[0, 0, 0], [30.0, 0, -20], [0, 0, 0]])
    for k in range(500):
        w = fw.update(k * 1_000_000, R, Om, np.zeros((3, 3)), np.zeros(3, bool))
        f = fw.k_F[:, None] * fw.speed_target**2  # the nominal thrust of the speed targets
        np.testing.assert_allclose(f, fw.rotor_setpoint_n, rtol=1e-12)
        # The commands (the targets led through the motor lag) stay within the motor's range too.
        assert np.all(w >= 0.0) and np.all(w <= fw.omega_max[:, None] * (1 + 1e-12))
        assert np.all(f >= 0.0) and np.all(f <= f_max + 1e-12)
        assert np.all(fw.rotor_setpoint_n >= 0.0) and np.all(fw.rotor_setpoint_n <= f_max)
    np.testing.assert_allclose(w, fw.speed_target, rtol=1e-9)  # held setpoints: the lead has died out
    np.testing.assert_allclose(fw.rotor_setpoint_n[0], f_max)
    np.testing.assert_allclose(fw.rotor_setpoint_n[2], [f_max, 0.0, 2.0, 3.0])


@settings(max_examples=60, deadline=None)
@given(
    f=st.floats(-5.0, 30.0),
    m=st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-0.5, 0.5)),
)
def test_mix_bounds_and_exact_when_feasible(f, m):
    fw = _fw(1)
    M = np.array([m])
    u = fw.mix(np.array([f]), M)[0]
    f_max = fw.f_max[0]
    assert np.all(u >= 0.0) and np.all(u <= f_max)
    A = mixer_matrix(0.17, 0.0245)
    exact = np.linalg.solve(A, [f, *m])
    if np.all(exact >= 1e-9) and np.all(exact <= f_max - 1e-9):
        np.testing.assert_allclose(u, exact, atol=1e-9)
    else:
        # Attitude first: roll/pitch moments kept whenever they alone fit in [0, f_max].
        wrench = A @ u
        rp_alone = np.array([m[0], m[1], -m[0], -m[1]]) / (2 * 0.17)
        if np.ptp(rp_alone) <= f_max:
            np.testing.assert_allclose(wrench[1:3], m[:2], atol=1e-9)
        else:  # scaled down, same direction
            assert np.dot(wrench[1:3], m[:2]) > 0.0


def test_motor_lag_reaches_63_percent_at_tau():
    """Rotor speed is the motor state: a speed step reaches 63 % at τ, and thrust k_F ω² follows."""
    core = _airborne(z=5.0)
    core.set_state(0, rotor_thrust_n=0.0)
    w_cmd = np.sqrt(2.0 / core.plant.k_F_nominal)  # the speed of 2 N
    out = []
    for _ in range(200):
        core.step(1, rotor_speed_cmd=np.full((1, 4), w_cmd))
        out.append(core.truth()["rotor"][0, 0])
    out = np.array(out)
    k63 = int(np.argmax(out >= 0.632 * w_cmd))
    # out[k] is the speed after k+1 steps, i.e. at (k+1) ms.
    assert abs((k63 + 1) * 1e-3 - 0.05) <= 0.001, k63
    assert out[-1] == pytest.approx(w_cmd * (1 - np.exp(-0.2 / 0.05)), rel=1e-9)
    # The thrust of the step's mean speed: below the commanded 2 N by the square of the lag.
    assert core.truth()["f"][0, 0] == pytest.approx(2.0 * (1 - np.exp(-0.2 / 0.05)) ** 2, rel=2e-3)


def test_motor_lag_compensation_makes_the_rotors_follow_at_tau_c():
    """The firmware leads its speed commands through its model of the 50 ms motor lag: a 10 % thrust step
    reaches 63 % of its speed change at τ_c = 15 ms (1 ms grid), 50 ms without the lead."""
    for comp, want in ((None, 0.050), (0.015, 0.015)):
        core = _airborne(z=5.0, firmware_gains=FirmwareGains(motor_comp_tau_s=comp))
        hover = core.firmware.hover_thrust_n[0]
        w0 = core.truth()["rotor"][0, 0]
        w1 = w0 * np.sqrt(1.1)
        out = []
        for _ in range(120):
            core.set_attitude_command(0, 1.1 * hover, LEVEL, ZERO3)
            core.step(1)
            out.append(core.truth()["rotor"][0, 0])
        k63 = int(np.argmax((np.array(out) - w0) >= 0.632 * (w1 - w0)))
        assert abs((k63 + 1) * 1e-3 - want) <= 0.0011, (comp, k63)
        assert out[-1] == pytest.approx(w1, rel=2e-3 if comp else 0.02)


def test_failsafe_levels_descends_lands_and_cuts_motors():
    core = _airborne(z=2.0, cmd_timeout_s=0.25)
    hover = core.firmware.hover_thrust_n[0]
    tilted = (np.cos(0.1), np.sin(0.1), 0.0, 0.0)  # last command: 0.2 rad roll
    for k in range(500):
        if k % 10 == 0:
            core.set_attitude_command(0, hover, tilted, ZERO3)
        core.step()
    assert not core.failsafe_active[0]
    last_cmd = core.t_ns - 10 * 1_000_000
    core.step(260)  # now 0.25 s + since the last command
    assert core.failsafe_active[0] and core.t_ns - last_cmd > 250_000_000
    core.step(1500)
    t = core.truth()
    assert np.hypot(*_roll_pitch(t["q"][0])) < 0.01  # levelled
    assert t["v"][0, 2] == pytest.approx(-0.5, abs=0.05)  # gentle descent
    for _ in range(60):
        core.step(100)
        if core.on_ground[0]:
            break
    core.step(500)
    t = core.truth()
    assert core.on_ground[0] and t["p"][0, 2] == pytest.approx(REST_HEIGHT_M, abs=2e-3)
    assert np.all(t["f"][0] < 1e-3)  # motors off (spun down)
    assert np.all(core.firmware.rotor_setpoint_n[0] == 0.0)
    # A fresh command ends the failsafe.
    core.set_attitude_command(0, 1.2 * hover, LEVEL, ZERO3)
    core.step(1)
    assert not core.failsafe_active[0] and core.firmware.rotor_setpoint_n[0].sum() > hover


def test_kill_vehicle_and_collisions():
    core = _airborne(n=2, z=1.0, spacing=0.4)
    hover = core.firmware.hover_thrust_n
    core.set_state(1, v=(-1.0, 0.0, 0.0))  # hulls 6 cm apart, closing at 1 m/s
    seen = []
    for k in range(300):
        if k % 10 == 0:
            for i in range(2):
                core.set_attitude_command(i, hover[i], LEVEL, ZERO3)
        if k == 150:
            core.kill_vehicle(0)
        core.step()
        seen += [(k, pair) for pair in core.collisions()]
    assert seen and {pair for _, pair in seen} == {(1, 2)}
    assert core.pop_collisions() == [(1, 2)] and core.pop_collisions() == []
    assert 40 <= seen[0][0] <= 80  # first touch ≈ 60 ms
    assert np.all(core.firmware.rotor_setpoint_n[0] == 0.0) and core.killed.tolist() == [True, False]
    # Killed at 150 ms: the rotors spin down with τ and the vehicle falls.
    assert core.truth()["f"][0].max() <= VehicleParams().thrust_max_n * np.exp(-0.15 / 0.05)
    assert core.truth()["p"][0, 2] < 0.95 and core.truth()["f"][1].min() > 0.5


def test_vectorised_fleet_matches_single_runs_and_model_mismatch():
    params = [
        VehicleParams(),
        VehicleParams(mass_kg=0.55),
        VehicleParams(inertia_kgm2=(2.6e-3, 2.2e-3, 4.4e-3)),
        VehicleParams(motor_tau_s=0.03, arm_m=0.18),
    ]
    cmds = [
        (1.0, (np.cos(0.1), np.sin(0.1), 0.0, 0.0), (0.0, 0.0, 0.0)),
        (1.1, (np.cos(0.15), 0.0, np.sin(0.15), 0.0), (0.0, 0.0, 0.5)),
        (0.95, (np.cos(0.3), 0.0, 0.0, np.sin(0.3)), (0.0, 0.0, 0.0)),
        (1.05, LEVEL, (0.2, 0.0, 0.0)),
    ]

    def run(idx_list):
        core = WorldCore([params[i] for i in idx_list], np.array([[3.0 * i, 0, 0, 0] for i in idx_list]))
        for j, i in enumerate(idx_list):
            core.set_state(j, p=(3.0 * i, 0.0, 2.0), rotor_thrust_n=2.0)
        for k in range(600):
            if k % 10 == 0:
                for j, i in enumerate(idx_list):
                    s, q, w = cmds[i]
                    core.set_attitude_command(j, s * 0.5 * GRAVITY_MPS2, q, w)
            core.step()
        return core.truth()

    fleet = run([0, 1, 2, 3])
    for i in range(4):
        single = run([i])
        for key in ("p", "v", "q", "w", "f"):
            np.testing.assert_allclose(fleet[key][i], single[key][0], atol=1e-9, err_msg=key)
    # Different vehicles did different things (the heavier one sinks under the same thrust).
    assert fleet["p"][1, 2] > fleet["p"][0, 2] - 1.0
    assert not np.allclose(fleet["q"][0], fleet["q"][1])


@settings(max_examples=40, deadline=None)
@given(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)), st.floats(1e-3, 2.5))
def test_attitude_error_small_angle_and_zero_at_target(axis, angle):
    ax = np.array(axis)
    if np.linalg.norm(ax) < 1e-3:
        return
    rv = ax / np.linalg.norm(ax) * angle
    R_d = quat_to_rotmat(quat_exp(np.array([0.3, -0.2, 1.0])))[None]
    R = R_d @ quat_to_rotmat(quat_exp(rv))[None]
    e_R, e_W = attitude_errors(R, R_d, np.zeros((1, 3)), np.zeros((1, 3)))
    # R_dᵀR = exp(θâ): (E − Eᵀ)^∨ = 2 sinθ a, √(1 + tr) = 2 cos(θ/2), so e_R = sin(θ/2) a exactly.
    np.testing.assert_allclose(e_R[0], np.sin(angle / 2) * rv / angle, atol=1e-12)
    e0, _ = attitude_errors(R_d, R_d, np.zeros((1, 3)), np.zeros((1, 3)))
    np.testing.assert_allclose(e0, 0.0, atol=1e-15)


# ---------------------------------------------------------------------------------------------- mocap


def _moving_pose(t_s: np.ndarray):
    p = np.stack([np.sin(t_s), 0.5 * np.cos(0.7 * t_s), 1.0 + 0.2 * t_s], axis=-1)
    v = np.stack([np.cos(t_s), -0.35 * np.sin(0.7 * t_s), 0.2 + 0 * t_s], axis=-1)
    rate = np.array([0.3, -0.5, 1.0])  # constant body rate
    q = quat_exp(rate * t_s[:, None])
    return p, v, q, rate


def test_mocap_latency_exact():
    cfg = MocapConfig(noise_pos_m=0.0, noise_att_rad=0.0, latency_ms=7.0)
    mc = MocapEmulator(1, cfg, np.random.default_rng(1))
    ts = np.arange(0, 500) * 1_000_000
    p, _, q, _ = _moving_pose(ts * 1e-9)
    for k, t in enumerate(ts):
        mc.record(int(t), p[k : k + 1], q[k : k + 1])
        if k >= 10 and k % 10 == 0:
            pm, _, qm, _ = mc.sample(int(t))
            np.testing.assert_array_equal(pm[0], p[k - 7])
            np.testing.assert_allclose(qm[0], q[k - 7], atol=1e-15)
            stamp, _, _ = mc.measured_truth(int(t))
            assert stamp == t - 7_000_000


def test_mocap_noise_std_and_differentiated_velocity():
    n = 200
    cfg = MocapConfig()
    mc = MocapEmulator(n, cfg, np.random.default_rng(2))
    ts = np.arange(0, 3001) * 1_000_000
    p1, v1, q1, rate = _moving_pose(ts * 1e-9)
    pos_err, att_err, v_err, w_err = [], [], [], []
    for k, t in enumerate(ts):
        mc.record(int(t), np.repeat(p1[k : k + 1], n, 0), np.repeat(q1[k : k + 1], n, 0))
        if k % 10 == 0 and k >= 10:
            p, v, q, w = mc.sample(int(t))
            j = k - 5  # 5 ms latency
            pos_err.append(p - p1[j])
            att_err.append(quat_log(quat_multiply(np.repeat(q1[j : j + 1] * [1, -1, -1, -1], n, 0), q)))
            if k >= 500:  # after the filters have converged
                v_err.append(v - v1[j])
                w_err.append(w - rate)
    pos_err, att_err = np.concatenate(pos_err), np.concatenate(att_err)
    assert np.std(pos_err) == pytest.approx(cfg.noise_pos_m, rel=0.05)
    assert np.std(att_err) == pytest.approx(cfg.noise_att_rad, rel=0.05)
    v_err, w_err = np.concatenate(v_err), np.concatenate(w_err)
    assert abs(v_err.mean()) < 0.01 and np.sqrt(np.mean(v_err**2)) < 0.03
    assert np.abs(w_err.mean(axis=0)).max() < 0.01 and np.sqrt(np.mean(w_err**2)) < 0.15


def test_world_mocap_sample_tracks_truth():
    core = _airborne(z=1.0, mocap=MocapConfig(noise_pos_m=0.0, noise_att_rad=0.0, latency_ms=5.0))
    core.set_state(0, v=(0.5, 0.0, 0.0))
    for _ in range(30):
        core.set_attitude_command(0, core.firmware.hover_thrust_n[0], LEVEL, ZERO3)
        core.step(10)
        p, v, q, w = core.mocap_sample()
    t = core.truth()
    np.testing.assert_allclose(p[0], t["p"][0] - [0.5 * 0.005, 0, 0], atol=1e-6)
    np.testing.assert_allclose(v[0], [0.5, 0, 0], atol=1e-6)
    np.testing.assert_allclose(w[0], 0.0, atol=1e-9)


def test_bench_world_runs():
    out = bench_world(ns=(1, 3), steps=20)
    assert set(out) == {"ideal", "lab"}
    assert all(set(r) == {1, 3} and all(0 < us < 1e5 for us in r.values()) for r in out.values())


def test_firmware_config_timeout_override():
    fw = Firmware([VehicleParams()], config=FirmwareConfig(cmd_timeout_s=0.5), cmd_timeout_s=0.1)
    assert fw.config.cmd_timeout_s == 0.1
    fw.set_attitude_command(0, 5.0, LEVEL, ZERO3, 0)
    R, z3 = np.eye(3)[None], np.zeros((1, 3))
    fw.update(100_000_000, R, z3, z3, np.zeros(1, bool))
    assert not fw.failsafe_active[0]
    fw.update(100_000_001, R, z3, z3, np.zeros(1, bool))
    assert fw.failsafe_active[0]


# ------------------------------------------------------------------------- the split step


def _random_rotations(rng, n, max_angle):
    rv = rng.normal(size=(n, 3))
    rv *= (rng.uniform(0, max_angle, n) / np.linalg.norm(rv, axis=1))[:, None]
    return quat_to_rotmat(quat_exp(rv))


def test_world_step_is_mj_step_with_firmware_from_the_quaternion():
    """The split step (mj_step1 → firmware on data.xmat → plant wrench → mj_step2) is the plain loop
    of mj_step with R from the free joint's quaternion, to rounding."""
    core = _airborne(n=2, z=1.0)
    ref = WorldCore([VehicleParams()] * 2, np.array([[0.0, 0, 0, 0], [2.0, 0, 0, 0]]), rng=np.random.default_rng(0))
    for i in range(2):
        ref.set_state(i, p=(2.0 * i, 0.0, 1.0), rotor_thrust_n=VehicleParams().mass_kg * GRAVITY_MPS2 / 4)
    m, d, fw, plant = ref.model, ref.data, ref.firmware, ref.plant
    hover = core.firmware.hover_thrust_n
    rng = np.random.default_rng(4)
    t_ns = 0
    for _ in range(60):
        for i in range(2):
            q, w = quat_exp(rng.normal(size=3) * 0.2), rng.normal(size=3)
            core.set_attitude_command(i, hover[i] * 1.1, q, w)
            fw.set_attitude_command(i, hover[i] * 1.1, q, w, t_ns)
        core.step(10)
        for _ in range(10):
            qpos, qvel = d.qpos.reshape(2, 7), d.qvel.reshape(2, 6)
            R = quat_to_rotmat(qpos[:, 3:7])
            cmd = fw.update(t_ns, R, qvel[:, 3:6], qvel[:, 0:3], qpos[:, 2] < REST_HEIGHT_M + 0.005)
            plant.world_wrench(plant.rotor_step(cmd), R, qvel[:, 0:3], qvel[:, 3:6], d.xfrc_applied[1:3])
            mujoco.mj_step(m, d)
            t_ns += 1_000_000
    assert core.t_ns == t_ns
    moved = np.abs(d.qpos.reshape(2, 7)[:, :3] - [[0, 0, 1.0], [2.0, 0, 1.0]]).max()
    assert moved > 0.05  # the vehicles flew somewhere
    np.testing.assert_allclose(core.data.qpos, d.qpos, rtol=0, atol=2e-10)  # measured 1.2e-10
    np.testing.assert_allclose(core.data.qvel, d.qvel, rtol=0, atol=2e-9)  # measured 1.2e-9


def test_mocap_latest_record_wins_at_equal_stamps():
    """set_state at the current instant records a second pose with the same stamp: samples report it."""
    core = _airborne(z=1.0, mocap=MocapConfig(noise_pos_m=0.0, noise_att_rad=0.0, latency_ms=5.0))
    stamp, p, _ = core.mocap.measured_truth(5_000_000)
    assert stamp == 0 and p[0, 2] == pytest.approx(1.0)


def test_lateness_reports_each_doubling_of_the_lag_once():
    """A realtime world's lag behind its wall clock (world.process.Lateness): ``world_late`` at 0.1 s, then at
    each doubling, not every tick; the ticks begun more than a tick late are counted, the worst lag kept."""
    from formflight.world.process import Lateness

    late = Lateness(tick_s=0.01)
    said = [late.note(lag) for lag in (0.0, 0.005, 0.02, 0.099, 0.1, 0.15, 0.19, 0.2, 0.9, 0.3, 0.01)]
    assert said == [False, False, False, False, True, False, False, True, True, False, False]
    assert late.next_s == pytest.approx(1.6)  # 0.9 passed 0.4 and 0.8 at once: the next level is 1.6 s
    assert late.figures() == {"lag_max_ms": 900.0, "late_ticks": 8}
