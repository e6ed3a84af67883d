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

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formflight.netem.link import LinkModel
from formflight.wire.messages import State
from formflight.wire.netem_config import NetemConfig
from formflight.wire.scenario import Scenario

__all__ = ["VehicleLinks", "WORLD_NODE", "MOCAP_NODE"]

WORLD_NODE = 0  # the vehicle end of a command link (robot ids start at 1)
MOCAP_NODE = 1000  # robot i's samples leave from node MOCAP_NODE + i: one state link per robot
# Streams of their own, apart from the robot-to-robot links netem draws with the same seed.
_CMD_SEED_KEY, _STATE_SEED_KEY = 0x434D44, 0x535441


@dataclass
class VehicleLinks:
    cmd: LinkModel | None = None
    state: LinkModel | None = None
    _last: dict[int, State] = field(default_factory=dict)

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

    def deliver_states(self, t_ns: int, fresh: Sequence[State]) -> list[State]:
        """Send this tick's samples over the state link; return what each agent receives now."""
        assert self.state is not None
        for st in fresh:
            self.state.submit(t_ns, MOCAP_NODE + st.id, st.to_bytes(), key_suffix="state")
        for d in self.state.pop_due(t_ns):
            st = State.from_bytes(d.payload)
            if st.id not in self._last or st.t_ns > self._last[st.id].t_ns:  # never step back in time
                self._last[st.id] = st
        out = []
        for st in fresh:
            got = self._last.get(st.id)
            # Until the first sample gets through, the agent sees the current one (it must answer).
            src = got if got is not None else st
            out.append(State(id=st.id, t_ns=t_ns, p=src.p, v=src.v, q=src.q, w=src.w, measured_ns=src.t_ns))
        return out

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, lm in (("cmd", self.cmd), ("state", self.state)):
            if lm is None:
                continue
            out[name] = {f"{a}->{b}": st.to_dict() for (a, b), st in lm.stats().items()}
        return out


def _seed(seed: int, key: int) -> int:
    return int(np.random.SeedSequence(seed, spawn_key=(key,)).generate_state(1)[0])
