"""``summary.json``: the figures of one run, computed from its MCAP alone (DESIGN.md, run folder).

The errors and their statistics are tools.metrics' (the report uses the same); the track window is
``[leader.start_s, leader.start_s + leader.duration_s]``, and the shape errors leave out its first 2 s
(the followers are still joining the shape).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from formflight.tools.mcaplog import channel_counts
from formflight.tools.metrics import (
    formation_target,
    min_pair_distances,
    pair_shape_error,
    planned_peaks,
    stats,
    tracking_error,
)
from formflight.tools.rundata import RunData, load_run
from formflight.wire.scenario import Scenario

__all__ = ["write_summary", "summarise"]

_NS = 1_000_000_000


def summarise(run: RunData, scen: Scenario) -> dict[str, Any]:
    """The ``summary.json`` map of a run: per robot its tracking error (m), planned peaks, plan sizes,
    solve times and drops; per link the netem counters; event counts, collisions and pair shape errors."""
    t0 = int(round(scen.leader.start_s * _NS))
    t1 = int(round(scen.track_end_s * _NS))
    robots: dict[str, Any] = {}
    for r in scen.robot:
        i = r.id
        entry: dict[str, Any] = {"role": r.role}
        if i in run.truth_t:
            _, err = tracking_error(run, i, t0, t1)
            entry["tracking_error_m"] = stats(err)
            t = run.truth_t[i]
            m = (t >= t0) & (t <= t1)
            entry["min_altitude_while_tracking_m"] = float(run.truth_p[i][m, 2].min()) if m.any() else None
        v_max, a_max = planned_peaks(run, i, t0, t1)
        if np.isfinite(v_max):
            entry["peak_planned_speed_mps"] = v_max
            entry["peak_planned_accel_mps2"] = a_max
        if run.plan_bytes.get(i):
            b = np.asarray(run.plan_bytes[i])
            entry["plan_bytes"] = {"median": float(np.median(b)), "max": int(b.max()), "count": int(b.size)}
            # What the robot puts on the inter-robot radio (plan/<i>, broadcast once whoever hears it),
            # per fleet second: the paper's XBee budget is 57.6 kbps (issue 11).
            entry["radio_kbps"] = float(b.sum()) * 8e-3 / scen.duration_s
            sec = np.asarray(run.plan_bytes_t[i], dtype=np.int64) // _NS
            _, which = np.unique(sec, return_inverse=True)  # (stamps may be anything a hostile sender chose)
            entry["radio_kbps_peak_1s"] = float(np.bincount(which, weights=b).max()) * 8e-3
            sent = np.asarray(run.plan_bytes_t[i], dtype=np.int64)
            in_track = (sent >= t0) & (sent < t1)
            entry["radio_kbps_track"] = float(b[in_track].sum()) * 8e-3 / max(1e-9, (t1 - t0) / _NS)
        for ev in run.events:
            if ev.get("kind") == "agent_end" and ev.get("source") == f"agent/{i}":
                us = np.asarray(ev.get("details", {}).get("solve_us", []), dtype=float)
                if us.size:
                    entry["solve_us"] = {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)),
                                         "n": int(us.size)}
                cpu_us = np.asarray(ev.get("details", {}).get("solve_cpu_us", []), dtype=float)
                if cpu_us.size:  # the same solves in CPU time: preemption on a loaded host excluded
                    entry["solve_cpu_us"] = {"p50": float(np.percentile(cpu_us, 50)),
                                             "p99": float(np.percentile(cpu_us, 99)), "n": int(cpu_us.size)}
                entry["dropped_messages"] = ev.get("details", {}).get("dropped", {})
                if "cpu_s" in ev.get("details", {}):
                    entry["agent_cpu_s"] = ev["details"]["cpu_s"]
                d = ev.get("details", {})
                if d.get("flight_fleet_s"):
                    # the robot's cost in flight (issue 11): core-s per fleet s, all its threads / the main one
                    entry["cpu_per_fleet_s"] = d["cpu_flight_s"] / d["flight_fleet_s"]
                    entry["main_thread_cpu_per_fleet_s"] = d["cpu_main_s"] / d["flight_fleet_s"]
                    if isinstance(d.get("cpu_main_split_s"), dict):  # what the main thread did, per fleet s
                        entry["main_thread_split_per_fleet_s"] = {
                            k: float(v) / d["flight_fleet_s"] for k, v in d["cpu_main_split_s"].items()}
                if ev.get("details", {}).get("plans_received"):
                    entry["plan_age_on_arrival_ms"] = ev["details"].get("plan_age_ms")
                    entry["plans_received"] = ev["details"]["plans_received"]
                entry["final_phase"] = ev.get("details", {}).get("phase")
                if isinstance(d.get("ticks"), int):  # ticks it acted on (realtime: fewer when starved)
                    entry["ticks_acted"] = d["ticks"]
                    entry["ticks_share"] = d["ticks"] / (scen.duration_ns // scen.tick_ns + 1)
        robots[str(i)] = entry
    out: dict[str, Any] = {"scenario": scen.source, "fleet": scen.fleet.name, "duration_s": scen.duration_s,
                           "track_window_s": [scen.leader.start_s, scen.track_end_s], "robots": robots,
                           "messages_per_key": channel_counts(run.path)}
    for ev in run.events:
        if ev.get("kind") == "run_end" and ev.get("source") == "world":
            d = ev.get("details", {})
            out["wall_time_s"] = d.get("wall_s")
            out["real_time_factor"] = d.get("rtf")
            out["world_dropped_messages"] = d.get("dropped", {})
            out["silent_ticks"] = d.get("silent_ticks", {})
            if "step_cpu_s" in d:  # the world's own costs (issue 11, item 4)
                out["world"] = {k: d.get(k) for k in ("vehicles", "steps", "step_cpu_s", "publish_cpu_s", "cpu_s",
                                                      "step_us_per_vehicle", "steps_ahead", "announced_ticks")}
                # realtime: how far behind the wall clock its ticks began (world.process.Lateness)
                out["world"].update({k: d[k] for k in ("lag_max_ms", "late_ticks") if k in d})
        elif ev.get("kind") == "recorder_end" and ev.get("source") == "recorder":
            d = ev.get("details", {})
            out["recorder"] = {k: d.get(k) for k in ("written", "dropped_total", "queue_peak_items", "queue_peak_bytes",
                                                     "queue_max_items", "messages_per_s", "wall_s", "cpu_s")}
    for ev in run.events:
        if ev.get("kind") == "netem_end":
            d = ev.get("details", {})
            links = d.get("links", [])
            out["netem"] = {f"{lk['src']}->{lk['dst']}": {
                "sent": lk["sent"], "delivered": lk["delivered"],
                "delivered_ratio": lk["delivered"] / lk["sent"] if lk["sent"] else None,
                "dropped": {k[8:]: v for k, v in lk.items() if k.startswith("dropped_")},
                "delay_mean_ms": lk.get("delay_mean_ms")} for lk in links}
            tot = d.get("totals", {})
            out["netem_totals"] = {"links": len(links), "sent": tot.get("sent"), "delivered": tot.get("delivered"),
                                   "deliveries_per_fleet_s": (tot.get("delivered") or 0) / scen.duration_s,
                                   "cpu_s": d.get("cpu_s")}
    out["events"] = {k: n for k, n in _count_kinds(run.events).items()}
    out["untrusted_events"] = dict(run.untrusted_events)
    out["collisions"] = [ev.get("details", {}).get("robots") for ev in run.events if ev.get("kind") == "collision"]
    if scen.formation is not None:
        out["shape_error"] = _shape_errors(run, scen, t0 + 2 * _NS, t1)
        d = min_pair_distances(run)
        if d:
            out["separation"] = {"min_separation_m": scen.min_separation_m,
                                 "closest_m": {f"{i}-{j}": v for (i, j), v in d.items()},
                                 "closest_pair": "-".join(map(str, min(d, key=d.get))),
                                 "closest_overall_m": min(d.values())}
    return out


def _count_kinds(events: list[dict[str, Any]]) -> dict[str, int]:
    c: dict[str, int] = defaultdict(int)
    for ev in events:
        c[str(ev.get("kind"))] += 1
    return dict(c)


def _shape_errors(run: RunData, scen: Scenario, t0_ns: int, t1_ns: int) -> dict[str, Any]:
    """Statistics of every pair's shape error, keyed ``"i-j"`` (i before j in the robot list)."""
    shape = formation_target(scen, run)  # the moving target s(t) when the formation changes shape
    ids = [r.id for r in scen.vehicle_robots if r.id in run.truth_t]
    out: dict[str, Any] = {}
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            i, j = ids[a], ids[b]
            _, e, ey = pair_shape_error(run, shape, i, j, t0_ns, t1_ns)
            out[f"{i}-{j}"] = {"position_m": stats(e), "yaw_rad": stats(ey)}
    return out


def write_summary(run_dir: Path, scen: Scenario) -> dict[str, Any]:
    """Compute the summary of ``run_dir/run.mcap`` and write it to ``run_dir/summary.json``."""
    summ = summarise(load_run(run_dir), scen)
    (Path(run_dir) / "summary.json").write_text(json.dumps(summ, indent=2, default=float))
    return summ
