"""A run's MCAP read back as arrays: truth, the plans each robot sent, events and status per robot.

The one reader behind ``summary.json`` (tools.summary), the report (tools.analysis) and
``formflight.load_run`` (tools.api). Times are fleet-clock ``t_ns`` (int64 ns), positions m,
quaternions ``[w, x, y, z]``.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from formflight.tools.mcaplog import iter_messages, load_msgpack
from formflight.wire.messages import Plan, WireError
from formflight.wire.poly import PiecewisePolynomial

__all__ = ["RunData", "load_run", "trusted_event"]

# Events that only one process can truthfully report (docs/security.md): counted only from its key.
_EVENT_OWNER = {"run_start": "world", "run_end": "world", "run_stopped": "world", "collision": "world",
                "ground_contact": "world", "airborne": "world", "agent_silent_tick": "world",
                "netem_stats": "netem", "netem_end": "netem", "netem_config": "netem",
                "recorder_end": "recorder", "recorder_failed": "recorder"}


def trusted_event(topic: str, d: dict[str, Any]) -> bool:
    """Whether an event describes the process whose key it came on: its ``source`` is the key's
    ``event/<source>`` (world, netem, recorder, agent/<i>), and events only one process can report
    (run_end, collision, agent_end, ...) come from that process. A fake ``run_end`` on ``event/x`` counts
    for nothing (in the secure profile the router's access control also stops it at the door)."""
    src = topic.split("/event/", 1)[1] if "/event/" in topic else None
    if src is None or d.get("source") != src:
        return False
    if not (src in ("world", "netem", "recorder") or (src.startswith("agent/") and src[6:].isdigit())):
        return False
    kind = d.get("kind")
    owner = _EVENT_OWNER.get(kind) if isinstance(kind, str) else None
    if kind == "agent_end":
        return src.startswith("agent/")
    return owner is None or owner == src


class RunData:
    """Arrays read back from a run's MCAP: truth per robot, plans per robot (as sent), events, status.

    ``truth_t[i]`` (n,) int64 ns, ``truth_p[i]`` (n, 3) m, ``truth_q[i]`` (n, 4), sorted by time;
    ``plans[i]`` the ``(t_ns sent, polynomial)`` of every ``plan/<i>`` in sending order.
    """

    def __init__(self, mcap_path: Path) -> None:
        self.path = Path(mcap_path)
        self.truth_t: dict[int, np.ndarray] = {}
        self.truth_p: dict[int, np.ndarray] = {}
        self.truth_q: dict[int, np.ndarray] = {}
        self.plans: dict[int, list[tuple[int, PiecewisePolynomial]]] = defaultdict(list)
        self.plan_bytes: dict[int, list[int]] = defaultdict(list)
        self.plan_bytes_t: dict[int, list[int]] = defaultdict(list)  # each plan_bytes entry's send stamp (ns)
        self.events: list[dict[str, Any]] = []
        self.untrusted_events: dict[str, int] = defaultdict(int)  # {topic: count} not counted (see trusted_event)
        self.status: dict[int, list[dict[str, Any]]] = defaultdict(list)
        truth = defaultdict(list)
        for topic, _t, d in load_msgpack(self.path, "**/truth/*"):
            try:  # a truth that is not one (a hostile publisher's, recorded like everything) is not read
                row = (int(d["t_ns"]), [float(x) for x in d["p"]], [float(x) for x in d["q"]])
                i = int(topic.rsplit("/", 1)[1])
            except (KeyError, TypeError, ValueError):
                continue
            if len(row[1]) == 3 and len(row[2]) == 4:
                truth[i].append(row)
        for i, rows in truth.items():
            rows.sort(key=lambda r: r[0])
            self.truth_t[i] = np.array([r[0] for r in rows], dtype=np.int64)
            self.truth_p[i] = np.array([r[1] for r in rows], dtype=float)
            self.truth_q[i] = np.array([r[2] for r in rows], dtype=float)
        for topic, _t, payload in iter_messages(self.path, topic_glob="*/*/plan/*"):
            i = int(topic.rsplit("/", 1)[1])
            try:
                plan = Plan.from_bytes(payload, expect_id=i)
            except WireError:
                continue
            self.plans[i].append((plan.t_ns, plan.to_polynomial()))
            self.plan_bytes[i].append(len(payload))
            self.plan_bytes_t[i].append(plan.t_ns)
        for i in self.plans:
            self.plans[i].sort(key=lambda r: r[0])
        for topic, _t, d in load_msgpack(self.path, "**/event/**"):
            if trusted_event(topic, d):
                self.events.append({**d, "topic": topic})
            elif len(self.untrusted_events) < 64 or topic in self.untrusted_events:
                self.untrusted_events[topic] += 1
        for topic, _t, d in load_msgpack(self.path, "**/status/*"):
            self.status[int(topic.rsplit("/", 1)[1])].append(d)

    def plan_in_force(self, i: int, t_ns: np.ndarray) -> np.ndarray:
        """Robot i's own planned ``[x, y, z, ψ]`` at each time: the latest plan it had sent by then."""
        return self.planned_derivative(i, t_ns, 0)

    def planned_derivative(self, i: int, t_ns: np.ndarray, r: int) -> np.ndarray:
        """Derivative r of the plan in force at each time, (n, 4) (NaN before robot i's first plan)."""
        out = np.full((len(t_ns), 4), np.nan)
        plans = self.plans.get(i, [])
        if not plans:
            return out
        sent = np.array([p[0] for p in plans], dtype=np.int64)
        which = np.searchsorted(sent, t_ns, side="right") - 1
        for k in np.unique(which[which >= 0]):
            m = which == k
            out[m] = plans[k][1].evaluate(t_ns[m], r)
        return out


def load_run(run_dir: Path) -> RunData:
    """The run folder's ``run.mcap`` read back."""
    return RunData(Path(run_dir) / "run.mcap")
