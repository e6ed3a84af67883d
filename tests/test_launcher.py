"""The launcher: a dying process stops the fleet (non-zero exit, its last log lines shown) and
Ctrl-C stops everything cleanly; either way the log stays readable."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from formflight.shell.transport import Endpoints, open_session
from formflight.tools.mcaplog import channel_counts, time_span
from formflight.wire.keys import Keys
from formflight.wire.messages import Clock
from tests.conftest import SCENARIOS, wait_for_file


def _start(children, tmp_path, name):
    out = tmp_path / name
    p = children.start(["-m", "formflight", "up", str(SCENARIOS / "single.toml"), "--out", str(out), "--no-progress"],
                       log=tmp_path / f"{name}.log")
    return p, out


def _wait_fleet_time(endpoint: str, t_s: float, timeout_s: float) -> None:
    seen = threading.Event()

    def on_clock(sample) -> None:
        if Clock.from_bytes(bytes(sample.payload.to_bytes())).t_ns >= t_s * 1e9:
            seen.set()

    with open_session(Endpoints(connect=(endpoint,))) as s:
        sub = s.declare_subscriber(Keys("single").clock, on_clock)
        assert seen.wait(timeout_s), f"fleet time never reached {t_s} s"
        sub.undeclare()


def _children_of(pid: int) -> list[int]:
    r = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    return [int(x) for x in r.stdout.split()]


def _cmdline(pid: int) -> str:
    try:
        return open(f"/proc/{pid}/cmdline", "rb").read().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.timeout(180)
def test_a_dead_world_stops_the_fleet_with_its_last_log_lines(children, tmp_path):
    p, out = _start(children, tmp_path, "deadworld")
    endpoint = wait_for_file(out / "endpoint", 60, p)
    _wait_fleet_time(endpoint, 2.0, 60)
    kids = _children_of(p.pid)
    world = next(k for k in kids if "formflight.world.process" in _cmdline(k))
    os.kill(world, signal.SIGKILL)
    rc = p.wait(timeout=60)
    log = (tmp_path / "deadworld.log").read_text()
    assert rc == 1
    assert "process world exited with status -9; last log lines:" in log
    assert "all ready" in log  # the world's own last lines, shown by the launcher
    time.sleep(0.5)
    assert not [k for k in kids if _cmdline(k)], "every other process was stopped"
    counts = channel_counts(out / "run.mcap")  # the recorder finished the file
    assert counts["formflight/single/truth/1"] >= 200
    assert time_span(out / "run.mcap")[1] >= 2_000_000_000


@pytest.mark.timeout(180)
def test_ctrl_c_stops_everything_and_finishes_the_log(children, tmp_path):
    p, out = _start(children, tmp_path, "ctrlc")
    endpoint = wait_for_file(out / "endpoint", 60, p)
    _wait_fleet_time(endpoint, 1.0, 60)
    kids = _children_of(p.pid)
    assert len(kids) == 3  # world, recorder, agent 1
    p.send_signal(signal.SIGINT)
    rc = p.wait(timeout=60)
    assert rc == 130
    time.sleep(0.5)
    assert not [k for k in kids if _cmdline(k)], "every process was stopped"
    counts = channel_counts(out / "run.mcap")
    assert counts["formflight/single/clock"] >= 100


def test_cpu_placement_is_by_expected_load_when_the_world_overlaps_the_agents():
    """Round robin while the world idles in the agents' phase; once it works then (fleet.lockstep_overlap with
    the lab's links), its CPU carries fewer agents: at 16 robots 6 beside the world, 10 beside the recorder."""
    from formflight.tools.launch import CpuPlacer, expected_load
    from formflight.wire.scenario import DEFAULT_SCENARIO, load_scenario
    from formflight.world.vehicle_links import lockstep_overlap

    def agents_by_cpu(n: int, by_load: bool, hub: bool = False) -> tuple[dict[str, int], list[int]]:
        p = CpuPlacer([0, 1], n, by_load)
        fixed = {name: p.place(name) for name in (["router"] if hub else []) + ["world", "recorder"]}
        agents = [p.place(f"agent{i}") for i in range(1, n + 1)]
        return fixed, [agents.count(0), agents.count(1)]

    assert agents_by_cpu(16, False) == ({"world": 0, "recorder": 1}, [8, 8])
    assert agents_by_cpu(16, True) == ({"world": 0, "recorder": 1}, [6, 10])
    assert agents_by_cpu(4, True) == ({"world": 0, "recorder": 1}, [1, 3])
    fixed, agents = agents_by_cpu(64, True, hub=True)
    assert fixed == {"router": 0, "world": 1, "recorder": 0} and agents == [33, 31]
    assert expected_load("agent", 64) == 1.0 and expected_load("world", 16) == 3.0 + 0.12 * 16
    on = load_scenario(DEFAULT_SCENARIO)
    assert lockstep_overlap(on) == (8, True) and lockstep_overlap(on).on  # the lab's radio and state path
    off = load_scenario(DEFAULT_SCENARIO, ["fleet.lockstep_overlap=false"])
    assert not lockstep_overlap(off).on
    assert not lockstep_overlap(load_scenario(DEFAULT_SCENARIO, ["world.preset=\"ideal\""])).on  # no links
    assert not lockstep_overlap(load_scenario(DEFAULT_SCENARIO, ["fleet.clock=\"realtime\""])).on


def test_cpu_pinning_is_for_a_lockstep_fleet_of_more_processes_than_cpus():
    from formflight.tools.launch import pinned_cpus

    cpus = sorted(os.sched_getaffinity(0))
    many = len(cpus) + 1
    if len(cpus) > 1:
        assert pinned_cpus("auto", many, lockstep=True) == cpus
        assert pinned_cpus("on", 2, lockstep=False) == cpus  # asked for: pinned whatever the fleet
    assert pinned_cpus("auto", len(cpus), lockstep=True) is None  # no more processes than CPUs
    assert pinned_cpus("auto", many, lockstep=False) is None  # realtime: the scheduler's
    assert pinned_cpus("off", many, lockstep=True) is None
    with pytest.raises(ValueError, match="pin_cpus 'always': one of auto, on, off"):
        pinned_cpus("always", many, lockstep=True)


def test_the_agents_yield_to_the_world_in_realtime_only():
    """The agents' niceness: 19 in realtime (the world keeps the wall clock on a loaded host), 0 in lockstep
    (the world waits for each agent: none may be starved), or as asked; anything else refused by name."""
    from formflight.tools.launch import REALTIME_AGENT_NICE, agent_nice

    assert agent_nice(None, lockstep=True) == 0 and agent_nice(None, lockstep=False) == REALTIME_AGENT_NICE == 19
    assert agent_nice(5, lockstep=True) == 5 and agent_nice(0, lockstep=False) == 0
    for bad in (-1, 20):
        with pytest.raises(ValueError, match="agent_nice"):
            agent_nice(bad, lockstep=False)


@pytest.mark.timeout(60)
def test_an_agent_started_by_hand_yields_with_nice(children, tmp_path):
    """``formflight agent --nice 19`` (what the compose file gives a realtime fleet's agents, and what a robot
    started by hand on the world's host takes): the process and its session's autogroup at 19, read from the
    kernel while it waits for its world; outside 0-19 refused by argparse, naming the flag."""
    from formflight.shell.transport import free_tcp_port
    from formflight.tools.launch import _niceness
    from tests.test_netns import _wait_line

    log = tmp_path / "agent.log"
    p = children.start(["-m", "formflight", "agent", "--scenario", "formation", "--id", "2", "--nice", "19",
                        "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"], log=log)
    _wait_line(log, "ready", 40, p)
    nice, group = _niceness(p.pid)
    base = os.getpriority(os.PRIO_PROCESS, 0)
    assert nice == min(19, base + 19) and group in (19, None), (nice, group)
    p.send_signal(signal.SIGTERM)
    r = subprocess.run([sys.executable, "-m", "formflight", "agent", "--scenario", "formation", "--id", "2",
                        "--nice", "20"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "--nice: invalid choice: 20" in r.stderr, r.stderr[-500:]


def test_a_realtime_fleet_too_big_for_the_host_is_foreseen():
    """expected_cores: what the launcher's processes want at real time (expected_load x a follower's measured
    0.13 core-s per fleet s). 8 robots fit 2 cores (flown: the agents acted on 98-99 % of the ticks), 16 do not
    (20-28 %): the launcher warns before such a realtime flight (docs/performance.md, stop 25)."""
    from formflight.tools.launch import AGENT_CORE_S_PER_FLEET_S, expected_cores

    def fleet(n: int) -> list[str]:
        return ["world", "recorder", *(f"agent{i}" for i in range(1, n + 1))]

    assert expected_cores(fleet(8), 8) == pytest.approx(AGENT_CORE_S_PER_FLEET_S * (8 + 3.96 + 1.16))
    assert expected_cores(fleet(4), 4) < expected_cores(fleet(8), 8) < 2.0 < expected_cores(fleet(16), 16)
    assert expected_cores(["router", *fleet(64)], 64) > expected_cores(fleet(64), 64)  # the router counts
    # Warned above 60 % of the host: 6 robots (1.4 cores) acted on 44-57 % of the ticks in a slow hour and
    # collided, 4 (1.1) on 92-100 % (docs/performance.md, stop 26).
    from formflight.tools.launch import _realtime_load_warning

    def warn(n: int) -> str | None:
        return _realtime_load_warning(n, round(expected_cores(fleet(n), n), 2), 2)

    assert warn(4) is None
    assert "may miss ticks in a slower hour (over 60% of the host)" in warn(6) and "1.4 cores" in warn(6)
    assert "will miss ticks" in warn(16) and "2.9 cores and this host gives 2" in warn(16)


@pytest.mark.timeout(60)
def test_the_launcher_says_a_starved_agents_events_and_believes_no_forged_one():
    """formflight up's live lines from agent.tick_share's events (tools.launch._starvation_lines), through a real
    Zenoh session: an agent's own event is said; one whose source is not its key's (anyone may publish there in the
    plain profile), one that does not decode, and other kinds are not. Each batch goes out in order, the forged
    ones first, until the lines of the real ones come back."""
    import zenoh

    from formflight.shell.transport import free_tcp_port, loopback_endpoint
    from formflight.tools.launch import _starvation_lines
    from formflight.wire.messages import Event

    keys, ep = Keys("t-starved"), loopback_endpoint(free_tcp_port())
    missed = Event(t_ns=8_000_000_000, kind="ticks_missed", source="agent/4",
                   details={"share": 0.38, "from_tick": 700, "window_ticks": 100})
    batch = [("agent/4", Event(t_ns=8_000_000_000, kind="ticks_missed", source="agent/3",  # forged source
                               details={"share": 0.01, "from_tick": 700, "window_ticks": 100}).to_bytes()),
             ("agent/4", b"\xc1 not msgpack"),
             ("agent/2", Event(t_ns=1, kind="collision", source="agent/2", details={"robots": [2, 3]}).to_bytes()),
             ("agent/2", Event(t_ns=1, kind="ticks_missed", source="agent/2", details={"share": "x"}).to_bytes()),
             ("agent/4", missed.to_bytes()),
             ("agent/4", Event(t_ns=9_000_000_000, kind="ticks_regained", source="agent/4",
                               details={"worst_share": 0.38, "windows": 1, "from_tick": 700,
                                        "window_ticks": 100}).to_bytes())]
    said = ["formflight: agent/4 acted on 38% of the ticks of the 1 s to 8.0 s fleet time: this host is not carrying "
            "it in realtime",
            "formflight: agent/4 back on the ticks at 9.0 s fleet time after 1 s short of them (worst 38%)"]
    lines: list[str] = []
    with open_session(Endpoints(listen=(ep,))) as launcher, open_session(Endpoints(connect=(ep,))) as anyone:
        sub = launcher.declare_subscriber(keys.event("agent/*"), zenoh.handlers.RingChannel(64))
        end = time.monotonic() + 20
        # until three batches are back (the first may come in part, as the route comes up), every one in order
        while lines.count(said[1]) < 3 and time.monotonic() < end:
            for src, payload in batch:
                anyone.put(keys.event(src), payload)
            time.sleep(0.05)
            lines += _starvation_lines(sub, 0.01)
        sub.undeclare()
    whole = lines[lines.index(said[0]):]  # the batches that came whole, in order
    assert set(lines) <= set(said) and whole.count(said[1]) >= 2 and whole == said * (len(whole) // 2), lines
