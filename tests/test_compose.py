"""The compose fleet: written from the scenario (``formflight compose``), and it starts in any order.

The start-order test runs the services' own commands (from the generated file, host networking on
loopback, the image's paths mapped to this checkout) in reverse order — agents, recorder and world
first, the router last — and the fleet still flies: the clients retry their connect
(deploy/zenoh/client.json5). The healthchecks are the ones in the file, run as written.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from formflight.shell.transport import free_tcp_port
from formflight.tools.compose import IMAGE_ZENOH_DIR, ComposeConfig, compose, compose_yaml
from formflight.wire.scenario import load_scenario
from tests.conftest import ROOT, SCENARIOS, assert_flew


def _local(cmd: list[str], runs: Path, certs: Path | None = None) -> list[str]:
    """A service's command as this checkout runs it: the image's paths mapped to the repository, the
    ``runs`` and ``certs`` volumes to folders."""
    out = []
    for a in cmd:
        a = a.replace(IMAGE_ZENOH_DIR, str(ROOT / "deploy" / "zenoh"))
        if a == "/runs" or a.startswith("/runs/"):
            a = str(runs) + a[len("/runs"):]
        if certs is not None and (a == "/certs" or a.startswith("/certs/")):
            a = str(certs) + a[len("/certs"):]
        out.append(a)
    assert out[0] == "formflight", out
    return ["-m", "formflight", *out[1:]]


def test_checked_in_compose_file_is_the_generated_one():
    assert (ROOT / "deploy" / "compose.yaml").read_text() == compose_yaml(ComposeConfig("formation")), \
        "regenerate it: formflight compose formation --out deploy/compose.yaml"


def test_compose_has_one_service_per_process_and_robot():
    yaml = pytest.importorskip("yaml")
    c = yaml.safe_load(compose_yaml(ComposeConfig("formation")))
    robots = load_scenario(SCENARIOS / "formation.toml").robot_ids
    assert set(c["services"]) == {"certs", "router", "world", "recorder", *(f"agent-{i}" for i in robots)}
    assert c["volumes"] == {"runs": {}, "certs": {}} and "runs:/runs" in c["services"]["recorder"]["volumes"]
    # Secure by default: a one-shot certs service, the router's mutual-TLS profile, every process a TLS
    # client with its own certificate (docs/security.md).
    assert c["services"]["router"]["command"] == ["formflight", "router", "--certs", "/certs"]
    assert c["services"]["certs"]["command"][:4] == ["formflight", "certs", "/certs", "--if-missing"]
    for name, svc in c["services"].items():
        assert svc["image"] == "formflight:latest", name
        if name not in ("router", "certs"):
            cmd = svc["command"]
            assert cmd[cmd.index("--connect") + 1] == "tls/router:7447", name
            assert cmd[cmd.index("--zenoh-config") + 1] == f"/certs/zenoh/{name}.json5", name
            assert svc["depends_on"] == {"certs": {"condition": "service_completed_successfully"},
                                         "world" if name.startswith("agent-") else "router":
                                         {"condition": "service_healthy"}}, name
        if name.startswith("agent-"):
            assert svc["command"][svc["command"].index("--id") + 1] == name.removeprefix("agent-")
    assert c["services"]["router"]["healthcheck"]["test"][:3] == ["CMD", "formflight", "health"]
    assert c["services"]["world"]["healthcheck"]["test"][-2:] == ["--alive", "world"]
    # --insecure: plain TCP, the router told so, no certs service
    ins = compose(ComposeConfig("formation", insecure=True))
    assert "certs" not in ins["services"] and "--insecure" in ins["services"]["router"]["command"]
    assert ins["services"]["world"]["command"][ins["services"]["world"]["command"].index("--connect") + 1] \
        == "tcp/router:7447"
    # a scenario with [netem] gets a netem service and the world waits for it
    n = compose(ComposeConfig("formation", ("netem.success_prob=0.8",)))
    assert "netem" in n["services"] and "--require" in n["services"]["world"]["command"]
    assert n["services"]["world"]["command"][-2:] == ["--require", "netem"]
    # realtime: the agents yield the host's CPUs to the world, as formflight up runs them; lockstep: not
    rt = compose(ComposeConfig("formation", ('fleet.clock="realtime"',)))
    for name, svc in rt["services"].items():
        if name.startswith("agent-"):
            assert svc["command"][-2:] == ["--nice", "19"], name
            assert "--nice" not in c["services"][name]["command"], name
    # a scenario file that is not shipped is mounted into the containers
    f = compose(ComposeConfig(str(SCENARIOS / "single.toml")))
    assert set(f["services"]) == {"certs", "router", "world", "recorder", "agent-1"}
    assert f["services"]["agent-1"]["volumes"] == [f"{SCENARIOS / 'single.toml'}:/scenario/single.toml:ro",
                                                "certs:/certs:ro"]


@pytest.mark.parametrize("service", ["certs", "router", "world", "recorder", "agent-1"])
def test_every_service_command_is_a_real_invocation(service):
    """Each command (and healthcheck), run here with --help: the subcommand exists and knows its flags."""
    svc = compose(ComposeConfig("formation"))["services"][service]
    for cmd in (svc["command"], svc.get("healthcheck", {}).get("test", ["CMD"])[1:]):
        if not cmd:
            continue
        r = subprocess.run([sys.executable, *_local(cmd, Path("/tmp"))[:3], "--help"], capture_output=True,
                           text=True, cwd=ROOT, timeout=60)
        assert r.returncode == 0, r.stderr[-2000:]
        for flag in (a for a in cmd[2:] if a.startswith("--")):
            assert flag in r.stdout, f"{service}: formflight {cmd[1]} has no {flag}"


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(300)
def test_services_started_in_reverse_order_still_fly(children, tmp_path):
    port = free_tcp_port()
    runs = tmp_path / "runs"
    runs.mkdir()
    c = compose(ComposeConfig("formation", ("leader.duration_s=2",), network="host", router_port=port,
                              runs=str(runs)))
    names = list(c["services"])
    assert names[:2] == ["certs", "router"] and names[-1].startswith("agent-")
    logs = tmp_path / "logs"
    logs.mkdir()
    certs = tmp_path / "certs"
    made = subprocess.run([sys.executable, *_local(c["services"]["certs"]["command"], runs, certs)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)  # the one-shot service runs first
    assert made.returncode == 0, made.stderr[-2000:]
    procs = {}
    for name in reversed(names[2:]):  # agents, recorder, world: the router is not there yet
        procs[name] = children.start(_local(c["services"][name]["command"], runs, certs), log=logs / f"{name}.log")
    time.sleep(1.5)  # the scenario under test: the router comes late (clients must keep trying)
    assert {n: p.poll() for n, p in procs.items()} == {n: None for n in procs}, "a client gave up before the router"
    procs["router"] = children.start(_local(c["services"]["router"]["command"], runs, certs),
                                     log=logs / "router.log")
    for name in ("router", "world"):  # the file's healthchecks, as written, retried as compose does
        test = c["services"][name]["healthcheck"]["test"][1:]
        end = time.monotonic() + 60
        while True:
            r = subprocess.run([sys.executable, *_local(test, runs, certs), "--timeout-s", "10"], cwd=ROOT,
                               capture_output=True, text=True, timeout=60)
            if r.returncode == 0 or time.monotonic() > end:
                break
            time.sleep(0.5)  # the healthcheck interval
        assert r.returncode == 0, (name, r.stderr[-2000:])
    assert procs["world"].wait(timeout=240) == 0, (logs / "world.log").read_text()[-3000:]
    procs["recorder"].send_signal(signal.SIGINT)
    assert procs["recorder"].wait(timeout=30) == 0
    assert_flew(runs / "run.mcap", load_scenario(SCENARIOS / "formation.toml", ["leader.duration_s=2"]).duration_s)
    for name in names[2:]:
        if name.startswith("agent-"):
            assert procs[name].wait(timeout=30) == 0, (logs / f"{name}.log").read_text()[-2000:]
