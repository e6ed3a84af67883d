"""The netem process (netem/process.py), run for real: alone against this test's own session playing
world and agents (barrier, byte identity, held plans, rejects, run-time config, accounting), and
inside whole fleets launched with ``formflight up`` (determinism, delivered ratio ρ, shape error,
a run-time change of ρ)."""

from __future__ import annotations

import math
import os
import queue
import re
import signal
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from formflight.shell.transport import (
    Endpoints,
    declare_alive,
    free_tcp_port,
    loopback_endpoint,
    open_session,
    wait_alive,
)
from formflight.tools.mcaplog import iter_messages, load_msgpack
from formflight.wire.keys import Keys
from formflight.wire.messages import Clock, Event, Plan
from formflight.wire.scenario import load_scenario
from tests.conftest import SCENARIOS, wait_for_file

FORMATION = SCENARIOS / "formation.toml"
TICK = 10_000_000  # ns, 100 Hz
Z_999 = 3.2905  # two-sided 99.9 % normal quantile
RX = re.compile(r"/rx/(\d+)/plan/(\d+)$")
TX = re.compile(r"/plan/(\d+)$")


# ------------------------------------------------------------------------------------ helpers
class _Tap:
    """Everything this test's session hears on some keys, in arrival order, with a blocking wait."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._cv = threading.Condition()

    def __call__(self, sample: Any) -> None:
        with self._cv:
            self.items.append((str(sample.key_expr), bytes(sample.payload.to_bytes())))
            self._cv.notify_all()

    def wait_for(self, pred, timeout_s: float) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: pred(self.items), timeout=timeout_s)

    def since(self, n: int) -> list[tuple[str, bytes]]:
        with self._cv:
            return list(self.items[n:])

    def __len__(self) -> int:
        with self._cv:
            return len(self.items)


def _plan(i: int, seq: int, t_ns: int, role: str = "follower") -> Plan:
    rng = np.random.default_rng(seq * 10 + i)  # distinct payloads, so identity is checked byte by byte
    coeffs = rng.normal(scale=0.01, size=(2, 4, 8))  # small: plausible to netem's PlanGuard
    coeffs[:, 2, 0] += 1.0  # 1 m up
    return Plan(id=i, seq=seq, t_ns=t_ns, role=role, t0_ns=t_ns, durations=np.array([0.5, 1.0]), coeffs=coeffs)


def _is_ack(t_ns: int):
    return lambda items: any(k.endswith("/ack/netem") and Clock.from_bytes(p).t_ns == t_ns for k, p in items)


def _events(tap: _Tap, kind: str) -> list[Event]:
    return [e for k, p in tap.since(0) if "/event/" in k and (e := Event.from_bytes(p)).kind == kind]


def _check_launcher(rc: int, log: str) -> None:
    """The run completed. rc 1 is accepted only for the launcher's known race (an agent that ended
    its run with status 0 before the world did is reported as a death; see docs/netem.md)."""
    deaths = re.findall(r"process (\S+) exited with status (-?\d+)", log)
    ok = rc == 0 or (rc == 1 and deaths and all(n.startswith("agent") and s == "0" for n, s in deaths))
    assert ok, log[-6000:]


def _launch(children, tmp_path: Path, name: str, sets: list[str]):
    out = tmp_path / name
    args = ["-m", "formflight", "up", str(FORMATION), "--out", str(out), "--no-progress"]
    for s in sets:
        args += ["--set", s]
    return out, children.start(args, log=tmp_path / f"{name}.log")


def _wait_run(proc, tmp_path: Path, name: str, timeout_s: float = 300) -> None:
    rc = proc.wait(timeout=timeout_s)
    _check_launcher(rc, (tmp_path / f"{name}.log").read_text())


def _rx_sequence(mcap: Path) -> list[tuple[int, str]]:
    """(log_time, topic without the fleet prefix) of every delivery, in the file's log-time order."""
    return [(t, topic.split("/", 2)[2]) for topic, t, _ in iter_messages(mcap, topic_glob="**/rx/*/plan/*")]


def _netem_events(mcap: Path, kind: str) -> list[dict]:
    return [d for _, _, d in load_msgpack(mcap, "**/event/netem") if d.get("kind") == kind]


# Without [netem].neighbours netem forwards along the formation's graph (the leader hears nobody); these
# tests of netem's mechanics play four agents that all listen to each other.
ALL_TO_ALL = 'netem.neighbours={ "1" = [2, 3, 4], "2" = [1, 3, 4], "3" = [1, 2, 4], "4" = [1, 2, 3] }'


# ------------------------------------------------------------------------ netem alone, no world
@pytest.mark.timeout(60)
def test_barrier_held_plans_byte_identity_rejects_and_config(children, tmp_path):
    """This session plays the world (clock) and four agents (plans, done markers, liveliness)."""
    fleet = f"netemalone{free_tcp_port()}"
    keys = Keys(fleet)
    ep = loopback_endpoint(free_tcp_port())
    with open_session(Endpoints(listen=(ep,))) as s:
        tap = _Tap()
        # One subscriber on the network thread, so the tap sees netem's messages in link order.
        handler = zenoh.handlers.Callback(tap, indirect=False)
        subs = [s.declare_subscriber(keys.prefix + "/rx/**", handler), s.declare_subscriber(keys.ack("netem"), handler),
                s.declare_subscriber(keys.event("netem"), handler)]
        tokens = {i: declare_alive(s, fleet, f"agent/{i}") for i in (1, 2, 3, 4)}
        pub = {k: s.declare_publisher(k) for k in
               [keys.clock, keys.netem_config] + [keys.plan(i) for i in (1, 2, 3, 4)]
               + [keys.done(i) for i in (1, 2, 3, 4)]}
        proc = children.start(["-m", "formflight.netem.process", "--scenario", str(FORMATION), "--connect", ep,
                               "--set", f'fleet.name="{fleet}"', "--set", "netem.success_prob=1.0",
                               "--set", "fleet.lockstep_timeout_s=20", "--set", ALL_TO_ALL,
                               # a radio slot of one tick: each tick's barrier is the tick before (the slots'
                               # grid itself: tests/test_lockstep.py, and the fleets of every e2e test)
                               "--set", "formation.replan_hz=100"], log=tmp_path / "netem.log")
        wait_alive(s, fleet, ["netem"], 30)

        def clock(k: int) -> None:
            pub[keys.clock].put(Clock(t_ns=k * TICK, tick=k, epoch_ns=1).to_bytes())

        def done(k: int, robots=(1, 2, 3, 4)) -> None:
            for i in robots:
                pub[keys.done(i)].put(Clock(t_ns=k * TICK, tick=k).to_bytes())

        def tick_and_ack(k: int) -> list[tuple[str, bytes]]:
            """Clock k; everything netem published for tick k up to and including its ack."""
            n = len(tap)
            clock(k)
            assert tap.wait_for(_is_ack(k * TICK), 10), f"no ack/netem for tick {k}"
            got = tap.since(n)
            cut = next(m for m, (key, p) in enumerate(got) if key.endswith("/ack/netem")
                       and Clock.from_bytes(p).t_ns == k * TICK)
            return [(key, p) for key, p in got[:cut] if "/rx/" in key]

        # tick 0: nothing to wait for and nothing to deliver
        assert tick_and_ack(0) == []
        # agents answer tick 0: robots 1 and 2 send a plan each, then their done markers
        p1, p2 = _plan(1, 1, 0, "leader").to_bytes(), _plan(2, 1, 0).to_bytes()
        pub[keys.plan(1)].put(p1)
        pub[keys.plan(2)].put(p2)
        done(0)
        rx = tick_and_ack(1)  # zero delay: sent at t_0, delivered at t_1, before the ack
        assert sorted(rx) == sorted([(keys.rx_plan(j, 1), p1) for j in (2, 3, 4)]
                                    + [(keys.rx_plan(j, 2), p2) for j in (1, 3, 4)])
        # the model's total order: by (t_deliver, src, dst)
        assert [RX.search(k).groups() for k, _ in rx] == [("2", "1"), ("3", "1"), ("4", "1"),
                                                         ("1", "2"), ("3", "2"), ("4", "2")]

        # barrier: robot 3's end of slot t_1 is missing, so tick 2 waits for it; its plan of the slot ends it, as
        # a done marker would (docs/wire.md: a robot sends done/<i> only in a slot without a plan)
        p3 = _plan(3, 1, TICK).to_bytes()
        done(1, robots=(1, 2, 4))
        n = len(tap)
        clock(2)
        assert not tap.wait_for(_is_ack(2 * TICK), 1.0), "netem acked tick 2 without robot 3's end of slot"
        assert all("/rx/" not in k for k, _ in tap.since(n))
        pub[keys.plan(3)].put(p3)
        assert tap.wait_for(_is_ack(2 * TICK), 10)
        got = tap.since(n)
        assert sorted((k, p) for k, p in got if "/rx/" in k) == sorted((keys.rx_plan(j, 3), p3) for j in (1, 2, 4))
        assert got[-1][0].endswith("/ack/netem"), "deliveries come before the ack"

        # a plan already stamped t_3 when clock t_3 is handled (a leader does not wait) waits for tick 4
        done(2)
        early = _plan(1, 2, 3 * TICK, "leader").to_bytes()
        pub[keys.plan(1)].put(early)
        assert tick_and_ack(3) == []
        done(3)
        assert sorted(tick_and_ack(4)) == sorted((keys.rx_plan(j, 1), early) for j in (2, 3, 4))

        # bad plans are dropped and counted, never forwarded
        pub[keys.plan(2)].put(b"\xc1 not msgpack")
        pub[keys.plan(2)].put(_plan(3, 9, 4 * TICK).to_bytes())  # claims robot 3 on robot 2's key
        # a run-time change, invalid (event names the key) and valid (applied at the next tick)
        pub[keys.netem_config].put(msgpack.packb({"success_prob": 1.5}))
        pub[keys.netem_config].put(msgpack.packb({"no_such_key": 1}))
        pub[keys.netem_config].put(msgpack.packb({"delay_ms": 25.0}))
        good = _plan(4, 1, 4 * TICK).to_bytes()
        pub[keys.plan(4)].put(good)
        done(4)
        assert tick_and_ack(5) == []  # 25 ms: sent at t_4 = 40 ms, due at 65 ms
        done(5)
        assert tick_and_ack(6) == []
        done(6)
        assert sorted(tick_and_ack(7)) == sorted((keys.rx_plan(j, 4), good) for j in (1, 2, 3))
        # Reported at most once a second (the second refusal is counted, in netem_stats below).
        rejected = _events(tap, "netem_config_rejected")
        assert len(rejected) == 1
        assert "netem/config.success_prob" in rejected[0].details["reason"]
        applied = _events(tap, "netem_config")
        assert len(applied) == 1 and applied[0].t_ns == 5 * TICK and applied[0].details["given"] == ["delay_ms"]
        assert applied[0].details["config"]["delay_ms"] == 25.0

        # a dead agent is not waited for: robot 4 retires
        tokens.pop(4).undeclare()
        time.sleep(0.3)  # liveliness DELETE propagation; the barrier timeout is 20 s, so a miss would show
        done(7)
        tick_and_ack(8)
        done(8, robots=(1, 2, 3))
        t0 = time.monotonic()
        tick_and_ack(9)
        assert time.monotonic() - t0 < 5.0, "netem waited for a dead agent"

        # accounting: the 1 s stats event counts exactly what was sent and delivered
        # Fleet time moves one tick per clock (a clock that jumps ahead is refused, not followed).
        for k in range(9, 99):
            done(k, robots=(1, 2, 3))
            clock(k + 1)
        done(99, robots=(1, 2, 3))
        clock(100)
        assert tap.wait_for(lambda it: _events(tap, "netem_stats"), 10)
        stats = _events(tap, "netem_stats")[0].details
        links = {(d["src"], d["dst"]): d for d in stats["links"]}
        assert links[(1, 2)]["sent"] == 2 and links[(1, 2)]["delivered"] == 2
        assert links[(4, 1)]["sent"] == 1 and links[(4, 1)]["delivered"] == 1
        assert links[(4, 1)]["delay_sum_ms"] == pytest.approx(25.0)  # model time: t_sent + delay_ms
        assert links[(1, 2)]["delay_sum_ms"] == 0.0
        assert links[(2, 1)]["sent"] == 1 and links[(3, 4)]["sent"] == 1
        assert stats["totals"]["sent"] == 3 * 5 and stats["totals"]["delivered"] == 3 * 5
        assert stats["rejected"] == {keys.plan(2): 2, keys.netem_config: 2}
        assert stats["config_changes"] == 1

        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert tap.wait_for(lambda it: _events(tap, "netem_end"), 5)
        for sub in subs:
            sub.undeclare()


# ------------------------------------------------------------------------------ whole fleets
def _truth(mcap: Path) -> dict[int, dict[int, np.ndarray]]:
    out: dict[int, dict[int, np.ndarray]] = {}
    for topic, _, d in load_msgpack(mcap, "**/truth/*"):
        out.setdefault(int(topic.rsplit("/", 1)[1]), {})[d["t_ns"]] = np.asarray(d["p"], float)
    return out


def _shape_rms(mcap: Path, scen, t0_ns: int, t1_ns: int) -> float:
    """RMS over followers and time of |(p_i − p_1) − s_1i| (position part of eq. 6's error, from truth)."""
    tr = _truth(mcap)
    lead = scen.leader_id
    sq = []
    for i in scen.robot_ids:
        if i == lead:
            continue
        s = scen.shape_vector(i)[:3]
        sq += [float(np.sum((p - tr[lead][t] - s) ** 2)) for t, p in tr[i].items()
               if t0_ns <= t <= t1_ns and t in tr[lead]]
    assert len(sq) > 50, "too little truth in the window"
    return math.sqrt(sum(sq) / len(sq))


def _link_counts(mcap: Path, end_ns: int) -> tuple[Counter, Counter]:
    """Plans each robot sent that netem took in (stamped before the last tick), and copies delivered per link."""
    sent, got = Counter(), Counter()
    for topic, t, _ in iter_messages(mcap, topic_glob="**/plan/*"):
        if (m := RX.search(topic)) is not None:
            got[(int(m[2]), int(m[1]))] += 1
        elif (m := TX.search(topic)) is not None and t < end_ns:
            sent[int(m[1])] += 1
    return sent, got


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(240)
def test_two_runs_with_the_same_seed_deliver_the_same_plans_at_the_same_ticks(children, tmp_path):
    sets = ["netem.success_prob=0.6", "leader.duration_s=4", "fleet.duration_s=7"]
    # Both at once: lockstep must not depend on how busy the machine is. Separate fleet names, so
    # the two fleets cannot hear each other whatever the Zenoh scouting does (the seed is the same).
    runs = [_launch(children, tmp_path, name, [*sets, f'fleet.name="det{name}"']) for name in ("a", "b")]
    for (_, proc), name in zip(runs, ("a", "b"), strict=True):
        _wait_run(proc, tmp_path, name)
    seq_a, seq_b = (_rx_sequence(out / "run.mcap") for out, _ in runs)
    dests = load_scenario(FORMATION, sets).plan_destinations()  # the graph's edges: nobody sends to the leader
    sent = sum(n * len(dests[i]) for i, n in _link_counts(runs[0][0] / "run.mcap", 7 * 10**9)[0].items())
    print(f"rx messages: {len(seq_a)} of {sent} copies sent", file=sys.stderr)
    assert len(seq_a) > 300, "a run of 7 s carries hundreds of plans"
    assert 0.5 * sent < len(seq_a) < 0.7 * sent, "rho = 0.6: some plans dropped, most delivered"
    assert seq_a == seq_b
    end_a, end_b = (_netem_events(out / "run.mcap", "netem_end") for out, _ in runs)
    assert len(end_a) == 1 and end_a[0]["details"]["links"] == end_b[0]["details"]["links"]


@pytest.mark.timeout(240)
def test_formation_at_rho_04_delivers_04_per_link_and_keeps_its_shape(children, tmp_path):
    wall0 = time.monotonic()
    out, proc = _launch(children, tmp_path, "r", ["netem.success_prob=0.4", "leader.duration_s=6",
                                                  "fleet.duration_s=10"])
    _wait_run(proc, tmp_path, "r")
    wall_s = time.monotonic() - wall0
    scen = load_scenario(FORMATION, ["netem.success_prob=0.4", "leader.duration_s=6", "fleet.duration_s=10"])
    mcap = out / "run.mcap"
    sent, got = _link_counts(mcap, scen.duration_ns)
    end = _netem_events(mcap, "netem_end")[0]["details"]
    # its CPU (every thread, from its ready token on): some, and no more than its life on every core
    assert 0 < end["cpu_s"] < wall_s * os.cpu_count(), (end["cpu_s"], wall_s)
    links = {(d["src"], d["dst"]): d for d in end["links"]}
    ids = scen.robot_ids
    dests = scen.plan_destinations()
    # netem forwards along the graph's edges only (the leader hears nobody: no copy goes to it)
    assert {e for e, k in got.items() if k} == {(i, j) for i in ids for j in dests[i]}
    assert set(links) == {(i, j) for i in ids for j in dests[i]}
    for i in ids:
        for j in dests[i]:
            n, k = sent[i], got[(i, j)]
            half = Z_999 * math.sqrt(n * 0.4 * 0.6)
            assert n > 50, (i, n)
            assert abs(k - 0.4 * n) <= half, f"link {i}->{j}: {k} of {n} delivered, expected 0.4 ± {half / n:.3f}"
            # netem's own accounting agrees with what the recorder saw
            assert (links[(i, j)]["sent"], links[(i, j)]["delivered"]) == (n, k), (i, j)
    t0 = int((scen.leader.start_s + 2.0) * 1e9)
    rms = _shape_rms(mcap, scen, t0, scen.duration_ns)
    print(f"shape error RMS {rms * 100:.2f} cm from {t0 / 1e9:.1f} s", file=sys.stderr)
    # 3.67 cm measured (lab plant, seed 1); over seeds 1-5 1.05-3.67 cm: which plans are lost decides it (this
    # seed gave 1.12 cm before stop 18, when the ground hold went out 5x as often and shifted every later draw)
    assert rms < 0.055


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(240)
def test_runtime_change_to_rho_0_stops_delivery_and_followers_go_on(children, tmp_path):
    sets = ["netem.success_prob=1.0", "leader.duration_s=6", "fleet.duration_s=8"]
    scen = load_scenario(FORMATION, sets)
    keys = Keys(scen.fleet.name)
    out, proc = _launch(children, tmp_path, "c", sets)
    endpoint = wait_for_file(out / "endpoint", 60, proc)
    change_at = int(7.0e9)  # mid-course, past the hard acceleration of the first 2 s of tracking
    clocks: queue.Queue[int] = queue.Queue()
    with open_session(Endpoints(connect=(endpoint,))) as s:
        sub = s.declare_subscriber(
            keys.clock, lambda smp: clocks.put(Clock.from_bytes(bytes(smp.payload.to_bytes())).t_ns))
        pub = s.declare_publisher(keys.netem_config)
        while (t := clocks.get(timeout=120)) < change_at:
            pass
        pub.put(msgpack.packb({"success_prob": 0.0}))
        sub.undeclare()
        _wait_run(proc, tmp_path, "c")
    mcap = out / "run.mcap"
    applied = _netem_events(mcap, "netem_config")
    assert len(applied) == 1 and applied[0]["details"]["config"]["success_prob"] == 0.0
    t_apply = applied[0]["t_ns"]
    assert change_at <= t_apply < t + 10**9, "applied at a tick soon after it was sent"
    rx = _rx_sequence(mcap)
    assert len(rx) > 100
    # plans stamped t_apply − 1 tick are submitted at t_apply under the new rho: nothing after that
    assert max(t for t, _ in rx) <= t_apply - 2 * TICK
    sent_after = [t for topic, t, _ in iter_messages(mcap, topic_glob="**/plan/*")
                  if TX.search(topic) and not RX.search(topic) and t > t_apply]
    assert len(sent_after) > 20, "the robots go on planning"
    # followers fly on on the neighbour plans they hold: ages grow, they stay airborne and in shape
    for i in scen.robot_ids:
        if i == scen.leader_id:
            continue
        ages = [d["ages"].get(str(scen.leader_id)) for _, _, d in load_msgpack(mcap, f"**/status/{i}")
                if t_apply + 3 * 10**8 <= d["t_ns"] <= t_apply + 4 * 10**8]
        assert ages and min(a for a in ages if a is not None) >= 0.25, (i, ages)
    tr = _truth(mcap)
    for i in scen.robot_ids:
        assert min(p[2] for t, p in tr[i].items() if t >= t_apply) > 0.5, f"robot {i} came down"
    rms = _shape_rms(mcap, scen, t_apply, t_apply + int(0.4e9))
    print(f"shape error RMS {rms * 100:.2f} cm in the 0.4 s after the change", file=sys.stderr)
    assert rms < 0.011  # 0.72 cm measured (lab plant)


@pytest.mark.timeout(60)
def test_realtime_forwards_on_arrival_and_a_timer_delivers_delayed_plans(children, tmp_path):
    fleet = f"netemrt{free_tcp_port()}"
    keys = Keys(fleet)
    ep = loopback_endpoint(free_tcp_port())
    with open_session(Endpoints(listen=(ep,))) as s:
        tap = _Tap()
        arrived: list[int] = []  # monotonic ns of each rx, parallel to tap.items (one subscriber: in order)

        def on_rx(sample: Any) -> None:
            arrived.append(time.monotonic_ns())
            tap(sample)

        sub = s.declare_subscriber(keys.prefix + "/rx/**", on_rx)
        proc = children.start(["-m", "formflight.netem.process", "--scenario", str(FORMATION), "--connect", ep,
                               "--set", f'fleet.name="{fleet}"', "--set", 'fleet.clock="realtime"',
                               "--set", "netem.delay_ms=300", "--set", ALL_TO_ALL], log=tmp_path / "netem.log")
        wait_alive(s, fleet, ["netem"], 30)
        s.put(keys.clock, Clock(t_ns=0, tick=0, epoch_ns=time.time_ns()).to_bytes())
        time.sleep(0.2)  # the clock only sets netem's epoch; give it time to arrive before the plan

        def send_and_wait(p: bytes, n_before: int) -> list[float]:
            t_sent = time.monotonic_ns()
            s.put(keys.plan(2), p)
            assert tap.wait_for(lambda it: len(it) >= n_before + 3, 10)
            assert sorted(tap.since(n_before)) == sorted((keys.rx_plan(j, 2), p) for j in (1, 3, 4))
            return [(t - t_sent) / 1e6 for t in arrived[n_before:n_before + 3]]

        waited = send_and_wait(_plan(2, 1, 0).to_bytes(), 0)
        print(f"delay_ms = 300: delivered after {min(waited):.1f}..{max(waited):.1f} ms wall", file=sys.stderr)
        assert min(waited) >= 300.0 - 2.0 and max(waited) < 300.0 + 250.0
        # a run-time change applies on arrival in realtime (there is no tick to wait for)
        s.put(keys.netem_config, msgpack.packb({"delay_ms": 0.0}))
        time.sleep(0.3)  # no ack in realtime; the assert below would catch a change not yet applied
        waited = send_and_wait(_plan(2, 2, 0).to_bytes(), 3)
        print(f"delay_ms = 0: delivered after {min(waited):.1f}..{max(waited):.1f} ms wall", file=sys.stderr)
        assert max(waited) < 150.0
        sub.undeclare()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
