"""The world process: every vehicle in one MuJoCo model, their firmware, mocap emulation, and — in
lockstep — the fleet clock (DESIGN.md, Time).

Lockstep tick k (period 1/control.rate_hz, 10 ms by default):
  1. publish ``clock`` (t_k), ``state/<i>`` (the mocap estimate) and ``truth/<i>``;
  2. wait until every live agent has answered t_k (``cmd/<i>`` stamped t_k, or ``ack/agent/<i>`` for a
     virtual leader with no vehicle) — an agent that does not answer within
     ``fleet.lockstep_timeout_s`` of wall time is silent for that tick (its vehicle keeps its last
     command; the firmware failsafe takes over after ``world.cmd_timeout_s``);
  3. hand the commands to the firmware and step physics and firmware ``1000/rate_hz`` times at 1 kHz.
The overlap (``fleet.lockstep_overlap``, on by default; docs/decisions.md): with an emulated command link
(the "lab" preset's radio) a command of t_k cannot act before t_k plus the link's least delay (7.8 ms),
so the world steps that far *before* step 2, while the agents compute, and only the rest after it; with
an emulated state path that delays every sample (the lab's: >= 10 ms), the states it delivers at t_k+1
left at a tick already stepped, so the world announces tick k+1 (clock and states) as soon as tick k's
commands are in and steps the rest of tick k while the agents compute k+1 — its mocap samples and truths
follow when it gets there. The physics is then off the lockstep's critical path, and the flight is the
same to the last bit: every step sees the same commands, every agent the same states.
In realtime the same loop is paced by the wall clock and never waits for anyone. It cannot run ahead of
its wall clock, only fall behind it (a loaded host): :class:`Lateness` measures how far, the
``world_late`` event says so as it grows, and ``run_end`` reports the most (``lag_max_ms``) and the ticks
begun more than a tick late (``late_ticks``). Past ``guard.clock_tolerance_s`` every agent refuses the
clock; the launcher runs the agents at a lower priority in realtime so the world keeps it (docs/decisions.md).

A command is applied only if :class:`formflight.shell.lockstep.CommandGate` takes it: it answers the
latest state the world sent (lockstep: that very tick; realtime: a published tick at most
``guard.cmd_window_ms`` old), it is the next of its agent's session (a restarted agent's new session
only once the old one has been silent for the firmware's command timeout), one per tick, and ``off``
only for a vehicle on the ground. Everything else is dropped, counted per reason and reported
(``message_dropped``; the counts in ``run_end``).
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import zenoh

from formflight.shell.lockstep import CommandGate, Liveliness, TickBarrier, agent_name
from formflight.shell.runtime import (
    EventSink,
    Inbox,
    Rejects,
    add_process_args,
    decode,
    endpoints_from_args,
    run_shell,
    scenario_from_args,
)
from formflight.shell.transport import Endpoints, declare_alive, wait_alive, watch_alive
from formflight.wire.keys import Keys, parse_key
from formflight.wire.messages import Clock, Command, State, Truth
from formflight.wire.scenario import Scenario
from formflight.world.factory import build_core
from formflight.world.model import REST_HEIGHT_M
from formflight.world.vehicle_links import VehicleLinks, lockstep_overlap

__all__ = ["Lateness", "WorldProcessConfig", "main", "cli"]

_BLOCK = zenoh.CongestionControl.BLOCK  # lockstep messages must never be dropped
OFF_HEIGHT_M = 0.10  # "off" is taken only this close to the ground (see _World._may_cut)
LATE_FIRST_S = 0.1  # realtime: world_late is emitted at this lag behind the wall clock, then at each doubling


class Lateness:
    """How far a realtime world's ticks begin behind its wall clock. :meth:`note` takes each tick's lag (s,
    negative when early) and returns True when it passes the next reporting level (``first_s``, then each
    doubling): the moment to say so once, not every tick."""

    def __init__(self, tick_s: float, first_s: float = LATE_FIRST_S) -> None:
        self.tick_s, self.next_s = float(tick_s), float(first_s)
        self.max_s = 0.0
        self.late_ticks = 0  # ticks begun more than one tick late

    def note(self, lag_s: float) -> bool:
        if lag_s > self.tick_s:
            self.late_ticks += 1
        self.max_s = max(self.max_s, lag_s)
        if lag_s < self.next_s:
            return False
        while self.next_s <= lag_s:
            self.next_s *= 2.0
        return True

    def figures(self) -> dict[str, float | int]:
        return {"lag_max_ms": round(self.max_s * 1e3, 3), "late_ticks": self.late_ticks}


@dataclass(frozen=True)
class WorldProcessConfig:
    scenario: Scenario
    endpoints: Endpoints
    require: tuple[str, ...] = ()  # liveliness names to wait for besides the agents (e.g. "recorder")
    ready_timeout_s: float = 60.0
    log_level: str = "INFO"


class _World:
    def __init__(self, cfg: WorldProcessConfig, session, log) -> None:
        s = self.s = cfg.scenario
        self.cfg, self.session, self.log = cfg, session, log
        self.keys = Keys(s.fleet.name)
        self.ids = [r.id for r in s.vehicle_robots]
        self.index = {rid: k for k, rid in enumerate(self.ids)}
        self.agent_names = {r.id: agent_name(r.id) for r in s.robot}
        self.robot_of = {n: i for i, n in self.agent_names.items()}
        self.core = build_core(s)
        self.links = VehicleLinks.from_scenario(s, self.ids)
        self.tick_ns = s.tick_ns
        self.steps_per_tick = int(round(1000 / s.control.rate_hz))
        self.events = EventSink(session, self.keys, "world", log)
        self.rejects = Rejects(self.events, log)
        self.inbox = Inbox()
        self.lockstep = s.fleet.clock == "lockstep"
        # Steps of a tick taken before its commands are in (those no command of this tick can reach yet), and
        # whether the next tick is announced as soon as this one's commands are in (its states are older than
        # the physics still to step): then all of the physics overlaps the agents (vehicle_links.Overlap).
        self.steps_ahead, self.announce_early = lockstep_overlap(s, self.links)
        self.may_cut = np.zeros(len(self.ids), bool)  # each vehicle's _may_cut at the tick last published
        # Its vehicles' commands and its virtual leaders' acks, by name (not cmd/*: issue 11).
        answers = [self.keys.cmd(r.id) if r.has_vehicle else self.keys.ack(f"agent/{r.id}") for r in s.robot]
        self.subs = [session.declare_subscriber(k, self.inbox.handler) for k in answers]
        # Realtime: the clock and the mocap states go as the lab's mocap does (UDP): a sample a starved
        # subscriber cannot take is dropped rather than stall the physics, which is the fleet's wall clock.
        # The truths (for the recorder, which keeps up) are never dropped.
        live = _BLOCK if self.lockstep else zenoh.CongestionControl.DROP
        self.pub_clock = session.declare_publisher(self.keys.clock, congestion_control=live)
        self.pub_state = {i: session.declare_publisher(self.keys.state(i), congestion_control=live) for i in self.ids}
        self.pub_truth = {i: session.declare_publisher(self.keys.truth(i), congestion_control=_BLOCK) for i in self.ids}
        self.liveliness = Liveliness()
        # Every agent answers each tick: a vehicle's with its command, a virtual leader's with an ack.
        self.barrier = TickBarrier(self.agent_names.values(), self.liveliness)
        self.watch = watch_alive(session, s.fleet.name, self._on_alive)
        g = s.guard
        self.gate = CommandGate(self.tick_ns, s.fleet.clock == "lockstep", int(g.cmd_window_ms * 1e6),
                                int(round(s.world.cmd_timeout_s * 1e9)))
        self.virtual = {r.id for r in s.robot if not r.has_vehicle}
        self.tolerance_ns = int(g.stamp_tolerance_ms * 1e6)
        self.last_published_ns = -1
        self.was_on_ground = np.ones(len(self.ids), bool)
        self.collided: set[tuple[int, int]] = set()
        self.stop = threading.Event()

    def _on_alive(self, name: str, alive: bool) -> None:
        self.liveliness.on_change(name, alive)
        if not alive and name.startswith("agent/"):
            self.log.warning("process %s is gone", name)

    def _handle(self, t_ns: int) -> None:
        """Take the commands (and virtual leaders' acks) that answer the latest published tick."""
        now = self.last_published_ns
        self.rejects.absorb(t_ns, self.inbox)
        for rec in self.inbox.drain():
            msg = decode(rec, self.rejects, now_ns=max(now, 0), tolerance_ns=self.tolerance_ns)
            if msg is None:
                continue
            pk = parse_key(rec.key)
            if pk.kind == "ack":
                if pk.sender not in self.virtual:
                    self.rejects.drop(t_ns, rec.key, f"ack from agent {pk.sender}: only a virtual leader answers "
                                                     "with an ack", reason="ack_not_virtual")
                elif self.lockstep and msg.t_ns != now:
                    self.rejects.drop(t_ns, rec.key, f"ack.t_ns {msg.t_ns} of agent {pk.sender} does not answer "
                                                     f"the current tick {now}", reason="not_current_tick")
                else:
                    self.barrier.answer(agent_name(pk.sender), msg.t_ns, horizon_ns=now)
                continue
            assert isinstance(msg, Command)
            if msg.id not in self.index:
                self.rejects.drop(t_ns, rec.key, f"Command.id: robot {msg.id} has no vehicle in this world",
                                  reason="no_vehicle")
                continue
            v = self.gate.offer(msg.id, msg.session, msg.seq, msg.t_ns, msg.mode, now,
                                bool(self.may_cut[self.index[msg.id]]) if msg.mode == "off" else False)
            if v.answered:
                self.barrier.answer(agent_name(msg.id), msg.t_ns)
            if not v:
                self.rejects.refuse(t_ns, rec.key, v)
                continue
            if self.links.cmd is not None:
                # The command's arrival answers the tick; its content crosses the impaired link.
                self.links.send_command(t_ns, msg.id, rec.payload, msg)
            else:
                self._apply(msg, t_ns)

    def _may_cut(self, z_m: np.ndarray) -> np.ndarray:
        """Whether ``off`` may cut each vehicle's motors, from the truth's heights ``z_m`` (N,): on the ground,
        or within OFF_HEIGHT_M of resting (the end of a landing, where an agent's landed phase may come a
        few cm early; a drop from there is harmless). Anywhere higher, ``off`` would drop the vehicle.
        Taken at the tick the command answers (publish), whatever the world has stepped since."""
        return np.asarray(self.core.on_ground, bool) | (z_m < REST_HEIGHT_M + OFF_HEIGHT_M)

    def _apply(self, msg: Command, t_ns: int) -> None:
        k = self.index[msg.id]
        if msg.mode == "attitude":
            self.core.set_attitude_command(k, msg.thrust, msg.q_d, msg.w_d, t_ns)
        elif msg.mode == "rotor":
            self.core.set_rotor_command(k, msg.f, t_ns)
        else:
            self.core.set_rotor_command(k, np.zeros(4), t_ns)

    def step_tick(self, steps: int | None = None) -> None:
        """Physics and firmware for ``steps`` 1 ms steps (default: one control period); with an impaired
        command link, commands are applied at the 1 ms step they are delivered."""
        steps = self.steps_per_tick if steps is None else steps
        if self.links.cmd is None:
            self.core.step(steps)
            return
        for _ in range(steps):
            for msg in self.links.commands_due(self.core.t_ns):
                self._apply(msg, self.core.t_ns)
            self.core.step(1)

    def publish(self, tick: int, t_ns: int, epoch_ns: int, announced: bool = False) -> None:
        """Tick ``t_ns``'s clock, states and truths; ``announced``: its clock and states went out already
        (:meth:`announce`), so this tick's mocap samples only join the state link."""
        # Encoded from the sample's rows, not through N messages (issue 11: the world's publishing at 64).
        p, v, q, w = self.core.mocap_sample()
        if announced:
            self.links.submit_states(t_ns, self.ids, p, v, q, w)
        elif self.links.state is not None:
            self._put_clock_states(tick, t_ns, epoch_ns, self.links.deliver_states(t_ns, self.ids, p, v, q, w))
        else:
            self._put_clock_states(tick, t_ns, epoch_ns, State.encode_rows(self.ids, t_ns, p, v, q, w))
        # Truth after the states: the agents compute while the recorder's copy goes out.
        tr = self.core.truth()
        self.may_cut = self._may_cut(tr["p"][:, 2])
        extras = self.core.plant.reports_extras
        opt = dict(air_mps=tr["air"], downwash_mps=tr["downwash"], rotor_radps=tr["rotor"]) if extras else None
        bat = tr["battery_v"] if extras and self.core.plant.battery is not None else None
        for i, b in zip(self.ids, Truth.encode_rows(self.ids, t_ns, tr["p"], tr["v"], tr["q"], tr["w"], tr["f"],
                                                    opt, bat), strict=True):
            self.pub_truth[i].put(b)

    def announce(self, tick: int, t_ns: int, epoch_ns: int) -> bool:
        """The next tick's clock and states before the physics gets there, when they cannot depend on it:
        the state link delays every sample (``least_delay_ns`` > 0), so what it delivers at ``t_ns`` left
        at a tick already stepped — once a sample of every robot has got through (before that an agent
        sees the current sample). False when it cannot (then :meth:`publish` sends them at ``t_ns``)."""
        if not self.announce_early or not self.links.all_delivered(self.ids):
            return False
        self._put_clock_states(tick, t_ns, epoch_ns, self.links.states_due(t_ns, self.ids))
        return True

    def _put_clock_states(self, tick: int, t_ns: int, epoch_ns: int, states: list[bytes]) -> None:
        """Tick ``t_ns`` announced: its clock, then every agent's state (in the order of ``self.ids``)."""
        self.last_published_ns = t_ns
        self.pub_clock.put(Clock(t_ns=t_ns, tick=tick, epoch_ns=epoch_ns).to_bytes())
        for i, b in zip(self.ids, states, strict=True):
            self.pub_state[i].put(b)

    def _late(self, t_ns: int, lag_s: float) -> None:
        """Realtime: tick ``t_ns`` begins ``lag_s`` behind the wall clock — said once per level (:class:`Lateness`)."""
        tolerance_s = self.s.guard.clock_tolerance_s
        self.events.emit(t_ns, "world_late", lag_ms=round(lag_s * 1e3, 1), tolerance_ms=tolerance_s * 1e3)
        self.log.warning("the world is %.2f s behind the wall clock at fleet time %.2f s: this host cannot carry "
                         "the fleet in realtime%s (lockstep flies the same fleet at whatever speed it can)", lag_s,
                         t_ns * 1e-9, f"; past {tolerance_s:g} s every agent refuses its clock"
                         if lag_s < tolerance_s else "; the agents refuse its clock now")

    def _contacts(self, t_ns: int) -> None:
        on = np.asarray(self.core.on_ground, bool)
        for k in np.flatnonzero(on != self.was_on_ground):
            self.events.emit(t_ns, "ground_contact" if on[k] else "airborne", robot=self.ids[k])
        self.was_on_ground = on
        for pair in self.core.pop_collisions():
            if pair not in self.collided:
                self.collided.add(pair)
                self.events.emit(t_ns, "collision", robots=list(pair))

    def wait_answers(self, t_ns: int) -> None:
        """Lockstep barrier: every live agent has answered t_ns, or the wall-clock timeout passed."""
        deadline = time.monotonic() + self.s.fleet.lockstep_timeout_s
        while not self.stop.is_set():
            self._handle(t_ns)
            if self.barrier.complete(t_ns):
                return
            left = deadline - time.monotonic()
            if left <= 0:
                to = self.barrier.timed_out(t_ns)
                for name, ticks in (to.report if to else {}).items():
                    self.events.emit(t_ns, "agent_silent_tick", robot=self.robot_of[name], ticks=ticks)
                return
            self.inbox.wait(min(left, 0.05))

    def run(self) -> int:
        s = self.s
        names = sorted(set(self.agent_names.values()) | set(self.cfg.require))
        self.token = declare_alive(self.session, s.fleet.name, "world")
        self.log.info("waiting for %s", names)
        wait_alive(self.session, s.fleet.name, names, self.cfg.ready_timeout_s)
        self.log.info("all ready: %d vehicles, %s clock, %.1f s", len(self.ids), s.fleet.clock, s.duration_s)
        n_ticks = int(s.duration_ns // self.tick_ns)
        lockstep = self.lockstep
        epoch_ns = time.time_ns()
        # The resolved scenario goes into the log itself, so a report needs nothing but the MCAP.
        self.events.emit(0, "run_start", clock=s.fleet.clock, ticks=n_ticks, epoch_ns=epoch_ns, scenario=s.to_dict(),
                         plant=self.core.describe())
        wall0 = time.perf_counter()
        # The world's own figures at scale (issue 11, item 4): CPU of the physics + firmware steps and of
        # publishing the clock, states and truths (main thread, time.thread_time: waiting costs nothing).
        step_cpu = publish_cpu = 0.0
        announced, announced_ticks = False, 0
        late = Lateness(self.tick_ns * 1e-9)
        cpu0 = time.process_time()
        for tick in range(n_ticks + 1):
            if self.stop.is_set():
                self.events.emit(self.core.t_ns, "run_stopped", tick=tick, dropped=dict(self.rejects.counts),
                                 refused=dict(self.rejects.reasons))
                return 0
            t_ns = tick * self.tick_ns
            assert self.core.t_ns == t_ns, (self.core.t_ns, t_ns)
            if not lockstep:
                lag = wall0 + t_ns * 1e-9 - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
                elif late.note(-lag):
                    self._late(t_ns, -lag)
            if not announced:  # (announced: commands wait for the barrier, where "off" is judged at t_ns)
                self._handle(t_ns)
            c0 = time.thread_time()
            self.publish(tick, t_ns, epoch_ns, announced)
            publish_cpu += time.thread_time() - c0
            announced = False
            if tick == n_ticks:
                break
            ahead = 0
            if lockstep:
                if self.steps_ahead:  # while the agents compute: steps none of their commands can reach
                    c0 = time.thread_time()
                    self.step_tick(self.steps_ahead)
                    step_cpu += time.thread_time() - c0
                    ahead = self.steps_ahead
                self.wait_answers(t_ns)
                if self.announce_early:  # the agents compute the next tick while the world steps to it
                    c0 = time.thread_time()
                    announced = self.announce(tick + 1, t_ns + self.tick_ns, epoch_ns)
                    publish_cpu += time.thread_time() - c0
                    announced_ticks += announced
            c0 = time.thread_time()
            self.step_tick(self.steps_per_tick - ahead)
            c1 = time.thread_time()
            self._contacts(self.core.t_ns)
            step_cpu += c1 - c0
        wall = time.perf_counter() - wall0
        self.events.emit(self.core.t_ns, "run_end", wall_s=wall, rtf=s.duration_s / max(wall, 1e-9),
                         dropped=dict(self.rejects.counts), refused=dict(self.rejects.reasons),
                         silent_ticks={i: self.barrier.silent_ticks[n] for i, n in self.agent_names.items()},
                         vehicle_links=self.links.stats(), vehicles=len(self.ids), steps=n_ticks * self.steps_per_tick,
                         step_cpu_s=step_cpu, publish_cpu_s=publish_cpu, cpu_s=time.process_time() - cpu0,
                         steps_ahead=self.steps_ahead, announced_ticks=announced_ticks,
                         **({} if lockstep else late.figures()),
                         step_us_per_vehicle=step_cpu * 1e6 / max(1, n_ticks * self.steps_per_tick * len(self.ids)))
        self.log.info("run end: %.1f s fleet time in %.2f s wall (RTF %.2f)", s.duration_s, wall,
                      s.duration_s / max(wall, 1e-9))
        self.events.confirm_recorded()  # the shutdown handshake: run_end is in the record before we go
        return 0


def main(cfg: WorldProcessConfig) -> int:
    return run_shell("world", cfg.log_level, cfg.endpoints, lambda session, log: _World(cfg, session, log))


def cli(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formflight world", description="the world process")
    add_process_args(ap)
    ap.add_argument("--require", action="append", default=[], metavar="NAME",
                    help="also wait for this process's liveliness token (e.g. recorder, netem)")
    ap.add_argument("--ready-timeout-s", type=float, default=None,
                    help="how long to wait for every process to be ready (default 60 s + 1 s per robot: "
                         "64 Python processes start in about a minute on 2 cores)")
    a = ap.parse_args(argv)
    scen = scenario_from_args("formflight world", a)
    ready = a.ready_timeout_s if a.ready_timeout_s is not None else 60.0 + len(scen.robot)
    return main(WorldProcessConfig(scenario=scen, endpoints=endpoints_from_args(a), require=tuple(a.require),
                                   ready_timeout_s=ready, log_level=a.log_level))


if __name__ == "__main__":
    raise SystemExit(cli())
