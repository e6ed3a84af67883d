"""``formflight bench``: speed figures, printed, never asserted (tests check correctness only).

Figures: minimum-snap solve for the 8-keyframe course (equality-only and bounded); the formation QP;
one SE(3) control step; world step per vehicle at N = 1, 4, 16, 64; the lockstep real-time factor of
``single.toml`` through the real processes.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["main", "bench_se3", "bench_lockstep"]

_SCEN = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"


def bench_se3(n: int = 2000) -> dict[str, float]:
    from agent.se3 import FlatReference, SE3PositionController
    from wire.vehicle import VehicleParams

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


def bench_lockstep(scenario: Path, overrides: Sequence[str] = ()) -> dict[str, float]:
    from tools.launch import LaunchConfig, launch

    with tempfile.TemporaryDirectory() as d:
        rc = launch(LaunchConfig(scenario_path=scenario, out_dir=Path(d) / "run", overrides=tuple(overrides),
                                 progress=False, log_level="WARNING"))
        summ = json.loads((Path(d) / "run" / "summary.json").read_text()) if rc == 0 else {}
    robots = summ.get("robots", {})
    return {"exit": rc, "real_time_factor": summ.get("real_time_factor"), "wall_s": summ.get("wall_time_s"),
            "fleet_s": summ.get("duration_s"),
            "cpu_per_agent_s": {k: r.get("agent_cpu_s") for k, r in robots.items()},
            "plan_bytes_median": {k: r.get("plan_bytes", {}).get("median") for k, r in robots.items()}}


_ALL = {"minsnap", "horizon", "se3", "world", "lockstep", "formation", "deploy", "netem"}


def _f(x: object) -> str:
    return f"{x:.2f}" if isinstance(x, float) else str(x)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formflight bench", description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append", default=[],
                    choices=sorted(_ALL), help="run only these")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of lines")
    a = ap.parse_args(argv)
    want = set(a.only) or _ALL
    res: dict[str, object] = {}

    def show(name: str, value: object) -> None:
        res[name] = value
        if not a.json:
            print(f"{name:<28} {value}", flush=True)

    if "minsnap" in want:
        from agent.minsnap import bench_minsnap

        r = bench_minsnap()
        show("minsnap eq-only (µs)", f"median {r['eq_median_us']:.0f}  p99 {r['eq_p99_us']:.0f}  (target ≤ 1000)")
        show("minsnap bounded (µs)", f"median {r['bounded_median_us']:.0f}  p99 {r['bounded_p99_us']:.0f}")
    if "horizon" in want:
        from agent.horizon import bench_horizon

        r = bench_horizon()
        show("formation QP (µs)", f"p50 {r['p50_us']:.0f}  p99 {r['p99_us']:.0f}  (target p99 ≤ 200)")
        if "fresh_p50_us" in r:
            show("formation QP, fresh plans (µs)", f"p50 {r['fresh_p50_us']:.0f}  p99 {r['fresh_p99_us']:.0f}")
    if "se3" in want:
        r = bench_se3()
        show("SE(3) step (µs)", f"p50 {r['p50_us']:.0f}  p99 {r['p99_us']:.0f}")
    if "world" in want:
        from world.core import bench_world

        r = bench_world()
        for n, us in r.items():
            show(f"world step N={n} (µs)", f"{us:.0f} per 1 ms step  ({us / n:.1f} per vehicle)")
    if "lockstep" in want:
        r = bench_lockstep(_SCEN / "single.toml")
        show("lockstep single.toml", f"RTF {_f(r['real_time_factor'])}  wall {_f(r['wall_s'])} s  (target RTF ≥ 5)")
    if "formation" in want:
        r = bench_lockstep(_SCEN / "formation.toml")
        show("lockstep formation.toml", f"RTF {_f(r['real_time_factor'])}  wall {_f(r['wall_s'])} s "
             f"for {_f(r['fleet_s'])} s of fleet time")
        fleet = r["fleet_s"] or 1.0
        cpu = {k: v for k, v in r["cpu_per_agent_s"].items() if v is not None}
        show("CPU per agent (% of a core)", {k: _f(100 * v / (r["wall_s"] or 1)) for k, v in cpu.items()})
        show("CPU per agent per fleet s", {k: _f(v / fleet) for k, v in cpu.items()})
        show("plan bytes (median)", f"{r['plan_bytes_median']}  (target ≤ 300 B per follower plan)")
    if "deploy" in want:
        from tools.router import bench_deploy

        show("plan latency via router", bench_deploy())
    if "netem" in want:
        try:
            from netem.process import bench_netem
        except ImportError as e:
            show("netem", f"unavailable: {e}")
        else:
            show("netem", bench_netem())
    if a.json:
        print(json.dumps(res, default=str))
    return 0
