"""The launcher: a dying process stops the fleet (non-zero exit, its last log lines shown) and
Ctrl-C stops everything cleanly; either way the log stays readable."""

from __future__ import annotations

import os
import signal
import subprocess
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
