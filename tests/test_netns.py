"""One process per host: the formation across network namespaces.

Hosts: ``hub`` (router, world, recorder, a probe) at 10.200.0.1 and ``r1``..``r4`` (one agent each)
at 10.200.0.2-5, each a network namespace with one veth to a bridge in a namespace of its own.
Every process is a Zenoh client of the router over TCP (deploy/zenoh/*.json5 as shipped), so every
message crosses a real network stack: the robot's veth, the bridge, the hub's veth.

Asserts figures from the MCAP the recorder wrote: every tick's truth, no silent ticks, the shape
error; and for a cable cut at the bridge, robot 4 dropped by its neighbours (weights renormalised,
``neighbour_lost``) and taken back once the cable is restored (``neighbour_regained``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from formflight.tools.metrics import formation_shape, pair_shape_error
from formflight.tools.rundata import RunData
from formflight.wire.scenario import load_scenario
from tests.conftest import ROOT, SCENARIOS
from tests.netns_util import NetnsLab, Probe, netns_unavailable

_WHY = netns_unavailable()
needs_netns = pytest.mark.skipif(_WHY is not None, reason=f"network namespaces unavailable: {_WHY}")

SCEN = SCENARIOS / "formation.toml"
# Shortened course: the leader's 5 m polyline in 8 s, landing cut short by fleet.duration_s.
SHORT = ("leader.duration_s=8.0", "fleet.duration_s=14.5", "fleet.lockstep_timeout_s=0.5")
ZCFG = str(ROOT / "deploy" / "zenoh" / "client.json5")
RCFG = str(ROOT / "deploy" / "zenoh" / "router.json5")


def _start(children, lab: NetnsLab, host: str, args: list[str], log: Path) -> subprocess.Popen:
    out = open(log, "wb")  # noqa: SIM115 - the child owns it
    p = subprocess.Popen(lab.cmd(host, sys.executable, "-u", *args), stdout=out, stderr=subprocess.STDOUT,
                         cwd=ROOT, start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    out.close()
    children.procs.append(p)
    return p


def _wait_line(log: Path, text: str, timeout_s: float, proc: subprocess.Popen) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if log.exists() and text in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise RuntimeError(f"exited with {proc.returncode} before printing {text!r}:\n{log.read_text()[-3000:]}")
        time.sleep(0.05)
    raise TimeoutError(f"{log.name}: no {text!r} within {timeout_s} s")


def _stop(procs: list[subprocess.Popen], timeout_s: float = 10.0) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)


class Fleet:
    """The formation's processes, each in its own namespace, as clients of a router on the hub."""

    def __init__(self, lab: NetnsLab, children, tmp: Path, overrides: tuple[str, ...]) -> None:
        self.lab, self.children, self.tmp = lab, children, tmp
        self.overrides = overrides
        self.scen = load_scenario(SCEN, list(overrides))
        lab.add_host("hub")
        for r in self.scen.robot:
            lab.add_host(f"r{r.id}")
        self.router_ep = f"tcp/{lab.hosts['hub']}:7447"
        (tmp / "logs").mkdir(exist_ok=True)

    def log(self, name: str) -> Path:
        return self.tmp / "logs" / f"{name}.log"

    def start(self) -> Probe:
        lab, ch, ep = self.lab, self.children, self.router_ep
        assert all(lab.reachable(f"r{r.id}", "hub") for r in self.scen.robot), "the namespaces cannot reach the hub"
        common = ["--scenario", str(SCEN), *(a for o in self.overrides for a in ("--set", o)),
                  "--connect", ep, "--mode", "client", "--zenoh-config", ZCFG]
        self.router = _start(ch, lab, "hub", ["-m", "formflight.tools.router", "--listen", ep, "--zenoh-config", RCFG,
                                                   "--insecure"], self.log("router"))
        _wait_line(self.log("router"), "router listening on", 30, self.router)
        self.probe_p = _start(ch, lab, "hub", ["-m", "tests.netns_util", "probe", "--fleet", self.scen.fleet.name,
                                               "--connect", ep], self.log("probe"))
        _wait_line(self.log("probe"), '"ready"', 30, self.probe_p)
        self.recorder = _start(ch, lab, "hub", ["-m", "formflight.tools.record", "--fleet", self.scen.fleet.name,
                                                "--out", str(self.tmp / "run.mcap"), "--connect", ep,
                                                "--mode", "client", "--zenoh-config", ZCFG], self.log("recorder"))
        self.world = _start(ch, lab, "hub", ["-m", "formflight.world.process", *common, "--require", "recorder"],
                            self.log("world"))
        self.agents = {r.id: _start(ch, lab, f"r{r.id}", ["-m", "formflight.agent.process", *common, "--id", str(r.id)],
                                    self.log(f"agent{r.id}")) for r in self.scen.robot}
        return Probe(self.log("probe"))

    def finish(self, timeout_s: float) -> RunData:
        try:
            rc = self.world.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the world did not finish within {timeout_s} s:\n{self.log('world').read_text()[-3000:]}")
        assert rc == 0, self.log("world").read_text()[-3000:]
        _stop(list(self.agents.values()))  # agents first: their agent_end events reach the recorder
        _stop([self.recorder, self.probe_p], timeout_s=20)
        _stop([self.router])
        return RunData(self.tmp / "run.mcap")


def _world_end(run: RunData) -> dict:
    return next(e for e in run.events if e.get("kind") == "run_end" and e.get("source") == "world")["details"]


def _shape_medians(run: RunData, scen, t0_s: float, t1_s: float) -> dict[str, float]:
    out = {}
    ids = [r.id for r in scen.robot]
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            _, e, _ = pair_shape_error(run, formation_shape(scen), ids[a], ids[b], int(t0_s * 1e9), int(t1_s * 1e9))
            out[f"{ids[a]}-{ids[b]}"] = float(np.median(e))
    return out


def _weights_of(run: RunData, i: int) -> list[tuple[float, dict[str, float]]]:
    return [(d["t_ns"] * 1e-9, {str(k): float(v) for k, v in d["weights"].items()}) for d in run.status.get(i, [])]


def _check_flight(run: RunData, scen, label: str) -> dict[str, float]:
    n_ticks = int(scen.duration_ns // int(1e9 / scen.control.rate_hz))
    for r in scen.robot:
        assert len(run.truth_t[r.id]) >= n_ticks, f"{label}: truth/{r.id} has {len(run.truth_t[r.id])} < {n_ticks}"
        assert len(run.plans[r.id]) > 10, f"{label}: robot {r.id} sent {len(run.plans[r.id])} plans"
    t0, t1 = scen.leader.start_s + 1.0, scen.track_end_s
    med = _shape_medians(run, scen, t0, t1)
    print(f"{label}: shape error medians (m) over [{t0:.1f}, {t1:.1f}] s: {json.dumps(med)}", file=sys.stderr)
    return med


@needs_netns
@pytest.mark.timeout(240)
def test_formation_across_namespaces_lockstep_with_cut_link(children, tmp_path):
    """Lockstep formation over TCP through the router; robot 4's cable cut at t=7 s, restored 2 s later."""
    with NetnsLab() as lab:
        fleet = Fleet(lab, children, tmp_path, SHORT)
        probe = fleet.start()
        procs = [fleet.world, *fleet.agents.values()]
        probe.wait_until(lambda p: p.t_s >= 7.0, 120, procs)
        wall_cut = time.monotonic()
        lab.cut("r4")
        # The world waits for every *live* agent: robot 4 stays alive until the router's lease (1 s)
        # expires, so fleet time stalls for about a second of wall time and then goes on without it.
        probe.wait_until(lambda p: any(d.get("kind") == "neighbour_lost" and d["details"].get("neighbour") == 4
                                       for d in p.lines if d.get("k") == "event"), 60, procs)
        lost_after_s = time.monotonic() - wall_cut
        probe.wait_until(lambda p: p.t_s >= 9.0, 60, procs)
        lab.restore("r4")
        wall_restore = time.monotonic()
        probe.wait_until(lambda p: any(d.get("kind") == "neighbour_regained" and d["details"].get("neighbour") == 4
                                       for d in p.lines if d.get("k") == "event"), 60, procs)
        regained_after_s = time.monotonic() - wall_restore
        run = fleet.finish(120)
    scen = fleet.scen
    print(f"cut link: neighbour_lost after {lost_after_s:.2f} s wall, neighbour_regained {regained_after_s:.2f} s "
          "wall after the restore", file=sys.stderr)
    end = _world_end(run)
    print(f"lockstep across namespaces: {end['wall_s']:.1f} s wall, RTF {end['rtf']:.2f}, silent ticks "
          f"{end['silent_ticks']}", file=sys.stderr)
    n_ticks = int(scen.duration_ns // int(1e9 / scen.control.rate_hz))
    assert len(run.truth_t[1]) >= n_ticks
    # Robots 1-3 answered every tick; robot 4 only missed the ticks while its cable was cut.
    silent = {int(k): v for k, v in end["silent_ticks"].items()}
    assert silent[1] == silent[2] == silent[3] == 0, silent
    # Before the cut the formation flew as on one machine: the followers hold the shape among themselves.
    med = _shape_medians(run, scen, scen.leader.start_s + 0.5, 7.0)
    print(f"shape error medians before the cut (m): {json.dumps(med)}", file=sys.stderr)
    assert med["2-3"] < 0.05 and med["2-4"] < 0.05 and med["3-4"] < 0.05, med

    # Neighbours 2 and 3 dropped robot 4 (weight 0, the rest renormalised to sum 1), then took it back.
    lost = [e for e in run.events if e.get("kind") == "neighbour_lost" and e["details"].get("neighbour") == 4]
    back = [e for e in run.events if e.get("kind") == "neighbour_regained" and e["details"].get("neighbour") == 4]
    assert {e["source"] for e in lost} >= {"agent/2", "agent/3"}, lost
    assert {e["source"] for e in back} >= {"agent/2", "agent/3"}, back
    t_lost = min(e["t_ns"] for e in lost) * 1e-9
    t_back = max(e["t_ns"] for e in back) * 1e-9
    assert 7.0 <= t_lost < 9.0 < t_back, (t_lost, t_back)
    for i in (2, 3):
        w = _weights_of(run, i)
        during = [ws for t, ws in w if t_lost + 0.05 < t < 9.0]
        assert during, f"no status/{i} while robot 4 was cut"
        for ws in during:
            assert ws.get("4", 0.0) == 0.0, ws
            assert abs(sum(ws.values()) - 1.0) < 1e-9, ws
        after = [ws for t, ws in w if t > t_back + 0.05]
        assert after and after[-1].get("4", 0.0) > 0.0, after[-1:]
        assert abs(sum(after[-1].values()) - 1.0) < 1e-9


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@needs_netns
@pytest.mark.timeout(180)
def test_formation_across_namespaces_realtime(children, tmp_path):
    """The same formation on the wall clock (fleet.clock = realtime): every process on its own timers."""
    with NetnsLab() as lab:
        fleet = Fleet(lab, children, tmp_path, (*SHORT, 'fleet.clock="realtime"'))
        probe = fleet.start()
        probe.wait_until(lambda p: p.t_s >= 0.0, 60, [fleet.world, *fleet.agents.values()])
        run = fleet.finish(90)
    scen = fleet.scen
    end = _world_end(run)
    print(f"realtime across namespaces: {end['wall_s']:.1f} s wall for {scen.duration_s:.1f} s, "
          f"RTF {end['rtf']:.3f}", file=sys.stderr)
    # The real-time factor is a speed figure (printed, not asserted): the world's realtime loop is
    # paced by the wall clock and falls behind when a tick's work exceeds its period on a busy host.
    med = _check_flight(run, scen, "realtime")
    good = med["2-3"] < 0.05 and med["2-4"] < 0.05 and med["3-4"] < 0.05
    sent = np.array([t for t, _ in run.plans[1]], dtype=np.int64) * 1e-9
    gap = float(np.diff(sent).max())
    print(f"realtime: longest gap between the leader's plans {gap:.2f} s (rebroadcast every "
          f"{1 / scen.leader.rebroadcast_hz:.2f} s)", file=sys.stderr)
    # Periodic work is due-time gated (agent/core.py): a realtime agent that falls behind and skips
    # ticks still rebroadcasts and replans, so the leader's plans never pause for long.
    assert gap < 3.0 / scen.leader.rebroadcast_hz, gap
    assert good, med


_TOKEN_HOLDER = """
import sys, time, signal
sys.path.insert(0, {root!r})
from formflight.shell.transport import Endpoints, open_session, declare_alive
with open_session(Endpoints(connect=({ep!r},), mode="client", config_file={cfg!r})) as s:
    tok = declare_alive(s, "leasetest", "agent/{i}")
    print("token up", flush=True)
    signal.sigwait([signal.SIGTERM])
"""


@needs_netns
@pytest.mark.timeout(120)
def test_liveliness_after_cut_link_vs_killed_process(children, tmp_path):
    """How long a robot looks alive after its cable is cut (the Zenoh lease of deploy/zenoh/*.json5, 1 s)
    and after its process is killed (the kernel closes the TCP connection: at once)."""
    with NetnsLab() as lab:
        hub = lab.add_host("hub")
        lab.add_host("r1")
        lab.add_host("r2")
        ep = f"tcp/{hub}:7447"
        (tmp_path / "logs").mkdir()
        router = _start(children, lab, "hub", ["-m", "formflight.tools.router", "--listen", ep, "--zenoh-config", RCFG,
                                               "--insecure"], tmp_path / "logs" / "router.log")
        _wait_line(tmp_path / "logs" / "router.log", "router listening on", 30, router)
        probe_log = tmp_path / "logs" / "probe.log"
        probe_p = _start(children, lab, "hub", ["-m", "tests.netns_util", "probe", "--fleet", "leasetest",
                                                "--connect", ep], probe_log)
        _wait_line(probe_log, '"ready"', 30, probe_p)
        holders = {}
        for i in (1, 2):
            code = _TOKEN_HOLDER.format(root=str(ROOT), ep=ep, cfg=ZCFG, i=i)
            holders[i] = _start(children, lab, f"r{i}", ["-c", code], tmp_path / "logs" / f"holder{i}.log")
            _wait_line(tmp_path / "logs" / f"holder{i}.log", "token up", 30, holders[i])
        probe = Probe(probe_log)

        def gone(name):
            return lambda p: any(d.get("k") == "alive" and d["name"] == name and not d["alive"] for d in p.lines)

        probe.wait_until(lambda p: sum(1 for d in p.lines if d.get("k") == "alive" and d["alive"]) >= 2, 30)
        t_cut = time.time()
        lab.cut("r1")
        probe.wait_until(gone("agent/1"), 40)
        cut_s = next(d["wall"] for d in probe.lines if d.get("k") == "alive" and d["name"] == "agent/1"
                     and not d["alive"]) - t_cut
        t_kill = time.time()
        os.killpg(holders[2].pid, signal.SIGKILL)
        probe.wait_until(gone("agent/2"), 40)
        kill_s = next(d["wall"] for d in probe.lines if d.get("k") == "alive" and d["name"] == "agent/2"
                      and not d["alive"]) - t_kill
        lab.restore("r1")
        t_restore = time.time()
        # The cut client's own lease expired too; it reconnects by itself and re-declares its token.
        probe.wait_until(lambda p: [d["alive"] for d in p.lines if d.get("k") == "alive"
                                    and d["name"] == "agent/1"][-1:] == [True], 40)
        t_back = [d["wall"] for d in probe.lines if d.get("k") == "alive" and d["name"] == "agent/1"][-1]
        _stop([probe_p, router, holders[1]])
    print(f"liveliness token gone: {cut_s:.2f} s after a cable cut (lease 1 s), {kill_s:.3f} s after SIGKILL; "
          f"back {t_back - t_restore:.2f} s after the cable was restored", file=sys.stderr)
    lease_s = 1.0
    assert 0.5 * lease_s <= cut_s <= 3.0 * lease_s, cut_s
    assert kill_s < 0.5 * lease_s, kill_s


# -- deployment files ---------------------------------------------------------------------------------

# The compose file's tests are in test_compose.py (it is generated from the scenario).


def test_containerfile_installs_the_wheel_and_the_zenoh_configs():
    """The image installs formflight from its wheel (every package folder is in the wheel: test_package.py)
    and keeps deploy/zenoh where the compose file names it; tests/test_image.py builds and flies it."""
    from formflight.tools.compose import IMAGE_ZENOH_DIR

    text = (ROOT / "deploy" / "Containerfile").read_text()
    assert text.startswith("#") and "ARG BASE=" in text and "FROM ${BASE}" in text
    assert "--no-index --find-links /tmp/wheels formflight" in text
    assert f"COPY zenoh {IMAGE_ZENOH_DIR}" in text


@pytest.mark.parametrize("name,mode", [("router", "router"), ("client", "client"), ("peer", "peer")])
def test_zenoh_configs_load(name, mode):
    import zenoh

    c = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh" / f"{name}.json5"))
    assert json.loads(c.get_json("mode")) == mode
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("transport/link/tx/lease")) == 1000
    if mode != "router":  # start order does not matter: a client keeps trying the router (docs/deploy.md)
        assert json.loads(c.get_json("connect/timeout_ms")) == 60000
        assert json.loads(c.get_json("connect/retry"))["period_init_ms"] == 250


@needs_netns
@pytest.mark.timeout(150)
def test_plan_latency_across_namespaces(children, tmp_path):
    """Benchmark (printed, not asserted as a target): plan/2 from a process in r2 to one in r3 through
    the router in hub, plain TCP and mutual TLS (certificates from tools.certs)."""
    from formflight.tools.certs import CertsConfig, make_fleet_certs, write_zenoh_config

    certs = tmp_path / "certs"
    with NetnsLab() as lab:
        hub = lab.add_host("hub")
        lab.add_host("r2")
        lab.add_host("r3")
        make_fleet_certs(CertsConfig(out_dir=certs, agents=4, fleet="bench", san=(hub,)))
        (tmp_path / "logs").mkdir()
        figures = {}
        for proto in ("tcp", "tls"):
            ep = f"{proto}/{hub}:7447"
            rargs = ["--listen", ep] + (["--insecure"] if proto == "tcp" else [])
            sub_cfg: list[str] = []
            pub_cfg: list[str] = []
            if proto == "tls":
                rargs += ["--zenoh-config", str(certs / "zenoh" / "router.json5")]
                sub_cfg = ["--zenoh-config", str(write_zenoh_config(certs, "agent-3", connect=(ep,)))]
                pub_cfg = ["--zenoh-config", str(write_zenoh_config(certs, "agent-2", connect=(ep,)))]
            log = tmp_path / "logs" / f"router-{proto}.log"
            router = _start(children, lab, "hub", ["-m", "formflight.tools.router", *rargs], log)
            _wait_line(log, "router listening on", 30, router)
            sub_log = tmp_path / "logs" / f"sub-{proto}.log"
            sub = _start(children, lab, "r3", ["-m", "tests.netns_util", "latency", "sub", "--connect", ep, *sub_cfg],
                         sub_log)
            pub = _start(children, lab, "r2", ["-m", "tests.netns_util", "latency", "pub", "--connect", ep, *pub_cfg],
                         tmp_path / "logs" / f"pub-{proto}.log")
            _wait_line(sub_log, '"latency"', 60, sub)
            _stop([pub, sub, router])
            us = np.asarray(json.loads(sub_log.read_text().strip().splitlines()[-1])["us"])
            assert len(us) >= 450, f"{proto}: only {len(us)} of 500 plans arrived"
            figures[proto] = (np.percentile(us, 50), np.percentile(us, 99))
    for proto, (p50, p99) in figures.items():
        print(f"plan latency across namespaces via the router ({proto}): p50 {p50:.0f} us, p99 {p99:.0f} us",
              file=sys.stderr)
