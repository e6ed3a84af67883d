"""The optional vehicle links (``[netem.vehicle]``): the paper's ZigBee command link (agent →
vehicle, 100 Hz) and the mocap-to-agent state link, impaired by netem's own link model.

They live in the world process because both ends of each link are the world's: the command's
arrival still answers the lockstep tick (so the barrier and determinism are untouched) while its
content crosses the impaired link and reaches the firmware at the 1 ms step it is delivered; a
state published at tick k carries the newest sample the state link has delivered by then, with
``measured_ns`` saying when it was taken (a lost sample leaves the previous one in force). Off by
default: without ``[netem.vehicle]`` nothing here runs — unless ``world.vehicle_links`` is on (the "lab"
preset's default), which supplies the lab's ZigBee command link and mocap state path
(``wire.netem_config.LAB_VEHICLE_LINKS``, docs/plant.md; ``Scenario.vehicle_links``).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from formflight.netem.link import LinkModel
from formflight.wire.messages import Command, State
from formflight.wire.netem_config import NetemConfig
from formflight.wire.scenario import Scenario

__all__ = ["VehicleLinks", "WORLD_NODE", "MOCAP_NODE", "Overlap", "lockstep_overlap"]

WORLD_NODE = 0  # the vehicle end of a command link (robot ids start at 1)
MOCAP_NODE = 1000  # robot i's samples leave from node MOCAP_NODE + i: one state link per robot
# Streams of their own, apart from the robot-to-robot links netem draws with the same seed.
_CMD_SEED_KEY, _STATE_SEED_KEY = 0x434D44, 0x535441
_KEEP_NS = 2_000_000_000  # a sample's row is kept this long for its delivery (then decoded from the payload)
_STEP_NS = 1_000_000  # the world's physics step (world.model.TIMESTEP_S; not imported: no MuJoCo here)
_CMD_KEEP = 16  # a robot's last commands kept decoded for their delivery (a lost one ages out; a miss decodes)


@dataclass
class VehicleLinks:
    cmd: LinkModel | None = None
    state: LinkModel | None = None
    _last: dict[int, tuple[int, tuple]] = field(default_factory=dict)  # robot -> (stamp, row) delivered last
    _in_flight: dict[tuple[int, int], tuple] = field(default_factory=dict)  # (robot, stamp) -> row sent
    _cmd_sent: dict[int, deque] = field(default_factory=dict)  # robot -> its last (payload, Command) sent

    @classmethod
    def from_scenario(cls, s: Scenario, vehicle_ids: Sequence[int]) -> VehicleLinks:
        """The links of ``[netem.vehicle]``; without that table, the lab's radio and state path when
        ``world.vehicle_links`` (the "lab" preset's default) is on."""
        params = s.vehicle_links
        out = cls()
        if "cmd" in params:
            cfg = NetemConfig(default=params["cmd"], neighbours={i: (WORLD_NODE,) for i in vehicle_ids})
            out.cmd = LinkModel(cfg, [WORLD_NODE, *vehicle_ids], seed=_seed(s.fleet.seed, _CMD_SEED_KEY))
        if "state" in params:
            cfg = NetemConfig(default=params["state"], neighbours={MOCAP_NODE + i: (i,) for i in vehicle_ids})
            nodes = [*vehicle_ids, *(MOCAP_NODE + i for i in vehicle_ids)]
            out.state = LinkModel(cfg, nodes, seed=_seed(s.fleet.seed, _STATE_SEED_KEY))
        return out

    def deliver_states(self, t_ns: int, ids: Sequence[int], p: np.ndarray, v: np.ndarray, q: np.ndarray,
                       w: np.ndarray) -> list[bytes]:
        """Send this tick's samples (rows of p, v (N, 3), q (N, 4), w (N, 3) for robots ``ids``) over the state
        link; return the ``state/<i>`` payload each agent receives now, in the order of ``ids``."""
        rows = self.submit_states(t_ns, ids, p, v, q, w)
        return self.states_due(t_ns, ids, rows)

    def submit_states(self, t_ns: int, ids: Sequence[int], p: np.ndarray, v: np.ndarray, q: np.ndarray,
                      w: np.ndarray) -> list[tuple]:
        """Send this tick's samples over the state link (the first half of :meth:`deliver_states`); returns
        their rows."""
        assert self.state is not None
        t = int(t_ns)
        rows = list(zip(p.tolist(), v.tolist(), q.tolist(), w.tolist(), strict=True))
        for i, row in zip(ids, rows, strict=True):
            self.state.submit(t, MOCAP_NODE + i, State.encode_row(i, t, *row), key_suffix="state")
            self._in_flight[(i, t)] = row  # what the payload holds, so a delivery needs no decoding
        return rows

    def states_due(self, t_ns: int, ids: Sequence[int], current: Sequence[tuple] | None = None) -> list[bytes]:
        """The ``state/<i>`` payload each agent receives at ``t_ns`` (the second half of
        :meth:`deliver_states`): the newest sample the link has delivered by then. ``current``, the rows
        of this tick's samples, stands in for a robot none of whose samples got through yet; without it
        every robot must have had one (:meth:`all_delivered`)."""
        assert self.state is not None
        t = int(t_ns)
        for d in self.state.pop_due(t):
            i = d.src - MOCAP_NODE
            row = self._in_flight.pop((i, d.t_sent_ns), None)
            if row is None:  # held longer than _KEEP_NS: read it back
                st = State.from_bytes(d.payload)
                row = (st.p.tolist(), st.v.tolist(), st.q.tolist(), st.w.tolist())
            if i not in self._last or d.t_sent_ns > self._last[i][0]:  # never step back in time
                self._last[i] = (d.t_sent_ns, row)
        keep = self._in_flight  # samples the link lost are never delivered: forget them after _KEEP_NS
        while keep and next(iter(keep))[1] < t - _KEEP_NS:
            del keep[next(iter(keep))]
        out = []
        for k, i in enumerate(ids):
            # Until the first sample gets through, the agent sees the current one (it must answer).
            measured, got = self._last[i] if current is None else self._last.get(i, (t, current[k]))
            out.append(State.encode_row(i, t, *got, measured_ns=measured))
        return out

    def all_delivered(self, ids: Sequence[int]) -> bool:
        """Whether a sample of every robot in ``ids`` has got through (then :meth:`states_due` needs no
        current rows)."""
        return all(i in self._last for i in ids)

    def send_command(self, t_ns: int, robot: int, payload: bytes, msg: Command) -> None:
        """Robot ``robot``'s command (its ``payload`` as received, already decoded and checked as ``msg``)
        leaves over the command link at ``t_ns``."""
        assert self.cmd is not None
        self.cmd.submit(t_ns, robot, payload, key_suffix="cmd")
        sent = self._cmd_sent.get(robot)
        if sent is None:
            sent = self._cmd_sent[robot] = deque(maxlen=_CMD_KEEP)
        sent.append((payload, msg))

    def commands_due(self, t_ns: int) -> list[Command]:
        """The commands the command link delivers at or before ``t_ns``, in delivery order: each the one
        decoded when it was sent (the same payload object), decoded again only when it is no longer kept."""
        assert self.cmd is not None
        out = []
        for d in self.cmd.pop_due(t_ns):
            msg = next((m for b, m in self._cmd_sent.get(d.src, ()) if b is d.payload), None)
            out.append(msg if msg is not None else Command.from_bytes(d.payload))
        return out

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, lm in (("cmd", self.cmd), ("state", self.state)):
            if lm is None:
                continue
            out[name] = {f"{a}->{b}": st.to_dict() for (a, b), st in lm.stats().items()}
        return out


class Overlap(NamedTuple):
    """How far the lockstep world runs ahead of its agents (``fleet.lockstep_overlap``, world/process.py)."""

    steps_ahead: int  # 1 ms steps of a tick stepped before its commands are in (none of them can act yet)
    announce_early: bool  # the next tick's clock and states go out as soon as this tick's commands are in

    @property
    def on(self) -> bool:
        return bool(self.steps_ahead or self.announce_early)


def lockstep_overlap(s: Scenario, links: VehicleLinks | None = None) -> Overlap:
    """The world's overlap for scenario ``s``: ``steps_ahead`` — the command link's least delay in whole
    steps (a command of t_k cannot act before t_k + that), at most a tick; ``announce_early`` — the state
    path delays every sample (least delay > 0), so what it delivers at t_k+1 left at a tick already
    stepped. Nothing in realtime, with ``fleet.lockstep_overlap = false``, or without those links."""
    if s.fleet.clock != "lockstep" or not s.fleet.lockstep_overlap:
        return Overlap(0, False)
    links = links if links is not None else VehicleLinks.from_scenario(s, [r.id for r in s.vehicle_robots])
    ahead = min(s.tick_ns // _STEP_NS, -(-links.cmd.least_delay_ns() // _STEP_NS)) if links.cmd is not None else 0
    return Overlap(ahead, links.state is not None and links.state.least_delay_ns() > 0)


def _seed(seed: int, key: int) -> int:
    return int(np.random.SeedSequence(seed, spawn_key=(key,)).generate_state(1)[0])
