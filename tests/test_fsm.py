"""Tests of the flight state machine (agent/fsm.py), run with no physics: the vehicle is taken to be
exactly on its reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.agent.fsm import (
    FlightPhase,
    FlightSchedule,
    FlightStateMachine,
    clear_of,
    hold,
    smooth_transfer,
    transfer_from_state,
    wrap_angle,
)
from formflight.wire.poly import PiecewisePolynomial, derivative_coeffs, horner

S = 1_000_000_000
TICK = 10_000_000  # 100 Hz
GROUND = np.array([0.3, -0.2, 0.05, 0.1])  # where the robot sits (x, y, z, ψ)
START = np.array([1.0, 2.0, 1.2, 0.6])
Ph = FlightPhase


def _plan(t0_ns: int) -> PiecewisePolynomial:
    """A synthetic track plan starting at START: two rest-to-rest legs, 2 s each."""
    mid = START + np.array([1.5, -1.0, 0.3, 0.4])
    a = smooth_transfer(t0_ns, 2.0, START, mid)
    b = smooth_transfer(t0_ns + 2 * S, 2.0, mid, START + np.array([0.5, 0.5, -0.2, 0.0]))
    return PiecewisePolynomial(t0_ns, np.array([2.0, 2.0]), np.concatenate([a.coeffs, b.coeffs]))


def _fly(fsm, plan, t_end_ns, on_tick=None, start=START):
    """Run the FSM at 100 Hz, feeding the reference back as the vehicle state. Returns the ticks,
    the returned polynomials and, at every tick, the previous tick's polynomial evaluated now."""
    pose = GROUND.copy()
    out = []
    prev = None
    for t in range(0, t_end_ns + 1, TICK):
        if on_tick is not None:
            on_tick(t, fsm)
        ref = fsm.update(t, pose[:3], pose[3], plan, start)
        out.append((t, fsm.phase, ref, prev))
        pose = ref.evaluate(t)
        prev = ref
    return out


def _phase_times(events):
    return [(e.new, e.t_ns) for e in events]


def test_full_schedule_sequence_times_and_continuity():
    sched = FlightSchedule(takeoff_at_ns=1 * S, track_start_ns=8 * S)
    fsm = FlightStateMachine(sched)
    plan = _plan(8 * S)
    run = _fly(fsm, plan, 20 * S)
    events = fsm.pop_events()
    assert fsm.pop_events() == []
    assert [e.new for e in events] == [
        Ph.TAKEOFF, Ph.GOTO_START, Ph.TRACK, Ph.HOVER, Ph.LAND, Ph.LANDED
    ]
    assert [e.old for e in events] == [Ph.IDLE, Ph.TAKEOFF, Ph.GOTO_START, Ph.TRACK, Ph.HOVER, Ph.LAND]
    # takeoff 1 s, lasts 2 s; goto 2 s then holds until the plan's t0 at 8 s; plan is 4 s; hover 1 s;
    # the descent from the plan's end height takes max(2, 35/16 · h / 0.5) s
    h = (plan.evaluate(plan.t_end_ns)[2]) - 0.02
    t_land = max(2.0, 35 / 16 * h / 0.5)
    land_end = 13 * S + round(t_land * 1e9)
    expect = [1 * S, 3 * S, 8 * S, 12 * S, 13 * S, (land_end + TICK - 1) // TICK * TICK]
    assert [e.t_ns for e in events] == expect

    # continuity of position and velocity wherever the polynomial changes (switches and idle holds)
    for t, _, ref, prev in run[1:]:
        if prev is not ref:
            np.testing.assert_allclose(ref.evaluate(t), prev.evaluate(t), atol=1e-9)
            np.testing.assert_allclose(ref.evaluate(t, 1), prev.evaluate(t, 1), atol=1e-9)
    # and no step in the reference between ticks anywhere (speeds here stay below 3 m/s)
    pos = np.array([ref.evaluate(t)[:3] for t, _, ref, _ in run])
    assert np.max(np.linalg.norm(np.diff(pos, axis=0), axis=1)) < 3.0 * TICK * 1e-9

    by_t = {t: (ph, ref) for t, ph, ref, _ in run}
    # idle: hold the ground pose
    np.testing.assert_allclose(by_t[S - TICK][1].evaluate(S - TICK), GROUND, atol=1e-12)
    # takeoff: starts at the ground position, ends at the start point's altitude, at rest
    tk = by_t[1 * S][1]
    np.testing.assert_allclose(tk.evaluate(1 * S), GROUND, atol=1e-12)
    np.testing.assert_allclose(tk.evaluate(3 * S), [*GROUND[:2], START[2], GROUND[3]], atol=1e-12)
    for r in (1, 2, 3):
        np.testing.assert_allclose(tk.evaluate(3 * S - 1, r), 0.0, atol=1e-6)
        np.testing.assert_allclose(tk.evaluate(1 * S, r), 0.0, atol=1e-12)
    assert tk.evaluate(2 * S, 1)[2] > 0.5  # really climbing in between
    # goto ends at the start point before the plan begins
    np.testing.assert_allclose(by_t[7 * S][1].evaluate(7 * S), START, atol=1e-12)
    assert by_t[7 * S][0] is Ph.GOTO_START
    # track returns the plan itself
    assert by_t[10 * S][1] is plan and by_t[10 * S][0] is Ph.TRACK
    # landed: on the ground at the plan's final x, y, thrust off
    final = by_t[20 * S][1].evaluate(20 * S)
    np.testing.assert_allclose(final[:2], plan.evaluate(plan.t_end_ns)[:2], atol=1e-9)
    assert final[2] == pytest.approx(0.02)
    assert fsm.phase is Ph.LANDED and not fsm.thrust_enabled


def test_goto_shortened_to_meet_track_start_and_late_start():
    sched = FlightSchedule(takeoff_at_ns=1 * S, track_start_ns=4 * S)  # 1 s left after takeoff
    fsm = FlightStateMachine(sched)
    _fly(fsm, _plan(4 * S), 4 * S + TICK)
    ev = _phase_times(fsm.pop_events())
    assert ev[:3] == [(Ph.TAKEOFF, 1 * S), (Ph.GOTO_START, 3 * S), (Ph.TRACK, 4 * S)]
    # too little time: goto keeps min_goto_s and tracking starts when it ends
    fsm = FlightStateMachine(FlightSchedule(takeoff_at_ns=1 * S, track_start_ns=3 * S + 2 * TICK))
    _fly(fsm, _plan(3 * S), 4 * S)
    ev = _phase_times(fsm.pop_events())
    assert ev[1:3] == [(Ph.GOTO_START, 3 * S), (Ph.TRACK, 3 * S + S // 2)]


def test_waits_for_start_point_and_plan():
    fsm = FlightStateMachine(FlightSchedule(takeoff_at_ns=0, track_start_ns=5 * S, takeoff_altitude_m=0.8))
    p = GROUND[:3]
    for t in range(0, 4 * S, TICK):
        ref = fsm.update(t, p, GROUND[3], None, None)
    assert fsm.phase is Ph.TAKEOFF  # no start point: keeps holding the takeoff altitude
    assert ref.evaluate(4 * S)[2] == pytest.approx(0.8)
    for t in range(4 * S, 9 * S, TICK):
        fsm.update(t, p, GROUND[3], None, START)
    assert fsm.phase is Ph.GOTO_START  # no plan yet
    plan = _plan(9 * S)
    assert fsm.update(9 * S, p, GROUND[3], plan, START) is plan
    assert fsm.phase is Ph.TRACK


def test_track_returns_replaced_plans_and_track_end():
    fsm = FlightStateMachine(FlightSchedule(takeoff_at_ns=0, track_start_ns=5 * S, track_end_ns=7 * S))
    p = GROUND[:3]
    for t in range(0, 5 * S, TICK):
        fsm.update(t, p, 0.0, _plan(5 * S), START)
    # a follower replans at every tick: the FSM returns exactly what it is given
    plans = [_plan(5 * S + k * TICK) for k in range(200)]
    for k, pl in enumerate(plans):
        assert fsm.update(5 * S + k * TICK, p, 0.0, pl, START) is pl
    assert fsm.update(7 * S, p, 0.0, _plan(7 * S), START) is not None
    assert fsm.phase is Ph.HOVER  # track_end_ns reached although the plan runs on


def test_command_hover_brakes_continuously_then_lands():
    sched = FlightSchedule(takeoff_at_ns=1 * S, track_start_ns=8 * S, hover_s=0.5, brake_s=1.0)
    fsm = FlightStateMachine(sched)
    cmd_t = 9 * S  # mid-plan, moving
    run = _fly(fsm, _plan(8 * S), 20 * S,
               on_tick=lambda t, f: f.command_hover(t, "no neighbour left") if t == cmd_t else None)
    ev = fsm.pop_events()
    assert [(e.new, e.t_ns, e.reason) for e in ev[3:5]] == [
        (Ph.HOVER, cmd_t, "no neighbour left"), (Ph.LAND, cmd_t + 3 * S // 2, "hover done")
    ]
    by_t = {t: ref for t, _, ref, _ in run}
    prev = _plan(8 * S)
    assert np.linalg.norm(prev.evaluate(cmd_t, 1)[:3]) > 0.5
    brake = by_t[cmd_t]
    for r in (0, 1, 2, 3):  # continuous up to jerk
        np.testing.assert_allclose(brake.evaluate(cmd_t, r), prev.evaluate(cmd_t, r), atol=1e-9)
    np.testing.assert_allclose(brake.evaluate(cmd_t + S - 1, 1), 0.0, atol=1e-6)
    assert fsm.phase is Ph.LANDED
    assert not fsm.command_hover(20 * S, "again")  # nothing to do once landed


def test_command_hover_indefinite_and_command_land():
    fsm = FlightStateMachine(FlightSchedule(takeoff_at_ns=0, track_start_ns=5 * S))
    for t in range(0, S, TICK):
        fsm.update(t, GROUND[:3], GROUND[3], None, START)
    assert fsm.command_hover(S, "abort", hold_s=math.inf)
    for t in range(S, 30 * S, 10 * TICK):
        fsm.update(t, GROUND[:3], GROUND[3], _plan(5 * S), START)
    assert fsm.phase is Ph.HOVER
    assert fsm.command_land(30 * S, "operator")
    assert not fsm.command_land(30 * S + TICK, "operator")
    fsm.update(40 * S, GROUND[:3], GROUND[3], None, START)
    assert [e.new for e in fsm.pop_events()] == [Ph.TAKEOFF, Ph.HOVER, Ph.LAND, Ph.LANDED]


def test_a_landing_touches_down_outside_every_keep_out_disc():
    """A silent robot's predicted wreck (agent/core.py gives the discs): the touchdown moves radially out of
    it to its edge; with none in the way the robot lands where it hovers."""
    fsm = FlightStateMachine(FlightSchedule(takeoff_at_ns=0, track_start_ns=5 * S))
    asked = []
    fsm.touchdown_keepouts = lambda t: asked.append(t) or [(wreck[0], wreck[1], 0.89)]
    for t in range(0, S, TICK):
        fsm.update(t, GROUND[:3], GROUND[3], None, START)
    assert fsm.command_hover(S, "abort", hold_s=math.inf)
    for t in range(S, 4 * S, TICK):
        fsm.update(t, GROUND[:3], GROUND[3], None, START)
    hover = fsm.reference.evaluate(4 * S)
    wreck = hover[:2] + [0.3, 0.0]
    assert fsm.command_land(4 * S, "operator") and asked == [4 * S]
    touch = fsm.reference.evaluate(fsm.reference.t_end_ns)
    assert np.hypot(touch[0] - wreck[0], touch[1] - wreck[1]) == pytest.approx(0.89)
    assert touch[1] == pytest.approx(hover[1], abs=1e-9) and touch[0] < hover[0], "radially away"
    ref = fsm.reference
    aside = ref.evaluate(ref.t0_ns + int(round(ref.knots_s[1] * S)))
    assert ref.n_segments == 2 and aside[2] == pytest.approx(hover[2], abs=1e-9), "aside at its height, then down"
    np.testing.assert_allclose(aside[:2], touch[:2], atol=1e-9)
    np.testing.assert_allclose(clear_of([0.0, 0.0], [(1.0, 0.0, 0.5)]), [0.0, 0.0])
    np.testing.assert_allclose(clear_of([1.0, 0.0], [(1.0, 0.0, 0.5)]), [1.0, 0.5])  # at the centre: +y
    out = clear_of([0.0, 0.0], [(0.2, 0.0, 0.5), (-0.5, 0.0, 0.5)])  # two overlapping discs
    assert np.hypot(out[0] - 0.2, out[1]) >= 0.5 - 1e-9 and np.hypot(out[0] + 0.5, out[1]) >= 0.5 - 1e-9


def test_command_hover_along_a_parking_plan():
    fsm = FlightStateMachine(FlightSchedule(takeoff_at_ns=0, track_start_ns=5 * S, hover_s=0.5))
    plan = _plan(5 * S)
    for t in range(0, 6 * S, TICK):
        fsm.update(t, GROUND[:3], GROUND[3], plan, START)
    cur = fsm.reference_derivatives(6 * S, 3)
    np.testing.assert_allclose(cur, plan.derivatives(6 * S, 3))
    park = smooth_transfer(6 * S, 3.0, cur[0], cur[0] + np.array([0.0, 2.0, 0.0, 0.0]))
    assert fsm.command_hover(6 * S, "failure: silent, parking", plan=park)
    for t in range(6 * S, 9 * S + S // 2, TICK):
        assert fsm.update(t, GROUND[:3], GROUND[3], plan, START) is park  # the track plan is ignored
    assert fsm.phase is Ph.HOVER
    fsm.update(9 * S + S // 2, GROUND[:3], GROUND[3], plan, START)
    assert fsm.phase is Ph.LAND  # 0.5 s after the parking plan ends
    np.testing.assert_allclose(fsm.reference.evaluate(9 * S + S // 2), park.evaluate(park.t_end_ns))


def test_command_land_from_idle_never_flies():
    fsm = FlightStateMachine(FlightSchedule(takeoff_at_ns=S, track_start_ns=5 * S))
    assert fsm.command_land(0, "robot disabled")
    ref = fsm.update(2 * S, GROUND[:3], GROUND[3], None, START)
    assert fsm.phase is Ph.LANDED and not fsm.thrust_enabled
    np.testing.assert_allclose(ref.evaluate(2 * S), GROUND)
    assert not fsm.command_hover(2 * S, "x")


def test_smooth_transfer_endpoints_and_yaw_wrap():
    x0 = np.array([0.0, 1.0, 2.0, 3.0])
    x1 = np.array([1.0, -1.0, 0.5, -3.0])
    tr = smooth_transfer(S, 2.0, x0, x1)
    assert tr.degree == 7 and tr.n_segments == 1
    np.testing.assert_allclose(tr.evaluate(S), x0, atol=1e-12)
    end = tr.evaluate(3 * S)
    np.testing.assert_allclose(end[:3], x1[:3], atol=1e-12)
    # 3 → −3 rad goes the short way, +0.283 rad, across π
    assert end[3] - x0[3] == pytest.approx(2 * math.pi - 6.0, abs=1e-12)
    for r in (1, 2, 3):
        np.testing.assert_allclose(tr.evaluate(S, r), 0.0, atol=1e-12)
        np.testing.assert_allclose(tr.evaluate(3 * S - 1, r), 0.0, atol=1e-6)
    # the midpoint of the symmetric profile is halfway, with peak speed 35/16 · mean
    np.testing.assert_allclose(tr.evaluate(2 * S)[:3], (x0[:3] + x1[:3]) / 2, atol=1e-12)
    assert tr.evaluate(2 * S, 1)[0] == pytest.approx(35 / 16 * 1.0 / 2.0)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-3, 3), min_size=16, max_size=16),
    st.lists(st.floats(-3, 3), min_size=4, max_size=4),
    st.floats(0.2, 5.0),
)
def test_transfer_from_state_matches_both_ends(d0, x1, T):
    d0 = np.asarray(d0).reshape(4, 4)
    tr = transfer_from_state(0, T, d0, np.asarray(x1))
    np.testing.assert_allclose(tr.derivatives(0, 3), d0, atol=1e-9)
    # the end of the segment, evaluated on its coefficients (at t_end the plan holds, derivatives 0)
    for r in range(4):
        end = horner(derivative_coeffs(tr.coeffs[0], r), T)
        np.testing.assert_allclose(end, x1 if r == 0 else 0.0, atol=1e-9 * max(1.0, T ** -r) * 1e3)


@settings(max_examples=60, deadline=None)
@given(st.floats(-50, 50))
def test_wrap_angle(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert math.remainder(w - a, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_wrap_angle_boundaries_and_hold():
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    h = hold(5 * S, START)
    np.testing.assert_allclose(h.evaluate(0), START)
    np.testing.assert_allclose(h.evaluate(100 * S, 1), 0.0)


def test_schedule_validation():
    with pytest.raises(ValueError):
        FlightSchedule(takeoff_at_ns=0, track_start_ns=S, takeoff_s=0.0)
    with pytest.raises(ValueError):
        FlightSchedule(takeoff_at_ns=0, track_start_ns=S, track_end_ns=0)


def test_resume_track_after_a_commanded_hover_but_not_after_the_track_window():
    fsm = FlightStateMachine(FlightSchedule(takeoff_at_ns=0, track_start_ns=5 * S, track_end_ns=9 * S))
    p = GROUND[:3]
    for t in range(0, 6 * S, TICK):
        fsm.update(t, p, 0.0, _plan(5 * S), START)
    assert fsm.phase is Ph.TRACK
    assert fsm.command_hover(6 * S, "no neighbour left", hold_s=math.inf)
    for t in range(6 * S, 7 * S, TICK):
        fsm.update(t, p, 0.0, None, START)
    again = _plan(7 * S)
    assert fsm.resume_track(7 * S, "neighbours heard again", again)
    assert fsm.update(7 * S + TICK, p, 0.0, again, START) is again and fsm.phase is Ph.TRACK
    assert fsm.command_hover(8 * S, "no neighbour left", hold_s=math.inf)
    assert not fsm.resume_track(9 * S, "too late", _plan(9 * S)) and fsm.phase is Ph.HOVER
    assert [e.new for e in fsm.pop_events()][-4:] == [Ph.TRACK, Ph.HOVER, Ph.TRACK, Ph.HOVER]
