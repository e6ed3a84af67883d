"""``formflight change``: an operator's run-time change of formation, published on ``formation/change``.

Every agent checks it against its shape schedule (consistent, holdable, after the last change, at least
``RUNTIME_LEAD_S`` ahead) and adopts it or answers ``formation_change_refused`` (docs/formation.md). In
the secure profile only the leader's and the operator's certificates may publish the key
(``formflight certs`` makes an ``operator`` certificate).

    formflight change --connect tcp/127.0.0.1:7447 --fleet formation --at 12 --transition 3 \\
        --shape '{"2": [-0.7, -0.6, 0, 0], "3": [-0.7, 0.6, 0, 0], "4": [-1.4, 0, 0, 0]}'

``--after T`` waits until the fleet clock has passed T s before publishing (``--at`` may then be given
relative to it with ``+``: ``--at +2``).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

from formflight.shell.runtime import add_transport_args, endpoints_from_args
from formflight.shell.transport import Endpoints, open_session
from formflight.wire.keys import Keys
from formflight.wire.messages import Clock, FormationChangeRequest, WireError

__all__ = ["Change", "publish_change", "publish_changes", "cli"]


class Change(NamedTuple):
    """One change to publish: ``at_s`` a fleet time in s, or ``"+d"``: d s after the fleet clock passed ``after_s``."""

    at_s: float | str
    transition_s: float
    shape: dict[str, Any]
    confidence: Any = None
    graph: dict[str, Any] | None = None


def publish_change(endpoints: Endpoints, fleet: str, at_s: float | str, transition_s: float,
                   shape: dict[str, Any], confidence: Any = None, graph: dict[str, Any] | None = None,
                   after_s: float | None = None, timeout_s: float = 60.0, sender: int = 0) -> FormationChangeRequest:
    """Publish one ``formation/change`` (``at_s`` a fleet time in s, or ``"+d"``: d s after the fleet
    clock passed ``after_s``); returns what was sent. Raises TimeoutError if the clock never gets there."""
    return publish_changes(endpoints, fleet, [Change(at_s, transition_s, shape, confidence, graph)], after_s,
                           timeout_s, sender)[0]


def publish_changes(endpoints: Endpoints, fleet: str, changes: Sequence[Change], after_s: float | None = None,
                    timeout_s: float = 60.0, sender: int = 0) -> list[FormationChangeRequest]:
    """Publish ``changes`` on ``formation/change`` in order, back to back from one session (Zenoh keeps the
    order of one publisher's puts), once the fleet clock has passed ``after_s``: a lockstep fleet on a fast host
    moves seconds of fleet time while a session opens and its routes settle, so several changes meant for one
    moment go together. Each is checked here first; returns what was sent."""
    keys = Keys(fleet)
    now = [0]
    seen = threading.Event()

    def on_clock(sample: Any) -> None:
        try:
            now[0] = max(now[0], Clock.from_bytes(bytes(sample.payload.to_bytes())).t_ns)
        except WireError:
            return
        if after_s is None or now[0] >= after_s * 1e9:
            seen.set()

    with open_session(endpoints) as session:
        sub = session.declare_subscriber(keys.clock, on_clock)
        pub = session.declare_publisher(keys.formation_change)
        if after_s is not None and not seen.wait(timeout_s):
            raise TimeoutError(f"the fleet clock of {fleet!r} did not pass {after_s} s within {timeout_s} s")
        reqs = []
        for ch in changes:
            at = ch.at_s
            start = float(at[1:]) + now[0] * 1e-9 if isinstance(at, str) and at.startswith("+") else float(at)
            req = FormationChangeRequest(id=sender, t_ns=now[0], t_s=start, transition_s=float(ch.transition_s),
                                         shape={str(k): tuple(v) for k, v in ch.shape.items()},
                                         confidence=ch.confidence, graph=ch.graph)
            FormationChangeRequest.from_bytes(req.to_bytes())  # refuse a malformed one here, not at the agents
            reqs.append(req)
        time.sleep(0.3)  # let the routes to the agents settle before the puts
        for req in reqs:
            pub.put(req.to_bytes())
        time.sleep(0.3)
        sub.undeclare()
    return reqs


def cli(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formflight change", description="publish a run-time change of formation")
    add_transport_args(ap, default_mode="client")
    ap.add_argument("--fleet", default="formation", help="fleet name (default formation)")
    ap.add_argument("--at", required=True, help="fleet time the change starts (s), or +D: D s after --after")
    ap.add_argument("--transition", type=float, required=True, help="transition_s: how long the blend lasts (s)")
    ap.add_argument("--shape", required=True, help='JSON {"<id>": [dx, dy, dz, dyaw], ...} from the leader')
    ap.add_argument("--confidence", default=None, help='"equal" or a JSON N×N matrix')
    ap.add_argument("--graph", default=None, help='JSON {"<id>": [ids it hears], ...}')
    ap.add_argument("--after", type=float, default=None, help="wait until the fleet clock passes this (s)")
    ap.add_argument("--timeout", type=float, default=60.0)
    a = ap.parse_args(argv)
    try:
        conf = None if a.confidence is None else (a.confidence if a.confidence == "equal" else json.loads(a.confidence))
        req = publish_change(endpoints_from_args(a), a.fleet, a.at, a.transition, json.loads(a.shape), conf,
                             json.loads(a.graph) if a.graph else None, a.after, a.timeout)
    except (ValueError, TimeoutError) as e:
        print(f"formflight change: {e}", file=sys.stderr)
        return 2
    print(f"formation/change published: starts at {req.t_s:g} s, over {req.transition_s:g} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(cli())
