"""Plan plausibility (shell/guard.py) and the bounded counters and rate limits, without Zenoh: the
issue's plan probes one by one, each refused with its reason, and the real streams taken."""

from __future__ import annotations

import numpy as np
import pytest

from formflight.agent.fsm import smooth_transfer
from formflight.shell.guard import BoundedCounter, PlanGuard, PlanLimits, RateLimit
from formflight.wire.messages import Plan
from formflight.wire.poly import PiecewisePolynomial

MS = 1_000_000
S = 1_000_000_000
TICK = 10 * MS


def _guard(**kw) -> PlanGuard:
    return PlanGuard(PlanLimits(max_span_s=30.0, **kw), TICK, takeover_ns=S)


def _plan(poly: PiecewisePolynomial, seq: int, t_ns: int, session: int = 0xAB, i: int = 1) -> Plan:
    return Plan.from_polynomial(i, seq, t_ns, "leader", poly, session=session)


def _hover(t0_ns: int, x: float = 0.0, z: float = 1.0) -> PiecewisePolynomial:
    c = np.zeros((1, 4, 8))
    c[0, 0, 0], c[0, 2, 0] = x, z
    return PiecewisePolynomial(t0_ns, np.array([1.0]), c)


def test_a_smooth_stream_is_taken_and_a_rebroadcast_costs_no_envelope_check():
    g = _guard()
    course = smooth_transfer(5 * S, 4.0, np.array([0, 0, 1.0, 0]), np.array([3.0, 1.0, 1.5, 0.5]))
    for k in range(50):
        t = 5 * S + k * 100 * MS
        v, poly = g.offer(_plan(course, k + 1, t), t + TICK)
        assert v, v.detail
        assert poly is not None
    assert g.total_refused == 0 and g.accepted[1] == 50


@pytest.mark.parametrize("make, reason", [
    # the probes: moved 5 m, 50 m/s, t0 = 2^62, plus span, segments and z
    (lambda t: _hover(t, x=5.0), "jump"),
    (lambda t: smooth_transfer(t, 0.2, np.array([0, 0, 1.0, 0]), np.array([6.0, 0, 1.0, 0])), "speed"),
    (lambda t: _hover(2**62), "starts_late"),
    (lambda t: PiecewisePolynomial(t, np.full(40, 1.0), np.zeros((40, 4, 8)) + [[[0]] * 2 + [[1.0]] + [[0]]]),
     "span"),
    (lambda t: _hover(t, z=-3.0), "below_ground"),
])
def test_each_implausible_plan_is_refused_with_its_reason(make, reason):
    g = _guard()
    assert g.offer(_plan(_hover(0), 1, 0), TICK)[0]
    t = 20 * TICK
    v, poly = g.offer(_plan(make(t), 2, t), t + TICK)
    assert not v and v.reason == reason and poly is None, v
    assert g.refused[(1, reason)] == 1
    assert "robot 1" in v.detail
    # and the real stream goes on
    assert g.offer(_plan(_hover(0), 3, t + TICK), t + 2 * TICK)[0]


def test_accel_and_jerk_envelope():
    g = _guard(max_speed_mps=100.0)
    t = 0
    fast = smooth_transfer(t, 0.5, np.array([0, 0, 1.0, 0]), np.array([3.0, 0, 1.0, 0]))  # ~90 m/s^2
    v, _ = g.offer(_plan(fast, 1, t), TICK)
    assert not v and v.reason == "accel"
    g = _guard(max_speed_mps=100.0, max_accel_mps2=1000.0, max_jerk_mps3=100.0)
    v, _ = g.offer(_plan(fast, 1, t), TICK)
    assert not v and v.reason == "jerk"


def test_newest_is_the_highest_sequence_of_the_session_not_the_latest_start():
    g = _guard()
    assert g.offer(_plan(_hover(0), 10, 0), TICK)[0]
    # an old copy (reordered by the network) is refused, though it starts later
    v, _ = g.offer(_plan(_hover(5 * TICK), 9, 0), 2 * TICK)
    assert not v and v.reason == "stale_seq"
    # a forger without the session, while the sender speaks
    v, _ = g.offer(_plan(_hover(0), 11, TICK, session=0x1), 2 * TICK)
    assert not v and v.reason == "session_conflict"
    # a restart (new session) once the old one fell quiet for the takeover time
    assert g.offer(_plan(_hover(0), 1, 200 * TICK, session=0x2), 200 * TICK)[0]


def test_the_jump_allowance_grows_with_the_age_of_the_previous_plan():
    g = _guard(jump_m=0.3, drift_mps=3.0)
    assert g.offer(_plan(_hover(0), 1, 0), TICK)[0]
    # 1 m away 0.5 s later: 0.3 + 3 · 0.5 = 1.8 m allowed
    assert g.offer(_plan(_hover(50 * TICK, x=1.0), 2, 50 * TICK), 50 * TICK)[0]
    v, _ = g.offer(_plan(_hover(51 * TICK, x=2.0), 3, 51 * TICK), 51 * TICK)
    assert not v and v.reason == "jump"


def test_repeated_refusals_distrust_the_sender_once():
    g = _guard(distrust_after=3)
    assert g.offer(_plan(_hover(0), 1, 0), TICK)[0]
    verdicts = [g.offer(_plan(_hover(k * TICK, x=5.0), k + 1, k * TICK), k * TICK)[0] for k in range(1, 6)]
    assert [v.distrust for v in verdicts] == [False, False, True, False, False]
    # a stale copy says nothing about the sender: it neither counts towards nor resets the run
    assert g.offer(_plan(_hover(6 * TICK), 1, 6 * TICK), 6 * TICK)[0].reason == "stale_seq"
    assert g.offer(_plan(_hover(7 * TICK), 8, 7 * TICK), 7 * TICK)[0]  # taken: the run resets
    vs = [g.offer(_plan(_hover((8 + k) * TICK, x=5.0), 9 + k, (8 + k) * TICK), (8 + k) * TICK)[0] for k in range(3)]
    assert vs[-1].distrust


def test_sent_ahead_and_size():
    g = _guard(stamp_tolerance_s=0.1)
    v, _ = g.offer(_plan(_hover(0), 1, 5 * S), 0)
    assert not v and v.reason == "sent_ahead"
    g = PlanGuard(PlanLimits(max_segments=4, max_span_s=30.0), TICK, S)
    many = PiecewisePolynomial(0, np.full(5, 0.1), np.zeros((5, 4, 8)) + [[[0]] * 2 + [[1.0]] + [[0]]])
    assert g.offer(_plan(many, 1, 0), TICK)[0].reason == "segments"


def test_rate_limit_and_bounded_counter():
    r = RateLimit(S, max_keys=2)
    assert r.allow("a", 0) == (True, 0)
    assert r.allow("a", 100 * MS) == (False, 0)
    assert r.allow("a", 200 * MS) == (False, 0)
    assert r.allow("a", S) == (True, 2)  # the next report says how many were not
    assert r.allow("b", 0)[0] and r.allow("c", 0)[0] and not r.allow("d", 0)[0]  # c and d share "(other)"
    c = BoundedCounter(2)
    for k in ["x", "y", "z", "w", "x"]:
        c.add(k)
    assert c == {"x": 2, "y": 1, "(other keys)": 2}


def _envelope_by_horner(p: Plan, lim: PlanLimits) -> tuple[float, list[float]]:
    """The envelope's figures the plain way (Horner's rule on each derivative's coefficients): lowest z and the
    peak speed, acceleration and jerk over the same sample points."""
    from formflight.wire.poly import derivative_coeffs, horner

    tau = p.durations[:, None] * np.linspace(0.0, 1.0, lim.samples_per_segment + 1)[None, :]
    pos = p.coeffs[:, :3, :]
    z = float(horner(pos[:, 2][:, None], tau).min())
    peaks = []
    for r in (1, 2, 3):
        d = horner(derivative_coeffs(pos, r)[:, None], tau[:, :, None])
        peaks.append(float(np.sqrt(np.max(np.einsum("msa,msa->ms", d, d)))))
    return z, peaks


@pytest.mark.parametrize("seed", range(30))
def test_the_envelope_is_horners_on_plans_as_flown(seed):
    """The batched envelope (powers once, one product per derivative) gives Horner's figures, on plans shaped as
    the fleet's (a follower's degree-11 horizon, 1 segment of 1.5 s; a leader's degree-7 course window; holds):
    each limit set just under the plan's own figure is the one it fails, with the figure in the message."""
    rng = np.random.default_rng(seed)
    m, n1 = [(1, 12), (4, 8), (7, 8), (2, 3), (1, 1)][seed % 5]
    c = np.zeros((m, 4, n1))
    c[:, :, 0] = rng.normal(size=(m, 4)) + [0.0, 0.0, 2.5, 0.0]
    if n1 > 1:
        c[:, :3, 1:] = rng.normal(size=(m, 3, n1 - 1)) * rng.choice([0.01, 0.3, 3.0]) / np.arange(1, n1) ** 2
    p = Plan(2, 1, 10**10, "follower", 10**10, rng.uniform(0.2, 2.0, m), c)
    lim = _guard().limits
    z, peaks = _envelope_by_horner(p, lim)
    free = dict(min_z_m=-1e9, max_speed_mps=1e9, max_accel_mps2=1e9, max_jerk_mps3=1e9)
    assert _guard(**free)._envelope(p).ok
    assert _guard(**{**free, "min_z_m": z + 1e-9})._envelope(p).reason == "below_ground"
    assert _guard(**{**free, "min_z_m": z - 1e-9})._envelope(p).ok
    for name, key, peak in zip(("speed", "accel", "jerk"), ("max_speed_mps", "max_accel_mps2", "max_jerk_mps3"), peaks,
                               strict=True):
        if peak == 0.0:  # below this derivative's degree (a hold): nothing to exceed
            assert n1 <= {"speed": 1, "accel": 2, "jerk": 3}[name] and _guard(**{**free, key: 1e-12})._envelope(p).ok
            continue
        v = _guard(**{**free, key: peak * (1 - 1e-9)})._envelope(p)
        assert v.reason == name and f"peak {name} {peak:.3g} " in v.detail, (v, peak)
        assert _guard(**{**free, key: peak * (1 + 1e-9)})._envelope(p).ok
