"""Fleets at scale (issue 11), through the real processes, lockstep, the lab plant: 16 robots in a grid, each
follower hearing its 3 nearest (``formflight scenario grid --robots 16 --neighbours 3``), fly a short course to
the end of the run; 64 (slow-marked) the same. Every figure is read back from the run's MCAP (shape error from
truth, the world's, recorder's and agents' end events) and its summary.json (start-up, RSS)."""

from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from formflight.tools.launch import REALTIME_LOAD_LIMIT, expected_load
from formflight.tools.metrics import formation_shape, pair_shape_error
from formflight.tools.rundata import load_run
from formflight.tools.scenario_gen import ScenarioSpec, scenario_toml
from formflight.wire.scenario import load_scenario
from formflight.world.process import LATE_FIRST_S

_NS = 1_000_000_000
# Realtime is not repeatable to the digit: 4 robots' worst graph edge RMS 0.80-1.20 cm in 17 runs (the agents
# on 92-100 % of the ticks); bound 3 cm, room for a loaded CI host (the realtime chaos test saw 6.5 cm at a load
# average of 10 for the 4-robot formation).
SHAPE_RT_BOUND_M = 0.03
# A short run: takeoff at 0.2 s (1.5 s), goto 0.5 s, the paper's course in 5 s from 2.5 s, the run ends at its end.
_SHORT = ["schedule.takeoff_at_s=0.2", "schedule.takeoff_s=1.5", "schedule.goto_s=0.5", "leader.start_s=2.5",
          "fleet.duration_s=7.5"]


def _fly(children, tmp_path, n: int, timeout_s: float, *flags: str):
    scen_file = tmp_path / f"grid{n}.toml"
    scen_file.write_text(scenario_toml(ScenarioSpec("grid", n, neighbours=3, duration_s=5.0)))
    out = tmp_path / "run"
    args = ["-m", "formflight", "up", str(scen_file), "--out", str(out), "--no-progress", *flags]
    for o in _SHORT:
        args += ["--set", o]
    p = children.start(args, log=tmp_path / "up.log")
    rc = p.wait(timeout=timeout_s)
    assert rc == 0, (tmp_path / "up.log").read_text()[-6000:]
    scen = load_scenario(scen_file, _SHORT)
    return scen, load_run(out), json.loads((out / "summary.json").read_text())


def _check_fleet(scen, run, summ, shape_bound_m: float) -> dict[str, float]:
    n = len(scen.robot)
    assert summ["complete"] and not summ["collisions"], summ.get("reason")
    assert not any(summ["silent_ticks"].values()), summ["silent_ticks"]  # every agent answered every tick
    ends = [e for e in run.events if e["kind"] == "agent_end"]
    assert len(ends) == n and all(e["details"]["ticks"] == int(scen.duration_ns // 10_000_000) + 1 for e in ends)
    assert all(summ["robots"][str(r.id)]["ticks_share"] == 1.0 for r in scen.robot)  # lockstep: every tick
    rec = next(e["details"] for e in run.events if e["kind"] == "recorder_end")
    assert rec["dropped_total"] == 0 and rec["queue_peak_items"] > 0
    assert 0 < rec["cpu_s"] < rec["wall_s"] * os.cpu_count()  # its CPU, every thread (figures: bench scale)
    # Plans go out in the radio's slots only, each slot closed by the robot's plan or done marker (docs/wire.md); no
    # follower's busiest second exceeds the paper's 57.6 kbps radio (54.3 measured at N = 16), nor the leader's
    # mean over the track (56.2); the leader's busiest second on this fast 5 s course is over it (74.3 kbps:
    # 0.93 kB windows of a short course at 10 Hz; leader.radio_kbps = 57.6 keeps it within, at a cost under loss:
    # docs/decisions.md).
    slot = scen.plan_slot_ns
    slots = scen.duration_ns // slot + 1
    for r in scen.robot:
        sent = np.asarray(run.plan_bytes_t[r.id], dtype=np.int64)
        assert sent.size and not np.any(sent % slot), (r.id, sorted(set((sent % slot).tolist())))
        # every slot closed once: by the robot's plan of the slot, or its done marker when it sends none
        per_key = summ["messages_per_key"]
        closed = per_key.get(f"formflight/{scen.fleet.name}/done/{r.id}", 0) + sent.size
        assert closed == slots and per_key[f"formflight/{scen.fleet.name}/plan/{r.id}"] == sent.size, (r.id, closed)
        radio = summ["robots"][str(r.id)]
        if r.role == "follower":
            assert radio["radio_kbps_peak_1s"] <= 57.6, (r.id, radio)
        else:
            assert radio["radio_kbps_track"] <= 57.6 and radio["radio_kbps_peak_1s"] < 80.0, (r.id, radio)
    # Every follower holds its place against the robots it hears, in the track window less its first 1.5 s.
    worst, fewest = _edge_shape_rms(run, scen)
    assert fewest > 50
    w = max(worst, key=worst.get)
    figures = {"shape_rms_max_cm": worst[w] * 100, "startup_s": summ["startup_s"],
               "rss_per_agent_mb": summ["rss_per_agent_mb"]["median"], "rtf": summ["real_time_factor"],
               "world_us_per_vehicle_step": summ["world"]["step_us_per_vehicle"],
               "radio_kbps_peak_1s_max": {role: max(summ["robots"][str(r.id)]["radio_kbps_peak_1s"] for r in scen.robot
                                                    if r.role == role) for role in ("leader", "follower")}}
    print(f"{n} robots: shape error RMS worst {worst[w] * 100:.2f} cm (pair {w}); {figures}", file=sys.stderr)
    assert worst[w] < shape_bound_m, (w, worst[w])
    # The launcher saw every process ready and measured it; in lockstep the agents run at the world's priority.
    procs = summ["processes"]
    assert all(procs[f"agent{r.id}"]["startup_s"] is not None and procs[f"agent{r.id}"]["rss_peak_mb"] > 10
               for r in scen.robot)
    assert {procs[f"agent{r.id}"]["nice"] for r in scen.robot} == {procs["world"]["nice"]}
    # More processes than CPUs in lockstep: each ran on one CPU (as the kernel had it), spread by expected
    # load (the world overlaps the agents: its CPU carries fewer of them), level within one agent.
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) > 1:
        assert summ["cpu_pinning"] == cpus and summ["cpu_placement"] == "by load"
        assert all(len(p["cpus"]) == 1 for p in procs.values()), procs
        load = [sum(expected_load(name, n) for name, p in procs.items() if p["cpus"] == [c])
                for c in cpus]
        assert max(load) - min(load) <= 1.0, load
        world_cpu = procs["world"]["cpus"]
        agents_by_cpu = [sum(p["cpus"] == [c] for name, p in procs.items() if name.startswith("agent")) for c in cpus]
        assert agents_by_cpu[cpus.index(world_cpu[0])] < max(agents_by_cpu), agents_by_cpu
    return figures


def _edge_shape_rms(run, scen) -> tuple[dict[str, float], int]:
    """Each graph edge's shape error RMS (m, "j-i") in the track window less its first 1.5 s, and the fewest
    samples any edge had."""
    t0, t1 = int((scen.leader.start_s + 1.5) * _NS), int(scen.track_end_s * _NS)
    shape = formation_shape(scen)
    rms, fewest = {}, None
    for i, js in scen.formation.graph.items():
        for j in js:
            _, e, _ = pair_shape_error(run, shape, int(i), int(j), t0, t1)
            fewest = len(e) if fewest is None else min(fewest, len(e))
            rms[f"{j}-{i}"] = float(np.sqrt(np.mean(e**2)))
    return rms, fewest or 0


def _check_handshake(out: Path, run, sources: list[str]) -> None:
    """Each process closed its session only once the recorder had all its events (the shutdown handshake):
    its log's count is the number of its events in the file, and none waited in vain."""
    for src in sources:
        log = (out / "logs" / f"{src.replace('/', '')}.log").read_text()
        said = re.findall(r"the recorder has all (\d+) events", log)
        in_file = sum(1 for e in run.events if e["source"] == src)
        assert said == [str(in_file)] and "the record may miss" not in log, (src, said, in_file)


@pytest.mark.timeout(180)
def test_sixteen_robots_fly_a_grid_to_the_end(children, tmp_path):
    scen, run, summ = _fly(children, tmp_path, 16, 150, "--log-level", "WARNING")
    assert summ["topology"] == "peers"  # auto: below STAR_FROM_ROBOTS the mesh
    # Measured (lockstep, lab plant): worst graph edge RMS 1.55 cm (pair 11-16); bound 1.5x.
    _check_fleet(scen, run, summ, shape_bound_m=0.023)


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_sixty_four_robots_fly_a_grid_to_the_end(children, tmp_path):
    scen, run, summ = _fly(children, tmp_path, 64, 1400, "--log-level", "WARNING")
    assert summ["topology"] == "router"  # auto: a star from STAR_FROM_ROBOTS robots
    # Measured (lockstep, lab plant): worst graph edge RMS 2.58 cm (pair 39-48); bound 1.5x. ~4 min on 2 cores.
    _check_fleet(scen, run, summ, shape_bound_m=0.039)


@pytest.mark.timeout(120)
def test_four_robots_fly_a_grid_through_one_plain_router(children, tmp_path):
    """``formflight up --router``: every process a client of one plain router on loopback (the star that
    costs less than the peer mesh at 64 robots, docs/performance.md); the same flight, the router's CPU in
    the summary, and every process's end events confirmed in the record before it closed."""
    scen, run, summ = _fly(children, tmp_path, 4, 100, "--router")
    # Measured (lockstep, lab plant): worst graph edge RMS 0.798 cm (pair 1-4), to the last digit the peer
    # mesh's (a lockstep flight does not depend on the transport's topology); bound 1.5x.
    _check_fleet(scen, run, summ, shape_bound_m=0.012)
    assert summ["topology"] == "router"
    assert 0 < summ["processes"]["router"]["cpu_s"] < summ["wall_time_s"] * os.cpu_count()
    assert "router listening on tcp/127.0.0.1" in (tmp_path / "run" / "logs" / "router.log").read_text()
    _check_handshake(tmp_path / "run", run, ["world", *(f"agent/{r.id}" for r in scen.robot)])


@pytest.mark.timeout(180)
def test_four_robots_in_realtime_the_world_keeps_the_wall_clock(children, tmp_path):
    """Realtime on a loaded host: 4 robots want ~1.1 of this VM's 2 cores (more at its slower hours). The
    launcher runs the agents at niceness 19 (their sessions' autogroups too), so the world — the fleet's wall
    clock — is never starved: it stays within the world_late threshold (0.1 s) of the wall clock, fewer than
    10 % of its ticks begin late, and no agent refuses its clock. At the agents' niceness 0 the same run put the
    world 140 and 146 ms behind (240 and 487 of 750 ticks late, `world_late` events; docs/performance.md,
    stop 26). The fleet fits the host with room: its agents act on 92-100 % of the ticks and the formation
    holds. (6 robots, 1.4 cores, were flown here until a slower hour starved their agents to 44-57 % of the
    ticks and they collided: the launcher now warns above 60 % of the host, REALTIME_LOAD_LIMIT.)"""
    scen, run, summ = _fly(children, tmp_path, 4, 150, "--realtime", "--log-level", "WARNING")
    assert summ["complete"] and not summ["collisions"], summ.get("reason")
    procs = summ["processes"]
    agents = [procs[f"agent{r.id}"] for r in scen.robot]
    assert all(a["nice"] == 19 and a["autogroup_nice"] in (19, None) for a in agents), agents
    assert procs["world"]["nice"] < 19 and procs["recorder"]["nice"] < 19
    world = summ["world"]
    # Measured (17 runs): at most 0.2-25.5 ms behind, 0-3 of 750 ticks begun more than a tick late; at niceness 0
    # 140-146 ms and 240-487. Bounds: the world_late threshold (0.1 s: no event), 10 % of the ticks.
    lag = {k: world[k] for k in ("lag_max_ms", "late_ticks")}
    assert lag["lag_max_ms"] < LATE_FIRST_S * 1e3 and lag["late_ticks"] <= 75, lag
    assert not any(e["kind"] == "world_late" for e in run.events)
    clock = f"formflight/{scen.fleet.name}/clock"
    assert not any(clock in summ["robots"][str(r.id)]["dropped_messages"] for r in scen.robot)
    # The ticks each agent acted on (92-100 % measured), as the launcher foresaw and reported them: 1.1 cores
    # wanted, no warning on 2 CPUs or more; the share line, with its verdict below 80 %.
    shares = [summ["robots"][str(r.id)]["ticks_share"] for r in scen.robot]
    assert all(0.0 < x <= 1.0 for x in shares), shares
    # ... and judged per second as they flew (agent.tick_share): a ticks_missed event for each starved episode
    # (tests/test_hostile.py freezes an agent to see one), every whole second of the run judged.
    for r in scen.robot:
        end = next(e["details"] for e in run.events if e["kind"] == "agent_end" and e["source"] == f"agent/{r.id}")
        said = [e["kind"] for e in run.events if e["source"] == f"agent/{r.id}" and e["kind"].startswith("ticks_")]
        assert end["share_windows"] == scen.duration_ns // scen.tick_ns // 100, end
        missed = said.count("ticks_missed")
        assert (missed == 0) == (end["starved_windows"] == 0) and missed <= end["starved_windows"], (said, end)
    cpus = len(os.sched_getaffinity(0))
    assert summ["realtime_load"] == {"expected_cores": pytest.approx(1.10, abs=0.01), "cpus": cpus}
    log = (tmp_path / "up.log").read_text()
    assert ("miss ticks" in log) == (summ["realtime_load"]["expected_cores"] > REALTIME_LOAD_LIMIT * cpus)
    line = re.search(r"agents acted on (\d+)%-(\d+)% of the run's ticks(: the host could not carry them)?", log)
    assert line and abs(int(line[1]) - min(shares) * 100) <= 1 and bool(line[3]) == (min(shares) < 0.8), log[-2000:]
    worst = max(_edge_shape_rms(run, scen)[0].values())
    print(f"4 robots in realtime: world lag max {world['lag_max_ms']:.1f} ms ({world['late_ticks']} late), agents "
          f"acted on {min(shares):.0%}-{max(shares):.0%} of the ticks, shape error RMS worst {worst * 100:.2f} cm",
          file=sys.stderr)
    assert worst < SHAPE_RT_BOUND_M, worst


def test_the_progress_line_names_who_is_not_ready():
    from formflight.tools.launch import _names

    waiting = [f"agent{i}" for i in range(2, 66)] + ["netem"]
    line = _names(waiting)
    assert line.startswith("agent2, agent3, ") and line.endswith(" more)") and len(line) <= 75
    shown = line.split(" (+")[0].split(", ")
    assert int(line.rsplit("+", 1)[1].split()[0]) == len(waiting) - len(shown)  # the count of those left out
    assert _names(["world", "recorder"]) == "world, recorder"


def _leader_sends(toml: str, overrides: list[str]) -> tuple[np.ndarray, np.ndarray, object]:
    """The leader's core flown along its own reference (no plant): when each plan went out and its bytes as
    the agent sends it (Plan.from_polynomial, a session id)."""
    import tempfile

    from formflight.agent.core import AgentCore, StateEstimate
    from formflight.wire.messages import Plan

    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "s.toml"
        f.write_text(toml)
        s = load_scenario(f, overrides)
    core, tick = AgentCore(s, 1), s.tick_ns
    r = s.robot[0]
    est = StateEstimate(0, np.array(r.start[:3], float), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    t_sent, nbytes = [], []
    for k in range(s.duration_ns // tick + 1):
        t = k * tick
        out = core.tick(t, est)
        if out.plan is not None:
            t_sent.append(t)
            nbytes.append(len(Plan.from_polynomial(1, core.plan_seq, t, "leader", out.plan, session=2**63 + 5)
                              .to_bytes()))
        dd = core.fsm.reference.derivatives(t + tick, 1)
        est = StateEstimate(t + tick, dd[0, :3].copy(), dd[1, :3].copy(), np.array([1.0, 0, 0, 0]), np.zeros(3))
    return np.asarray(t_sent, dtype=np.int64), np.asarray(nbytes), s


def _busiest_kbps(t: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """The busiest calendar second (summary.json's radio_kbps_peak_1s) and the busiest sliding second (kbps)."""
    sec = t // _NS
    return (max(b[sec == k].sum() for k in np.unique(sec)) * 8e-3,
            max(b[(t > x - _NS) & (t <= x)].sum() for x in t) * 8e-3)


def test_the_leaders_resends_keep_to_the_radio():
    """leader.radio_kbps (off by default): a re-send that would put more than a second's worth of the radio on it
    in the last second waits for a later slot. On the 5 s course of the 16-robot test the leader's 3 s windows
    are up to 0.93 kB: 74.3 kbps in its busiest second without the budget; the paper's 10 s and 9 s courses (the
    network and speed studies) and the default 16 s one are not touched by it."""
    fast = scenario_toml(ScenarioSpec("grid", 16, neighbours=3, duration_s=5.0))
    t, b, s = _leader_sends(fast, [*_SHORT, "leader.radio_kbps=57.6"])
    calendar, sliding = _busiest_kbps(t, b)
    # Measured 50.7 (calendar) and 55.2 (sliding) kbps; the bound is the radio.
    assert b.max() > 900 and calendar <= 57.6 and sliding <= 57.6, (calendar, sliding)
    t0, b0, s0 = _leader_sends(fast, _SHORT)
    assert s0.leader.radio_kbps is None and _busiest_kbps(t0, b0)[0] > 70.0  # what the budget holds back (74.3)
    base = (Path(__file__).parent.parent / "deploy" / "scenarios" / "formation.toml").read_text()
    for course in (["leader.duration_s=10.0"], ["leader.duration_s=9.0"], []):
        t, b, _ = _leader_sends(base, [*course, "leader.radio_kbps=57.6"])
        t0, b0, _ = _leader_sends(base, course)
        assert np.array_equal(t, t0) and np.array_equal(b, b0), course


def test_auto_topology_is_a_star_from_star_from_robots():
    from formflight.tools.launch import STAR_FROM_ROBOTS, LaunchConfig, topology_of

    cfg = LaunchConfig(scenario_path=Path("x.toml"), out_dir=Path("out"))
    assert [topology_of(cfg, n) for n in (1, 16, STAR_FROM_ROBOTS - 1, STAR_FROM_ROBOTS, 64)] == [
        "peers", "peers", "peers", "router", "router"]
    assert topology_of(LaunchConfig(Path("x"), Path("o"), topology="peers"), 64) == "peers"
    assert topology_of(LaunchConfig(Path("x"), Path("o"), topology="router"), 1) == "router"
    assert topology_of(LaunchConfig(Path("x"), Path("o"), secure=True, topology="peers"), 4) == "secure router"
    with pytest.raises(ValueError, match="topology: must be one of"):
        topology_of(LaunchConfig(Path("x"), Path("o"), topology="mesh"), 4)
