"""The controller that survives the lab (issue 10 item 3): latency compensation, disturbance observer,
gains chosen for a delay margin, direction-first saturation — unit tests of the pure cores, and
closed loops of the real agent core against the real world core and vehicle links, in process
(the same lockstep sequence as the processes, without Zenoh; deterministic).

Thresholds are about 1.5x what these runs measure (docs/control.md has the figures).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from formflight.agent.core import AgentCore, command_path_delay_s
from formflight.agent.margins import LoopDelays, axis_margins
from formflight.agent.predictor import (
    ActuationHistory,
    InnerLoopModel,
    PredictorConfig,
    StatePredictor,
    observer_gains,
)
from formflight.agent.se3 import FlatReference, PositionGains, lead_force, saturate_force
from formflight.tools.inprocess import fly_in_process
from formflight.wire.scenario import load_scenario
from formflight.wire.vehicle import GRAVITY_MPS2, FirmwareGains, VehicleParams

MS = 1_000_000
S = 1_000_000_000
LATENCY = ("netem.vehicle.state={delay_ms=40, jitter_ms=5}", "netem.vehicle.cmd={delay_ms=10, success_prob=0.9}")


# ----------------------------------------------------------------------------- in-process fleet


def _fly(name: str, overrides=()):
    """Fly a scenario through AgentCore + WorldCore + VehicleLinks in the world process's lockstep
    order (tools.inprocess); return {robot: tracking errors over the track window (m)} and the pairwise
    shape RMS (m)."""
    s = load_scenario(name, list(overrides))
    run = fly_in_process(s)
    ids, ts, truth, plans = [r.id for r in s.vehicle_robots], run.ts, run.truth, run.plans
    t0, t1 = int(s.leader.start_s * S), int(s.track_end_s * S)
    win = (ts >= t0) & (ts <= t1)
    errors = {}
    for i in ids:
        sent_t = np.array([t for t, _ in plans[i]])
        which = np.searchsorted(sent_t, ts[win], side="right") - 1
        ref = np.array([plans[i][k][1].evaluate(int(t))[:3] for k, t in zip(which, ts[win], strict=True)])
        errors[i] = np.linalg.norm(np.array(truth[i])[win] - ref, axis=1)
    shape = {}
    if s.formation is not None:
        late = (ts >= t0 + 2 * S) & (ts <= t1)
        for a in ids:
            for b in ids:
                if a < b:
                    d = (np.array(truth[b])[late] - np.array(truth[a])[late]
                         - (s.shape_vector(b) - s.shape_vector(a))[:3])
                    shape[(a, b)] = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    return errors, shape


# ----------------------------------------------------------------------------- observer and predictor


def test_observer_gains_place_the_poles():
    h, poles = 0.01, (30.0, 30.0, 1.0)
    lp, lv, ld = observer_gains(h, poles)
    phi = np.array([[1.0, h, h * h / 2], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    err = (np.eye(3) - np.outer([lp, lv, ld], [1.0, 0.0, 0.0])) @ phi
    got = np.sort(np.abs(np.linalg.eigvals(err)))
    np.testing.assert_allclose(got, np.sort(np.exp(-np.array(poles) * h)), rtol=1e-5)


def test_inner_loop_model_matches_the_firmware_tilt_response():
    """The nominal model the predictor runs reproduces the world's attitude loop + motors: a 0.1 rad
    pitch step in hover, compared with MuJoCo + firmware (motor-lag lead included) over 0.4 s (measured max gap
    1.54 % of the step: the lead acts on rotor speed, thrust goes as its square)."""
    from formflight.world.core import WorldCore
    from formflight.world.mocap import MocapConfig

    vp = VehicleParams()
    core = WorldCore([vp], np.array([[0.0, 0.0, 0.0, 0.0]]), FirmwareGains(), MocapConfig(noise_pos_m=0.0,
                                                                                          noise_att_rad=0.0))
    core.set_state(0, p=np.array([0.0, 0.0, 2.0]), rotor_thrust_n=np.full(4, vp.mass_kg * GRAVITY_MPS2 / 4))
    th = 0.1
    q_d = np.array([math.cos(th / 2), 0.0, math.sin(th / 2), 0.0])
    f = vp.mass_kg * GRAVITY_MPS2 / math.cos(th)
    model = ActuationHistory(InnerLoopModel.from_vehicle(vp), 1.0)
    model.reset(vp.mass_kg * GRAVITY_MPS2, (0.0, 0.0, 1.0))
    model.command(0, f, (math.sin(th), 0.0, math.cos(th)), (0.0, 0.0, 0.0))
    gap = 0.0
    for k in range(1, 401):
        core.set_attitude_command(0, f, q_d, np.zeros(3))
        core.step(1)
        model.advance(k * MS)
        R = core.data.xmat[1].reshape(3, 3)
        b = model.thrust_axis()
        gap = max(gap, abs(math.atan2(R[0, 2], R[2, 2]) - math.atan2(b[0], b[2])))
    assert gap < 0.023 * th


def _synthetic_flight(kappa=1.1, d=(0.3, -0.2), delay_ms=45, jitter_ms=5, loss=0.1, seconds=8.0, seed=3,
                      drag=(0.0, 0.0, 0.0), config=None, ref_amp=0.3, ref_w=0.8):
    """A vehicle that IS the nominal inner loop, but with thrust effectiveness κ, a horizontal push d and
    a drag −D v, flown by commands from a PD on the predictor; samples arrive late, jittered and lost.
    Returns the predictor and the true positions (ms → p) and the x tracking errors after 4 s."""
    rng = np.random.default_rng(seed)
    model = InnerLoopModel()
    plant = ActuationHistory(model, 1.0)
    pred = StatePredictor(model, config or PredictorConfig())
    errs = []
    p_true, v_true = np.array([0.0, 0.0, 1.0]), np.zeros(3)
    hist = {}  # ms → true position
    m, g = model.mass_kg, GRAVITY_MPS2
    t_cmd = 10 * MS
    for t_ms in range(int(seconds * 1000)):
        # plant step (1 ms): a = κ F/m − g e3 + d
        plant.advance(t_ms * MS)
        F = np.array(plant.specific_thrust())
        a = kappa * F - np.array([0.0, 0.0, g]) + np.array([d[0], d[1], 0.0]) - np.asarray(drag) * v_true
        v_true = v_true + a * 1e-3
        p_true = p_true + v_true * 1e-3
        hist[t_ms] = p_true.copy()
        if t_ms % 10:
            continue
        t_ns = t_ms * MS
        age = delay_ms + rng.uniform(0, jitter_ms)
        if rng.uniform() > loss:
            t_meas = t_ms - int(age)
            if t_meas >= 0:
                pred.measure(t_meas * MS, hist[t_meas], airborne=True)
        if not pred.initialised:
            pred.measure(t_ns, p_true, airborne=True)
        pr = pred.predict(t_ns + t_cmd)
        tau = t_ms * 1e-3
        ref = np.array([ref_amp * math.sin(ref_w * tau), 0.0, 1.0])
        ref_v = np.array([ref_amp * ref_w * math.cos(ref_w * tau), 0.0, 0.0])
        ref_a = np.array([-ref_amp * ref_w**2 * math.sin(ref_w * tau), 0.0, 0.0])
        if tau > 4.0:
            errs.append(p_true[0] - ref_amp * math.sin(ref_w * tau))
        u = -9.0 * (pr.p - ref) - 6.6 * (pr.v - ref_v) + ref_a - pr.d + np.array([0.0, 0.0, g])
        Fd = m * u / pr.effectiveness
        f = float(np.linalg.norm(Fd))
        b = Fd / f
        plant.command(t_ns + t_cmd, f, b, (0.0, 0.0, 0.0))
        pred.command(t_ns + t_cmd, f, b, (0.0, 0.0, 0.0))
    return pred, hist, np.array(errs)


def test_predictor_learns_thrust_effectiveness_and_push_and_predicts_through_the_delay():
    pred, _, _ = _synthetic_flight()
    assert pred.kappa == pytest.approx(1.1, abs=0.01)
    np.testing.assert_allclose(pred.d[:2], [0.3, -0.2], atol=0.02)
    assert pred.d[2] == 0.0


def test_drag_is_learnt_and_cancelled():
    """A drag of 0.5 /s in x (the lab's rotor drag is of that order) on a 1.2 m/s sway: the estimate
    reaches 0.46 /s and the tracking error halves against no drag model (`drag_rate` 0): RMS 24 mm
    against 51 mm measured (this synthetic loop sends no lead through the inner loop: the rest is its
    lag)."""
    kw = dict(d=(0.0, 0.0), kappa=1.0, drag=(0.5, 0.0, 0.0), seconds=20.0, ref_amp=1.0, ref_w=1.2, loss=0.0)
    pred, _, err = _synthetic_flight(**kw)
    _, _, err0 = _synthetic_flight(config=PredictorConfig(drag_rate=0.0), **kw)
    assert pred.drag[0] == pytest.approx(0.5, abs=0.1)
    rms, rms0 = np.sqrt(np.mean(err**2)), np.sqrt(np.mean(err0**2))
    assert rms < rms0 / 1.5


def test_prediction_error_through_45_ms_of_jittered_lossy_samples():
    """Predict to the command's action time from a sample 45-50 ms old (10 % lost), then compare
    with the truth when it comes: sub-millimetre once κ and d are learnt (measured 0.05 mm)."""
    rng = np.random.default_rng(5)
    model = InnerLoopModel()
    plant = ActuationHistory(model, 1.0)
    pred = StatePredictor(model)
    p, v = np.array([0.0, 0.0, 1.0]), np.zeros(3)
    hist, predicted = {}, {}
    for t_ms in range(8000):
        plant.advance(t_ms * MS)
        a = 1.1 * np.array(plant.specific_thrust()) - [0.0, 0.0, GRAVITY_MPS2] + [0.2, 0.1, 0.0]
        v = v + a * 1e-3
        p = p + v * 1e-3
        hist[t_ms] = p.copy()
        if t_ms % 10:
            continue
        t_meas = t_ms - 45 - int(rng.uniform(0, 5))
        if t_meas >= 0 and rng.uniform() > 0.1:
            pred.measure(t_meas * MS, hist[t_meas])
        elif not pred.initialised:
            pred.measure(t_ms * MS, p)
        pr = pred.predict((t_ms + 10) * MS)
        predicted[t_ms + 10] = pr.p
        ref = np.array([0.4 * math.sin(1.3 * t_ms * 1e-3), 0.2 * math.cos(0.9 * t_ms * 1e-3), 1.0])
        Fd = model.mass_kg * (-9.0 * (pr.p - ref) - 6.6 * pr.v - pr.d + [0.0, 0.0, GRAVITY_MPS2]) / pr.effectiveness
        f = float(np.linalg.norm(Fd))
        plant.command((t_ms + 10) * MS, f, Fd / f, (0.0, 0.0, 0.0))
        pred.command((t_ms + 10) * MS, f, Fd / f, (0.0, 0.0, 0.0))
    late = [np.linalg.norm(predicted[t] - hist[t]) for t in predicted if 5000 <= t < 8000]
    assert max(late) < 2e-4


def test_on_the_ground_the_estimates_hold_and_samples_are_used_once():
    pred = StatePredictor(InnerLoopModel(), PredictorConfig(disturbance_max_mps2=0.5))
    assert pred.measure(0, [0.0, 0.0, 0.05], airborne=False)
    assert not pred.measure(0, [0.0, 0.0, 0.05], airborne=False)  # the same sample twice
    for k in range(1, 200):  # motors off on the floor: the model says free fall, the floor says no
        pred.command(k * 10 * MS, 0.0, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
        pred.measure(k * 10 * MS, [0.0, 0.0, 0.05], airborne=False)
    assert pred.kappa == 1.0 and pred.d == [0.0, 0.0, 0.0]
    # Airborne with an impossible push: the horizontal estimate stays within its clamp (anti-windup).
    for k in range(200, 600):
        pred.command(k * 10 * MS, 4.905, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
        t = k * 10 * MS
        pred.measure(t, [0.5 * ((k - 200) * 0.01) ** 2 * 5.0, 0.0, 1.0], airborne=True)
    assert pred.d[0] == pytest.approx(0.5)


def test_command_path_delay_from_the_emulated_radio():
    s = load_scenario("single", [LATENCY[1]])
    assert command_path_delay_s(s) == pytest.approx(0.010)
    s = load_scenario("single", ["netem.vehicle.cmd={preset=\"zigbee\"}"])
    # zigbee: 5 ms + U[0, 5 ms] (mean 2.5) + airtime of one command at 57.6 kbps
    assert 0.0075 + 0.008 < command_path_delay_s(s) < 0.0075 + 0.025
    assert command_path_delay_s(load_scenario("single", ["control.cmd_delay_ms=7"])) == pytest.approx(0.007)
    # single.toml flies the lab: its ZigBee radio, 7.8 ms + U[0, 5] ms (docs/plant.md); none in "ideal".
    assert command_path_delay_s(load_scenario("single")) == pytest.approx(0.0103)
    assert command_path_delay_s(load_scenario("single", ['world.preset="ideal"'])) == 0.0


# ----------------------------------------------------------------------------- position loop pieces


def test_saturation_keeps_the_direction_then_the_magnitude():
    F = np.array([3.0, 4.0, 12.0])  # 13 N, within the tilt cone
    out, tilted, mag = saturate_force(F, 0.8, 10.0)
    assert not tilted and mag
    np.testing.assert_allclose(out / np.linalg.norm(out), F / 13.0)
    assert np.linalg.norm(out) == pytest.approx(10.0)
    F = np.array([6.0, 8.0, 4.9])  # leans 64°: keep F_z and the azimuth, lean back to 0.8 rad
    out, tilted, mag = saturate_force(F, 0.8, 100.0)
    assert tilted and not mag
    assert out[2] == pytest.approx(4.9)
    assert math.atan2(math.hypot(out[0], out[1]), out[2]) == pytest.approx(0.8)
    assert math.atan2(out[1], out[0]) == pytest.approx(math.atan2(8.0, 6.0))
    out, tilted, _ = saturate_force(np.array([1.0, 0.0, -2.0]), 0.8, 100.0)  # free fall asked for
    assert tilted and np.allclose(out, 0.0)


def test_lead_through_the_inner_loop_tracks_the_plan_force():
    """The planned force of a 1.5 m/s², 2 rad/s sway, sent through the nominal inner loop (10 ms holds,
    Ω_d from the plan's jerk) with and without the lead: the lead cuts the worst force error 3x
    (measured 0.017 N → 0.0054 N)."""
    model = InnerLoopModel()
    m = model.mass_kg

    def ref(t):
        w, A = 2.0, 1.5 / 4.0
        c, s = math.cos(w * t), math.sin(w * t)
        return FlatReference(position=np.array([A * s, 0, 1.0]), velocity=np.array([A * w * c, 0, 0]),
                             acceleration=np.array([-A * w * w * s, 0, 0]), jerk=np.array([-A * w**3 * c, 0, 0]),
                             snap=np.array([A * w**4 * s, 0, 0]), yaw=0.0)

    def run(lead: bool) -> float:
        h = ActuationHistory(model, 1.0)
        r0 = ref(0.0)
        h.reset(float(np.linalg.norm(m * (r0.acceleration + [0, 0, GRAVITY_MPS2]))), (0.0, 0.0, 1.0))
        worst = 0.0
        for k in range(600):
            r = ref(k * 0.01)
            want = m * (r.acceleration + [0, 0, GRAVITY_MPS2])
            F = lead_force(r, m, model) if lead else want
            f = float(np.linalg.norm(F))
            b = F / f
            n = np.linalg.norm(want)  # the rate feed-forward the controller sends: ḃ of the plan's force
            h.command(k * 10 * MS, f, b, (m * r.jerk - np.dot(b, m * r.jerk) * b) / n)
            h.advance(k * 10 * MS)
            if k > 200:
                worst = max(worst, float(np.linalg.norm(np.array(h.specific_thrust()) * m - want)))
        return worst

    without, with_lead = run(False), run(True)
    assert with_lead < 0.008 and without > 2.0 * with_lead


def test_gains_give_the_stated_margins():
    """docs/control.md §4: at the plant input, x/y axis, ω_n = 5, ζ = 0.9, β = 0.7, observer (30, 30, 4), the
    firmware's loop beneath (ω_a = 25 rad/s, ζ 0.8, rotors at 15 ms): PM 33°, delay margin 66 ms, GM 6.8 dB
    with the nominal delays; PM 26°, 61 ms, GM 4.8 dB with 45 + 10 ms compensated; z 27°, 65 ms. The
    requirement: delay margin ≥ 55 ms, PM ≥ 25°, GM ≥ 4.5 dB. The same gains on the former firmware
    (ω_a = 15 rad/s behind the 50 ms lag) fail it, and the paper's loop (no predictor) has 28 ms."""
    g = PositionGains.from_bandwidth(0.5)
    assert g.k_r == pytest.approx((12.5,) * 3) and g.k_v == pytest.approx((4.5,) * 3) and g.rate_feedback == 0.7
    inner = InnerLoopModel.from_vehicle(VehicleParams())
    assert inner.motor_tau_s == 0.015 and inner.omega2_rad_s2 == 625.0 and inner.damping_per_s == 40.0
    kp, kv = 25.0, 9.0
    xy = lambda s: inner.tilt_response(s, 0.7)  # noqa: E731
    obs = (30.0, 30.0, 4.0)
    nom = axis_margins(kp, kv, obs, xy, LoopDelays())
    lat = axis_margins(kp, kv, obs, xy, LoopDelays(state_s=0.045, cmd_s=0.010))
    z = axis_margins(kp, kv, obs, inner.thrust_response, LoopDelays(state_s=0.045, cmd_s=0.010))
    assert nom.phase_deg > 32.0 and nom.delay_s > 0.064 and nom.gain_db > 6.5 and nom.modulus > 0.45
    assert lat.phase_deg > 25.0 and lat.delay_s > 0.055 and lat.gain_db > 4.5
    assert z.phase_deg > 25.0 and z.delay_s > 0.055
    before = InnerLoopModel()  # the former firmware: 450 / 31.5 behind the 50 ms lag
    old_fw = axis_margins(kp, kv, obs, lambda s: before.tilt_response(s, 0.7), LoopDelays(state_s=0.045, cmd_s=0.010))
    assert old_fw.delay_s < 0.055 and old_fw.gain_db < 4.5
    old = axis_margins(25.0, 9.0, (30.0, 30.0, 1.0), before.tilt_response, LoopDelays(), predict=False)
    assert 0.02 < old.delay_s < 0.035
    old_lat = axis_margins(25.0, 9.0, (30.0, 30.0, 1.0), before.tilt_response,
                           LoopDelays(state_s=0.045, cmd_s=0.010), predict=False)
    assert old_lat.phase_deg < 0.0


# ----------------------------------------------------------------------------- closed loops, in process


def test_single_baseline_is_not_worse():
    """single.toml (the lab plant), 16 s: leader median 0.28 cm, p95 0.63 cm measured (1.06 / 2.42 cm with the
    former firmware and gains; 4.89 cm with the paper's eq. (2) before issue 10)."""
    err, _ = _fly("single")
    assert np.median(err[1]) < 0.0042 and np.percentile(err[1], 95) < 0.0095


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
def test_single_with_latency_and_command_loss():
    """Lab plant + 40 ms (+0-5 ms) state latency, 10 ms command delay, 10 % command loss: median 0.35 cm,
    p95 0.77 cm measured (issue target ≤ 3 cm; 33.5 cm before). Without the predictor: 2.19 cm."""
    err, _ = _fly("single", LATENCY)
    assert np.median(err[1]) < 0.0053 and np.percentile(err[1], 95) < 0.0115
    err, _ = _fly("single", (*LATENCY, "control.predict=false"))
    assert np.median(err[1]) > 0.015


def test_single_with_a_heavier_vehicle():
    """Lab plant, the vehicle 10 % heavier than the model: median 0.24 cm, p95 0.48 cm measured (target ≤ 1 cm;
    a steady 3.9 cm before)."""
    err, _ = _fly("single", ("robot[0].world_vehicle={mass_kg=0.55}",))
    assert np.median(err[1]) < 0.0036 and np.percentile(err[1], 95) < 0.0072


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
def test_measured_delay_margin():
    """Unmodelled command delay (the predictor told 0 ms): 70 ms still flies (p95 0.44 cm), 80 ms does not
    (p95 18 cm and growing; 74 ms rings at p95 2.2 cm) — the analysis says 66 ms (x, y) and 71 ms (z)."""
    err, _ = _fly("single", ("netem.vehicle.cmd={delay_ms=70}", "control.cmd_delay_ms=0"))
    assert np.percentile(err[1], 95) < 0.0066
    err, _ = _fly("single", ("netem.vehicle.cmd={delay_ms=80}", "control.cmd_delay_ms=0"))
    assert np.percentile(err[1], 95) > 0.05


def test_formation_fastest_speed_trial():
    """paper/speed_course.toml (the lab plant) at 9 s (3.47 m/s, 6.24 m/s² planned), with 40 ms state latency
    and 10 % command loss on top: every robot's p95 4.25-4.60 cm, worst pair's shape RMS 0.56 cm measured
    (targets 10 / 5 cm; 8.2-9.2 cm and 2.53 cm with the former firmware and gains, without the latency)."""
    err, shape = _fly("paper/speed_course", LATENCY)
    for i, e in err.items():
        assert np.percentile(e, 95) < 0.069, i
    assert max(shape.values()) < 0.0085


def test_formation_in_wind_with_gusts():
    """formation.toml (the lab plant) in 3 m/s of wind with 1 m/s Dryden gusts: leader median 2.69 cm, worst
    robot median 2.69 cm, worst pair's shape RMS 2.64 cm measured (targets ≤ 3 cm and ≤ 3 cm; 7.0 cm and
    5.4 cm with the former firmware and gains). A gust is a force the agent cannot see coming: what is left
    is the disturbance observer's 4 /s and the position loop's 5 rad/s against ~0.5 m/s² of gust drag."""
    err, shape = _fly("formation", ("world.wind.mean_mps=[3, 0, 0]", "world.wind.gust_std_mps=1.0"))
    assert max(np.median(e) for e in err.values()) < 0.03
    assert max(shape.values()) < 0.03


@pytest.mark.parametrize("override, path", [
    ("control.rate_feedback=1.5", "control.rate_feedback"),
    ("control.cmd_delay_ms=-1", "control.cmd_delay_ms"),
    ("control.state_latency_ms=300", "control.state_latency_ms"),
    ("control.observer_poles_rad_s=[30, 30, 0]", "control.observer_poles_rad_s"),
    ("control.omega_n_rad_s=0", "control.omega_n_rad_s"),
    ("control.max_tilt_rad=1.7", "control.max_tilt_rad"),
    ("control.predict=1", "control.predict"),
    ("formation.knots_s=[0.5, 0.4]", "formation.knots_s"),
    ("formation.knots_s=[1.5]", "formation.knots_s"),
    ("formation.continuity=11", "formation.continuity"),
    ("formation.degree=14", "formation.degree"),
])
def test_new_keys_are_validated_with_their_path(override, path):
    from formflight.wire.scenario import ScenarioError

    with pytest.raises(ScenarioError, match=path.replace(".", r"\.")):
        load_scenario("formation", [override])


def test_new_keys_reach_the_agent():
    s = load_scenario("formation", ["control.omega_n_rad_s=2.5", "control.zeta=1.3", "control.rate_feedback=0.2",
                                    "formation.degree=7", "formation.knots_s=[0.3]", "control.cmd_delay_ms=12"])
    leader, follower = AgentCore(s, 1), AgentCore(s, 2)
    assert leader.controller.gains.k_r[0] == pytest.approx(0.5 * 2.5**2)
    assert leader.controller.gains.k_v[0] == pytest.approx(2 * 1.3 * 2.5 * 0.5)
    assert leader.controller.gains.rate_feedback == 0.2
    assert leader.cmd_delay_ns == 12 * MS and leader.predictor is not None
    assert follower.horizon.config.degree == 7 and follower.horizon.config.knots_s == (0.3,)
    off = AgentCore(load_scenario("single", ["control.predict=false"]), 1)
    assert off.predictor is None and off.controller.gains.rate_feedback == 0.0
