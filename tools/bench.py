"""``formflight bench``: speed figures, printed, never asserted (tests check correctness only).

Figures: minimum-snap solve for the 8-keyframe course (equality-only and bounded) and for 1 000
keyframes (banded); the formation QP (and with the separation rows: inactive, and solved by PIQP;
docs/formation.md); one SE(3) control step and one predictor + SE(3) tick; world step per vehicle at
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

__all__ = ["main", "bench_se3", "bench_control_tick", "bench_lockstep", "bench_netem", "bench_reject", "bench_flood",
           "bench_secure"]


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
    """One control tick as the agent runs it with latency compensation: a new sample 45 ms old into
    the observer, the prediction 10 ms ahead, the position loop on it, the command into the history."""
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


_ALL = {"minsnap", "horizon", "se3", "world", "lockstep", "formation", "deploy", "netem", "reject", "flood", "secure"}


def _f(x: object) -> str:
    return f"{x:.2f}" if isinstance(x, float) else str(x)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formflight bench", description=__doc__.splitlines()[0])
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
