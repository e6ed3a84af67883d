"""The netem process: the lossy, slow network between robots (paper Sect. 5.3) as its own OS process.

A thin shell around :class:`netem.link.LinkModel`. Robot-to-robot plans go ``plan/<i>`` → netem →
``rx/<j>/plan/<i>`` with the payload bytes unchanged; whether and when each copy arrives is the
link model's decision (success probability ρ, latency, jitter, bandwidth, outages, partitions).

Lockstep (``fleet.clock = "lockstep"``; deterministic — the same seed delivers the same messages at
the same ticks). On ``clock`` t_k (period 1/control.rate_hz):

1. wait until the end of the last radio slot before t_k — the slot's plan, or the done marker
   ``done/<i>`` of a slot without one (plans go out only in slots, ``Scenario.plan_slot_ns``: so once a
   slot) — is in from every live agent whose plans somebody
   takes (``Scenario.listening``: netem
   subscribes to those robots' plans and markers only, and forwards along the graph's edges). Zenoh
   keeps order per publisher session along one
   path and a slot's plan or marker is the last an agent sends in it, so netem then holds every plan
   sent before t_k. A dead agent (liveliness ``alive/agent/<i>`` gone) is not waited for; after
   ``fleet.lockstep_timeout_s`` of wall time netem goes on and emits ``netem_barrier_timeout``;
2. apply run-time config changes that are due (``netem/config``), then submit to the model every
   held plan stamped before t_k, in (t_ns, sender, arrival) order, with send time = the plan's t_ns.
   Plans already stamped t_k (a leader does not wait for netem) stay held until tick k+1, so the
   result never depends on how fast the processes ran;
3. ``pop_due(t_k)`` and publish each delivery on ``rx/<dst>/plan/<src>`` in the model's total order;
4. publish ``ack/netem`` (Clock: t_ns = t_k, tick = k) after the deliveries on the same session, so
   an agent that has it has every plan due by t_k.

So at zero configured delay a plan sent at tick k-1 is used at tick k: one tick (10 ms at 100 Hz)
of latency in fleet time, on top of the configured ``delay_ms``.

Realtime (``fleet.clock = "realtime"``): no barrier and no ack. Fleet time is
``time.time_ns() − epoch_ns`` (epoch from the Clock message); a plan is submitted on arrival with
send time = now, and due deliveries are published as soon as the model says (the loop sleeps until
``next_due_ns()`` or the next message).

Accounting: once a second of fleet time an event ``netem_stats`` (source ``netem``), and one
``netem_end`` when the run's last tick has been handled (or at shutdown, if it came earlier); see
:func:`stats_details` for the shape. Bad plans (undecodable, id not matching the key, unknown
sender, stamped in the future or going back in time, or implausible by
:class:`formflight.shell.guard.PlanGuard`: window, size, envelope, sequence, jump) are dropped and
counted with their reason (:class:`formflight.shell.runtime.Rejects`), never forwarded. Fleet time
moves only by the world's clock (:class:`formflight.shell.lockstep.FleetClock`): in lockstep one
tick per clock, so a clock from anyone else that jumps ahead is refused, not followed. A refused
``netem/config`` is reported at most once a second (``netem_config_rejected`` with the count of
those not reported).
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import msgpack
import zenoh

from formflight.netem.link import LinkModel
from formflight.shell.guard import RateLimit, plan_guard
from formflight.shell.lockstep import Liveliness, PlanGate, TickBarrier, agent_name, fleet_clock, slot_before
from formflight.shell.runtime import (
    WAKE_KEY,
    EventSink,
    Inbox,
    Received,
    Rejects,
    add_process_args,
    decode,
    endpoints_from_args,
    run_shell,
    scenario_from_args,
    setup_logging,
)
from formflight.shell.transport import Endpoints, declare_alive, watch_alive
from formflight.wire.keys import Keys, parse_key
from formflight.wire.messages import Clock, Plan
from formflight.wire.netem_config import NetemConfig, config_from_mapping, link_params_from_mapping
from formflight.wire.scenario import Scenario

__all__ = [
    "NetemProcessConfig",
    "ConfigChange",
    "parse_config_change",
    "stats_details",
    "main",
    "cli",
]


_NS_PER_S = 1_000_000_000
_STRUCT_KEYS = ("link", "outage", "partition", "neighbours")
_IDLE_WAIT_S = 0.2  # longest sleep of the main loop with nothing to do (signal and stop checks)


@dataclass(frozen=True)
class NetemProcessConfig:
    """What the netem shell needs: the scenario (its ``[netem]`` table, robots, seed, clock), where
    to connect, and how often (fleet seconds) to publish ``netem_stats``."""

    scenario: Scenario
    endpoints: Endpoints
    log_level: str = "INFO"
    stats_period_s: float = 1.0


@dataclass(frozen=True)
class ConfigChange:
    """A validated run-time change (``netem/config``), applied at the first tick with t ≥ ``at_ns``.

    ``config`` is the whole new network configuration; ``given`` the keys the message named.
    """

    config: NetemConfig
    given: tuple[str, ...]
    at_ns: int = 0


def parse_config_change(d: Any, current: NetemConfig, robot_ids: Sequence[int],
                        path: str = "netem/config") -> ConfigChange:
    """Validate a ``netem/config`` message (a map of ``[netem]`` keys) as a patch over ``current``.

    Link parameter keys (and ``preset``, applied under the keys given) change the default link;
    ``link`` / ``outage`` / ``partition`` / ``neighbours`` replace that whole part (``neighbours``
    nil = all-to-all; ``link`` overrides are rebuilt over the new default); parts not named stay.
    Schedule times are fleet seconds, as in the scenario. ``at_s`` (optional, fleet s) delays the
    change to the first tick at or after it. Raises ``ValueError`` naming ``path.key``.
    """
    if not isinstance(d, Mapping):
        raise ValueError(f"{path}: payload must be a map of [netem] keys, got {type(d).__name__}")
    if not d:
        raise ValueError(f"{path}: empty map, nothing to change")
    for k in d:
        if not isinstance(k, str):
            raise ValueError(f"{path}: key {k!r} is not a string")
    d = dict(d)
    at_ns = 0
    if "at_s" in d:
        at = d.pop("at_s")
        if not isinstance(at, int | float) or isinstance(at, bool) or not math.isfinite(at) or at < 0:
            raise ValueError(f"{path}.at_s must be a finite number of fleet seconds >= 0, got {at!r}")
        at_ns = int(round(at * _NS_PER_S))
    flat = {k: v for k, v in d.items() if k not in _STRUCT_KEYS}
    default = link_params_from_mapping(flat, path, base=current.default)
    full: dict[str, Any] = default.to_dict()
    all_to_all = "neighbours" in d and d["neighbours"] is None
    for k in _STRUCT_KEYS:
        if k in d and not (k == "neighbours" and all_to_all):
            full[k] = d[k]
    parsed = config_from_mapping(full, robot_ids, path)
    if "link" in d:
        links = parsed.links
    else:  # keep the overrides, only their params as they were
        links = current.links
    if all_to_all:
        neighbours = None
    elif "neighbours" in d:
        neighbours = parsed.neighbours
    else:
        neighbours = current.neighbours
    cfg = NetemConfig(
        default=parsed.default, links=links,
        outages=parsed.outages if "outage" in d else current.outages,
        partitions=parsed.partitions if "partition" in d else current.partitions,
        neighbours=neighbours,
    )
    # The model checks robots named against its own ids too; fail here, naming the message.
    LinkModel(cfg, robot_ids, seed=0)
    return ConfigChange(cfg, tuple(sorted(d)), at_ns)


def stats_details(model: LinkModel, t_ns: int, tick: int, rejected: Mapping[str, int],
                  config_changes: int) -> dict[str, Any]:
    """The ``details`` of a ``netem_stats`` / ``netem_end`` event.

    ``{"t_s", "tick", "links": [{"src", "dst", sent, delivered, dropped_loss, dropped_outage,
    dropped_partition, dropped_queue, in_flight, bytes_delivered, delay_mean_ms, delay_std_ms,
    delay_sum_ms, delay_sumsq_ms2, delay_hist_edges_ms, delay_hist}...], "totals": {same counters},
    "rejected": {key: count}, "config_changes": n}`` — counters cumulative since the run began.
    """
    return {
        "t_s": t_ns / _NS_PER_S,
        "tick": int(tick),
        "links": [{"src": s, "dst": d, **st.to_dict()} for (s, d), st in model.stats().items()],
        "totals": model.totals().to_dict(),
        "rejected": dict(rejected),
        "config_changes": int(config_changes),
    }


class _Netem:
    def __init__(self, cfg: NetemProcessConfig, session: Any, log: Any) -> None:
        s = self.s = cfg.scenario
        self.cfg, self.session, self.log = cfg, session, log
        self.keys = Keys(s.fleet.name)
        self.ids = list(s.robot_ids)
        self.model = LinkModel(s.netem_config, self.ids, seed=s.fleet.seed)
        self.lockstep = s.fleet.clock == "lockstep"
        self.tick_ns = s.tick_ns
        self.stats_ns = int(round(cfg.stats_period_s * _NS_PER_S))
        self.events = EventSink(session, self.keys, "netem", log)
        self.rejects = Rejects(self.events, log)
        # In lockstep a plan ends its sender's slot as its done marker does (docs/wire.md): both wake the loop.
        self.inbox = Inbox()
        # Traffic that follows the graph (issue 11): netem takes the plans (and, in lockstep, the done
        # markers) of the robots somebody hears, and forwards them along the edges of the graph only.
        listening = s.listening()
        self.senders = sorted({j for js in listening.values() for j in js})
        subs = [self.keys.clock, self.keys.netem_config] + [self.keys.plan(j) for j in self.senders]
        if self.lockstep:
            subs += [self.keys.done(j) for j in self.senders]
        # The callback runs on Zenoh's network thread (indirect=False): with the default, every
        # subscriber has its own Python thread, and the inbox would see plan/<i> and done/<i> out of
        # the order they came in on the link — breaking the barrier of step 1.
        handler = zenoh.handlers.Callback(self.inbox.callback, indirect=False)
        self.subs = [session.declare_subscriber(k, handler) for k in subs]
        # BLOCK, not the default DROP: a delivery must never vanish in a full send queue.
        block = dict(congestion_control=zenoh.CongestionControl.BLOCK)
        self._block = block
        self.pub_rx = {(i, j): session.declare_publisher(self.keys.rx_plan(i, j), **block)
                       for i, js in listening.items() for j in js}
        self.pub_ack = session.declare_publisher(self.keys.ack("netem"), **block)
        self.liveliness = Liveliness()
        self.watch = watch_alive(session, s.fleet.name, self._on_alive)
        # Step 1's barrier: the done marker of the last slot of every live robot whose plans it forwards.
        self.barrier = TickBarrier([agent_name(i) for i in self.senders], self.liveliness)
        self.robot_of = {agent_name(i): i for i in self.ids}
        self.gate: PlanGate[tuple[Plan, bytes]] = PlanGate(self.lockstep)  # (plan, payload)
        self.tolerance_ns = int(s.guard.stamp_tolerance_ms * 1e6)
        self.clock = fleet_clock(s, self.tick_ns)
        self.guard = plan_guard(s, self.tick_ns)
        self.config_reports = RateLimit(1_000_000_000)
        self.slot_ns = s.plan_slot_ns
        self.last_submit: dict[int, int] = {}
        self.clocks: list[Clock] = []
        self.changes: list[ConfigChange] = []
        self.n_changes = 0
        self.now_ns = 0
        self.tick = 0
        self.last_tick_ns = -1
        self.epoch_ns: int | None = None
        self.next_stats_ns = self.stats_ns
        self.ended = False
        self.cpu0_s: float | None = None  # process CPU at the ready token (netem_end.cpu_s)
        self.stop = threading.Event()

    # ------------------------------------------------------------------ inputs
    def _on_alive(self, name: str, alive: bool) -> None:
        self.liveliness.on_change(name, alive)
        self.inbox.wake()  # let a waiting barrier look again

    def _handle(self, rec: Received) -> None:
        if rec.key == WAKE_KEY:
            return
        try:
            pk = parse_key(rec.key)
        except ValueError as e:
            self.rejects.drop(self.now_ns, rec.key, str(e))
            return
        if pk.kind == "netem/config":
            self._on_config(rec)
            return
        is_clock = pk.kind == "clock"
        ref = max(self.clock.t_ns, self.now_ns, 0)
        if not self.lockstep and self.clock.epoch_ns is not None:
            ref = max(ref, rec.wall_ns - self.clock.epoch_ns)  # realtime: fleet time is the wall clock
        msg = decode(rec, self.rejects, now_ns=None if is_clock or not self.clock.started else ref,
                     tolerance_ns=self.tolerance_ns)
        if msg is None:
            return
        if is_clock:
            v = self.clock.offer(msg.t_ns, msg.tick, msg.epoch_ns, rec.wall_ns)
            if not v:
                self.rejects.refuse(self.now_ns, rec.key, v)
                return
            if self.epoch_ns is None:
                self.epoch_ns = self.clock.epoch_ns
            self.clocks.append(msg)
            return
        horizon = ref + self.tolerance_ns if self.clock.started else None
        if isinstance(msg, Plan):
            self._on_plan(rec, msg)
        if self.lockstep and (pk.kind == "done" or isinstance(msg, Plan)):  # a slot's plan ends it as its marker does
            if not self.barrier.answer(agent_name(pk.sender), msg.t_ns, horizon_ns=horizon):
                self.rejects.drop(self.now_ns, rec.key, f"{pk.kind}.t_ns {msg.t_ns} of agent {pk.sender} is ahead of "
                                                        "the fleet clock", reason="marker_ahead")

    def _on_plan(self, rec: Received, plan: Plan) -> None:
        if plan.id not in self.ids:
            self.rejects.drop(self.now_ns, rec.key, f"Plan.id: robot {plan.id} is not in the scenario {self.ids}")
            return
        if self.lockstep:
            self.gate.hold((plan, rec.payload), plan.t_ns, plan.id)
        else:
            self._submit_now(plan, rec.payload)

    def _believed(self, plan: Plan, now_ns: int) -> bool:
        """PlanGuard's verdict at fleet time ``now_ns``; a refusal is counted with its reason."""
        v, _ = self.guard.offer(plan, now_ns)
        if not v:
            self.rejects.refuse(now_ns, self.keys.plan(plan.id), v)
        return bool(v)

    def _on_config(self, rec: Received) -> None:
        try:
            try:
                d = msgpack.unpackb(rec.payload, raw=False, strict_map_key=False)
            except Exception as e:
                raise ValueError(f"netem/config: payload is not MessagePack ({type(e).__name__})") from None
            # A patch over the config that will be in force when it applies (queued changes first).
            base = self.changes[-1].config if self.changes else self.model.config
            change = parse_config_change(d, base, self.ids)
        except ValueError as e:
            self.rejects.drop(self.now_ns, rec.key, str(e), reason="config")
            ok, suppressed = self.config_reports.allow(rec.key, time.monotonic_ns())
            if ok:
                self.events.emit(self.now_ns, "netem_config_rejected", reason=str(e)[:300],
                                 not_reported_before=suppressed, count=self.rejects.counts[rec.key])
            return
        self.changes.append(change)
        if not self.lockstep:
            self._apply_changes(self._fleet_now())

    # ------------------------------------------------------------------ the model
    def _apply_changes(self, t_ns: int) -> None:
        due = [c for c in self.changes if c.at_ns <= t_ns]
        if not due:
            return
        self.changes = [c for c in self.changes if c.at_ns > t_ns]
        for c in due:
            cfg = c.config
            self.model.set_params(default=cfg.default, links=cfg.links, outages=cfg.outages,
                                  partitions=cfg.partitions, neighbours=cfg.neighbours)
            self.n_changes += 1
            self.events.emit(t_ns, "netem_config", tick=self.tick, given=list(c.given), config=cfg.to_dict())

    def _submit(self, t_ns: int, src: int, payload: bytes, key: str) -> None:
        last = self.last_submit.get(src, -1)
        if t_ns < last:
            self.rejects.drop(self.now_ns, key, f"Plan.t_ns: {t_ns} is before robot {src}'s previous plan ({last})")
            return
        self.last_submit[src] = t_ns
        self.model.submit(t_ns, src, payload)

    def _publish_due(self, t_ns: int) -> int:
        out = self.model.pop_due(t_ns)
        for d in out:
            pub = self.pub_rx.get((d.dst, d.src))
            if pub is None:  # an edge a run-time netem/config added (nobody listening declared it)
                pub = self.pub_rx[(d.dst, d.src)] = self.session.declare_publisher(
                    self.keys.rx_plan(d.dst, d.src), **self._block)
            pub.put(d.payload)
        return len(out)

    def _fleet_now(self) -> int:
        return time.time_ns() - (self.epoch_ns or 0)

    def _submit_now(self, plan: Plan, payload: bytes) -> None:
        if self.epoch_ns is None:  # no clock yet: fleet time unknown, so hold it
            self.gate.hold((plan, payload), 0, plan.id)
            return
        src = plan.id
        if not self._believed(plan, self._fleet_now()):
            return
        now = max(self._fleet_now(), self.last_submit.get(src, 0))
        self._submit(now, src, payload, self.keys.plan(src))
        self._publish_due(now)

    def _stats(self, t_ns: int) -> None:
        while t_ns >= self.next_stats_ns:
            self.events.emit(t_ns, "netem_stats", **self._details(t_ns))
            self.next_stats_ns += self.stats_ns

    def _details(self, t_ns: int) -> dict[str, Any]:
        d = stats_details(self.model, t_ns, self.tick, self.rejects.counts, self.n_changes)
        d["barrier_timeouts"] = self.barrier.timeouts
        d["refused"] = dict(self.rejects.reasons)
        d["plans_refused"] = self.guard.counts()
        return d

    def _end(self, t_ns: int) -> None:
        if not self.ended:
            self.ended = True
            # Its CPU, every thread, from its ready token on (issue 11: netem at scale; bench scale).
            cpu_s = time.process_time() - self.cpu0_s if self.cpu0_s is not None else None
            self.events.emit(t_ns, "netem_end", **self._details(t_ns), cpu_s=cpu_s)

    # ------------------------------------------------------------------ lockstep
    def _barrier(self, clock: Clock) -> None:
        """Step 1: every live agent's done marker for the last slot before t_k is in (or the wall-clock
        timeout passed)."""
        if clock.tick == 0:
            return
        prev = slot_before(clock.t_ns, self.slot_ns)
        deadline = time.monotonic() + self.s.fleet.lockstep_timeout_s
        while not self.stop.is_set() and not self.barrier.complete(prev):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            if self.inbox.wait(min(left, _IDLE_WAIT_S)):
                for r in self.inbox.drain():
                    self._handle(r)
        to = self.barrier.timed_out(prev) if not self.stop.is_set() else None
        if to is not None:
            self.events.emit(clock.t_ns, "netem_barrier_timeout", tick=clock.tick,
                             robots=[self.robot_of[n] for n in to.waiting],
                             never_alive=[self.robot_of[n] for n in to.never_alive],
                             timeout_s=self.s.fleet.lockstep_timeout_s)

    def _lockstep_tick(self, clock: Clock) -> None:
        self._barrier(clock)
        t = clock.t_ns
        self.now_ns, self.tick, self.last_tick_ns = t, clock.tick, t
        self._apply_changes(t)
        for plan, payload in self.gate.release(t):
            if self._believed(plan, t):
                self._submit(plan.t_ns, plan.id, payload, self.keys.plan(plan.id))
        self._publish_due(t)
        self.pub_ack.put(Clock(t_ns=t, tick=clock.tick, epoch_ns=clock.epoch_ns).to_bytes())
        self._stats(t)
        if t >= self.s.duration_ns:
            self._end(t)

    # ------------------------------------------------------------------ loops
    def run(self) -> int:
        self.token = declare_alive(self.session, self.s.fleet.name, "netem")
        self.cpu0_s = time.process_time()
        self.log.info("netem ready: %d robots, %s, seed %d, default link %s", len(self.ids), self.s.fleet.clock,
                      self.s.fleet.seed, self.model.config.default)
        while not self.stop.is_set():
            if self.lockstep:
                self._lockstep_step()
            else:
                self._realtime_step()
        self._end(self.now_ns)
        self.events.confirm_recorded()  # the shutdown handshake: netem_end is in the record before we go
        return 0

    def _lockstep_step(self) -> None:
        if self.inbox.wait(_IDLE_WAIT_S):
            for r in self.inbox.drain():
                self._handle(r)
        self.rejects.absorb(self.now_ns, self.inbox)
        while self.clocks and not self.stop.is_set():
            self.clocks.sort(key=lambda c: c.t_ns)
            c = self.clocks.pop(0)
            if c.t_ns <= self.last_tick_ns:
                continue  # a repeated or stale clock: nothing new to do
            self._lockstep_tick(c)
            for r in self.inbox.drain():
                self._handle(r)

    def _realtime_step(self) -> None:
        nxt = self.model.next_due_ns()
        timeout = _IDLE_WAIT_S
        if nxt is not None and self.epoch_ns is not None:
            timeout = min(timeout, max(0.0, (nxt - self._fleet_now()) * 1e-9))
        if self.inbox.wait(timeout):
            for r in self.inbox.drain():
                self._handle(r)
        self.rejects.absorb(self.now_ns, self.inbox)
        if self.epoch_ns is None:
            return
        for plan, payload in self.gate.release_all():  # plans that came before the first clock
            self._submit_now(plan, payload)
        now = self._fleet_now()
        self.now_ns = now
        self._apply_changes(now)
        self._publish_due(now)
        for c in self.clocks:
            self.tick = max(self.tick, c.tick)
            if c.t_ns >= self.s.duration_ns:
                self._end(now)
        self.clocks.clear()
        self._stats(now)


def main(cfg: NetemProcessConfig) -> int:
    return run_shell("netem", cfg.log_level, cfg.endpoints, lambda session, log: _Netem(cfg, session, log))


def cli(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formflight netem", description="the network emulator between robots")
    add_process_args(ap)
    ap.add_argument("--stats-period-s", type=float, default=1.0, help="fleet seconds between netem_stats events")
    a = ap.parse_args(argv)
    scen = scenario_from_args("formflight netem", a)
    if scen.netem is None:
        log = setup_logging("netem", a.log_level)
        log.info("the scenario has no [netem] table: every link is ideal (rho = 1, no delay)")
    if not a.stats_period_s > 0:
        ap.error("--stats-period-s must be > 0")
    return main(NetemProcessConfig(scenario=scen, endpoints=endpoints_from_args(a), log_level=a.log_level,
                                   stats_period_s=a.stats_period_s))


if __name__ == "__main__":
    raise SystemExit(cli())
