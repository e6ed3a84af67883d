"""The lockstep protocol core (shell/lockstep.py), without Zenoh: every edge case the world, agent and
netem shells rely on."""

from __future__ import annotations

import threading

from formflight.shell.lockstep import DoneMarkers, Liveliness, PlanGate, TickBarrier, agent_name, slot_before
from formflight.wire.keys import parse_key

MS = 1_000_000
TICK = 10 * MS


def _fleet(*alive: str) -> Liveliness:
    lv = Liveliness()
    for n in alive:
        lv.on_change(n, True)
    return lv


def test_names_and_keys_agree():
    assert agent_name(3) == "agent/3"
    pk = parse_key("formflight/f/ack/agent/3")
    assert (pk.kind, pk.source, pk.sender) == ("ack", "agent/3", 3)
    pk = parse_key("formflight/f/ack/netem")
    assert (pk.source, pk.sender) == ("netem", None)
    assert parse_key("formflight/f/alive/agent/12").sender == 12
    pk = parse_key("formflight/f/done/4")
    assert (pk.kind, pk.sender) == ("done", 4)


def test_a_neighbour_is_waited_for_once_a_slot():
    """Plans go out only in slots (50 ms: 5 ticks): the inputs of tick t are complete with the done markers
    of the last slot strictly before t — so the first tick after a slot waits, the next four do not."""
    slot = 5 * TICK
    assert [slot_before(k * TICK, slot) // TICK for k in range(12)] == [-5, 0, 0, 0, 0, 0, 5, 5, 5, 5, 5, 10]
    b = TickBarrier(["agent/2"], _fleet("agent/2"))
    b.answer("agent/2", 0)  # its marker of the slot at t = 0
    assert [b.complete(slot_before(k * TICK, slot)) for k in range(1, 8)] == [True] * 5 + [False] * 2


def test_barrier_opens_when_every_live_member_answered():
    names = [agent_name(i) for i in (1, 2, 3)]
    b = TickBarrier(names, _fleet(*names))
    assert b.waiting(0) == names
    b.answer("agent/1", 0)
    b.answer("agent/3", 0)
    assert b.waiting(0) == ["agent/2"] and not b.complete(0)
    b.answer("agent/2", 0)
    assert b.complete(0)
    # A marker answers every tick up to it, not beyond.
    assert b.waiting(TICK) == names
    b.answer("agent/2", 5 * TICK)
    assert "agent/2" not in b.waiting(3 * TICK) and "agent/2" in b.waiting(6 * TICK)


def test_complete_is_the_waiting_list_being_empty_through_answers_deaths_and_returns():
    """complete() skips the members it already saw answer the open tick: it must still say exactly what
    waiting() says, whatever the order of answers, deaths, returns and ticks (the world asks it once per
    command at 64 robots)."""
    import numpy as np

    rng = np.random.default_rng(7)
    names = [agent_name(i) for i in range(1, 9)]
    lv = _fleet(*names)
    b = TickBarrier(names, lv)
    t, seen = 0, {True: 0, False: 0}
    for _ in range(3000):
        u = rng.random()
        n = names[int(rng.integers(len(names)))]
        if u < 0.6:
            b.answer(n, t + TICK * int(rng.integers(-1, 2)))
        elif u < 0.7:
            lv.on_change(n, bool(rng.random() < 0.5))
        elif u < 0.8:
            t += TICK
        elif u < 0.85:
            t = max(0, t - TICK)  # an older tick asked again
        got = b.complete(t)
        assert got == (not b.waiting(t)), (t, b.waiting(t))
        seen[got] += 1
    assert min(seen.values()) > 300, seen  # both answers exercised


def test_markers_only_move_forward():
    m = DoneMarkers()
    assert m.latest("x") == -1
    m.mark("x", 5 * TICK)
    m.mark("x", 2 * TICK)  # a late, older answer changes nothing
    assert m.latest("x") == 5 * TICK


def test_a_dead_member_is_not_waited_for_and_one_that_comes_back_is():
    names = ["agent/1", "agent/2"]
    lv = _fleet(*names)
    b = TickBarrier(names, lv)
    b.answer("agent/1", 0)
    lv.on_change("agent/2", False)  # its token went: dead or cut off
    assert b.complete(0) and b.timed_out(0) is None
    lv.on_change("agent/2", True)  # heard again
    assert b.waiting(0) == ["agent/2"]


def test_a_member_never_seen_costs_one_timeout_then_is_given_up_until_it_appears():
    lv = _fleet("agent/1")
    b = TickBarrier(["agent/1", "agent/2"], lv)
    b.answer("agent/1", 0)
    assert b.waiting(0) == ["agent/2"]  # never seen: waited for (it may still be starting)
    to = b.timed_out(0)
    assert to.waiting == ("agent/2",) and to.never_alive == ("agent/2",) and to.report == {"agent/2": 1}
    b.answer("agent/1", TICK)
    assert b.complete(TICK) and b.timeouts == 1  # given up: the next tick does not wait again
    lv.on_change("agent/2", True)
    assert b.waiting(TICK) == ["agent/2"]  # its token appeared: waited for again


def test_a_late_live_member_is_booked_silent_and_reported_sparingly():
    lv = _fleet("agent/1")
    b = TickBarrier(["agent/1"], lv, report_every=100)
    reports = []
    for k in range(250):
        to = b.timed_out(k * TICK)
        assert to is not None and to.never_alive == ()  # alive, just late: never given up
        reports += list(to.report.values())
    assert b.silent_ticks["agent/1"] == 250 and reports == [1, 100, 200]
    b.answer("agent/1", 250 * TICK)
    assert b.timed_out(250 * TICK) is None  # nobody waiting: no timeout booked
    assert b.timeouts == 250


def test_liveliness_is_safe_across_threads():
    lv = Liveliness()

    def flap(name):
        for k in range(2000):
            lv.on_change(name, k % 2 == 0)

    ts = [threading.Thread(target=flap, args=(f"agent/{i}",)) for i in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert lv.alive() == frozenset()  # every flapper ended on "gone"
    assert not lv.expected("agent/1") and lv.expected("agent/9")


def test_plan_gate_lockstep_releases_exactly_what_was_sent_before_the_tick():
    g: PlanGate[str] = PlanGate(lockstep=True)
    g.hold("2@t1", TICK, 2)
    g.hold("3@t0", 0, 3)
    g.hold("2@t0", 0, 2)
    g.hold("1@t2", 2 * TICK, 1)  # a faster neighbour's plan of this very tick
    assert g.release(2 * TICK) == ["2@t0", "3@t0", "2@t1"]  # (send time, sender) order
    assert len(g) == 1 and g.release(2 * TICK) == []
    assert g.release(3 * TICK) == ["1@t2"]


def test_plan_gate_same_sender_same_stamp_keeps_arrival_order():
    g: PlanGate[str] = PlanGate(lockstep=True)
    g.hold("first", 0, 2)
    g.hold("second", 0, 2)
    assert g.release(TICK) == ["first", "second"]


def test_plan_gate_realtime_releases_everything_and_release_all_keeps_arrival_order():
    g: PlanGate[str] = PlanGate(lockstep=False)
    g.hold("late-stamp", 5 * TICK, 1)
    g.hold("early-stamp", 0, 2)
    assert g.release(0) == ["early-stamp", "late-stamp"]
    g.hold("b", 9, 2)
    g.hold("a", 1, 1)
    assert g.release_all() == ["b", "a"] and len(g) == 0


# ------------------------------------------------------------------------------------ what is believed
from formflight.shell.lockstep import CommandGate, FleetClock, Sessions, StateGate  # noqa: E402

S = 1_000_000_000


def test_fleet_clock_lockstep_moves_one_tick_at_a_time_and_never_past_the_end():
    c = FleetClock(TICK, end_ns=30 * S, lockstep=True, max_rtf=50, cut_gap_ns=S)
    assert c.offer(0, 0, 1, wall_ns=0) and c.t_ns == 0
    assert c.offer(TICK, 1, 1, wall_ns=2 * MS)
    # a clock 4.9 s ahead, 2 ms of wall time after the last: refused, and fleet time stays
    v = c.offer(TICK + 490 * TICK, 491, 1, wall_ns=4 * MS)
    assert not v and v.reason == "jump" and c.t_ns == TICK
    # 2^63 and friends: past the run's end, or not a tick at all
    assert c.offer(2**63 // TICK * TICK, 2**63 // TICK, 1, wall_ns=5 * MS).reason == "beyond_end"
    assert c.offer(2**63, 1, 1, wall_ns=5 * MS).reason == "inconsistent"
    assert c.offer(0, 0, 1, wall_ns=6 * MS).reason == "stale"
    # after a silence long enough to be a cut link, a bounded step is believed
    assert c.offer(100 * TICK, 100, 1, wall_ns=2 * MS + S)
    assert not c.offer(100 * TICK + 60 * S, 100 + 6000, 1, wall_ns=2 * MS + S + S)  # faster than max_rtf


def test_fleet_clock_realtime_is_pinned_to_the_epoch_and_the_wall_clock():
    epoch = 1_700_000_000 * S
    c = FleetClock(TICK, end_ns=30 * S, lockstep=False, tolerance_ns=S)
    assert c.offer(0, 0, epoch, wall_ns=epoch + MS)
    assert c.offer(10 * TICK, 10, epoch, wall_ns=epoch + 100 * MS + MS)
    assert c.offer(11 * TICK, 11, epoch + 5 * S, wall_ns=epoch + 110 * MS).reason == "epoch"
    assert c.offer(500 * TICK, 500, epoch, wall_ns=epoch + 120 * MS).reason == "offset"  # 4.9 s ahead
    assert c.epoch_ns == epoch and c.t_ns == 10 * TICK


def test_sessions_newest_is_the_highest_sequence_no_faster_than_the_ticks():
    s = Sessions(TICK, takeover_ns=250 * MS)
    assert s.offer(2, 0xA, 10, 100 * TICK, now_ns=100 * TICK)
    assert s.offer(2, 0xA, 11, 101 * TICK, now_ns=101 * TICK)
    assert s.check(2, 0xA, 11, 102 * TICK, 102 * TICK).reason == "stale_seq"
    assert s.check(2, 0xA, 2**62, 102 * TICK, 102 * TICK).reason == "seq_jump"
    assert s.check(2, 0xA, 14, 102 * TICK, 102 * TICK).reason == "seq_jump"  # 3 ahead in one tick
    assert s.check(2, 0xA, 12, 100 * TICK, 102 * TICK).reason == "stale_time"
    assert s.check(2, 0xA, 13, 102 * TICK, 102 * TICK)  # one lost on the way: fine
    # another session while the current one speaks: refused; after it fell quiet: the restart is taken
    assert s.check(2, 0xB, 1, 102 * TICK, 102 * TICK).reason == "session_conflict"
    assert s.offer(2, 0xB, 1, 130 * TICK, 130 * TICK)
    assert s.current(2) == (0xB, 1)
    # after a silence even the same session may start over (a restart with a derived id)
    assert s.check(2, 0xB, 1, 131 * TICK, 131 * TICK).reason == "stale_seq"
    assert s.offer(2, 0xB, 1, 160 * TICK, 160 * TICK)


def test_command_gate_lockstep_current_tick_one_per_tick_and_off_only_on_the_ground():
    g = CommandGate(TICK, lockstep=True, window_ns=100 * MS, takeover_ns=250 * MS)
    assert g.offer(2, 7, 1, 0, "off", tick_ns_now=0, on_ground=True)
    assert g.offer(2, 7, 2, TICK, "attitude", tick_ns_now=TICK, on_ground=True)
    assert g.offer(2, 7, 3, TICK, "attitude", TICK, False).reason == "stale_time"  # a second answer to TICK
    assert g.offer(2, 7, 3, 0, "attitude", TICK, False).reason == "not_current_tick"
    # the probe: {id: 2, seq: 2^62, mode: "off"} for the current tick, from no session of ours
    assert g.offer(2, 0, 2**62, 2 * TICK, "off", 2 * TICK, False).reason == "session_conflict"
    assert g.offer(2, 7, 2**62, 2 * TICK, "attitude", 2 * TICK, False).reason == "seq_jump"
    v = g.offer(2, 7, 3, 2 * TICK, "off", 2 * TICK, on_ground=False)
    assert v.reason == "off_airborne" and v.answered  # refused, but it answers the tick (no barrier timeout)
    assert not g.offer(2, 0, 5, 3 * TICK, "attitude", 3 * TICK, False).answered  # a forger answers nothing
    assert g.offer(2, 7, 4, 3 * TICK, "attitude", 3 * TICK, False)  # the real stream still goes through


def test_command_gate_realtime_window():
    g = CommandGate(TICK, lockstep=False, window_ns=100 * MS, takeover_ns=250 * MS)
    assert g.offer(1, 5, 1, 50 * TICK, "attitude", 51 * TICK, False)
    assert g.offer(1, 5, 2, 52 * TICK, "attitude", 51 * TICK, False).reason == "unsent_state"
    assert g.offer(1, 5, 2, 51 * TICK + 3, "attitude", 51 * TICK, False).reason == "unsent_state"
    assert g.offer(1, 5, 2, 40 * TICK, "attitude", 51 * TICK, False).reason == "stale"


def test_state_gate_once_in_order_only_for_announced_ticks():
    g: StateGate[str] = StateGate(TICK, lockstep=True)
    assert g.offer(TICK, "early", clock_ns=0).reason == "ahead_of_clock"
    assert g.offer(0, "s0", clock_ns=0)
    assert g.offer(0, "forged", clock_ns=0).reason == "duplicate"
    assert g.ready(0) == [0] and g.take(0) == "s0"
    assert g.offer(0, "again", clock_ns=TICK).reason == "stale"  # the "state stamped t = 0"
    assert g.offer(TICK - 1, "x", clock_ns=TICK).reason == "off_grid"
    assert g.offer(TICK, "s1", TICK) and g.offer(2 * TICK, "s2", 2 * TICK)
    assert g.take(2 * TICK) == "s2" and len(g) == 0  # acting on a newer tick drops the older


def test_barrier_refuses_markers_beyond_the_horizon():
    b = TickBarrier(["agent/1"], _fleet("agent/1"))
    assert not b.answer("agent/1", 2**62, horizon_ns=5 * TICK)  # would stop it ever waiting again
    assert b.waiting(TICK) == ["agent/1"]
    assert b.answer("agent/1", TICK, horizon_ns=5 * TICK) and b.complete(TICK)
