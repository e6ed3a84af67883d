"""The agent's 100 Hz loop in plain floats (issue 11 item 3, docs/performance.md): every rewritten piece
gives the numbers of the array formulation it replaced — to the bit where the float operations are the
same ones, to rounding where numpy's matmul / arctan2 were replaced (FMA, SIMD libm).

The old formulations are written out here as they were, so the comparison does not depend on the code
under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from formflight.agent.core import _percentile_us, _thrust_axis_and_rate
from formflight.agent.neighbours import NeighbourTable
from formflight.agent.predictor import ActuationHistory, InnerLoopModel, PredictorConfig, StatePredictor
from formflight.agent.se3 import FlatReference, PositionGains, SE3PositionController
from formflight.wire.geometry import quat_to_rot, yaw_of
from formflight.wire.poly import MAX_DERIVATIVE, PiecewisePolynomial, derivative_coeffs
from formflight.wire.scenario import load_scenario
from formflight.wire.vehicle import VehicleParams
from tests.conftest import SCENARIOS

S = 1_000_000_000


def _old_scalar_derivatives(plan: PiecewisePolynomial, t_ns: int, up_to: int) -> np.ndarray:
    """The scalar path of PiecewisePolynomial.derivatives before issue 11 item 3: Horner on a zero-padded
    (derivatives × axes × powers) table, in numpy."""
    m, a, n1 = plan.coeffs.shape
    table = np.zeros((m, MAX_DERIVATIVE + 1, a, n1))
    for r in range(MAX_DERIVATIVE + 1):
        if r < n1:
            dc = derivative_coeffs(plan.coeffs, r)
            table[:, r, :, : dc.shape[-1]] = dc
    t_rel = (int(t_ns) - plan.t0_ns) * 1e-9
    end = float(plan.knots_s[-1])
    if t_rel <= 0.0:
        k, tau = 0, 0.0
    elif t_rel >= end:
        k, tau = m - 1, float(plan.durations_s[-1])
    else:
        k = min(max(int(np.searchsorted(plan.knots_s, t_rel, side="right")) - 1, 0), m - 1)
        tau = t_rel - float(plan.knots_s[k])
    c = table[k]
    acc = c[: up_to + 1, :, -1].copy()
    for j in range(n1 - 2, -1, -1):
        acc *= tau
        acc += c[: up_to + 1, :, j]
    if not 0.0 <= t_rel <= end:
        acc[1:] = 0.0
    return acc


@pytest.mark.parametrize("degree", [0, 1, 3, 7, 9])
def test_plan_derivatives_in_floats_are_the_padded_numpy_horner(degree):
    rng = np.random.default_rng(degree)
    plan = PiecewisePolynomial(t0_ns=2 * S, durations_s=rng.uniform(0.2, 1.5, 3),
                               coeffs=rng.normal(size=(3, 4, degree + 1)))
    knots = [plan.t0_ns + int(round(k * S)) for k in plan.knots_s]
    times = [0, plan.t0_ns, plan.t_end_ns, plan.t_end_ns + 7, *knots,
             *rng.integers(plan.t0_ns - S, plan.t_end_ns + S, 50)]
    for t in times:
        for up_to in range(MAX_DERIVATIVE + 1):
            want = _old_scalar_derivatives(plan, int(t), up_to)
            assert plan.derivatives_list(int(t), up_to) == want.tolist()
            assert np.array_equal(plan.derivatives(int(t), up_to), want)
        for r in range(MAX_DERIVATIVE + 1):
            assert np.array_equal(plan.evaluate(int(t), r), _old_scalar_derivatives(plan, int(t), r)[r])


def _old_advance(h: ActuationHistory, t_ns: int) -> None:
    """ActuationHistory.advance before issue 11 item 3: per-axis loops on lists."""
    end_ms = (int(t_ns) + 500_000) // 1_000_000
    m = h.model
    w2, c, dt, dec = m.omega2_rad_s2, m.damping_per_s, h._dt, h._decay
    gain = 1.0 - dec
    inv_m = 1.0 / m.mass_kg
    b, bd, al, V, P, q = h.b, h.bd, h.al, h._V, h._P, h._queue
    while h._now_ms < end_ms:
        while q and q[0][0] <= h._now_ms:
            h._cmd = q.pop(0)[1:]
        f_d, b_d, bdot_d = h._cmd
        h.f = dec * h.f + gain * f_d
        for k in range(3):
            u = w2 * (b_d[k] - b[k]) + c * (bdot_d[k] - bd[k])
            al[k] = dec * al[k] + gain * u
            bd[k] += dt * al[k]
            b[k] += dt * bd[k]
        nb = math.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
        s = h.f * inv_m / nb
        a = (s * b[0], s * b[1], s * b[2])
        for k in range(3):
            P[k] += dt * V[k] + 0.5 * dt * dt * a[k]
            V[k] += dt * a[k]
        h._now_ms += 1
        h._ring[h._now_ms % h._cap] = (V[0], V[1], V[2], P[0], P[1], P[2])


def test_actuation_history_unrolled_is_the_per_axis_loop():
    rng = np.random.default_rng(1)
    model = InnerLoopModel(mass_kg=0.53, motor_tau_s=0.03)
    new, old = ActuationHistory(model, 0.2, t0_ns=3_000_000), ActuationHistory(model, 0.2, t0_ns=3_000_000)
    t = 3_000_000
    for _ in range(400):
        t += int(rng.integers(1, 25)) * 1_000_000 + int(rng.integers(0, 999_999))
        # commands acting a few ms ahead, sometimes with a shorter delay than the last (queue reordered)
        t_act = t + int(rng.integers(0, 12_000_000))
        cmd = (float(rng.uniform(3, 7)), rng.normal(size=3) * 0.1 + [0, 0, 1], rng.normal(size=3) * 0.3)
        for h in (new, old):
            h.command(t_act, *cmd)
        new.advance(t)
        _old_advance(old, t)
        assert new._ring == old._ring and new._now_ms == old._now_ms
        assert (new.f, new.b, new.bd, new.al, new._V, new._P) == (old.f, old.b, old.bd, old.al, old._V, old._P)


def test_predict_floats_is_predict():
    rng = np.random.default_rng(2)
    pred = StatePredictor(InnerLoopModel(), PredictorConfig())
    t = 0
    for k in range(300):
        t += 10_000_000
        pred.measure(t - 25_000_000, [0.01 * k, 0.0, 1.0 + 0.001 * k] + rng.normal(size=3) * 1e-3, [0.0, 0.0, 0.0],
                     airborne=k > 5)
        p, v, a, d, kap, b3 = pred.predict_floats(t + 8_000_000)
        got = pred.predict(t + 8_000_000)
        assert (got.p.tolist(), got.v.tolist(), got.a.tolist(), got.d.tolist(), got.effectiveness, got.b3.tolist()) \
            == (list(p), list(v), list(a), list(d), kap, list(b3))
        pred.command(t + 8_000_000, 4.9 + 0.1 * math.sin(k), (0.01, 0.0, 1.0), (0.0, 0.02, 0.0))


@pytest.mark.parametrize("lead", [False, True])
def test_update_floats_is_update(lead):
    rng = np.random.default_rng(3)
    params = VehicleParams()
    ctrl = SE3PositionController(params, PositionGains(), InnerLoopModel() if lead else None)
    for _ in range(300):
        d = rng.normal(size=(5, 4)) * [[1, 1, 1, 3], [1, 1, 1, 1], [3, 3, 3, 1], [5, 5, 5, 1], [20, 20, 20, 1]]
        p, v, q, w = rng.normal(size=3), rng.normal(size=3), rng.normal(size=4), rng.normal(size=3)
        extra = {}
        if rng.random() < 0.7:
            extra = {"disturbance": rng.normal(size=3), "thrust_axis": np.array([0.1, 0.0, 1.0]) / math.hypot(0.1, 1.0),
                     "acceleration": rng.normal(size=3), "effectiveness": float(rng.uniform(0.8, 1.2))}
        want = ctrl.update(p, v, q, w, FlatReference.from_derivatives(d), **extra)
        want_state = (ctrl.last_force_n.tolist(), ctrl.tilt_limited, ctrl.thrust_limited)
        floats = {k: (x.tolist() if isinstance(x, np.ndarray) else x) for k, x in extra.items()}
        f, q_d, w_d = ctrl.update_floats(p.tolist(), v.tolist(), q, d.tolist(), **floats)
        assert (f, list(q_d), list(w_d)) == (want.thrust_n, want.q_d.tolist(), want.w_d.tolist())
        assert (ctrl.last_force_n.tolist(), ctrl.tilt_limited, ctrl.thrust_limited) == want_state
    # rows 0..3 only: no snap, as FlatReference.from_derivatives
    d = rng.normal(size=(4, 4))
    want = ctrl.update(p, v, q, w, FlatReference.from_derivatives(d))
    assert ctrl.update_floats(p.tolist(), v.tolist(), q, d.tolist())[0] == want.thrust_n


def test_command_axis_and_rate_in_floats_match_the_rotation_matrix():
    """b_d = R_d e3 and R_d (Ω_d × e3): the old code built R_d with quat_to_rot and multiplied in numpy
    (BLAS: fused multiply-adds), so they agree to rounding, not to the bit."""
    rng = np.random.default_rng(4)
    for _ in range(2000):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w = rng.normal(size=3)
        R = quat_to_rot(q)
        b, bdot = _thrust_axis_and_rate(q.tolist(), w.tolist())
        assert list(b) == R[:, 2].tolist()  # the same float expressions as quat_to_rot's
        np.testing.assert_allclose(bdot, R @ np.array([w[1], -w[0], 0.0]), rtol=0, atol=4e-16 * (1 + np.abs(w).max()))
        old = float(np.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2)))  # numpy's, before
        assert yaw_of(q) == pytest.approx(old, abs=1e-15)


def test_status_percentiles_are_numpys():
    rng = np.random.default_rng(5)
    for n in [*range(1, 60), 199, 480, 2001]:
        x = rng.lognormal(-7.0, 1.0, n).tolist()
        want = np.percentile(np.asarray(x) * 1e6, (50, 99)).tolist()
        assert [_percentile_us(sorted(x), 50), _percentile_us(sorted(x), 99)] == want


def test_solve_times_are_a_window_and_its_percentiles_numpys():
    """An hour's flight keeps the last _SOLVE_WINDOW solve times (sorted beside them), not every one: the status
    percentiles are numpy's over that window, the count is of every solve."""
    from formflight.agent.core import _SOLVE_WINDOW, AgentCore

    core = AgentCore(load_scenario(SCENARIOS / "formation.toml"), 2)
    rng = np.random.default_rng(6)
    x = rng.lognormal(-7.0, 1.0, _SOLVE_WINDOW + 777).tolist()
    for v in x:
        core._record_solve(v)
    window = x[-_SOLVE_WINDOW:]
    assert list(core.solve_s) == window and core._solve_sorted == sorted(window)
    fig = core._status(0)["figures"]
    assert [fig["solve_us_p50"], fig["solve_us_p99"]] == np.percentile(np.asarray(window) * 1e6, (50, 99)).tolist()
    assert fig["solves"] == len(x)


class _NoFastPath(NeighbourTable):
    def update(self, t_ns):
        self._weights_row = None  # always the full evaluation
        return super().update(t_ns)


def test_neighbour_table_skip_when_nothing_moved_gives_the_same_events():
    rng = np.random.default_rng(6)
    plan = PiecewisePolynomial(0, np.array([1.0]), np.zeros((1, 4, 8)))
    row = {1: 0.5, 2: 0.3, 3: 0.2}
    a, b = NeighbourTable(4, row, 0.3, others=[5]), _NoFastPath(4, row, 0.3, others=[5])
    t = 0
    for _ in range(3000):
        t += 10_000_000
        u = rng.random()
        j = int(rng.integers(1, 6))
        new_row = {1: 0.6, 2: 0.4} if rng.random() < 0.5 else row
        for tab in (a, b):
            if u < 0.25:
                tab.on_plan(j, plan, t)
            elif u < 0.26:
                tab.distrust(j, t)
            elif u < 0.265:
                tab.set_row(new_row)
        ea, eb = a.update(t), b.update(t)
        assert ea == eb
        assert (a.weights, a.alive, a.isolated, a.plans.keys()) == (b.weights, b.alive, b.isolated, b.plans.keys())
