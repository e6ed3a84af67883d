"""The agent process: one robot's off-board computer (DESIGN.md). A thin shell around
:class:`agent.core.AgentCore`: it owns the Zenoh session, gathers each tick's inputs, and publishes
the plan, events, status and command the core returns.

Lockstep inputs of tick k (t_k): ``state/<me>`` stamped t_k (or ``clock`` for a virtual leader); and,
for a follower, every neighbour plan sent before t_k: via netem, netem's ``ack/netem`` for t_k
(netem publishes it after its deliveries for t_k, on the same path); listening directly, each live
neighbour's end of the last radio slot before t_k — its plan of the slot, or its done marker ``done/<j>``
in a slot without one (plans go out only in slots, ``Scenario.plan_slot_ns``: so it waits for a neighbour
once a slot, not every tick). So the same seed gives the same run however busy the machine
is. In realtime the agent acts on each state as it comes, and sends no done marker.

What it believes (docs/security.md): fleet time only from the world's clock
(:class:`~formflight.shell.lockstep.FleetClock`: monotonic, bounded steps, never past the run's end) — in
lockstep, for a robot with a vehicle, from its own state, which stamps the tick, checked the same way;
a state only for a tick that clock announced, once, never older than the last tick acted on
(:class:`~formflight.shell.lockstep.StateGate`); a neighbour plan only if
:class:`~formflight.shell.guard.PlanGuard` finds it plausible — every refusal is counted with its
reason, and repeated refusals give the neighbour weight 0 as for a failure. Its own plans and
commands carry a random session id for this process life and count up within it.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np
import zenoh

from formflight.agent.core import AgentCore, StateEstimate
from formflight.agent.tick_share import TICKS_MISSED, TickShare
from formflight.shell.guard import plan_guard
from formflight.shell.lockstep import (
    Liveliness,
    PlanGate,
    StateGate,
    TickBarrier,
    agent_name,
    fleet_clock,
    slot_before,
)
from formflight.shell.runtime import (
    EventSink,
    Inbox,
    Received,
    Rejects,
    add_process_args,
    decode,
    endpoints_from_args,
    run_shell,
    scenario_from_args,
    yield_cpu,
)
from formflight.shell.transport import Endpoints, declare_alive, watch_alive
from formflight.wire.formation_change import FormationChange
from formflight.wire.keys import Keys, parse_key
from formflight.wire.messages import (
    Clock,
    Command,
    FormationChangeRequest,
    Plan,
    State,
    Status,
    max_payload,
)
from formflight.wire.scenario import Scenario

_BLOCK = zenoh.CongestionControl.BLOCK  # lockstep messages must never be dropped

__all__ = ["AgentProcessConfig", "main", "cli"]

_SEEN_RING = 4  # mocap states kept per robot kept clear of (a few ticks: the one before this tick is in it)
# A quiet robot's mocap states are taken from this long before it counts as silent: 15 lockstep ticks for the
# subscription to reach the world (it goes out before this tick's command, on the same link), so the state a
# column starts from is the same in every run.
_SEE_AHEAD_S = 0.15
_STATE_MAX_B = max_payload("state")
_SPLIT = ("wait", "inputs", "plans", "core", "publish")  # the main thread's CPU in flight (agent_end)


def _keep_raw(ring: deque, sample) -> None:
    """Zenoh's thread: keep a neighbour's state as it came (a deque append is atomic); one larger than a
    state can be is not even copied (decoding would refuse it)."""
    if len(sample.payload) <= _STATE_MAX_B:
        ring.append(Received(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))


def session_id(s: Scenario, robot_id: int) -> int:
    """This process life's session id (never 0). Lockstep: derived from the fleet, the seed and the
    robot, so two runs with the same seed send the same bytes (a restart is still told apart: a new
    stream is taken after the old one fell silent, whatever its id); realtime: random."""
    if s.fleet.clock != "lockstep":
        return int.from_bytes(os.urandom(8), "little") | 1
    h = hashlib.blake2b(f"{s.fleet.name}/{s.fleet.seed}/{robot_id}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") | 1


@dataclass(frozen=True)
class AgentProcessConfig:
    scenario: Scenario
    robot_id: int
    endpoints: Endpoints
    log_level: str = "INFO"


class _Agent:
    def __init__(self, cfg: AgentProcessConfig, session, log) -> None:
        s = self.s = cfg.scenario
        self.cfg, self.session, self.log = cfg, session, log
        self.id = cfg.robot_id
        self.keys = Keys(s.fleet.name)
        self.core = AgentCore(s, self.id)
        self.events = EventSink(session, self.keys, f"agent/{self.id}", log)
        self.rejects = Rejects(self.events, log)
        self.lockstep = s.fleet.clock == "lockstep"
        listen = s.formation.listen if s.formation is not None else "auto"
        self.via_netem = (listen == "netem") or (listen == "auto" and s.netem is not None)
        # A robot with a vehicle acts on its state: what comes before it is read when the state or a slot's
        # end wakes the loop (shell.runtime.Inbox). Heard directly in lockstep, a neighbour's plan ends its
        # slot (it is its sender's done marker too), so it wakes the loop.
        self.plans_close_slots = self.lockstep and not self.via_netem
        self.inbox = Inbox(quiet=({"clock", "rx"} if self.core.has_vehicle else {"rx"})
                           | (set() if self.plans_close_slots else {"plan"}))
        # Traffic that follows the graph (issue 11): exactly the keys of the robots this one hears at some
        # time of the formation's schedule, and nothing whose rate grows with the fleet.
        self.hears = s.listening()[self.id]
        has_vehicle = {r.id: r.has_vehicle for r in s.robot}
        # In lockstep a robot with a vehicle reads fleet time from its own state, stamped with the tick the world
        # publishes it for right after that tick's clock: one 100 Hz stream fewer (issue 11; docs/wire.md).
        self.clock_from_state = self.lockstep and self.core.has_vehicle
        self._own_state = self.keys.state(self.id)
        subs = ([] if self.clock_from_state else [self.keys.clock]) + [self.keys.formation_change] + (
            [self._own_state] if self.core.has_vehicle else [])
        if self.via_netem:
            subs += [self.keys.rx_plan(self.id, j) for j in self.hears] + ([self.keys.ack("netem")] if self.hears
                                                                            else [])
        else:  # a neighbour's done marker follows its plan of the slot
            for j in self.hears:
                subs += [self.keys.plan(j), self.keys.done(j)]
        self.subs = [session.declare_subscriber(k, self.inbox.handler) for k in subs]
        # The mocap states of the robots it keeps clear of, from when one falls quiet (_SEE_AHEAD_S before it
        # counts as silent; 100 Hz each from every robot near would be a tenth of a follower's cost), kept raw
        # (the last few, nothing decoded, the loop not woken) and read only while it is silent: the lab's
        # motion capture sees a dead robot too.
        self._seen_raw: dict[int, deque[Received]] = {}
        self._seeable = {j for j in self.core.listens_to if has_vehicle.get(j)} if self.core.separation else set()
        self.pub_plan = session.declare_publisher(self.keys.plan(self.id), congestion_control=_BLOCK)
        self.pub_cmd = session.declare_publisher(self.keys.cmd(self.id), congestion_control=_BLOCK)
        self.pub_ack = session.declare_publisher(self.keys.ack(f"agent/{self.id}"), congestion_control=_BLOCK)
        self.pub_done = session.declare_publisher(self.keys.done(self.id), congestion_control=_BLOCK)
        self.pub_status = session.declare_publisher(self.keys.status(self.id), congestion_control=_BLOCK)
        self.liveliness = Liveliness()
        self.watch = watch_alive(session, s.fleet.name, self.liveliness.on_change)
        # Inputs of tick t are complete when netem's ack for t is in (via netem), or every live
        # neighbour's done marker for the last slot before t (listening directly).
        members = (["netem"] if self.hears else []) if self.via_netem else [agent_name(j) for j in self.hears]
        self.inputs = TickBarrier(members, self.liveliness)
        self.now_ns = 0
        self.session_id = session_id(s, self.id)
        self.tolerance_ns = int(s.guard.stamp_tolerance_ms * 1e6)
        tick = self.core.tick_ns
        self.clock = fleet_clock(s, tick)
        self.states: StateGate[StateEstimate | None] = StateGate(tick, self.lockstep)
        self.guard = plan_guard(s, tick)
        self.gate: PlanGate[tuple[str, Plan]] = PlanGate(self.lockstep)
        self.plan_ages_ms: list[float] = []  # age of each neighbour plan when it reached the core
        self.cmd_seq = 0
        self.ticks_run = 0
        self.tick_share = TickShare()  # realtime: the ticks this agent acts on, judged per second as it flies
        self.cpu0: tuple[float, float, int] | None = None
        # The main thread's CPU in flight by what it did (thread_time_ns, ~0.3 µs a reading, 6 a tick): the
        # inputs (waking, decoding, handling), the plan guard, the core's tick and publishing (issue 11).
        self.split_ns = dict.fromkeys(_SPLIT, 0)
        self.epoch_ns = 0
        self.clock_ns = 0  # the latest fleet time the world announced
        self.offsets_ms: list[float] = []
        self._offset_warned = 0.0
        self.stop = threading.Event()

    def _handle(self, rec) -> None:
        # The reference for "stamped in the future" is the world's clock as this agent believes it
        # (FleetClock: it moves only by the world's clock, in bounded steps), never a message's own claim.
        is_clock = rec.key == self.keys.clock
        ref = max(self.clock.t_ns, self.now_ns, 0)
        if not self.lockstep and self.clock.epoch_ns is not None:
            ref = max(ref, rec.wall_ns - self.clock.epoch_ns)  # realtime: fleet time is the wall clock
        # A clock is checked by the fleet clock, not against itself; so is the own state that stands for it.
        as_clock = is_clock or (self.clock_from_state and rec.key == self._own_state)
        msg = decode(rec, self.rejects, now_ns=None if as_clock else ref, tolerance_ns=self.tolerance_ns)
        if msg is None:
            return
        pk = parse_key(rec.key)
        if isinstance(msg, State):
            if self.clock_from_state and msg.t_ns > self.clock.t_ns:  # the tick it announces, checked as a clock
                v = self.clock.offer(msg.t_ns, msg.t_ns // self.core.tick_ns, 0, rec.wall_ns)
                if not v:
                    self.rejects.refuse(self.now_ns, rec.key, v)
                    return
                self.clock_ns = self.clock.t_ns
            v = self.states.offer(msg.t_ns, StateEstimate(msg.t_ns, msg.p, msg.v, msg.q, msg.w,
                                                            measured_ns=msg.measured_ns), self.clock.t_ns)
            if not v:
                self.rejects.refuse(self.now_ns, rec.key, v)
        elif pk.kind == "clock":
            v = self.clock.offer(msg.t_ns, msg.tick, msg.epoch_ns, rec.wall_ns)
            if not v:
                self.rejects.refuse(self.now_ns, rec.key, v)
                return
            self.clock_ns = self.clock.t_ns
            self.epoch_ns = self.clock.epoch_ns or 0
            if not self.lockstep:
                self._clock_offset(msg.t_ns, rec.wall_ns)
            if not self.core.has_vehicle:
                self.states.offer(msg.t_ns, None, self.clock.t_ns)
        elif isinstance(msg, Plan):
            if msg.id != self.id:
                self.gate.hold((rec.key, msg), msg.t_ns, msg.id)
            if self.plans_close_slots:
                self._slot_closed(rec.key, pk.kind, agent_name(pk.sender), msg.t_ns, ref)
        elif isinstance(msg, Clock) and pk.kind in ("ack", "done"):
            self._slot_closed(rec.key, pk.kind, pk.source if pk.kind == "ack" else agent_name(pk.sender), msg.t_ns, ref)
        elif isinstance(msg, FormationChangeRequest):  # checked against the schedule by the core
            self.core.on_formation_change(FormationChange(msg.t_s, msg.transition_s, msg.shape, msg.confidence,
                                                          msg.graph), max(self.now_ns, self.clock_ns), msg.id)

    def _slot_closed(self, key: str, kind: str, who: str, t_ns: int, ref: int) -> None:
        """``who`` (a neighbour, or netem) has sent everything it sends up to ``t_ns``: its done marker, its
        slot's plan, or netem's ack. One far ahead of the fleet clock is refused (it would stop the
        barrier from ever waiting for ``who`` again)."""
        if not self.inputs.answer(who, t_ns, horizon_ns=ref + self.tolerance_ns):
            self.rejects.drop(self.now_ns, key, f"{kind}.t_ns {t_ns} of {who} is ahead of the fleet clock",
                              reason="marker_ahead")

    def _clock_offset(self, t_ns: int, wall_ns: int) -> None:
        """Realtime: this host's fleet time at arrival minus the world's stamp — clock offset plus
        transport latency (the paper assumes synchronised clocks; we measure how far off they are)."""
        if not self.epoch_ns:
            return
        self.offsets_ms.append(((wall_ns - self.epoch_ns) - t_ns) * 1e-6)
        del self.offsets_ms[:-100]
        # The smallest of the last 100 strips queueing delay: clock difference + minimum latency.
        off_ms = min(self.offsets_ms, key=abs)
        bound = self.s.fleet.clock_offset_warn_ms
        if len(self.offsets_ms) >= 20 and abs(off_ms) > bound and time.monotonic() - self._offset_warned > 5.0:
            self._offset_warned = time.monotonic()
            self.events.emit(t_ns, "clock_offset", offset_ms=off_ms, bound_ms=bound)
            self.log.warning("clock offset against the world %.1f ms (bound %.0f ms): synchronise clocks "
                             "(chrony/PTP)", off_ms, bound)

    def _inputs_due(self, t_ns: int) -> int:
        """The tick whose answers complete tick t_ns's inputs: netem's of t_ns, or the neighbours' of the
        last slot before t_ns."""
        return t_ns if self.via_netem else slot_before(t_ns, self.core.slot_ns)

    def _inputs_complete(self, t_ns: int) -> bool:
        if not self.lockstep or self.core.is_leader:
            return True
        return self.inputs.complete(self._inputs_due(t_ns))

    def _feed_plans(self, t_ns: int) -> None:
        """Hand the core the plans the gate lets it use at tick t_ns, stamped in lockstep with their
        send time — so what a robot knows at a tick never depends on process timing."""
        for key, m in self.gate.release(t_ns):
            v, poly = self.guard.offer(m, t_ns)
            if not v:
                self.rejects.refuse(t_ns, key, v)
                if v.distrust:
                    self.core.distrust(m.id, t_ns)
                continue
            self.plan_ages_ms.append((t_ns - m.t_ns) * 1e-6)
            self.core.on_plan(m.id, poly, m.t_ns if self.lockstep else self.now_ns)

    def _see(self, t_ns: int) -> None:
        """Take the mocap states of each robot about to count as silent, and hand the core that of each silent
        one: the newest stamped before this tick in lockstep (the world published it before this robot's own
        state of t_ns, on the same link: the same one in every run), the newest in realtime. Decoded and
        checked like any message, newest first, only until one will do."""
        quiet = self.core.silent_neighbours(t_ns, ahead_s=_SEE_AHEAD_S)
        if not quiet:  # (the silent ones are among them)
            return
        for j in quiet:
            if j in self._seeable and j not in self._seen_raw:
                ring: deque[Received] = deque(maxlen=_SEEN_RING)
                self._seen_raw[j] = ring
                self.subs.append(self.session.declare_subscriber(
                    self.keys.state(j), zenoh.handlers.Callback(partial(_keep_raw, ring), indirect=False)))
        for j in self.core.silent_neighbours(t_ns):
            for rec in reversed(list(self._seen_raw.get(j, ()))):
                msg = decode(rec, self.rejects, now_ns=t_ns, tolerance_ns=self.tolerance_ns)
                if isinstance(msg, State) and (msg.t_ns < t_ns or not self.lockstep):
                    self.core.on_seen(j, msg.t_ns, msg.p, msg.v)
                    break

    def _run_tick(self, t_ns: int, est: StateEstimate | None) -> None:
        self.now_ns = t_ns
        split, ct = self.split_ns, time.thread_time_ns
        c0 = ct()
        self._feed_plans(t_ns)
        if self._seeable:
            self._see(t_ns)
        c1 = ct()
        out = self.core.tick(t_ns, est)
        c2 = ct()
        split["plans"] += c1 - c0
        split["core"] += c2 - c1
        # The answer the world waits for goes first: in lockstep everything after it (the plan, the done
        # marker, events, status) runs while the world steps physics, on the CPU that would idle.
        if self.core.has_vehicle:
            self.cmd_seq += 1
            self.pub_cmd.put(Command(id=self.id, seq=self.cmd_seq, t_ns=t_ns, mode=out.mode, thrust=out.thrust_n,
                                     q_d=out.q_d, w_d=out.w_d, f=out.f, session=self.session_id).to_bytes())
        else:
            self.pub_ack.put(Clock(t_ns=t_ns, tick=t_ns // self.core.tick_ns).to_bytes())
        if out.plan is not None:
            self.pub_plan.put(Plan.from_polynomial(self.id, self.core.plan_seq, t_ns,
                                                   "leader" if self.core.is_leader else "follower",
                                                   out.plan, session=self.session_id).to_bytes())
        # A slot's plan is its sender's done marker too (a neighbour waiting for it may go on); a slot without
        # one (a leader between re-sends, a robot off the radio) is closed by done/<i>.
        if out.slot and self.lockstep and out.plan is None:
            self.pub_done.put(Clock(t_ns=t_ns, tick=t_ns // self.core.tick_ns).to_bytes())
        for kind, details in out.events:
            self.events.emit(t_ns, kind, **details)
        if out.status is not None:
            st = out.status
            if self.offsets_ms:
                st["figures"]["clock_offset_ms"] = float(min(self.offsets_ms, key=abs))
            self.pub_status.put(Status(id=self.id, t_ns=t_ns, mode=st["mode"], weights=st["weights"],
                                       ages=st["ages"], figures=st["figures"]).to_bytes())
        split["publish"] += ct() - c2

    def run(self) -> int:
        s = self.s
        self.token = declare_alive(self.session, s.fleet.name, agent_name(self.id))
        self.log.info("robot %d (%s) ready; %s", self.id, self.core.role,
                      "via netem" if self.via_netem else "listening to plans directly")
        end_ns = s.duration_ns
        waiting_since: float | None = None
        split, ct = self.split_ns, time.thread_time_ns
        while not self.stop.is_set():
            c0 = ct()
            rec = self.inbox.get(timeout_s=0.2)
            c1 = ct()
            self.rejects.absorb(self.now_ns, self.inbox)
            if rec is not None:
                self._handle(rec)
                for r in self.inbox.drain():
                    self._handle(r)
            if self.ticks_run:
                split["wait"] += c1 - c0
                split["inputs"] += ct() - c1
            ready = self.states.ready(self.clock.t_ns)
            if not ready:
                continue
            t_ns = ready[0] if self.lockstep else ready[-1]  # realtime: act on the newest state only
            if not self._inputs_complete(t_ns):
                waiting_since = waiting_since or time.monotonic()
                if time.monotonic() - waiting_since < s.fleet.lockstep_timeout_s * 0.5:
                    continue
                to = self.inputs.timed_out(self._inputs_due(t_ns))
                if to is not None:
                    self.log.warning("tick %d: inputs from %s incomplete after the timeout; going on%s", t_ns,
                                     ", ".join(to.waiting),
                                     f" (never alive: {', '.join(to.never_alive)})" if to.never_alive else "")
            waiting_since = None
            est = self.states.take(t_ns)
            if not self.ticks_run:  # the flight's CPU is counted from the first tick (start-up apart)
                self.cpu0 = (time.process_time(), time.thread_time(), t_ns)
                split.update(dict.fromkeys(_SPLIT, 0))
            self._run_tick(t_ns, est)
            self.ticks_run += 1
            if not self.lockstep:
                self._judge_share(t_ns)
            if t_ns >= end_ns:
                break
        us = self.core.solve_times_us()
        ages = np.asarray(self.plan_ages_ms) if self.plan_ages_ms else np.zeros(1)
        self.events.emit(self.now_ns, "agent_end", solve_us=us[-2000:], dropped=dict(self.rejects.counts),
                         refused=dict(self.rejects.reasons), plans_refused=self.guard.counts(),
                         phase=self.core.fsm.phase.value, plans_received=len(self.plan_ages_ms),
                         cpu_s=time.process_time(), ticks=self.ticks_run, **self._flight_cpu(),
                         **({} if self.lockstep else self.tick_share.figures()),
                         **self.core.end_figures(),
                         plan_age_ms={"p50": float(np.percentile(ages, 50)), "p99": float(np.percentile(ages, 99)),
                                      "max": float(ages.max())})
        self.events.confirm_recorded()  # the shutdown handshake: agent_end is in the record before we go
        return 0

    def _judge_share(self, t_ns: int) -> None:
        """Realtime: say as it happens when this agent acts on too few of the fleet's ticks (agent.tick_share)."""
        for kind, details in self.tick_share.note(t_ns // self.s.tick_ns):
            self.events.emit(t_ns, kind, **details)
            if kind == TICKS_MISSED:
                self.log.warning("acted on %.0f%% of the ticks in the last %.1f s: this host is not carrying "
                                 "the agent (it acts on the newest state and skips the rest)", details["share"] * 100,
                                 details["window_ticks"] * self.s.tick_ns * 1e-9)
            else:
                self.log.warning("back on >= %.0f%% of the ticks after %.1f s starved (worst %.0f%%)",
                                 self.tick_share.starved * 100,
                                 details["windows"] * details["window_ticks"] * self.s.tick_ns * 1e-9,
                                 details["worst_share"] * 100)

    def _flight_cpu(self) -> dict[str, float]:
        """CPU from the first tick to the last: the whole process (Zenoh's threads too) and the main
        thread, and the fleet time it covered — the per-robot cost of issue 11 (core-s per fleet s)."""
        if self.cpu0 is None:
            return {}
        cpu, main, t0 = self.cpu0
        main_s = time.thread_time() - main
        split = {k: v * 1e-9 for k, v in self.split_ns.items()}
        split["rest"] = main_s - sum(split.values())
        return {"cpu_flight_s": time.process_time() - cpu, "cpu_main_s": main_s,
                "flight_fleet_s": (self.now_ns - t0) * 1e-9, "cpu_main_split_s": split}


def main(cfg: AgentProcessConfig) -> int:
    return run_shell(f"agent{cfg.robot_id}", cfg.log_level, cfg.endpoints,
                     lambda session, log: _Agent(cfg, session, log))


def cli(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formflight agent", description="one robot's agent process")
    add_process_args(ap)
    ap.add_argument("--id", type=int, required=True, help="robot id (1 = the leader)")
    ap.add_argument("--nice", type=int, choices=range(20), default=0, metavar="0-19",
                    help="run at this niceness, the session's autogroup too: a realtime agent on the world's host "
                         "yields the CPU to the world, the fleet's clock (formflight up does it: --agent-nice)")
    a = ap.parse_args(argv)
    scen = scenario_from_args("formflight agent", a)
    if a.id not in scen.robot_ids:
        ap.error(f"--id {a.id}: the scenario has robots {scen.robot_ids}")
    yield_cpu(a.nice)
    return main(AgentProcessConfig(scenario=scen, robot_id=a.id, endpoints=endpoints_from_args(a),
                                   log_level=a.log_level))


if __name__ == "__main__":
    raise SystemExit(cli())
