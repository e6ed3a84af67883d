"""``formflight bench``: speed figures, printed, never asserted (tests check correctness only).

Figures: minimum-snap solve for the 8-keyframe course (equality-only and bounded) and for 1 000
keyframes (banded); the formation QP (and with the separation rows: inactive, and solved by PIQP;
docs/formation.md); one SE(3) control step, one predictor + SE(3) tick, and every AgentCore tick of a
4-robot grid flown in process (``agent_tick``: the agent's control path, CPU per tick); world step per vehicle at
N = 1, 4, 16, 64 with the "ideal" and the "lab" plant (CPU time of the stepping thread); the lockstep
real-time factor of ``single.toml`` through the real processes; the cost of refusing garbage (µs per
message, per receiving process) and the lockstep real-time factor under a garbage flood at several
rates (``flood``); the secure profile (mutual TLS through a router with the access control) against
the plain one (``secure``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from formflight.shell.transport import Endpoints, free_tcp_port, loopback_endpoint, open_session, wait_alive
from formflight.wire.keys import Keys
from formflight.wire.messages import Clock, Plan
from formflight.wire.scenario import load_scenario, scenario_path

__all__ = ["main", "bench_scale", "scale_table", "scale_plot",
           "bench_se3", "bench_control_tick", "bench_agent_tick", "bench_lockstep", "bench_netem", "bench_reject",
           "bench_flood", "bench_secure"]


def bench_se3(n: int = 2000) -> dict[str, float]:
    from formflight.agent.se3 import FlatReference, SE3PositionController
    from formflight.wire.vehicle import VehicleParams

    c = SE3PositionController(VehicleParams())
    ref = FlatReference.from_derivatives(np.array([[0.1, 0.2, 1.0, 0.3], [0.5, 0.1, 0, 0.1], [1, 0, 0, 0],
                                                   [0, 1, 0, 0], [0, 0, 0, 0]], float))
    p, v, q, w = np.array([0, 0, 1.0]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3)
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        c.update(p, v, q, w, ref)
        ts.append(time.perf_counter() - t0)
    us = np.asarray(ts) * 1e6
    return {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99))}


def bench_control_tick(n: int = 2000) -> dict[str, float]:
    """One control tick with latency compensation through the public (array) API: a new sample 45 ms old
    into the observer, the prediction 10 ms ahead, the position loop on it, the command into the history.
    (The agent itself runs the same numbers in floats: :func:`bench_agent_tick`.)"""
    from formflight.agent.predictor import InnerLoopModel, StatePredictor
    from formflight.agent.se3 import FlatReference, SE3PositionController
    from formflight.wire.geometry import quat_to_rot
    from formflight.wire.vehicle import VehicleParams

    vp = VehicleParams()
    inner = InnerLoopModel.from_vehicle(vp)
    c, pred = SE3PositionController(vp, inner=inner), StatePredictor(inner)
    ref = FlatReference.from_derivatives(np.array([[0.1, 0.2, 1.0, 0.3], [0.5, 0.1, 0, 0.1], [1, 0, 0, 0],
                                                   [0, 1, 0, 0], [0, 0, 0, 0]], float))
    q, w = np.array([1.0, 0, 0, 0]), np.zeros(3)
    ts = []
    for k in range(n):
        t_ns = (k + 10) * 10_000_000
        t0 = time.perf_counter()
        pred.measure(t_ns - 45_000_000, np.array([0.1, 0.2, 1.0]) + 1e-4 * (k % 3))
        pr = pred.predict(t_ns + 10_000_000)
        cmd = c.update(pr.p, pr.v, q, w, ref, disturbance=pr.d, thrust_axis=pr.b3, acceleration=pr.a,
                       effectiveness=pr.effectiveness)
        R_d = quat_to_rot(cmd.q_d)
        pred.command(t_ns + 10_000_000, cmd.thrust_n, R_d[:, 2], R_d @ np.array([cmd.w_d[1], -cmd.w_d[0], 0.0]))
        ts.append(time.perf_counter() - t0)
    us = np.asarray(ts[100:]) * 1e6
    return {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99))}


def bench_agent_tick(robots: int = 4, duration_s: float = 8.0) -> dict[str, float]:
    """Every ``AgentCore.tick`` of a grid of ``robots`` (k = 3, the paper's course in ``duration_s``, lab
    plant) flown in process in the world's lockstep order (world core, vehicle links, no Zenoh): the
    main thread's control path without the shell's decoding and publishing. Thread CPU time per tick (µs)
    of the followers (all ticks, the 20 Hz QP included; and the median tick) and of the leader."""
    from formflight.tools.inprocess import fly_in_process
    from formflight.tools.scenario_gen import ScenarioSpec, scenario_toml

    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "grid.toml"
        f.write_text(scenario_toml(ScenarioSpec("grid", robots, neighbours=3, duration_s=duration_s)))
        s = load_scenario(f)
    run = fly_in_process(s)
    cost, agents = run.tick_cpu_ns, run.agents
    fol = np.concatenate([np.asarray(c, float) for i, c in cost.items() if not agents[i].is_leader]) * 1e-3
    lead = np.asarray(cost[s.leader_id], float) * 1e-3
    return {"follower_mean_us": float(fol.mean()), "follower_p50_us": float(np.median(fol)),
            "follower_p90_us": float(np.percentile(fol, 90)), "leader_mean_us": float(lead.mean()),
            "leader_p50_us": float(np.median(lead)), "ticks": float(len(lead))}


def bench_lockstep(scenario: Path, overrides: Sequence[str] = (), secure: bool = False) -> dict[str, float]:
    from formflight.tools.launch import LaunchConfig, launch

    with tempfile.TemporaryDirectory() as d:
        rc = launch(LaunchConfig(scenario_path=scenario, out_dir=Path(d) / "run", overrides=tuple(overrides),
                                 progress=False, log_level="WARNING", secure=secure))
        summ = json.loads((Path(d) / "run" / "summary.json").read_text()) if rc == 0 else {}
    robots = summ.get("robots", {})
    return {"exit": rc, "real_time_factor": summ.get("real_time_factor"), "wall_s": summ.get("wall_time_s"),
            "fleet_s": summ.get("duration_s"),
            "cpu_per_agent_s": {k: r.get("agent_cpu_s") for k, r in robots.items()},
            "plan_bytes_median": {k: r.get("plan_bytes", {}).get("median") for k, r in robots.items()}}


def bench_netem(n_latency: int = 2000, n_burst: int = 5000, rate_hz: float = 500.0,
                timeout_s: float = 60.0) -> dict[str, float]:
    """Speed of a real netem process on loopback, realtime clock, zero configured delay, ρ = 1.

    Latency: ``n_latency`` plans from robot 1, paced at ``rate_hz``, timed (wall µs, one host clock)
    from a publisher session to a subscriber session, both directly (``plan/1``) and through netem
    (``rx/2/plan/1``); the added latency is the difference. Throughput: ``n_burst`` plans sent as
    fast as possible; ``forwarded_per_s`` counts deliveries (three per plan with four robots).
    """
    scen_file = scenario_path("formation")
    fleet = f"benchnetem{free_tcp_port()}"
    ep = loopback_endpoint(free_tcp_port())
    sets = [f'fleet.name="{fleet}"', 'fleet.clock="realtime"', "netem.success_prob=1.0"]
    load_scenario(scen_file, sets)  # refuse bad overrides here
    keys = Keys(fleet)
    poly_plan = Plan(id=1, seq=0, t_ns=0, role="leader", t0_ns=0, durations=np.ones(3),
                     coeffs=np.zeros((3, 4, 8)))
    sent: dict[int, int] = {}
    got_direct: dict[int, int] = {}
    got_rx: dict[int, int] = {}
    n_rx = [0]
    cv = threading.Condition()

    def on_direct(sample: Any) -> None:
        t = time.perf_counter_ns()
        seq = Plan.from_bytes(bytes(sample.payload.to_bytes())).seq
        got_direct[seq] = t

    def on_rx(sample: Any) -> None:
        t = time.perf_counter_ns()
        key = str(sample.key_expr)
        if key.endswith("/rx/2/plan/1"):
            got_rx[Plan.from_bytes(bytes(sample.payload.to_bytes())).seq] = t
        with cv:
            n_rx[0] += 1
            cv.notify_all()

    with tempfile.TemporaryDirectory() as tmp, open_session(Endpoints(listen=(ep,))) as hub, \
            open_session(Endpoints(connect=(ep,))) as sub_s:
        log_path = Path(tmp) / "netem.log"
        with open(log_path, "wb") as fh:
            args = [sys.executable, "-m", "formflight.netem.process", "--scenario", str(scen_file),
                    "--connect", ep, "--log-level", "WARNING"]
            for x in sets:
                args += ["--set", x]
            proc = subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT)
        try:
            wait_alive(hub, fleet, ["netem"], timeout_s)
            subs = [sub_s.declare_subscriber(keys.plan(1), on_direct),
                    sub_s.declare_subscriber(keys.rx_plan("*", 1), on_rx)]
            pub = hub.declare_publisher(keys.plan(1))
            epoch = time.time_ns()
            hub.declare_publisher(keys.clock).put(Clock(t_ns=0, tick=0, epoch_ns=epoch).to_bytes())
            time.sleep(0.5)  # warm-up: routes and subscriber declarations settle (bench only, not a test)

            def send(seq: int) -> None:
                p = Plan(id=1, seq=seq, t_ns=time.time_ns() - epoch, role="leader", t0_ns=0,
                         durations=poly_plan.durations, coeffs=poly_plan.coeffs).to_bytes()
                sent[seq] = time.perf_counter_ns()
                pub.put(p)

            period = 1.0 / rate_hz
            t_next = time.perf_counter()
            for seq in range(n_latency):
                send(seq)
                t_next += period
                time.sleep(max(0.0, t_next - time.perf_counter()))
            end = time.monotonic() + 5.0
            with cv:
                cv.wait_for(lambda: n_rx[0] >= 3 * n_latency or time.monotonic() > end, timeout=5.0)
            lat_direct = np.array([got_direct[s] - sent[s] for s in sent if s in got_direct]) / 1e3
            lat_rx = np.array([got_rx[s] - sent[s] for s in sent if s in got_rx]) / 1e3
            with cv:
                base = n_rx[0]
            t0 = time.perf_counter()
            for seq in range(n_latency, n_latency + n_burst):
                send(seq)
            t_sent = time.perf_counter() - t0
            with cv:
                cv.wait_for(lambda: n_rx[0] - base >= 3 * n_burst, timeout=timeout_s)
                forwarded = n_rx[0] - base
            wall = time.perf_counter() - t0
            for s in subs:
                s.undeclare()
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q)) if a.size else math.nan

    return {
        "direct_p50_us": pct(lat_direct, 50), "direct_p99_us": pct(lat_direct, 99),
        "netem_p50_us": pct(lat_rx, 50), "netem_p99_us": pct(lat_rx, 99),
        "added_p50_us": pct(lat_rx, 50) - pct(lat_direct, 50), "added_p99_us": pct(lat_rx, 99) - pct(lat_direct, 99),
        "delivered_fraction": lat_rx.size / max(n_latency, 1),
        "plans_per_s_in": n_burst / max(t_sent, 1e-9), "forwarded_per_s": forwarded / max(wall, 1e-9),
        "burst_forwarded": float(forwarded), "burst_expected": float(3 * n_burst),
        "plan_bytes": float(len(poly_plan.to_bytes())),
    }



# -- hostile input ------------------------------------------------------------------------------------

_FLOOD_KEYS = ("clock", "state/2", "cmd/3", "plan/4", "rx/2/plan/1", "ack/netem", "netem/config", "event/x")

_FLOODER = """
import json, os, sys, time, zenoh
ep, prefix, keys = sys.argv[1], sys.argv[2], sys.argv[3].split(",")
rate, seconds = float(sys.argv[4]), float(sys.argv[5])
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("connect/endpoints", json.dumps([ep]))
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
pubs = [s.declare_publisher(prefix + "/" + k, congestion_control=zenoh.CongestionControl.BLOCK) for k in keys]
pool = [os.urandom(1 + n % 199) for n in range(4096)]
print("ready", flush=True)
sys.stdin.readline()
n, t0 = 0, time.monotonic()
burst = 64 if rate <= 0 else max(1, int(rate / 500))
while (now := time.monotonic()) < t0 + seconds:
    for _ in range(burst):
        pubs[n % len(pubs)].put(pool[n % 4096])
        n += 1
    if rate > 0:
        time.sleep(max(0.0, t0 + n / rate - now))
print(json.dumps({"messages": n, "wall_s": time.monotonic() - t0}), flush=True)
os._exit(0)
"""


def bench_reject(n: int = 20000) -> dict[str, float]:
    """Cost of refusing garbage in a receiving process, µs per message: Zenoh's own Python callback (a
    subscriber that does nothing), the inbox's early refusal (size, not a map) on top, and the full
    decode path for garbage that looks like a map (msgpack, then the message's validation)."""
    import resource

    import msgpack
    import zenoh

    from formflight.shell.runtime import Inbox, Received, Rejects, decode, share_the_gil

    share_the_gil()
    out: dict[str, float] = {}
    port = free_tcp_port()
    ep = loopback_endpoint(port)
    fleet = f"benchreject{port}"
    key = Keys(fleet).clock
    with open_session(Endpoints(listen=(ep,))) as s:
        for name in ("zenoh_callback_us", "inbox_refusal_us"):
            count = [0]
            inbox = Inbox()

            def cb(sample: Any, inbox=inbox, name=name, count=count) -> None:
                count[0] += 1
                if name == "inbox_refusal_us":
                    inbox.callback(sample)

            sub = s.declare_subscriber(key, zenoh.handlers.Callback(cb, indirect=False))
            p = subprocess.Popen([sys.executable, "-c", _FLOODER, ep, Keys(fleet).prefix, "clock", "0", "3"],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            assert p.stdout is not None and p.stdin is not None
            p.stdout.readline()
            time.sleep(0.5)  # routes settle (bench only)
            r0, c0 = resource.getrusage(resource.RUSAGE_SELF), count[0]
            p.stdin.write("go\n")
            p.stdin.flush()
            p.stdout.readline()
            p.wait(timeout=30)
            time.sleep(0.2)
            r1, c1 = resource.getrusage(resource.RUSAGE_SELF), count[0]
            cpu = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
            out[name] = cpu / max(c1 - c0, 1) * 1e6
            out[name.replace("_us", "_messages")] = float(c1 - c0)
            sub.undeclare()
    out["inbox_refusal_us"] -= out["zenoh_callback_us"]  # what the inbox adds
    quiet = __import__("logging").getLogger("bench.reject")
    quiet.setLevel("ERROR")
    rej = Rejects(None, quiet)
    maps = [msgpack.packb({"t_ns": k, "p": [1, 2], "junk": "x" * (k % 50)}) for k in range(n)]
    t0 = time.perf_counter()
    for k, m in enumerate(maps):
        decode(Received(Keys(fleet).state(2), m, k), rej, now_ns=0)
    out["decode_refusal_us"] = (time.perf_counter() - t0) / n * 1e6
    return out


def _flood_run(rate: float, seconds: float) -> dict[str, float]:
    """One formation run (netem, ρ = 1) flooded at ``rate`` for ``seconds`` of wall time from 7 s of
    fleet time; fleet time per wall second during the flood against the same just before it."""
    with tempfile.TemporaryDirectory() as d:
        run = Path(d) / "run"
        up = subprocess.Popen([sys.executable, "-m", "formflight", "up", "formation", "--out", str(run),
                               "--no-progress", "--log-level", "WARNING", "--set", "netem.success_prob=1.0"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            end = time.monotonic() + 60
            while not (run / "endpoint").exists():
                if time.monotonic() > end or up.poll() is not None:
                    raise RuntimeError("the fleet did not start")
                time.sleep(0.05)
            ep = (run / "endpoint").read_text().strip()
            progress: list[tuple[float, int]] = [(time.monotonic(), 0)]

            def on_clock(sample: Any) -> None:
                try:
                    progress.append((time.monotonic(), Clock.from_bytes(bytes(sample.payload.to_bytes())).t_ns))
                except ValueError:
                    pass

            with open_session(Endpoints(connect=(ep,))) as s:
                sub = s.declare_subscriber(Keys("formation").clock, on_clock)
                p = subprocess.Popen([sys.executable, "-c", _FLOODER, ep, Keys("formation").prefix,
                                      ",".join(_FLOOD_KEYS), str(rate), str(seconds)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                assert p.stdout is not None and p.stdin is not None
                p.stdout.readline()
                while progress[-1][1] < 7 * 1_000_000_000:
                    time.sleep(0.01)
                w0, f0 = progress[-1]
                time.sleep(seconds)
                w1, f1 = progress[-1]
                p.stdin.write("go\n")
                p.stdin.flush()
                fl0 = progress[-1]
                sent = json.loads(p.stdout.readline())
                fl1 = progress[-1]
                p.wait(timeout=30)
                sub.undeclare()
            rc = up.wait(timeout=300)
        finally:
            if up.poll() is None:
                up.kill()
    clean = (f1 - f0) * 1e-9 / max(w1 - w0, 1e-9)
    flood = (fl1[1] - fl0[1]) * 1e-9 / max(fl1[0] - fl0[0], 1e-9)
    return {"rate_per_s": sent["messages"] / sent["wall_s"], "rtf_clean": clean, "rtf_flood": flood,
            "ratio": flood / clean if clean else math.nan, "run_exit": float(rc)}


def bench_flood(rates: Sequence[float] = (1000, 2000, 5000, 0), seconds: float = 3.0) -> dict[str, Any]:
    """The lockstep formation (netem, ρ = 1) under a garbage flood: random bytes round-robin on eight
    keys at each rate (messages/s in all; 0 = as fast as one Python process can) — see :func:`_flood_run`."""
    return {(f"{rate:.0f}/s" if rate else "flat out"): _flood_run(rate, seconds) for rate in rates}


def bench_secure() -> dict[str, Any]:
    """The lockstep formation plain (loopback peers) against ``formflight up --secure`` (per-run CA, a
    router, every process its mutual-TLS client, the access control)."""
    plain = bench_lockstep(scenario_path("formation"))
    secure = bench_lockstep(scenario_path("formation"), secure=True)
    return {"plain_rtf": plain["real_time_factor"], "secure_rtf": secure["real_time_factor"],
            "plain_wall_s": plain["wall_s"], "secure_wall_s": secure["wall_s"],
            "secure_cost": (1 - secure["real_time_factor"] / plain["real_time_factor"])
            if plain["real_time_factor"] and secure["real_time_factor"] else None}


def _load() -> tuple[float, float, float]:
    return tuple(float(x) for x in Path("/proc/loadavg").read_text().split()[:3])  # type: ignore[return-value]


def bench_scale(robots: Sequence[int] = (1, 4, 16, 64), neighbours: int = 3, duration_s: float = 8.0,
                rho: float | None = None, out_dir: Path | None = None,
                progress: Any = None, pin_cpus: str = "auto", topology: str = "auto") -> dict[str, dict[str, Any]]:
    """The fleet at N robots (issue 11): a ``grid`` of N (the leader and N-1 followers each hearing its
    ``neighbours`` nearest, ``formflight scenario``), the paper's course of ``duration_s``, lockstep, the lab
    plant, flown through the real processes one N after another; every figure read from its summary.json.
    ``rho``: through netem with that success probability (else each robot listens directly); ``pin_cpus``:
    the launcher's (``formflight up --pin-cpus``); ``topology``: the launcher's (``formflight up --topology``:
    ``auto``, ``peers``, ``router``). ``{N: figures}``.
    """
    from formflight.tools.launch import LaunchConfig, launch
    from formflight.tools.scenario_gen import ScenarioSpec, scenario_toml

    res: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(out_dir) if out_dir is not None else Path(tmp)
        for n in robots:
            spec = ScenarioSpec("grid", int(n), neighbours=neighbours, duration_s=duration_s, success_prob=rho)
            scen_file = base / f"grid{n}.toml"
            scen_file.parent.mkdir(parents=True, exist_ok=True)
            scen_file.write_text(scenario_toml(spec))
            run = base / f"grid{n}"
            load0 = _load()
            t0 = time.monotonic()
            rc = launch(LaunchConfig(scenario_path=scen_file, out_dir=run, progress=False, log_level="WARNING",
                                     print_summary=False, startup_timeout_s=120.0, pin_cpus=pin_cpus,
                                     topology=topology))
            wall = time.monotonic() - t0
            summ = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
            res[str(n)] = r = _scale_figures(summ, n)
            r.update(exit=rc, launch_wall_s=wall, load_before=load0, load_after=_load(), cores=os.cpu_count(),
                     cpu_pinning=summ.get("cpu_pinning"), topology=summ.get("topology"))
            if progress is not None:
                progress(n, r)
    return res


def _mean_split(fol: list[dict[str, Any]]) -> dict[str, float] | None:
    """The followers' mean main-thread CPU per fleet second by what it did (agent_end's cpu_main_split_s)."""
    splits = [r["main_thread_split_per_fleet_s"] for r in fol if r.get("main_thread_split_per_fleet_s")]
    if not splits:
        return None
    return {k: float(np.mean([sp.get(k, 0.0) for sp in splits])) for k in splits[0]}


def _scale_figures(summ: dict[str, Any], n: int) -> dict[str, Any]:
    robots = summ.get("robots", {})
    fol = [r for r in robots.values() if r.get("role") == "follower"]
    lead = [r for r in robots.values() if r.get("role") != "follower"]

    def vals(rows: list[dict[str, Any]], key: str) -> list[float]:
        return [float(r[key]) for r in rows if r.get(key) is not None]

    def mean(xs: list[float]) -> float | None:
        return float(np.mean(xs)) if xs else None

    world = summ.get("world") or {}
    rec = summ.get("recorder") or {}
    wall = summ.get("wall_time_s") or None
    fleet = summ.get("duration_s") or None
    nt = summ.get("netem_totals") or {}
    ticks = (world.get("steps") or 0) / 10 or None  # 10 physics steps per 100 Hz tick
    router_cpu = ((summ.get("processes") or {}).get("router") or {}).get("cpu_s")
    qp = [float(r["solve_us"]["p99"]) for r in fol if r.get("solve_us")]
    qp_cpu = [float(r["solve_cpu_us"]["p99"]) for r in fol if r.get("solve_cpu_us")]
    return {
        "robots": n, "complete": summ.get("complete"), "real_time_factor": summ.get("real_time_factor"),
        "wall_s": wall, "fleet_s": fleet,
        "cpu_per_follower_per_fleet_s": mean(vals(fol, "cpu_per_fleet_s")),
        "cpu_per_follower_per_fleet_s_max": max(vals(fol, "cpu_per_fleet_s"), default=None),
        "main_thread_cpu_per_follower_per_fleet_s": mean(vals(fol, "main_thread_cpu_per_fleet_s")),
        "main_thread_split_per_follower_per_fleet_s": _mean_split(fol),
        "cpu_leader_per_fleet_s": mean(vals(lead, "cpu_per_fleet_s")),
        "cpu_per_robot_per_fleet_s": mean(vals(fol + lead, "cpu_per_fleet_s")),
        "world_step_us_per_vehicle": world.get("step_us_per_vehicle"),
        "world_publish_us_per_tick": (world["publish_cpu_s"] * 1e6 / ticks) if ticks and world.get("publish_cpu_s")
        else None,
        "world_cpu_per_fleet_s": (world["cpu_s"] / fleet) if fleet and world.get("cpu_s") else None,
        "recorder_written": rec.get("written"), "recorder_dropped": rec.get("dropped_total"),
        "recorder_msg_per_wall_s": (rec["written"] / wall) if wall and rec.get("written") else None,
        "recorder_msg_per_fleet_s": (rec["written"] / fleet) if fleet and rec.get("written") else None,
        "recorder_queue_peak_items": rec.get("queue_peak_items"),
        # from its ready token to its end (the wait for the fleet's start-up included: little CPU)
        "recorder_cpu_per_fleet_s": (rec["cpu_s"] / fleet) if fleet and rec.get("cpu_s") is not None else None,
        "netem_links": nt.get("links"),
        "netem_deliveries_per_fleet_s": nt.get("deliveries_per_fleet_s"),
        "netem_deliveries_per_wall_s": (nt["delivered"] / wall) if wall and nt.get("delivered") else None,
        "netem_cpu_per_fleet_s": (nt["cpu_s"] / fleet) if fleet and nt.get("cpu_s") is not None else None,
        # the router of a star (formflight up --router/--secure), sampled by the launcher from spawn to the end
        "router_cpu_per_fleet_s": (router_cpu / fleet) if fleet and router_cpu is not None else None,
        "startup_s": summ.get("startup_s"),
        "agent_startup_s_max": (summ.get("agent_startup_s") or {}).get("max"),
        "rss_per_agent_mb": (summ.get("rss_per_agent_mb") or {}).get("median"),
        "radio_kbps_peak_1s_follower_max": max(vals(fol, "radio_kbps_peak_1s"), default=None),
        "radio_kbps_peak_1s_leader": max(vals(lead, "radio_kbps_peak_1s"), default=None),
        "radio_kbps_mean_follower": mean(vals(fol, "radio_kbps")),
        "radio_kbps_track_follower_max": max(vals(fol, "radio_kbps_track"), default=None),
        "radio_kbps_track_leader": max(vals(lead, "radio_kbps_track"), default=None),
        "qp_p99_us_max": max(qp, default=None), "qp_p99_us_median": float(np.median(qp)) if qp else None,
        "qp_cpu_p99_us_max": max(qp_cpu, default=None),
        "qp_cpu_p99_us_median": float(np.median(qp_cpu)) if qp_cpu else None,
        "collisions": len(summ.get("collisions") or []),
    }


def scale_table(res: dict[str, dict[str, Any]]) -> str:
    """The bench's figures as a Markdown table (docs/performance.md)."""
    cols = [("N", "robots", "{}"), ("RTF", "real_time_factor", "{:.2f}"),
            ("CPU/follower (core-s per fleet s)", "cpu_per_follower_per_fleet_s", "{:.3f}"),
            ("max", "cpu_per_follower_per_fleet_s_max", "{:.3f}"),
            ("main thread", "main_thread_cpu_per_follower_per_fleet_s", "{:.3f}"),
            ("leader", "cpu_leader_per_fleet_s", "{:.3f}"),
            ("world µs/step/vehicle", "world_step_us_per_vehicle", "{:.1f}"),
            ("world publish µs/tick", "world_publish_us_per_tick", "{:.0f}"),
            ("recorder msg/s (wall)", "recorder_msg_per_wall_s", "{:.0f}"), ("drops", "recorder_dropped", "{}"),
            ("queue peak", "recorder_queue_peak_items", "{}"),
            ("netem deliveries/s (wall)", "netem_deliveries_per_wall_s", "{:.0f}"),
            ("startup s", "startup_s", "{:.1f}"), ("RSS/agent MB", "rss_per_agent_mb", "{:.0f}"),
            ("radio kbps peak (follower max / leader)", None, ""), ("QP p99 µs wall (max)", "qp_p99_us_max", "{:.0f}"),
            ("QP p99 µs CPU (median / max)", None, ""),
            ("load (1 min, before/after)", None, "")]

    def cell(r: dict[str, Any], key: str | None, fmt: str, title: str) -> str:
        if title.startswith("radio"):
            a, b = r.get("radio_kbps_peak_1s_follower_max"), r.get("radio_kbps_peak_1s_leader")
            return f"{'-' if a is None else f'{a:.1f}'} / {'-' if b is None else f'{b:.1f}'}"
        if title.startswith("QP p99 µs CPU"):
            a, b = r.get("qp_cpu_p99_us_median"), r.get("qp_cpu_p99_us_max")
            return "-" if a is None else f"{a:.0f} / {b:.0f}"
        if title.startswith("load"):
            return f"{r['load_before'][0]:.1f} / {r['load_after'][0]:.1f}"
        v = r.get(key) if key else None
        return "-" if v is None else fmt.format(v)

    lines = ["| " + " | ".join(c[0] for c in cols) + " |", "|" + "---|" * len(cols)]
    for r in res.values():
        lines.append("| " + " | ".join(cell(r, k, f, t) for t, k, f in cols) + " |")
    return "\n".join(lines)


def scale_plot(res: dict[str, dict[str, Any]], path: Path) -> Path:
    """The curve: RTF and CPU per follower per fleet second against N (log N), with the targets."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in res.values() if r.get("real_time_factor") is not None]
    ns = [r["robots"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
    a.plot(ns, [r["real_time_factor"] for r in rows], "o-")
    a.plot([16, 64], [1.0, 0.3], "rv", label="target (≥)")
    a.set(xscale="log", xlabel="robots N", ylabel="lockstep RTF", title="real-time factor (2 cores)")
    a.legend()
    fol = [r for r in rows if r.get("cpu_per_follower_per_fleet_s") is not None]
    b.plot([r["robots"] for r in fol], [r["cpu_per_follower_per_fleet_s"] for r in fol], "o-", label="all threads")
    b.plot([r["robots"] for r in fol], [r["main_thread_cpu_per_follower_per_fleet_s"] for r in fol], "s--",
           label="main thread")
    b.axhline(0.05, color="r", lw=0.8, label="target 0.05")
    b.set(xscale="log", xlabel="robots N", ylabel="core-s per fleet s", title="CPU per follower")
    b.legend()
    for ax in (a, b):
        ax.set_xticks(ns, [str(n) for n in ns])
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def scale_main(argv: Sequence[str]) -> int:
    """``formflight bench scale``."""
    from formflight.tools.launch import PIN_MODES, TOPOLOGIES

    ap = argparse.ArgumentParser(prog="formflight bench scale",
                                 description="the fleet at N robots (grid, k nearest heard, lockstep, the lab "
                                             "plant), one N after another; docs/performance.md")
    ap.add_argument("--robots", default="1,4,16,64", help="the fleet sizes, comma separated (default 1,4,16,64)")
    ap.add_argument("--neighbours", type=int, default=3, help="k: each follower hears its k nearest (default 3)")
    ap.add_argument("--duration-s", type=float, default=8.0, help="the leader's course (s, default 8)")
    ap.add_argument("--rho", type=float, default=None, help="through netem with this success probability")
    ap.add_argument("--out", type=Path, default=None, help="keep the scenarios and run folders here")
    ap.add_argument("--pin-cpus", choices=PIN_MODES, default="auto",
                    help="the launcher's CPU pinning (formflight up --pin-cpus; default auto)")
    ap.add_argument("--topology", choices=TOPOLOGIES, default="auto",
                    help="the launcher's (formflight up --topology: auto, peers, router; default auto)")
    ap.add_argument("--plot", type=Path, default=None, help="write the curve as a PNG here")
    ap.add_argument("--json", action="store_true", help="print one JSON object (units in the key names)")
    a = ap.parse_args(argv)
    ns = [int(x) for x in a.robots.split(",") if x.strip()]

    def show(n: int, r: dict[str, Any]) -> None:
        if not a.json:
            print(f"N={n:<3} {r['topology'] or '?'}  RTF {_f(r['real_time_factor'])}  "
                  f"CPU/follower {_f(r['cpu_per_follower_per_fleet_s'])} "
                  f"core-s per fleet s (main {_f(r['main_thread_cpu_per_follower_per_fleet_s'])})  world "
                  f"{_f(r['world_step_us_per_vehicle'])} µs/step/vehicle  recorder {_f(r['recorder_msg_per_wall_s'])} "
                  f"msg/s, {r['recorder_dropped']} dropped  netem {_f(r['netem_deliveries_per_wall_s'])} deliveries/s "
                  f"({_f(r['netem_cpu_per_fleet_s'])} core-s per fleet s)  "
                  + (f"router {_f(r['router_cpu_per_fleet_s'])} core-s per fleet s  "
                     if r["router_cpu_per_fleet_s"] is not None else "")
                  + f"startup {_f(r['startup_s'])} s  RSS/agent {_f(r['rss_per_agent_mb'])} MB  radio peak "
                  f"{_f(r['radio_kbps_peak_1s_follower_max'])} / {_f(r['radio_kbps_peak_1s_leader'])} kbps  "
                  f"QP p99 {_f(r['qp_p99_us_max'])} µs wall, {_f(r['qp_cpu_p99_us_max'])} CPU  "
                  f"(load {r['load_before'][0]:.1f} -> {r['load_after'][0]:.1f}, "
                  f"{r['cores']} cores; exit {r['exit']})", flush=True)

    res = bench_scale(ns, a.neighbours, a.duration_s, a.rho, a.out, progress=show, pin_cpus=a.pin_cpus,
                      topology=a.topology)
    if a.plot is not None:
        scale_plot(res, a.plot)
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print(scale_table(res))
    return 0


_ALL = {"minsnap", "horizon", "se3", "world", "lockstep", "formation", "deploy", "netem", "reject", "flood", "secure"}


def _f(x: object) -> str:
    return f"{x:.2f}" if isinstance(x, float) else str(x)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["scale"]:  # `formflight bench scale ...`: the fleet at N robots (minutes per N)
        return scale_main(argv[1:])
    ap = argparse.ArgumentParser(prog="formflight bench", description=__doc__.splitlines()[0],
                                 epilog="formflight bench scale --help: the fleet at N = 1, 4, 16, 64 robots")
    ap.add_argument("--only", action="append", default=[],
                    choices=sorted(_ALL), help="run only these")
    ap.add_argument("--json", action="store_true",
                    help="print one JSON object of numbers (units in the key names) instead of lines")
    a = ap.parse_args(argv)
    want = set(a.only) or _ALL
    res: dict[str, object] = {}

    def show(key: str, numbers: dict[str, Any], line: str) -> None:
        """``numbers`` go into the JSON (units in the key names), ``line`` is the human form."""
        res[key] = numbers
        if not a.json:
            print(f"{line}", flush=True)

    if "minsnap" in want:
        from formflight.agent.minsnap import bench_minsnap

        r = bench_minsnap()
        from formflight.agent.minsnap import MinimumSnapPlanner

        kf = np.cumsum(np.random.default_rng(1).normal(scale=0.3, size=(1000, 4)), axis=0)
        kf[:, 2] = np.abs(kf[:, 2]) + 1.0
        planner = MinimumSnapPlanner()
        planner.plan(kf, 600.0)
        r["keyframes_1000_ms"] = planner.last_solve_s * 1e3
        show("minsnap", r, f"{'minsnap eq-only (µs)':<28} median {r['eq_median_us']:.0f}  p99 {r['eq_p99_us']:.0f}  "
             f"(target ≤ 1000)\n{'minsnap bounded (µs)':<28} median {r['bounded_median_us']:.0f}  "
             f"p99 {r['bounded_p99_us']:.0f}\n{'minsnap 1000 keyframes':<28} {r['keyframes_1000_ms']:.0f} ms (banded)")
    if "horizon" in want:
        from formflight.agent.horizon import bench_horizon

        r = bench_horizon()
        line = f"{'formation QP (µs)':<28} p50 {r['p50_us']:.0f}  p99 {r['p99_us']:.0f}  (target p99 ≤ 200)"
        if "fresh_p50_us" in r:
            line += f"\n{'formation QP, fresh plans (µs)':<28} p50 {r['fresh_p50_us']:.0f}  p99 {r['fresh_p99_us']:.0f}"
        if "fleet_p50_us" in r:
            line += (f"\n{'formation QP, fleet plans (µs)':<28} p50 {r['fleet_p50_us']:.0f}  "
                     f"p99 {r['fleet_p99_us']:.0f}"
                     f"\n{'formation QP, CPU time (µs)':<28} p50 {r['cpu_p50_us']:.0f}  p99 {r['cpu_p99_us']:.0f}  "
                     f"(fresh {r['fresh_cpu_p50_us']:.0f} / {r['fresh_cpu_p99_us']:.0f}, "
                     f"fleet {r['fleet_cpu_p50_us']:.0f} / {r['fleet_cpu_p99_us']:.0f}; preemption excluded)")
        if "sep_constrained_cpu_p99_us" in r:
            line += (f"\n{'formation QP + separation (µs)':<28} rows inactive p50 {r['sep_free_cpu_p50_us']:.0f}  "
                     f"p99 {r['sep_free_cpu_p99_us']:.0f};  constrained (PIQP) p50 "
                     f"{r['sep_constrained_cpu_p50_us']:.0f}  p99 {r['sep_constrained_cpu_p99_us']:.0f}  "
                     "(CPU time; target p99 ≤ 1000)")
        show("horizon", r, line)
    if "se3" in want:
        r = bench_se3()
        show("se3", r, f"{'SE(3) step (µs)':<28} p50 {r['p50_us']:.0f}  p99 {r['p99_us']:.0f}")
        r = bench_control_tick()
        show("control_tick", r, f"{'predictor + SE(3) tick (µs)':<28} p50 {r['p50_us']:.0f}  p99 {r['p99_us']:.0f}  "
             "(a sample 45 ms old, predicted to +10 ms)")
        r = bench_agent_tick()
        show("agent_tick", r, f"{'AgentCore.tick, grid 4 (µs)':<28} follower mean {r['follower_mean_us']:.0f}  "
             f"p50 {r['follower_p50_us']:.0f}  p90 {r['follower_p90_us']:.0f};  leader mean "
             f"{r['leader_mean_us']:.0f}  p50 {r['leader_p50_us']:.0f}  (thread CPU, in process, QP included)")
    if "world" in want:
        from formflight.world.core import bench_world

        r = bench_world()
        show("world_step_us", {p: {str(n): us for n, us in rows.items()} for p, rows in r.items()},
             "\n".join(f"{f'world step {p} N={n} (µs)':<28} {us:.0f} per 1 ms step  ({us / n:.1f} per vehicle; "
                       f"target ≤ 15, ≤ 5 at N = 64)" for p, rows in r.items() for n, us in rows.items()))
    if "lockstep" in want:
        r = bench_lockstep(scenario_path("single"))
        show("lockstep_single", r, f"{'lockstep single.toml':<28} RTF {_f(r['real_time_factor'])}  "
             f"wall {_f(r['wall_s'])} s  (target RTF ≥ 5)")
    if "formation" in want:
        r = bench_lockstep(scenario_path("formation"))
        fleet = r["fleet_s"] or 1.0
        cpu = {k: v for k, v in r["cpu_per_agent_s"].items() if v is not None}
        pct = {k: 100 * v / (r["wall_s"] or 1) for k, v in cpu.items()}
        per_s = {k: v / fleet for k, v in cpu.items()}
        show("lockstep_formation", {**r, "cpu_per_agent_pct": pct, "cpu_per_agent_per_fleet_s": per_s},
             f"{'lockstep formation.toml':<28} RTF {_f(r['real_time_factor'])}  wall {_f(r['wall_s'])} s "
             f"for {_f(r['fleet_s'])} s of fleet time\n"
             f"{'CPU per agent (% of a core)':<28} { {k: _f(v) for k, v in pct.items()} }\n"
             f"{'CPU per agent per fleet s':<28} { {k: _f(v) for k, v in per_s.items()} }\n"
             f"{'plan bytes (median)':<28} {r['plan_bytes_median']}  (budget ≤ 330 B per follower plan)")
    if "deploy" in want:
        from formflight.tools.router import bench_deploy

        r = bench_deploy()
        show("deploy", r, f"{'plan latency via router':<28} {r}")
    if "netem" in want:
        r = bench_netem()
        show("netem", r, f"{'netem':<28} {r}")
    if "reject" in want:
        r = bench_reject()
        show("reject", r, f"{'refusing garbage (µs/msg)':<28} Zenoh's callback {r['zenoh_callback_us']:.1f} + inbox "
             f"{r['inbox_refusal_us']:.1f}; a map that does not decode {r['decode_refusal_us']:.1f}")
    if "flood" in want:
        r = bench_flood()
        show("flood", r, "\n".join(f"{f'lockstep under flood {k}':<28} {v['rate_per_s']:.0f} msg/s: RTF "
                                    f"{v['rtf_flood']:.2f} of clean {v['rtf_clean']:.2f} ({v['ratio']:.0%})"
                                    for k, v in r.items()))
    if "secure" in want:
        r = bench_secure()
        cost = _f(100 * r["secure_cost"] if r["secure_cost"] is not None else None)
        show("secure", r, f"{'formation plain vs secure':<28} RTF {_f(r['plain_rtf'])} vs {_f(r['secure_rtf'])}  "
             f"(cost {cost} %)")
    if a.json:
        print(json.dumps(res, indent=2))
    return 0
