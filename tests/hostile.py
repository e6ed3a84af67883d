"""A hostile publisher on the fleet's machine: ``python -m tests.hostile --connect EP --fleet F --report R``.

It joins the fleet as any process on the machine can (plain profile), follows the fleet clock, sniffs
the real streams it needs (the leader's and robot 3's plans, robot 2's commands) and fires every case
of issue 14's probe list at a scheduled fleet time, then a garbage flood for ``--flood-s`` seconds of
wall time (at most FLOOD_MAX_FLEET_S of fleet time), then a corpus of generated messages (``--corpus
FILE``: msgpack list of [key suffix, payload], made with hypothesis by the test). It writes what it sent,
per case and per key, and the fleet-time progress before and during the flood to ``--report`` (JSON), and
prints ``hostile ready`` once subscribed (the readiness signal). Nothing here asserts: tests/test_hostile.py
reads the run.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from collections import Counter, defaultdict
from typing import Any

import msgpack
import numpy as np
import zenoh

from formflight.shell.transport import Endpoints, open_session
from formflight.wire.keys import Keys
from formflight.wire.messages import Clock, Command, Event, Plan, State
from formflight.wire.scenario import load_scenario

TICK = 10_000_000
_S = 1_000_000_000

# Fleet time (s) of each single-message case; the leader's track runs from 5 s.
SCHEDULE = [
    (5.6, "cmd_seq_2e62_off"), (5.9, "cmd_junk_1e6"), (6.2, "plan_moved_5m"), (6.5, "plan_50mps"),
    (6.8, "plan_t0_2e62"), (7.1, "plan_100k_segments"), (7.4, "state_t0"), (7.7, "clock_2e63"),
    (8.0, "clock_ahead_4_9s"), (8.3, "ack_far"), (8.6, "huge_events"), (8.9, "fake_events"),
    (9.2, "netem_config_burst"), (9.5, "distrust_burst"), (9.8, "plan_claims_other_id"), (10.1, "markers_plausible"),
]
_FLOWN = load_scenario("formation")  # the fleet it attacks (tests/test_hostile.py changes nothing of these)
SLOT = _FLOWN.plan_slot_ns  # done markers mark the radio's slots
TOLERANCE = int(_FLOWN.guard.stamp_tolerance_ms * 1e6)  # a marker further ahead is refused (marker_ahead)
FLOOD_AT_S = 11.0
# Each phase after the schedule ends at its wall time or at this much fleet time, whichever comes first: in
# lockstep a fast host runs the fleet at RTF 2-3, where the wall-timed phases outran the fleet's 27 s and the
# corpus went out after the recorder had closed with the run (stop 27: 13 of its event/x never recorded).
CLEAN_MAX_FLEET_S, FLOOD_MAX_FLEET_S = 2.0, 4.0
FLOOD_KEYS = ["clock", "state/2", "cmd/3", "plan/4", "rx/2/plan/1", "ack/netem", "netem/config", "event/x"]


class _Sniffer:
    """The latest clock, the leader's and robot 3's plans and robot 2's command, as anyone may read them."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.clock: Clock | None = None
        self.clock_wall = 0.0
        self.plans: dict[int, Plan] = {}
        self.cmd2: Command | None = None
        self.mine: set[int] = set()  # hashes of what we published: our own samples come back to us

    def _take(self, sample: Any, cls: type) -> Any | None:
        """The sample decoded as ``cls``, unless it is ours (our own puts come back to us) or garbage."""
        data = bytes(sample.payload.to_bytes())
        if hash(data) in self.mine:
            return None
        try:
            return cls.from_bytes(data)
        except ValueError:
            return None

    def on_clock(self, sample: Any) -> None:
        c = self._take(sample, Clock)
        with self.lock:
            if c is not None and (self.clock is None or c.t_ns > self.clock.t_ns):
                self.clock = c
                self.clock_wall = time.monotonic()

    def on_plan(self, sample: Any) -> None:
        p = self._take(sample, Plan)
        with self.lock:
            if p is not None and (p.id not in self.plans or p.seq > self.plans[p.id].seq):
                self.plans[p.id] = p

    def on_cmd(self, sample: Any) -> None:
        c = self._take(sample, Command)
        with self.lock:
            if c is not None and (self.cmd2 is None or c.seq > self.cmd2.seq):
                self.cmd2 = c

    def t_ns(self) -> int:
        with self.lock:
            return self.clock.t_ns if self.clock is not None else -1


class Hostile:
    def __init__(self, session: zenoh.Session, fleet: str, seed: int) -> None:
        self.s, self.keys = session, Keys(fleet)
        self.rng = np.random.default_rng(seed)
        self.sent: dict[str, Counter] = defaultdict(Counter)
        self.sniff = _Sniffer()
        self.subs = [session.declare_subscriber(self.keys.clock, self.sniff.on_clock),
                     session.declare_subscriber(self.keys.plan(1), self.sniff.on_plan),
                     session.declare_subscriber(self.keys.plan(3), self.sniff.on_plan),
                     session.declare_subscriber(self.keys.cmd(2), self.sniff.on_cmd)]
        self.pubs: dict[str, zenoh.Publisher] = {}
        self.report: dict[str, Any] = {"cases": {}, "fired_at_s": {}}
        blob = os.urandom(30 * 1024 * 1024)  # made before the run, so firing costs no time
        self.huge = [msgpack.packb({"t_ns": k, "kind": "huge", "details": {"b": blob}}) for k in range(7)]

    def put(self, case: str, suffix: str, payload: bytes) -> None:
        key = f"{self.keys.prefix}/{suffix}"
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        if len(payload) < 4096:
            self.sniff.mine.add(hash(payload))
        pub.put(payload)
        self.sent[case][suffix] += 1

    # ------------------------------------------------------------------------------- the cases
    def _leader_like(self, case: str, make) -> None:
        with self.sniff.lock:
            lead = self.sniff.plans.get(1)
        if lead is None:
            return
        t = self.sniff.t_ns()
        poly = make(lead, t)
        # The leader's session, two ahead of its newest plan (stamped so the sequence may have moved that
        # far): nothing but the content can refuse it, whether or not the real next plan came first.
        p = Plan(id=1, seq=lead.seq + 2, t_ns=max(t, lead.t_ns + 2 * TICK), role="leader", t0_ns=poly[0],
                 durations=poly[1], coeffs=poly[2], session=lead.session)
        data = p.to_bytes()
        for j in (2, 3, 4):
            self.put(case, f"rx/{j}/plan/1", data)
        self.put(case, "plan/1", data)

    def fire(self, case: str) -> None:
        t = self.sniff.t_ns()
        self.report["fired_at_s"][case] = t * 1e-9
        if case == "cmd_seq_2e62_off":
            self.put(case, "cmd/2", msgpack.packb({"id": 2, "seq": 2**62, "t_ns": t, "mode": "off"}))
            self.put(case, "cmd/2", msgpack.packb({"id": 2, "seq": 2**62, "t_ns": t + TICK, "mode": "off"}))
            with self.sniff.lock:
                c2 = self.sniff.cmd2
            if c2 is not None:  # the sniffed session, 2^62 ahead: seq_jump
                self.put(case, "cmd/2", Command(id=2, seq=2**62, t_ns=t + TICK, mode="off",
                                                session=c2.session).to_bytes())
        elif case == "cmd_junk_1e6":
            self.put(case, "cmd/1", msgpack.packb({"id": 1, "seq": 10**6, "t_ns": t, "mode": "attitude", "thrust": 0.0,
                                                   "q_d": [1, 0, 0, 0], "w_d": [0, 0, 0], "junk": [0] * 1_000_000}))
        elif case == "plan_moved_5m":
            def moved(lead: Plan, now: int):
                c = np.array(lead.coeffs)
                c[:, 0, 0] += 5.0
                return lead.t0_ns, lead.durations, c
            self._leader_like(case, moved)
        elif case == "plan_50mps":
            def fast(lead: Plan, now: int):
                x = lead.to_polynomial().evaluate(now)
                c = np.zeros((1, 4, 8))
                c[0, :, 0] = x
                c[0, 0, 1] = 50.0
                return now, np.array([2.0]), c
            self._leader_like(case, fast)
        elif case == "plan_t0_2e62":
            def far(lead: Plan, now: int):
                x = lead.to_polynomial().evaluate(now)
                c = np.zeros((1, 4, 8))
                c[0, :, 0] = x
                return 2**62, np.array([1.0]), c
            self._leader_like(case, far)
        elif case == "plan_100k_segments":
            m = 100_000
            d = {"id": 1, "seq": 10**9, "t_ns": t, "role": "leader", "t0_ns": t, "durations": [0.01] * m,
                 "coeffs": np.ones((m, 4, 8), np.float32).tolist()}
            data = msgpack.packb(d, use_single_float=True)
            self.report["plan_100k_bytes"] = len(data)
            for j in (2, 3, 4):
                self.put(case, f"rx/{j}/plan/1", data)
            self.put(case, "plan/1", data)
        elif case == "state_t0":
            st = State(id=2, t_ns=0, p=[0.0, 0.0, 0.05], v=[0.0, 0.0, -5.0], q=[1, 0, 0, 0], w=[0, 0, 0])
            self.put(case, "state/2", st.to_bytes())
            ahead = State(id=2, t_ns=t + 500 * TICK, p=[0.0, 0.0, 0.05], v=[0.0, 0.0, -5.0], q=[1, 0, 0, 0],
                          w=[0, 0, 0])
            self.put(case, "state/2", ahead.to_bytes())
        elif case == "clock_2e63":
            self.put(case, "clock", msgpack.packb({"t_ns": 2**63, "tick": 1, "epoch_ns": 0}))
            k = 2**63 // TICK
            self.put(case, "clock", Clock(t_ns=k * TICK, tick=k).to_bytes())
        elif case == "clock_ahead_4_9s":
            k = t // TICK + 490
            with self.sniff.lock:
                ep = self.sniff.clock.epoch_ns if self.sniff.clock else 0
            self.put(case, "clock", Clock(t_ns=k * TICK, tick=k, epoch_ns=ep).to_bytes())
        elif case == "ack_far":
            self.put(case, "ack/netem", Clock(t_ns=2**62 // TICK * TICK, tick=2**62 // TICK).to_bytes())
            self.put(case, "ack/agent/1", Clock(t_ns=t + 500 * TICK, tick=t // TICK + 500).to_bytes())
            self.put(case, "done/3", Clock(t_ns=t + 500 * TICK, tick=t // TICK + 500).to_bytes())
        elif case == "huge_events":
            for huge in self.huge:  # the seven messages that added 216 MB to the MCAP
                self.put(case, "event/x", huge)
        elif case == "fake_events":
            self.put(case, "event/x", Event(t_ns=t, kind="run_end", source="world",
                                             details={"rtf": 99.0, "wall_s": 0.1}).to_bytes())
            self.put(case, "event/x", Event(t_ns=t, kind="collision", source="x",
                                             details={"robots": [1, 2]}).to_bytes())
            self.put(case, "event/x", Event(t_ns=t, kind="run_end", source="x", details={"rtf": 99.0}).to_bytes())
        elif case == "netem_config_burst":
            for k in range(200):
                self.put(case, "netem/config", msgpack.packb({"success_prob": 2.0 + k}))
        elif case == "distrust_burst":
            with self.sniff.lock:
                p3 = self.sniff.plans.get(3)
            if p3 is not None:
                # Robot 3's session, as far ahead as its sequence may have moved by now, 5 m away: nothing
                # but the content can refuse it, five times over (refused plans are not taken, so the
                # same one fits every time, and robot 3's own next plans still go through).
                seq = p3.seq + max(0, t - p3.t_ns) // TICK + 1
                for _ in range(5):
                    c = np.array(p3.coeffs)
                    c[:, 1, 0] += 5.0
                    forged = Plan(id=3, seq=seq, t_ns=max(t, p3.t_ns), role="follower", t0_ns=p3.t0_ns,
                                  durations=p3.durations, coeffs=c, session=p3.session)
                    self.put(case, "rx/2/plan/3", forged.to_bytes())
        elif case == "markers_plausible":
            # Forged lockstep markers that no check can tell from real ones (no session, the plain profile):
            # every robot's slot marker and netem's ack, just within the tolerance ahead of the clock, for
            # 0.3 s of wall time. They let netem and the followers go on before the real plans came; the flight
            # must not mind (docs/security.md).
            end = time.monotonic() + 0.3
            while time.monotonic() < end:
                now = self.sniff.t_ns()
                slot = (now + TOLERANCE - TICK) // SLOT * SLOT
                for j in (1, 2, 3, 4):
                    self.put(case, f"done/{j}", Clock(t_ns=slot, tick=slot // TICK).to_bytes())
                tick = (now + TOLERANCE - TICK) // TICK * TICK
                self.put(case, "ack/netem", Clock(t_ns=tick, tick=tick // TICK).to_bytes())
                time.sleep(0.005)
        elif case == "plan_claims_other_id":
            with self.sniff.lock:
                lead = self.sniff.plans.get(1)
            if lead is not None:
                self.put(case, "rx/2/plan/4", Plan(id=1, seq=lead.seq, t_ns=t, role="leader", t0_ns=lead.t0_ns,
                                                   durations=lead.durations, coeffs=lead.coeffs,
                                                   session=lead.session).to_bytes())
        self.report["cases"][case] = dict(self.sent[case])

    def flood(self, seconds: float, rate: float = 0.0, max_fleet_s: float = FLOOD_MAX_FLEET_S) -> None:
        """Random bytes round-robin on FLOOD_KEYS for ``seconds`` of wall time or ``max_fleet_s`` of fleet
        time, whichever ends first, at ``rate`` messages per second in all (0: as fast as this process can)."""
        pool = [os.urandom(int(n)) for n in self.rng.integers(1, 200, 4096)]
        t_end = time.monotonic() + seconds
        n = 0
        keys = [f"{self.keys.prefix}/{k}" for k in FLOOD_KEYS]
        pubs = [self.s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in keys]
        counts = Counter()
        wall0, fleet0 = time.monotonic(), self.sniff.t_ns()
        fleet_end = fleet0 + int(max_fleet_s * _S)
        burst = 64 if rate <= 0 else max(1, int(rate / 500))  # paced in bursts every 2 ms
        while (now := time.monotonic()) < t_end and self.sniff.t_ns() < fleet_end:
            for _ in range(burst):
                i = n % len(pubs)
                pubs[i].put(pool[n % len(pool)])
                counts[FLOOD_KEYS[i]] += 1
                n += 1
            if rate > 0:
                time.sleep(max(0.0, wall0 + n / rate - now))
        wall1, fleet1 = time.monotonic(), self.sniff.t_ns()
        self.sent["flood"].update(counts)
        self.report["cases"]["flood"] = dict(counts)
        self.report["flood"] = {"wall_s": wall1 - wall0, "fleet_s": (fleet1 - fleet0) * 1e-9,
                                "messages": n, "rate_per_s": n / max(wall1 - wall0, 1e-9),
                                "start_fleet_s": fleet0 * 1e-9}

    def corpus(self, items: list[list]) -> None:
        for suffix, payload in items:
            self.put("corpus", suffix, payload)
            time.sleep(0.002)
        self.report["cases"]["corpus"] = dict(self.sent["corpus"])


def _wait_fleet(h: Hostile, t_s: float, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while h.sniff.t_ns() < t_s * _S:
        if time.monotonic() > end:
            raise TimeoutError(f"fleet time never reached {t_s} s")
        time.sleep(0.002)


def _measure_clean(h: Hostile, wall_s: float) -> dict[str, float]:
    """Fleet time per wall time with nothing sent, for ``wall_s`` of wall time or CLEAN_MAX_FLEET_S of fleet
    time, whichever ends first."""
    w0, f0 = time.monotonic(), h.sniff.t_ns()
    while time.monotonic() < w0 + wall_s and h.sniff.t_ns() < f0 + CLEAN_MAX_FLEET_S * _S:
        time.sleep(0.005)
    return {"wall_s": time.monotonic() - w0, "fleet_s": (h.sniff.t_ns() - f0) * 1e-9}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--fleet", required=True)
    ap.add_argument("--report", required=True)
    ap.add_argument("--corpus", default=None)
    ap.add_argument("--flood-s", type=float, default=3.0)
    ap.add_argument("--flood-rate", type=float, default=0.0, help="messages per second in all (0: flat out)")
    ap.add_argument("--clean-s", type=float, default=1.5, help="wall seconds of clean progress measured before")
    ap.add_argument("--seed", type=int, default=14)
    a = ap.parse_args(argv)
    corpus = msgpack.unpackb(open(a.corpus, "rb").read()) if a.corpus else []
    with open_session(Endpoints(connect=(a.connect,))) as s:
        h = Hostile(s, a.fleet, a.seed)
        print("hostile ready", flush=True)
        try:
            for t_s, case in SCHEDULE:
                _wait_fleet(h, t_s, 120)
                h.fire(case)
            # clean reference: fleet time per wall second just before the flood
            _wait_fleet(h, FLOOD_AT_S - 0.1, 120)
            h.report["clean"] = _measure_clean(h, a.clean_s)
            h.flood(a.flood_s, a.flood_rate)
            h.report["clean_after"] = _measure_clean(h, a.clean_s)  # and just after, against drifting load
            h.corpus(corpus)
            h.report["last_sent_fleet_s"] = h.sniff.t_ns() * 1e-9  # the test checks the run had not ended
        finally:
            for sub in h.subs:
                sub.undeclare()
            with open(a.report, "w") as f:
                json.dump({**h.report, "sent": {c: dict(v) for c, v in h.sent.items()}}, f, indent=1)
    print("hostile done", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
