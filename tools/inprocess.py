"""A fleet flown in one process, in the world process's lockstep order: AgentCores, the world's core and
the vehicle links, no Zenoh (the control tests' plant-in-the-loop runs and ``bench_agent_tick``).

Per tick: the mocap sample goes through the state link; the plans sent before this tick reach every other
agent (stamped with their send time); each agent ticks on its state; its command goes through the command
link (or straight to the firmware); the world steps 1 ms at a time, delivering the commands that are due.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from formflight.agent.core import AgentCore, StateEstimate
from formflight.wire.messages import Command, State
from formflight.wire.scenario import Scenario
from formflight.world.factory import build_core
from formflight.world.vehicle_links import VehicleLinks

__all__ = ["InProcessRun", "fly_in_process"]

_MS = 1_000_000


@dataclass
class InProcessRun:
    """What the run produced: tick times (ns), each vehicle's true position per tick, each agent's plans as
    sent (send ns, plan) and the thread CPU time of each of its ticks (ns)."""

    ts: np.ndarray
    truth: dict[int, np.ndarray]
    plans: dict[int, list] = field(default_factory=dict)
    tick_cpu_ns: dict[int, list[int]] = field(default_factory=dict)
    agents: dict[int, AgentCore] = field(default_factory=dict)


def _apply(world, k: int, m: Command) -> None:
    if m.mode == "attitude":
        world.set_attitude_command(k, m.thrust, m.q_d, m.w_d, world.t_ns)
    else:
        world.set_rotor_command(k, m.f if m.mode == "rotor" else np.zeros(4), world.t_ns)


def fly_in_process(s: Scenario) -> InProcessRun:
    """Fly scenario ``s`` to its end in process (module docstring)."""
    world = build_core(s)
    ids = [r.id for r in s.vehicle_robots]
    links = VehicleLinks.from_scenario(s, ids)
    agents = {r.id: AgentCore(s, r.id) for r in s.robot}
    tick_ns = s.tick_ns
    truth: dict[int, list] = {i: [] for i in ids}
    plans: dict[int, list] = {i: [] for i in agents}
    cost: dict[int, list[int]] = {i: [] for i in agents}
    sent: list = []
    ts = []
    for tick in range(int(s.duration_ns // tick_ns) + 1):
        t_ns = tick * tick_ns
        p, v, q, w = world.mocap_sample()
        if links.state is not None:
            states = [State.from_bytes(b) for b in links.deliver_states(t_ns, ids, p, v, q, w)]
        else:
            states = [State(id=i, t_ns=t_ns, p=p[k], v=v[k], q=q[k], w=w[k]) for k, i in enumerate(ids)]
        tr = world.truth()
        ts.append(t_ns)
        for k, i in enumerate(ids):
            truth[i].append(tr["p"][k].copy())
        for t_sent, src, plan in [x for x in sent if x[0] < t_ns]:  # plans sent before this tick
            for j, a in agents.items():
                if j != src:
                    a.on_plan(src, plan, t_sent)
        sent = [x for x in sent if x[0] >= t_ns]
        by_id = {st.id: st for st in states}
        for i, a in agents.items():
            st = by_id.get(i)
            est = None if st is None else StateEstimate(st.t_ns, st.p, st.v, st.q, st.w, measured_ns=st.measured_ns)
            c0 = time.thread_time_ns()
            out = a.tick(t_ns, est)
            cost[i].append(time.thread_time_ns() - c0)
            if out.plan is not None:
                plans[i].append((t_ns, out.plan))
                sent.append((t_ns, i, out.plan))
            if a.has_vehicle:
                msg = Command(id=i, seq=tick + 1, t_ns=t_ns, mode=out.mode, thrust=out.thrust_n, q_d=out.q_d,
                              w_d=out.w_d, f=out.f)
                if links.cmd is not None:
                    b = msg.to_bytes()
                    links.send_command(t_ns, i, b, Command.from_bytes(b))  # as the world has it
                else:
                    _apply(world, ids.index(i), msg)
        if t_ns >= s.duration_ns:
            break
        for _ in range(tick_ns // _MS):
            if links.cmd is not None:
                for m in links.commands_due(world.t_ns):
                    _apply(world, ids.index(m.id), m)
            world.step(1)
    return InProcessRun(np.array(ts, dtype=np.int64), {i: np.array(v) for i, v in truth.items()}, plans, cost, agents)
