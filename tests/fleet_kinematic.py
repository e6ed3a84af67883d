"""A fleet of real AgentCores in process, each robot flying its reference exactly (no plant): the planning
and its events in the lockstep order of the processes (a plan sent at tick k is heard at tick k + 1),
deterministic and fast (about 1 s of wall time per 10 s of a four-robot flight). For the pure tests of
the horizon QP with the configuration the fleet flies (tests/test_separation.py)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formflight.agent.core import AgentCore, StateEstimate
from formflight.wire.scenario import Scenario, load_scenario

S = 1_000_000_000


def _quat_yaw(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


@dataclass
class KinematicRun:
    scenario: Scenario
    agents: dict[int, AgentCore]
    t_ns: np.ndarray  # (n,) tick times
    p: dict[int, np.ndarray]  # (n, 3) each robot's position at each tick
    events: list[tuple[int, int, str, dict]]  # (t_ns, robot, kind, details)

    def min_distance(self, i: int, j: int, after_s: float = 0.0) -> float:
        m = self.t_ns >= after_s * S
        return float(np.linalg.norm(self.p[i][m] - self.p[j][m], axis=1).min())

    def worst_shape_error(self, t0_s: float, t1_s: float) -> float:
        """The worst pair's position error against the schedule's s(t) over [t0_s, t1_s] (m)."""
        sch = self.scenario.shape_schedule()
        m = (self.t_ns >= t0_s * S) & (self.t_ns <= t1_s * S)
        ids = sorted(self.p)
        worst = 0.0
        for a in ids:
            for b in ids:
                if a < b:
                    s = sch.s_samples(a, b, self.t_ns[m])[:, 0, :3]
                    worst = max(worst, float(np.linalg.norm(self.p[b][m] - self.p[a][m] - s, axis=1).max()))
        return worst

    def kinds(self, kind: str) -> list[tuple[int, int, dict]]:
        return [(t, i, d) for t, i, k, d in self.events if k == kind]


def fly_kinematic(overrides=(), scenario: str = "formation", until_s: float | None = None,
                  inject=None) -> KinematicRun:
    """Fly ``scenario`` with ``overrides``; ``inject(t_ns, agents)`` is called before every tick (e.g. to
    hand the agents a run-time change)."""
    s = load_scenario(scenario, list(overrides))
    agents = {r.id: AgentCore(s, r.id) for r in s.robot}
    tick = int(S / s.control.rate_hz)
    est = {r.id: StateEstimate(0, np.array(r.start[:3], float), np.zeros(3), _quat_yaw(r.start[3]), np.zeros(3))
           for r in s.robot}
    end = s.duration_ns if until_s is None else int(until_s * S)
    ts, pos, events, sent = [], {i: [] for i in agents}, [], []
    for k in range(end // tick + 1):
        t = k * tick
        for t_sent, src, plan in sent:
            for j, a in agents.items():
                if j != src:
                    a.on_plan(src, plan, t_sent)
        sent = []
        if inject is not None:
            inject(t, agents)
        ts.append(t)
        for i, a in agents.items():
            e = est[i]
            pos[i].append(e.p.copy())
            out = a.tick(t, StateEstimate(t, e.p, e.v, e.q, e.w))
            events += [(t, i, kind, det) for kind, det in out.events]
            if out.plan is not None:
                sent.append((t, i, out.plan))
            d = a.fsm.reference.derivatives(t + tick, 1)
            est[i] = StateEstimate(t + tick, d[0, :3].copy(), d[1, :3].copy(), _quat_yaw(d[0, 3]), np.zeros(3))
    return KinematicRun(s, agents, np.array(ts, dtype=np.int64), {i: np.array(v) for i, v in pos.items()}, events)
