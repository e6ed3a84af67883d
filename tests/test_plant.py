"""The plant (docs/plant.md): rotors, aerodynamics, wind, interaction, sensors, battery, spread, presets."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from formflight.wire.geometry import quat_conjugate, quat_exp, quat_log, quat_multiply, quat_to_rot, rot_to_quat
from formflight.wire.messages import Truth
from formflight.wire.netem_config import LAB_VEHICLE_LINKS
from formflight.wire.scenario import ScenarioError, WorldConfig, load_scenario
from formflight.wire.vehicle import GRAVITY_MPS2, VehicleParams
from formflight.world.aero import RotorAero, downwash, ground_effect, induced_velocity_hover
from formflight.world.battery import cell_ocv
from formflight.world.core import WorldCore
from formflight.world.factory import build_core
from formflight.world.plant import unit_draws
from formflight.world.presets import PRESETS, is_resolved, resolve_world
from formflight.world.vehicle_links import VehicleLinks
from formflight.world.wind import WindField

LEVEL = (1.0, 0.0, 0.0, 0.0)
ZERO3 = (0.0, 0.0, 0.0)
K_F = PRESETS["lab"]["rotor"]["k_F"]
HOVER_W = np.sqrt(0.5 * GRAVITY_MPS2 / 4 / K_F)  # 469.2 rad/s


def _core(n=1, preset="lab", z=1.0, spacing=2.0, seed=1, **world):
    starts = np.array([[spacing * i, 0.0, 0.0, 0.0] for i in range(n)])
    core = WorldCore([VehicleParams()] * n, starts, rng=np.random.default_rng(0),
                     world=WorldConfig(preset=preset, **world), seed=seed)
    for i in range(n):
        core.set_state(i, p=(starts[i, 0], 0.0, z), rotor_thrust_n=0.5 * GRAVITY_MPS2 / 4)
    return core


def _hover(core, steps, z=None):
    """Hold hover with a PD on the true position (the agent's job, done here in-process)."""
    m = np.array([v.mass_kg for v in core.vehicles])
    z_ref = core.truth()["p"][:, 2].copy() if z is None else np.full(core.n, z)
    p_ref = core.truth()["p"].copy()
    p_ref[:, 2] = z_ref
    for _ in range(steps // 10):
        t = core.truth()
        a = 25.0 * (p_ref - t["p"]) - 9.0 * t["v"]
        for i in range(core.n):
            f = m[i] * np.array([a[i, 0], a[i, 1], GRAVITY_MPS2 + a[i, 2]])
            r3 = f / np.linalg.norm(f)
            ax = np.cross([0, 0, 1.0], r3)
            ang = np.arcsin(min(np.linalg.norm(ax), 1.0))
            q = quat_exp(ax / max(np.linalg.norm(ax), 1e-12) * ang) if ang > 1e-12 else np.array(LEVEL)
            core.set_attitude_command(i, float(np.linalg.norm(f)), q, ZERO3)
        core.step(10)


# ------------------------------------------------------------------------------------------- presets


def test_presets_resolve_every_key_and_pass_the_scenario_checks():
    for name in ("ideal", "lab"):
        w = resolve_world(WorldConfig(preset=name))
        assert is_resolved(w)
        for k in ("rotor", "aero", "wind", "interaction", "imu", "estimator", "battery", "spread"):
            getattr(w, k)._check(f"world.{k}")  # the preset's own values are in range
    assert WorldConfig().preset == "lab"  # a scenario that leaves it out flies the lab (docs/decisions.md)
    s = load_scenario("single", ['world.preset="lab"', "world.wind.gust_std_mps=0.3", "world.spread.mass=0"])
    w = resolve_world(s.world)
    assert w.wind.gust_std_mps == 0.3 and w.spread.mass == 0.0 and w.aero.k_d == 1.19e-4 and w.vehicle_links


@pytest.mark.parametrize("bad, msg", [
    ('world.preset="windy"', "world.preset: must be one of ['ideal', 'lab']"),
    ("world.wind.gust_std_mps=-1", "world.wind.gust_std_mps: must be >= 0"),
    ("world.wind.mean_mps=[1, 2]", "world.wind.mean_mps: must have 3 elements"),
    ("world.aero.c_D=[0.1, -1, 0]", "world.aero.c_D[1]: must be >= 0"),
    ("world.battery.soc0=1.5", "world.battery.soc0: must be in [0, 1]"),
    ('world.estimator.kind="ekf"', "world.estimator.kind: must be one of"),
    ("world.spread.k_F=0.5", "world.spread.k_F: a relative σ in [0, 0.3]"),
    ("world.imu.gyro_nois=1", "world.imu.gyro_nois: unknown key"),
    ("world.rotor.k_F=0", "world.rotor.k_F: must be > 0"),
])
def test_bad_plant_keys_are_refused_with_their_path(bad, msg):
    with pytest.raises(ScenarioError, match=msg.replace("[", r"\[").replace("]", r"\]")):
        load_scenario("single", [bad])


def test_ideal_preset_has_no_effects_and_publishes_no_extras():
    core = _core(preset="ideal")
    assert not core.plant.reports_extras and core.estimator is None and core.plant.battery is None
    _hover(core, 500)
    t = core.truth()
    assert np.all(t["air"] == 0.0) and np.isnan(t["battery_v"][0])
    np.testing.assert_allclose(t["f"][0], 0.5 * GRAVITY_MPS2 / 4, rtol=1e-6)  # no spread, no air, no sag


def test_lab_vehicle_links_default_and_overrides():
    s = load_scenario("single", ['world.preset="lab"'])
    links = VehicleLinks.from_scenario(s, [1])
    assert links.cmd is not None and links.state is not None
    p = links.cmd.config.params(1, 0)
    assert (p.success_prob, p.delay_ms, p.jitter_ms) == (LAB_VEHICLE_LINKS["cmd"]["success_prob"], 7.8, 5.0)
    assert links.state.config.params(1001, 1).delay_ms == 10.0
    off = VehicleLinks.from_scenario(load_scenario("single", ['world.preset="lab"', "world.vehicle_links=false"]),
                                     [1])
    assert off.cmd is None and off.state is None
    assert VehicleLinks.from_scenario(load_scenario("single", ['world.preset="ideal"']), [1]).cmd is None  # none
    assert VehicleLinks.from_scenario(load_scenario("single"), [1]).cmd is not None  # single.toml flies the lab
    given = VehicleLinks.from_scenario(load_scenario("single", ['world.preset="lab"',
                                                                "netem.vehicle.cmd.delay_ms=3.0"]), [1])
    assert given.cmd.config.params(1, 0).delay_ms == 3.0 and given.state is None  # [netem.vehicle] wins


def test_the_command_link_delivers_the_commands_decoded_on_arrival():
    """The lab's command link (ρ 0.98, 7.8 ± 5 ms): each command delivered is the one the world decoded and
    checked when it arrived (no second decode), in the link's order and with the link's losses; one no
    longer kept (more than _CMD_KEEP sent since) is read back from its payload, equal to it."""
    from formflight.wire.messages import Command

    def command(k: int) -> tuple[bytes, Command]:
        """Robot 1's k-th command (10 ms apart) as it arrives, and as the world decodes it."""
        b = Command(id=1, seq=k + 1, t_ns=k * 10_000_000, mode="attitude", thrust=4.9 + 1e-3 * k,
                    q_d=(1.0, 0.0, 0.0, 0.0), w_d=(0.0, 0.0, 0.01 * k), f=(0.0,) * 4).to_bytes()
        return b, Command.from_bytes(b)

    links = VehicleLinks.from_scenario(load_scenario("single", ['world.preset="lab"']), [1])
    sent, got = {}, []
    for k in range(400):
        t = k * 10_000_000
        b, msg = command(k)
        sent[msg.seq] = msg
        links.send_command(t, 1, b, msg)
        for ms in range(10):
            got += links.commands_due(t + ms * 1_000_000)
    stats = links.cmd.stats()[(1, 0)]
    # ρ = 0.98: the link's own counts (a seeded draw), every delivery handed over, and some lost.
    assert len(got) == stats.delivered == stats.sent - stats.dropped_loss - stats.in_flight and stats.dropped_loss > 0
    print(f"command link: {stats.sent} sent, {stats.delivered} delivered, {stats.dropped_loss} lost")
    assert all(m is sent[m.seq] for m in got)  # the very objects decoded on arrival
    # Held past the last _CMD_KEEP sends (500 ms on the link, 60 sent): decoded again from its payload.
    slow = VehicleLinks.from_scenario(load_scenario("single", ['world.preset="lab"', "netem.vehicle.cmd.delay_ms=500",
                                                               "netem.vehicle.cmd.jitter_ms=0",
                                                               "netem.vehicle.cmd.success_prob=1.0"]), [1])
    kept = {}
    for k in range(60):
        kept[k + 1] = command(k)
        slow.send_command(k * 10_000_000, 1, *kept[k + 1])
    late = slow.commands_due(600_000_000)
    assert [m.seq for m in late] == list(range(1, 12))  # sent at 0-100 ms
    assert all(m is not kept[m.seq][1] and m.to_bytes() == kept[m.seq][0] for m in late)


# ------------------------------------------------------------------------------------------- rotors


def test_rotor_speed_saturates_in_speed_and_idles_at_omega_min():
    core = _core(preset="lab", z=5.0, **{"spread": dataclasses.replace(WorldConfig().spread, k_F=0.0)})
    fw = core.firmware
    assert fw.omega_max[0] == pytest.approx(np.sqrt(3.1 / K_F)) == pytest.approx(746.02, abs=0.01)
    # A huge roll demand: two rotors at ω_max, two at the idle speed ω_min, never below while running.
    q = (np.cos(0.6), np.sin(0.6), 0.0, 0.0)
    hi, lo = 0.0, np.inf
    for _ in range(300):
        core.set_attitude_command(0, 6.0, q, ZERO3)
        core.step(1)
        cmd = fw.speed_cmd[0]
        hi, lo = max(hi, cmd.max()), min(lo, cmd.min())
        assert np.all(core.plant.omega[0] <= fw.omega_max[0] + 1e-9)
    assert hi == pytest.approx(fw.omega_max[0]) and lo == pytest.approx(75.0)


def test_thrust_and_yaw_are_k_omega_squared_with_per_rotor_spread():
    core = _core(preset="ideal", z=5.0, spread=dataclasses.replace(WorldConfig().spread, k_F=0.03, k_M=0.03))
    pl = core.plant
    w = np.array([[400.0, 450.0, 500.0, 550.0]])
    W = pl.aero.body_wrench(w)[0]
    f = pl.k_F[0] * w[0] ** 2
    assert W[2] == pytest.approx(f.sum(), rel=1e-12)
    assert W[3] == pytest.approx(0.17 * (f[0] - f[2]), rel=1e-12)  # M1 = d (f1 − f3)
    assert W[5] == pytest.approx(np.dot(pl.k_M[0] * [-1, 1, -1, 1], w[0] ** 2), rel=1e-12)
    assert np.std(pl.k_F[0] / K_F - 1) > 0.005  # the rotors do differ
    # The firmware keeps the nominal k_F: its commands are √(f/k_F,nominal).
    assert core.firmware.k_F[0] == K_F


# ------------------------------------------------------------------------------------------- aerodynamics


def test_aerodynamic_forces_at_3_mps_and_in_a_climb():
    a = PRESETS["lab"]["aero"]
    ra = RotorAero(np.array([0.17]), np.full((1, 4), K_F), np.full((1, 4), K_F * 0.0245), k_d=a["k_d"],
                   k_z=a["k_z"], k_h=a["k_h"], k_flap=a["k_flap"], c_D=a["c_D"])
    w = np.full((1, 4), HOVER_W)
    hover = ra.body_wrench(w, np.zeros((1, 3)), np.zeros((1, 3)))[0]
    fwd = ra.body_wrench(w, np.array([[3.0, 0.0, 0.0]]), np.zeros((1, 3)))[0]
    # Rotor drag −4 k_d ω v plus parasitic −c_Dx v²: 0.670 + 0.045 = 0.715 N at 3 m/s.
    assert fwd[0] == pytest.approx(-(4 * a["k_d"] * HOVER_W * 3.0 + a["c_D"][0] * 9.0), rel=1e-12)
    assert fwd[0] == pytest.approx(-0.7150, abs=1e-4)
    assert fwd[2] - hover[2] == pytest.approx(4 * a["k_h"] * 9.0, rel=1e-12)  # translational lift 0.122 N
    climb = ra.body_wrench(w, np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)))[0]
    assert climb[2] - hover[2] == pytest.approx(-(4 * a["k_z"] * HOVER_W + a["c_D"][2]), rel=1e-12)  # −0.445 N
    # Rolling at 1 rad/s: the hubs' own airspeed damps the roll through the inflow term.
    roll = ra.body_wrench(w, np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]))[0]
    assert roll[3] == pytest.approx(-2 * a["k_z"] * HOVER_W * 0.17**2, rel=1e-12)


def test_drag_decelerates_a_coasting_vehicle_in_lab_and_not_in_ideal():
    out = {}
    for preset in ("ideal", "lab"):
        core = _core(preset=preset, z=5.0, spread=dataclasses.replace(WorldConfig().spread, mass=0, k_F=0, k_M=0),
                     estimator=dataclasses.replace(WorldConfig().estimator, kind="truth"))
        core.set_state(0, v=(3.0, 0.0, 0.0))
        for _ in range(50):  # 0.5 s level coast at hover thrust
            core.set_attitude_command(0, core.firmware.hover_thrust_n[0], LEVEL, ZERO3)
            core.step(10)
        out[preset] = core.truth()["v"][0, 0]
    assert out["ideal"] == pytest.approx(3.0, abs=1e-6)
    # Lab: a ≈ −0.715 N / 0.5 kg = −1.43 m/s² at 3 m/s, falling with speed: measured 2.35 m/s after 0.5 s.
    assert 2.2 < out["lab"] < 2.5, out["lab"]


# ------------------------------------------------------------------------------------------- wind


def test_wind_gust_std_and_spatial_coherence():
    L = 5.0
    coh = []
    for seed in range(30):
        wf = WindField((0.0, 0.0, 0.0), 1.0, 0.5, L, 5.0, 32, np.random.default_rng(seed))
        coh.append(wf.coherence(np.array([1.0, 0.0, 0.0])))
    coh = np.array(coh)
    # Ensemble coherence at 1 m: exp(−1/L) = 0.819 (30 realisations of 32 modes: ±0.02 measured).
    assert coh.mean() == pytest.approx(np.exp(-1.0 / L), abs=0.03)
    wf = WindField((0.5, 0.0, 0.0), 1.0, 0.5, L, 5.0, 32, np.random.default_rng(7))
    t = np.arange(0.0, 3000.0, 0.1)
    a = np.stack([wf.velocity(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 0.0, 1.0]]), ti) for ti in t])
    g0, g1 = a[:, 0] - wf.mean, a[:, 1] - wf.mean
    assert np.mean(a[:, 0], axis=0) == pytest.approx([0.5, 0.0, 0.0], abs=0.15)
    assert np.std(g0[:, 0]) == pytest.approx(1.0, rel=0.08) and np.std(g0[:, 2]) == pytest.approx(0.5, rel=0.08)
    # Two points a metre apart: their gusts correlate as this realisation's coherence says.
    r = [np.corrcoef(g0[:, k], g1[:, k])[0, 1] for k in range(3)]
    np.testing.assert_allclose(r, wf.coherence(np.array([1.0, 0.0, 0.0])), atol=0.08)
    assert min(r) > 0.6
    # Same seed, same field; the same point twice, the same air.
    np.testing.assert_array_equal(a[:, 0], a[:, 2])
    wf2 = WindField((0.5, 0.0, 0.0), 1.0, 0.5, L, 5.0, 32, np.random.default_rng(7))
    np.testing.assert_array_equal(wf2.velocity(np.zeros((1, 3)), 12.3), wf.velocity(np.zeros((1, 3)), 12.3))


def test_mean_wind_pushes_a_vehicle_through_drag():
    core = _core(preset="lab", z=2.0, wind=dataclasses.replace(WorldConfig().wind, mean_mps=(3.0, 0.0, 0.0),
                                                                 gust_std_mps=0.0))
    for _ in range(30):
        core.set_attitude_command(0, core.firmware.hover_thrust_n[0], LEVEL, ZERO3)
        core.step(10)
    t = core.truth()
    np.testing.assert_allclose(t["air"][0], [3.0, 0.0, 0.0])
    assert t["v"][0, 0] > 0.3  # carried downwind: 0.3 s at ≈ 1.4 m/s² (measured 0.40 m/s)


# ------------------------------------------------------------------------------------------- interaction


def test_downwash_jet_below_a_hovering_vehicle():
    b3 = np.tile([0.0, 0.0, 1.0], (2, 1))
    T = np.full(2, 0.5 * GRAVITY_MPS2)
    v_h = induced_velocity_hover(T[0], 1.2, 0.1)
    assert v_h == pytest.approx(4.033, abs=1e-3)
    u = {}
    for dz in (0.3, 0.5, 1.0, 2.0):
        p = np.array([[0.0, 0.0, 3.0], [0.0, 0.0, 3.0 - dz]])
        u[dz] = downwash(p, b3, T, np.zeros((2, 3)), 1.2, 0.1, 0.094)
        assert np.all(u[dz][0] == 0.0)  # nothing above
    b0 = np.sqrt(np.log(2) * 4 * np.pi * 0.01 / np.pi)
    # U_c(0.5 m) = 2 v_h b0 / (b0 + S (0.5 − R)) = 6.58 m/s, down.
    assert u[0.5][1, 2] == pytest.approx(-2 * v_h * b0 / (b0 + 0.094 * 0.4), rel=1e-12)
    assert u[0.5][1, 2] == pytest.approx(-6.58, abs=0.01)
    assert u[2.0][1, 2] == pytest.approx(-3.89, abs=0.01)  # ∝ 1/s far below
    # Off the axis, the Gaussian profile: half the speed at the half-width b.
    b = b0 + 0.094 * 0.4
    p = np.array([[0.0, 0.0, 3.0], [b, 0.0, 2.5]])
    side = downwash(p, b3, T, np.zeros((2, 3)), 1.2, 0.1, 0.094)
    assert side[1, 2] == pytest.approx(0.5 * u[0.5][1, 2], rel=1e-9)
    # The paper's planar formation (0.85 m apart, same height): no one is in another's downwash.
    p = np.array([[0.0, 0.0, 1.0], [0.85, 0.0, 1.0], [0.0, 0.85, 1.02]])
    assert np.abs(downwash(np.array(p), np.tile([0, 0, 1.0], (3, 1)), np.full(3, 4.9), np.zeros((3, 3)), 1.2, 0.1,
                           0.094)).max() < 1e-3


def test_a_vehicle_below_another_feels_the_downwash_and_sinks():
    core = _core(n=2, preset="lab", spacing=0.0, z=1.5)
    core.set_state(1, p=(0.0, 0.0, 1.0), rotor_thrust_n=0.5 * GRAVITY_MPS2 / 4)
    core.step(1)
    t = core.truth()
    # Half a metre below a hovering vehicle: the jet's 6.58 m/s (its thrust differs from m g by the spread).
    assert t["downwash"][1, 2] == pytest.approx(-6.58, abs=0.15) and np.all(t["downwash"][0] == 0.0)
    np.testing.assert_allclose(t["air"][1], t["downwash"][1] + core.plant.wind.velocity(t["p"][1:2], 0.0)[0],
                               atol=1e-5)  # the gust at the start position (1 ms ago)
    for _ in range(20):
        for i in range(2):
            core.set_attitude_command(i, core.firmware.hover_thrust_n[i], LEVEL, ZERO3)
        core.step(10)
    t = core.truth()
    assert t["v"][1, 2] < -1.0 and t["v"][0, 2] > -0.1  # the lower one is pushed down (measured −1.5 m/s)


def test_ground_effect_cheeseman_bennett():
    np.testing.assert_allclose(ground_effect(np.array([0.1, 0.2, 1.0]), 0.1), [16 / 15, 64 / 63, 1 / (1 - 1 / 1600)])
    assert ground_effect(np.array([0.01]), 0.1)[0] == pytest.approx(4 / 3)
    near, far = _core(preset="lab", z=0.12), _core(preset="lab", z=2.0)
    for c in (near, far):
        c.set_attitude_command(0, c.firmware.hover_thrust_n[0], LEVEL, ZERO3)
        c.step(10)
    # Same speed commands, more thrust near the floor: rotor planes 12 cm up give ≈ +4.5 %.
    ratio = near.truth()["f"][0].sum() / far.truth()["f"][0].sum()
    assert ratio == pytest.approx(1 / (1 - (0.1 / 0.48) ** 2), rel=0.01)


# ------------------------------------------------------------------------------------------- battery


def test_battery_sags_over_a_hover_and_lowers_thrust():
    assert cell_ocv(1.0) == pytest.approx(4.1029, abs=1e-4) and cell_ocv(0.5) == pytest.approx(3.8034, abs=1e-4)
    core = _core(preset="lab", z=2.0, seed=2)
    pl = core.plant
    v0 = pl.battery.voltage_v[0]
    _hover(core, 2000)
    i_hover, v2 = pl.battery.current_a[0], pl.battery.voltage_v[0]
    _hover(core, 28000)
    v30 = pl.battery.voltage_v[0]
    # Hover draws ≈ 7 A (AscTec's ~20 min on 2.1 Ah); V_ref is the hover voltage at the start charge.
    assert 6.0 < i_hover < 8.0, i_hover
    assert v2 == pytest.approx(pl.battery.v_ref, abs=0.03)  # measured 0.02 V below (this unit's spread)
    sag = v2 - v30
    assert 0.03 < sag < 0.12, sag  # measured 0.06 V in 28 s (SoC −2.5 %)
    assert pl.battery.soc[0] == pytest.approx(0.95 - 30 * i_hover / 3600 / 2.1, abs=0.002)
    # The same speed command gives (V/V_ref)² of the thrust: the controller has to ask for more.
    assert pl.speed_factor[0, 0] == pytest.approx(v30 / pl.battery.v_ref)
    assert v0 > v2  # the load drops the voltage at once (internal resistance)


# ------------------------------------------------------------------------------------------- sensors


def test_imu_noise_and_estimator_error_at_rest():
    core = _core(preset="lab", z=1.0, seed=5)
    errs, gyro_err = [], []
    for _ in range(300):
        _hover(core, 10)
        g = core.imu.gyro - core.truth()["w"] - core.imu.b_g
        gyro_err.append(g[0])
        qe = rot_to_quat(core.estimator.R[0])
        errs.append(np.linalg.norm(quat_log(quat_multiply(quat_conjugate(core.truth()["q"][0]), qe))))
    sd = np.std(np.array(gyro_err), axis=0)
    np.testing.assert_allclose(sd, 8.7e-4 / np.sqrt(1e-3), rtol=0.15)  # 0.0275 rad/s per 1 kHz sample
    # The tilt error of the estimate: the accelerometer bias over g, a few mrad (measured 3.6 mrad).
    bias_tilt = np.linalg.norm(core.imu.b_a[0, :2]) / GRAVITY_MPS2
    assert np.median(errs[100:]) < 2.0 * bias_tilt + 2e-3


def test_the_firmware_flies_on_the_estimate_which_converges_at_k_acc():
    tilt = quat_to_rot(quat_exp(np.array([0.1, 0.0, 0.0])))
    imu = dataclasses.replace(WorldConfig().imu, accel_bias=0.0, gyro_bias=0.0)
    # Knock the estimate 0.1 rad off in roll: the firmware levels its *estimate*, so the vehicle tilts.
    core = _core(preset="lab", z=3.0, seed=5, imu=imu)
    core.estimator.R[0] = tilt @ core.estimator.R[0]
    for _ in range(30):
        core.set_attitude_command(0, core.firmware.hover_thrust_n[0], LEVEL, ZERO3)
        core.step(10)
    q = core.truth()["q"][0]
    # Truly rolled the other way (measured −0.085 rad after 0.3 s: the estimate has begun to recover).
    assert -0.1 < 2 * np.arctan2(q[1], q[0]) < -0.075
    # Held in place (the specific force is then −g), the accelerometer pulls the estimate back at k_acc:
    # e^{−0.2 t} of the tilt error with the bias gain off.
    core = _core(preset="lab", z=3.0, seed=5, imu=imu,
                 estimator=dataclasses.replace(WorldConfig().estimator, k_bias=0.0))
    core.estimator.R[0] = tilt @ core.estimator.R[0]
    errs = []
    for _ in range(5):
        _hover(core, 1000, z=3.0)
        R, Rh = quat_to_rot(core.truth()["q"][0]), core.estimator.R[0]
        errs.append(np.arccos(np.clip(R[2] @ Rh[2], -1.0, 1.0)))  # tilt error: angle of b₃ vs its estimate
    np.testing.assert_allclose(errs, 0.1 * np.exp(-0.2 * np.arange(1, 6)), atol=0.004)


def test_the_estimator_learns_the_gyro_bias():
    imu = dataclasses.replace(WorldConfig().imu, accel_bias=0.0, gyro_bias=0.005, gyro_bias_walk=0.0)
    core = _core(preset="lab", z=3.0, seed=5, imu=imu)
    b_g = core.imu.b_g[0].copy()
    _hover(core, 25000, z=3.0)
    b = core.estimator.bias[0]
    # Roll and pitch rates: learnt (ë + k_acc ė + k_bias k_acc e = 0: 8 % left after 25 s; measured 2-10 %).
    np.testing.assert_allclose(b[:2], b_g[:2], rtol=0.15)
    assert abs(b[2]) < 1e-4  # yaw: unobservable without a heading reference


def test_lab_failsafe_lands_on_the_estimator():
    core = _core(preset="lab", z=1.5, seed=3)
    _hover(core, 300)
    core.step(300)  # no command for 0.3 s: failsafe
    assert core.failsafe_active[0]
    for _ in range(80):
        core.step(100)
        if core.firmware.failsafe_landed[0]:
            break
    core.step(500)
    t = core.truth()
    assert core.on_ground[0] and core.firmware.failsafe_landed[0] and np.all(core.firmware.speed_cmd[0] == 0.0)
    assert np.abs(t["v"][0]).max() < 0.05


# ------------------------------------------------------------------------------------------- spread, determinism


def test_unit_spread_is_per_robot_seeded_and_the_agent_keeps_the_nominal_model():
    z = unit_draws(range(1, 401), seed=4)
    assert np.std(z[:, 0]) == pytest.approx(1.0, rel=0.1) and np.abs(z).max() <= 3.0
    np.testing.assert_array_equal(unit_draws([7], 4)[0], z[6])  # robot 7's draw, whatever the fleet
    s = load_scenario("formation", ['world.preset="lab"'])
    core = build_core(s)
    masses = [v.mass_kg for v in core.plant.true_vehicles]
    assert len(set(masses)) == 4 and all(abs(m / 0.5 - 1) < 0.06 for m in masses)
    assert all(s.model_params(i) == VehicleParams() for i in s.robot_ids)
    assert core.firmware.mass_kg.tolist() == [0.5] * 4  # the firmware knows the datasheet too


def test_lab_runs_are_deterministic_by_seed():
    def run(seed):
        core = build_core(load_scenario("formation", ['world.preset="lab"', f"fleet.seed={seed}"]))
        for i in range(4):
            core.set_state(i, p=(core.starts[i, 0], core.starts[i, 1], 1.0), rotor_thrust_n=1.2)
        for _ in range(50):
            for i in range(4):
                core.set_attitude_command(i, 4.9, LEVEL, ZERO3)
            core.step(10)
        return core.truth()
    a, b, c = run(1), run(1), run(2)
    for k in ("p", "q", "w", "air", "rotor", "battery_v"):
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.allclose(a["p"], c["p"])


def test_truth_carries_the_air_optionally():
    base = dict(id=2, t_ns=10, p=np.ones(3), v=np.zeros(3), q=np.array(LEVEL), w=np.zeros(3), f=np.ones(4))
    t = Truth(**base, air_mps=[0.1, 0.0, -6.5], downwash_mps=[0.0, 0.0, -6.6], rotor_radps=[469.0] * 4,
              battery_v=11.7)
    u = Truth.from_bytes(t.to_bytes(), expect_id=2)
    np.testing.assert_array_equal(u.air_mps, [0.1, 0.0, -6.5])
    assert u.battery_v == 11.7 and u.rotor_radps.shape == (4,)
    plain = Truth.from_bytes(Truth(**base).to_bytes())
    assert plain.air_mps is None and plain.battery_v is None
