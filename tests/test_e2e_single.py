"""End to end: `formflight up deploy/scenarios/single.toml` through real processes in lockstep.

Asserts figures read back from the MCAP the recorder wrote (never from summary.json alone): the
median tracking error, that the vehicle never touches the ground while tracking, and that garbage
published by this test on ``cmd/1`` and ``state/1`` was dropped, counted, and did not stop the run.
"""

from __future__ import annotations

import json
import sys
import threading

import numpy as np
import pytest

from formflight.shell.transport import Endpoints, open_session
from formflight.tools.metrics import tracking_error
from formflight.tools.rundata import load_run
from formflight.wire.keys import Keys
from formflight.wire.scenario import load_scenario
from tests.conftest import SCENARIOS, wait_for_file

GARBAGE = [b"\xc1\xc1", b"not msgpack at all", b"\x93\x01\x02\x03"]


@pytest.mark.timeout(600)
def test_single_flies_the_course_in_lockstep(children, tmp_path):
    out = tmp_path / "run"
    scen_path = SCENARIOS / "single.toml"
    scen = load_scenario(scen_path)
    launcher = children.start(["-m", "formflight", "up", str(scen_path), "--out", str(out), "--no-progress"],
                              log=tmp_path / "launcher.log")
    endpoint = wait_for_file(out / "endpoint", 60, launcher)
    keys = Keys(scen.fleet.name)
    ticking = threading.Event()
    sent = 0
    with open_session(Endpoints(connect=(endpoint,))) as session:
        # Readiness: a command from the agent reached this session, so the agent's link to it is up
        # (peers do not forward for each other) and garbage on state/1 will reach the agent.
        sub = session.declare_subscriber(keys.cmd(1), lambda s: ticking.set())
        assert ticking.wait(60), "the agent never commanded its vehicle"
        for key in (keys.cmd(1), keys.state(1)):
            pub = session.declare_publisher(key)
            for g in GARBAGE:
                pub.put(g)
                sent += 1
        sub.undeclare()
    rc = launcher.wait(timeout=540)
    log = (tmp_path / "launcher.log").read_text()
    assert rc == 0, log[-6000:]

    run = load_run(out)
    t0 = int(scen.leader.start_s * 1e9)
    t1 = int(scen.track_end_s * 1e9)
    t, err = tracking_error(run, 1, t0, t1)
    assert len(t) > 0.9 * scen.leader.duration_s * 100, "truth at 100 Hz over the whole track window"
    median = float(np.median(err))
    print(f"median tracking error {median * 100:.2f} cm, p95 {np.percentile(err, 95) * 100:.2f} cm", file=sys.stderr)
    # measured (lab plant): median 0.28 cm, p95 0.63 cm; the paper 2.7 cm (docs/results.md)
    assert median < 0.0042 and np.percentile(err, 95) < 0.0095
    m = (run.truth_t[1] >= t0) & (run.truth_t[1] <= t1)
    assert run.truth_p[1][m, 2].min() > 0.3, "the vehicle came near the ground while tracking"
    touch = [e for e in run.events if e.get("kind") == "ground_contact" and t0 <= e["t_ns"] <= t1]
    assert not touch, touch

    # Garbage on cmd/1 went to the world, on state/1 to the agent: each dropped and counted once.
    world_end = next(e for e in run.events if e.get("kind") == "run_end")
    agent_end = next(e for e in run.events if e.get("kind") == "agent_end")
    assert world_end["details"]["dropped"].get(keys.cmd(1)) == len(GARBAGE)
    assert agent_end["details"]["dropped"].get(keys.state(1)) == len(GARBAGE)
    drops = [e for e in run.events if e.get("kind") == "message_dropped"]
    assert {e["details"]["key"] for e in drops} >= {keys.cmd(1), keys.state(1)}

    summ = json.loads((out / "summary.json").read_text())
    assert abs(summ["robots"]["1"]["tracking_error_m"]["median"] - median) < 1e-9
    assert summ["messages_per_key"][keys.truth(1)] >= len(t)
    assert (out / "logs" / "world.log").exists() and (out / "scenario.json").exists()
