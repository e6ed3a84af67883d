"""The secure fleet profile: mutual TLS with the fleet CA from ``formflight certs``,
and the router's access control (robot i may publish only its own keys).

A real router process (``python -m tools.router``) runs with the config ``formflight certs`` wrote;
the test's own sessions are Zenoh clients with one certificate each. Also: a real agent process
drops a plan whose payload id disagrees with its key (``plan/2`` claiming id 3), which the access
control cannot see (the key is robot 2's own).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from formflight.shell.transport import Endpoints, free_tcp_port, open_session, wait_alive
from formflight.tools.certs import CertsConfig, CertsError, acl_config, make_fleet_certs, write_zenoh_config
from formflight.wire.keys import Keys
from formflight.wire.messages import Event, Plan, Recorded
from tests.conftest import ROOT, SCENARIOS

FLEET = "formation"
KEYS = Keys(FLEET)


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    make_fleet_certs(CertsConfig(out_dir=d, agents=4, fleet=FLEET))
    return d


@pytest.fixture
def router(certs, tmp_path):
    """A secure router process on tls/127.0.0.1:<free port>; yields its endpoint for clients."""
    port = free_tcp_port()
    log = tmp_path / "router.log"
    with open(log, "wb") as out:
        p = subprocess.Popen([sys.executable, "-u", "-m", "formflight.tools.router", "--zenoh-config",
                              str(certs / "zenoh" / "router.json5"), "--listen", f"tls/127.0.0.1:{port}"],
                             stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, start_new_session=True)
    try:
        end = time.monotonic() + 30
        while "router listening on" not in log.read_text():
            assert p.poll() is None, log.read_text()
            assert time.monotonic() < end, "router not ready in 30 s"
            time.sleep(0.05)
        yield f"tls/localhost:{port}"
    finally:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)


def _client(certs: Path, name: str, endpoint: str, tmp: Path) -> Endpoints:
    cfg = write_zenoh_config(certs, name, connect=(endpoint,), path=tmp / f"{name}.json5")
    return Endpoints(mode="client", config_file=str(cfg))


def _plan(i: int, seq: int = 1) -> bytes:
    coeffs = np.zeros((1, 4, 8))
    coeffs[0, 2, 0] = 1.0
    return Plan(id=i, seq=seq, t_ns=0, role="follower", t0_ns=0, durations=[1.0], coeffs=coeffs.tolist()).to_bytes()


def _opens(config: zenoh.Config) -> bool:
    try:
        s = zenoh.open(config)
    except Exception:
        return False
    s.close()
    return True


def _bare_client(endpoint: str, tls: dict | None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    if tls is not None:
        c.insert_json5("transport/link/tls", json.dumps(tls))
    return c


@pytest.mark.timeout(90)
def test_session_without_fleet_certificate_cannot_connect(certs, router, tmp_path):
    plain_tcp = "tcp/" + router.split("/", 1)[1]
    assert not _opens(_bare_client(plain_tcp, None)), "plain TCP reached a TLS-only router"
    # TLS that trusts the fleet CA but shows no client certificate: refused by mutual TLS.
    assert not _opens(_bare_client(router, {"root_ca_certificate": str(certs / "ca.pem")}))
    # A certificate named agent-2, but from another CA (someone ran formflight certs elsewhere).
    rogue = tmp_path / "rogue"
    make_fleet_certs(CertsConfig(out_dir=rogue, agents=2, fleet=FLEET))
    rogue_tls = {**json.loads(json.dumps(_tls_of(rogue, "agent-2"))), "root_ca_certificate": str(certs / "ca.pem")}
    assert not _opens(_bare_client(router, rogue_tls))
    # the fleet's own client config from the rogue CA (it retries for 60 s by design: 3 s are enough here)
    rogue_cfg = Path(_client(rogue, "agent-2", router, tmp_path).config_file)
    cfg = json.loads(rogue_cfg.read_text())
    cfg["connect"]["timeout_ms"] = 3000
    rogue_cfg.write_text(json.dumps(cfg))
    assert not _opens(zenoh.Config.from_file(str(rogue_cfg)))
    # The controls: the fleet's own certificate connects (the same bare config, with it) ...
    assert _opens(_bare_client(router, _tls_of(certs, "agent-2")))
    # ... and data flows between two fleet members.
    got = threading.Event()
    with open_session(_client(certs, "recorder", router, tmp_path)) as sub_s, \
            open_session(_client(certs, "agent-2", router, tmp_path)) as pub_s:
        sub = sub_s.declare_subscriber(KEYS.plan(2), lambda s: got.set())
        end = time.monotonic() + 10
        while not got.is_set() and time.monotonic() < end:
            pub_s.put(KEYS.plan(2), _plan(2))
            got.wait(0.1)
        sub.undeclare()
    assert got.is_set(), "a fleet member's plan did not reach another through the secure router"


def _tls_of(d: Path, name: str) -> dict:
    from formflight.tools.certs import tls_section

    return tls_section(d, name)


@pytest.mark.timeout(90)
def test_robot3_cannot_publish_on_robot2_keys(certs, router, tmp_path):
    seen: list[str] = []
    tokens: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def on_plan(s) -> None:
        with lock:
            seen.append(str(s.key_expr))

    with open_session(_client(certs, "agent-1", router, tmp_path)) as sub_s, \
            open_session(_client(certs, "agent-3", router, tmp_path)) as r3:
        sub = sub_s.declare_subscriber(KEYS.prefix + "/**", on_plan)
        lsub = sub_s.liveliness().declare_subscriber(
            KEYS.prefix + "/alive/**", lambda s: tokens.append((str(s.key_expr), s.kind == zenoh.SampleKind.PUT)),
            history=True)
        # Robot 3's own plan gets through (and proves the route is up) ...
        end = time.monotonic() + 10
        while KEYS.plan(3) not in seen and time.monotonic() < end:
            r3.put(KEYS.plan(3), _plan(3))
            time.sleep(0.05)
        assert KEYS.plan(3) in seen, "robot 3's own plan never arrived"
        # ... its forgeries on robot 2's keys never do, however many it sends.
        forged = [KEYS.plan(2), KEYS.cmd(2), KEYS.status(2), KEYS.event("agent/2"), KEYS.ack("agent/2"), KEYS.clock,
                  KEYS.formation_change]  # a follower may not change the formation
        t2 = r3.liveliness().declare_token(KEYS.alive("agent/2"))
        t3 = r3.liveliness().declare_token(KEYS.alive("agent/3"))
        for k in range(50):
            for key in forged:
                r3.put(key, _plan(2, seq=k + 2))
            r3.put(KEYS.plan(3), _plan(3, seq=k + 2))
            time.sleep(0.01)
        time.sleep(1.0)
        t2.undeclare()
        t3.undeclare()
        sub.undeclare()
        lsub.undeclare()
    with lock:
        counts = {k: seen.count(k) for k in set(seen)}
    assert counts.get(KEYS.plan(3), 0) >= 50, counts
    assert not set(counts) & set(forged), f"forged keys delivered: {counts}"
    assert (KEYS.alive("agent/3"), True) in tokens
    assert all(k != KEYS.alive("agent/2") for k, _ in tokens), tokens


@pytest.mark.timeout(90)
def test_only_the_recorder_answers_the_shutdown_handshake(certs, router, tmp_path):
    """``recorded/<key>`` (how many events the recorder has: a process's last wait before it closes) is
    answered through the router by the recorder's certificate only: robot 3's forged answer ("it has them
    all") never reaches robot 1, which would then close early and lose its last events."""
    key = KEYS.recorded(KEYS.event("agent/1"))
    asked: list[str] = []

    def answer(name: str, n: int):
        def on_query(q) -> None:
            asked.append(name)
            q.reply(q.key_expr, Recorded(key=KEYS.event("agent/1"), received=n).to_bytes())
        return on_query

    def answers(s) -> list[int]:
        return [Recorded.from_bytes(r.ok.payload.to_bytes()).received for r in s.get(key, timeout=5.0)
                if r.ok is not None]

    with open_session(_client(certs, "agent-1", router, tmp_path)) as a1, \
            open_session(_client(certs, "agent-3", router, tmp_path)) as r3, \
            open_session(_client(certs, "recorder", router, tmp_path)) as rec:
        # Robot 3 declares first: had the router taken its declaration, it would be in place by the time
        # the recorder's (declared after it) answers.
        forged = r3.declare_queryable(KEYS.recorded(KEYS.prefix + "/**"), answer("agent-3", 10**6))
        real = rec.declare_queryable(KEYS.recorded(KEYS.prefix + "/**"), answer("recorder", 2))
        end = time.monotonic() + 10
        while not (got := answers(a1)) and time.monotonic() < end:
            time.sleep(0.05)
        assert got == [2]  # the recorder's answer arrives, and only it
        real.undeclare()
        end = time.monotonic() + 10
        while (got := answers(a1)) and time.monotonic() < end:
            time.sleep(0.05)
        assert got == []  # with the recorder gone nobody answers: robot 3's queryable was refused
        forged.undeclare()
    assert "agent-3" not in asked


def test_acl_gives_each_robot_only_its_own_keys():
    acl = acl_config(FLEET, 4)
    rules = {r["id"]: r for r in acl["rules"]}
    assert acl["default_permission"] == "deny"
    assert rules["agent-3-put"]["key_exprs"] == [f"formflight/{FLEET}/{k}" for k in
                                                 ("plan/3", "done/3", "cmd/3", "status/3", "event/agent/3",
                                                  "ack/agent/3")]
    assert rules["agent-3-alive"]["key_exprs"] == [f"formflight/{FLEET}/alive/agent/3"]
    own = [p for p in acl["policies"] if p["subjects"] == ["agent-3"]]
    assert own == [{"rules": ["agent-3-put", "agent-3-alive"], "subjects": ["agent-3"]}]
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]}["agent-3"] == ["agent-3"]
    # a run-time change of formation: the leader's agent and the operator only
    change = f"formflight/{FLEET}/formation/change"
    may = sorted(r["id"] for r in acl["rules"] if change in r["key_exprs"])
    assert may == ["agent-1-put", "operator-put"]
    assert "operator-put" in [r for p in acl["policies"] if p["subjects"] == ["operator"] for r in p["rules"]]
    with pytest.raises(CertsError, match="agents: must be >= 1"):
        CertsConfig(out_dir=Path("/nonexistent"), agents=0)


def test_certs_refuses_to_replace_a_fleet_ca(certs):
    with pytest.raises(CertsError, match=r"ca\.key exists"):
        make_fleet_certs(CertsConfig(out_dir=certs, agents=4))
    r = subprocess.run([sys.executable, "-m", "formflight.tools.certs", str(certs)], capture_output=True, text=True,
                       cwd=ROOT)
    assert r.returncode == 1 and "ca.key exists" in r.stderr


@pytest.mark.timeout(120)
def test_agent_drops_plan_whose_id_disagrees_with_its_key(certs, router, tmp_path):
    """Robot 2's certificate may publish on plan/2 (its own key), but a payload claiming id 3 is refused
    by the receiving agent (robot 4, a real process): counted, reported, never planned with."""
    log = tmp_path / "agent4.log"
    with open(log, "wb") as out:
        agent = subprocess.Popen(
            [sys.executable, "-u", "-m", "formflight.agent.process", "--scenario", str(SCENARIOS / "formation.toml"),
             "--id", "4", "--mode", "client", "--zenoh-config",
             str(_client(certs, "agent-4", router, tmp_path).config_file)],
            stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, start_new_session=True)
    events: list[Event] = []
    try:
        with open_session(_client(certs, "agent-2", router, tmp_path)) as s2:
            sub = s2.declare_subscriber(KEYS.event("agent/4"),
                                        lambda s: events.append(Event.from_bytes(bytes(s.payload.to_bytes()))))
            wait_alive(s2, FLEET, ["agent/4"], 60)
            n = 5
            for k in range(n):
                s2.put(KEYS.plan(2), _plan(3, seq=k + 1))  # robot 2's own key, robot 3's id
                time.sleep(0.05)
            end = time.monotonic() + 10
            while not any(e.kind == "message_dropped" for e in events) and time.monotonic() < end:
                time.sleep(0.05)
            os.killpg(agent.pid, signal.SIGTERM)
            end = time.monotonic() + 20
            while not any(e.kind == "agent_end" for e in events) and time.monotonic() < end:
                time.sleep(0.05)
            sub.undeclare()
        assert agent.wait(20) == 0, log.read_text()[-3000:]
    finally:
        if agent.poll() is None:
            os.killpg(agent.pid, signal.SIGKILL)
            agent.wait(10)
    dropped = [e for e in events if e.kind == "message_dropped"]
    assert dropped, f"no message_dropped event; agent log:\n{log.read_text()[-3000:]}"
    assert dropped[0].details["key"] == KEYS.plan(2)
    assert "3" in dropped[0].details["reason"] and "2" in dropped[0].details["reason"], dropped[0].details
    end_ev = next(e for e in events if e.kind == "agent_end")
    assert end_ev.details["dropped"] == {KEYS.plan(2): n}, end_ev.details
    text = log.read_text()
    assert f"dropped message on {KEYS.plan(2)}" in text
    assert "neighbour_heard" not in text, "the forged plan reached the planner"


def test_missing_certificate_is_named(certs, tmp_path):
    with pytest.raises(CertsError, match=r"agent-9\.key does not exist: no certificate for process 'agent-9'"):
        write_zenoh_config(certs, "agent-9", connect=("tls/localhost:7447",), path=tmp_path / "x.json5")


@pytest.mark.timeout(150)
def test_formflight_up_secure_flies_and_a_stranger_cannot_join(children, tmp_path):
    """``formflight up --secure``: per-run certificates, a router with the access control, every process
    its client. While it flies, a session on this machine without the run's certificates (plain TCP,
    TLS without a client certificate, another CA's certificate) cannot open; the run completes."""
    from tests.conftest import wait_for_file

    out = tmp_path / "run"
    log = tmp_path / "up.log"
    p = children.start(["-m", "formflight", "up", str(SCENARIOS / "single.toml"), "--out", str(out), "--no-progress",
                        "--secure", "--set", "leader.duration_s=8"], log=log)
    endpoint = wait_for_file(out / "endpoint", 60, p)
    assert endpoint.startswith("tls/localhost:"), endpoint
    port = endpoint.rsplit(":", 1)[1]
    rogue = tmp_path / "rogue"
    make_fleet_certs(CertsConfig(out_dir=rogue, agents=1, fleet="single"))
    strangers = {"plain tcp": _bare_client(f"tcp/127.0.0.1:{port}", None),
                 "tls, no client certificate": _bare_client(endpoint, {"root_ca_certificate": str(out / "certs" /
                                                                                                  "ca.pem")}),
                 "another CA's agent-1": _bare_client(endpoint, {**_tls_of(rogue, "agent-1"),
                                                                 "root_ca_certificate": str(out / "certs" / "ca.pem")})}
    joined = {name: _opens(cfg) for name, cfg in strangers.items()}
    # the control: the run's own read-only certificate does connect
    assert _opens(zenoh.Config.from_file(str(out / "certs" / "zenoh" / "launcher.json5")))
    rc = p.wait(timeout=120)
    assert rc == 0, log.read_text()[-4000:]
    assert not any(joined.values()), joined
    summ = json.loads((out / "summary.json").read_text())
    assert summ["complete"] is True and summ["robots"]["1"]["tracking_error_m"]["p95"] < 0.03, summ["robots"]
    assert (out / "logs" / "router.log").exists() and "router listening on tls/127.0.0.1" in (
        out / "logs" / "router.log").read_text()
    # The shutdown handshake passes the access control: only the recorder may answer recorded/**.
    for name in ("world", "agent1"):
        assert "the recorder has all" in (out / "logs" / f"{name}.log").read_text(), name


def test_router_refuses_a_plain_profile_off_loopback():
    r = subprocess.run([sys.executable, "-m", "formflight", "router", "--zenoh-config",
                        str(ROOT / "deploy" / "zenoh" / "router.json5")], capture_output=True, text=True, cwd=ROOT,
                       timeout=60)
    assert r.returncode == 2
    assert "tcp/0.0.0.0:7447 is not TLS" in r.stderr and "no access control" in r.stderr and "--insecure" in r.stderr
    r = subprocess.run([sys.executable, "-m", "formflight", "router", "--certs", "/nonexistent"], capture_output=True,
                       text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "no /nonexistent/zenoh/router.json5" in r.stderr
