"""End to end, real processes, lockstep, the lab plant (issue 13): formations that change shape in flight
without collisions, and a fleet that keeps clear of a silent robot drifting into it.

Three short flights (one per scenario; the assertions of each share its run), every figure read back
from the run's MCAP: distances between centres from truth, the shape error against the moving target
s(t) (tools.metrics), events from ``event/*``. Thresholds: the physical bound ``formation.min_separation_m``
for distances; about 1.5x what these runs measure for shape errors (docs/formation.md has the figures).
"""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from formflight.shell.transport import Endpoints
from formflight.tools import report
from formflight.tools.change import Change, publish_changes
from formflight.tools.metrics import (
    formation_shape,
    formation_target,
    min_pair_distances,
    moving_shape_error,
    pair_shape_error,
)
from formflight.tools.rundata import load_run
from formflight.wire.scenario import load_scenario
from tests.conftest import SCENARIOS, wait_for_file

_NS = 1_000_000_000
# Robots 2 and 3 side by side behind the leader, robot 4 behind them; the change swaps 2 and 3 and brings
# 4 up into their crossing (a straight blend would put 2 and 3 at (−1.2, 0) mid-transition, 4 on its way there).
_SHAPE = '{"2" = [-1.2, 0.75, 0.0, 0.0], "3" = [-1.2, -0.75, 0.0, 0.0], "4" = [-2.4, 0.0, 0.0, 0.0]}'
_SWAPPED = {"2": [-1.2, -0.75, 0.0, 0.0], "3": [-1.2, 0.75, 0.0, 0.0], "4": [-1.2, 0.0, 0.0, 0.0]}
_T_CHANGE_S, _TRANSITION_S = 4.0, 3.0
# A short course: take off, line up, a straight 1.5 m track in 6 s (the change happens on it), stop.
COURSE = ["world.preset=\"lab\"", "leader.keyframes=[[0.0, 0.0, 1.0, 0.0], [1.5, 0.0, 1.0, 0.0]]",
          "leader.duration_s=6.0", "leader.start_s=3.0", "schedule.takeoff_s=1.5", "schedule.goto_s=1.0",
          "fleet.duration_s=9.2"]
SWAP_BASE = [*COURSE, f"formation.shape={_SHAPE}", "robot[1].start=[-1.2, 0.75, 0.0, 0.0]",
             "robot[2].start=[-1.2, -0.75, 0.0, 0.0]", "robot[3].start=[-2.4, 0.0, 0.0, 0.0]"]


def _toml_shape(shape: dict) -> str:
    return "{" + ", ".join(f'"{k}" = {v}' for k, v in shape.items()) + "}"


SWAP_CHANGE = (f"formation.change=[{{t_s = {_T_CHANGE_S}, transition_s = {_TRANSITION_S}, "
               f"shape = {_toml_shape(_SWAPPED)}}}]")
# every pair within this of s(t) from transition_s + 1 s on (1.5x the 0.28 cm measured in the swap)
SHAPE_REACHED_M = 0.0042
# the same at rho = 0.4 (1.5x the 0.77 cm measured; over seeds 1-6 0.36-3.16 cm: a loss burst's worst pair)
SHAPE_REACHED_LOSSY_M = 0.0115


def _start(children, tmp_path, name, overrides):
    out = tmp_path / name
    args = ["-m", "formflight", "up", str(SCENARIOS / "formation.toml"), "--out", str(out), "--no-progress"]
    for o in overrides:
        args += ["--set", o]
    return out, children.start(args, log=tmp_path / f"{name}.log")


def _finish(tmp_path, name, out, proc, overrides):
    rc = proc.wait(timeout=400)
    assert rc == 0, (tmp_path / f"{name}.log").read_text()[-6000:]
    return load_scenario(SCENARIOS / "formation.toml", list(overrides)), load_run(out)


def _events(run, kind):
    return [e for e in run.events if e.get("kind") == kind]


def _check_change(scen, run, start_s, label, reached_m=SHAPE_REACHED_M):
    """No two centres ever closer than min_separation; the new shape within SHAPE_REACHED_M from
    transition_s + 1 s to the track's end; phase events from every agent; no contact; any infeasible
    replans recovered."""
    d = min_pair_distances(run)
    closest = min(d.values())
    print(f"{label}: closest centres (m)", {k: round(v, 3) for k, v in d.items()},
          f"min_separation {scen.min_separation_m:.3f}; infeasible replan runs: "
          f"{len(_events(run, 'separation_infeasible'))}", file=sys.stderr)
    assert closest >= scen.min_separation_m, d
    assert d[(2, 3)] < 1.0, "robots 2 and 3 really crossed near each other"
    t, e = moving_shape_error(run, scen, int((start_s + _TRANSITION_S + 1.0) * _NS), int(scen.track_end_s * _NS))
    print(f"{label}: worst pair error against s(t) from transition_s + 1 s: {e.max() * 100:.2f} cm", file=sys.stderr)
    assert len(t) > 50 and e.max() < reached_m
    for what, at in (("start", start_s), ("end", start_s + _TRANSITION_S)):
        marks = [ev for ev in _events(run, "formation_change") if ev["details"]["phase"] == what]
        assert {ev["source"] for ev in marks} == {"agent/1", "agent/2", "agent/3", "agent/4"}, marks
        assert all(abs(ev["t_ns"] / _NS - at) < 0.011 for ev in marks)
    assert not _events(run, "collision")
    _recovered(run)


def _recovered(run) -> None:
    """Every run of infeasible replans (braking along the previous plan) ended within 0.5 s."""
    for ev in _events(run, "separation_infeasible"):
        back = [e["t_ns"] for e in _events(run, "separation_recovered") if e["source"] == ev["source"]
                and e["t_ns"] > ev["t_ns"]]
        assert back and back[0] - ev["t_ns"] <= _NS // 2, ev


@pytest.mark.timeout(400)
def test_swap_sides_with_a_third_in_the_crossing(children, tmp_path):
    ov = [*SWAP_BASE, SWAP_CHANGE]
    out, proc = _start(children, tmp_path, "swap", ov)
    scen, run = _finish(tmp_path, "swap", out, proc, ov)
    _check_change(scen, run, _T_CHANGE_S, "swap")
    # summary.json measures against the moving target and has the closest approach; the report has the
    # formation-change section with its two figures and both claims holding
    summ = json.loads((out / "summary.json").read_text())
    assert summ["separation"]["closest_overall_m"] >= scen.min_separation_m
    t0 = int((scen.leader.start_s + 2.0) * _NS)
    _, e, _ = pair_shape_error(run, formation_target(scen, run), 2, 3, t0, int(scen.track_end_s * _NS))
    assert summ["shape_error"]["2-3"]["position_m"]["median"] == pytest.approx(float(np.median(e)))
    _, fixed, _ = pair_shape_error(run, formation_shape(scen), 2, 3, t0, int(scen.track_end_s * _NS))
    assert np.median(fixed) > 0.5 > np.median(e), "against the fixed shape the swap would be a 1.5 m error"
    rep = tmp_path / "report"
    assert report.main(report.ReportConfig(out, rep)) == 0
    md = (rep / "results.md").read_text()
    assert "## Formation changes and separation (swap)" in md
    assert (rep / "pair_distances_swap.png").stat().st_size > 10_000
    assert (rep / "shape_error_moving_swap.png").stat().st_size > 10_000
    claims = [line for line in md.splitlines() if line.startswith("| No two centres") or line.startswith("| New shape")]
    assert len(claims) == 2 and all(line.rstrip().endswith("| holds |") for line in claims), claims


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(400)
def test_run_time_change_under_loss(children, tmp_path):
    """ρ = 0.4 on every robot-to-robot link; the change comes at run time on formation/change (an operator),
    after one that cannot be held, which every agent refuses naming the pair."""
    ov = [*SWAP_BASE, "netem.success_prob=0.4", "netem.delay_ms=10.0", "netem.jitter_ms=5.0"]
    out, proc = _start(children, tmp_path, "rho04", ov)
    ep = Endpoints(connect=(wait_for_file(out / "endpoint", 60, proc),), mode="client")
    bad = dict(_SWAPPED, **{"3": _SWAPPED["2"]})  # robots 2 and 3 asked for the same point
    # The two back to back from one session: one after the other, the second arrived 0.12 s short of its 0.5 s lead
    # on a host that ran this fleet at RTF ~3 (two sessions' start-ups and routes, 2.9 s of fleet time).
    publish_changes(ep, "formation", [Change(_T_CHANGE_S, _TRANSITION_S, bad), Change(_T_CHANGE_S, _TRANSITION_S,
                                                                                     _SWAPPED)], after_s=1.0)
    scen, run = _finish(tmp_path, "rho04", out, proc, ov)
    refused = _events(run, "formation_change_refused")
    assert {ev["source"] for ev in refused} == {"agent/1", "agent/2", "agent/3", "agent/4"}
    assert all("robots 2 and 3 are asked for the same point" in ev["details"]["reason"] for ev in refused)
    accepted = _events(run, "formation_change_accepted")
    assert {ev["source"] for ev in accepted} == {"agent/1", "agent/2", "agent/3", "agent/4"}
    delivered = [lk for ev in _events(run, "netem_end") for lk in ev["details"]["links"]]
    ratio = sum(lk["delivered"] for lk in delivered) / sum(lk["sent"] for lk in delivered)
    assert 0.3 < ratio < 0.5, ratio
    _check_change(scen, run, _T_CHANGE_S, "rho 0.4", SHAPE_REACHED_LOSSY_M)


@pytest.mark.timeout(400)
def test_silent_robot_drifting_into_the_formation(children, tmp_path):
    """Robot 4 falls silent behind the formation and heads for a park point on the leader's path, through
    the 1.2 m gap between robots 2 and 3 (too narrow for it): it replans around their plans and presses
    into the gap, they keep clear of it where the mocap sees it (docs/formation.md), nobody touches.
    Measured: 2-4 0.674 m, 3-4 0.667 m, and 0.635 m from the leader (which keeps clear of dead robots only)."""
    t_f = 4.0
    ov = [*COURSE, f"failure=[{{robot = 4, t_s = {t_f}, kind = \"silent\", park = [1.2, 0.0, 1.0]}}]"]
    out, proc = _start(children, tmp_path, "drift", ov)
    scen, run = _finish(tmp_path, "drift", out, proc, ov)
    assert not [t for t, _ in run.plans[4] if t >= t_f * _NS], "a silent robot transmits nothing"
    d = min_pair_distances(run)
    print("drift: closest centres (m)", {k: round(v, 3) for k, v in d.items()}, file=sys.stderr)
    assert min(d.values()) >= scen.min_separation_m, d
    assert not _events(run, "collision")
    # robot 4 really came into the formation: closer to the leader than its slot was (1.4 m), up against 2 and 3
    t4, p4 = run.truth_t[4], run.truth_p[4]
    lead = run.truth_p[1][np.isin(run.truth_t[1], t4)]
    late = t4 >= (t_f + 1.0) * _NS
    print(f"drift: robot 4 came within {np.linalg.norm(p4[late] - lead[late], axis=1).min():.2f} m of the leader",
          file=sys.stderr)
    assert np.linalg.norm(p4[late] - lead[late], axis=1).min() < 1.0 and max(d[(2, 4)], d[(3, 4)]) < 0.75


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(400)
def test_a_crashed_robots_vehicle_is_kept_clear_of_down_to_the_ground(children, tmp_path):
    """Robot 2's process is killed in a turn (the chaos test's seed 1, in lockstep): its firmware failsafe
    levels the vehicle, which coasts 0.3-0.5 m toward robot 4's slot as it descends, and lands there. The
    followers keep clear of where that failsafe flies it (a column down to the ground, never forgotten) and
    land clear of the wreck; the leader turns off its course around it (the followers follow) and back: no
    robot's centre comes within min_separation of it, through the landing. Measured over three runs: the
    leader 0.70-0.71 m, robot 3 0.69-0.70 m, robot 4 0.71-0.73 m (the kill lands at the launcher's wall-clock
    reaction, so a few cm vary); without the prediction robot 4 hit it, without the leader's avoidance the
    leader passed at 0.50 m. Should a replan find no separated plan, it recovers."""
    t_kill = 9.8
    ov = ["leader.duration_s=8", f"failure=[{{robot = 2, t_s = {t_kill}, kind = \"crash\"}}]"]
    out, proc = _start(children, tmp_path, "crash", ov)
    scen, run = _finish(tmp_path, "crash", out, proc, ov)
    assert not _events(run, "collision")
    t2, p2 = run.truth_t[2], run.truth_p[2]
    closest = {}
    for j in (1, 3, 4):
        m = np.isin(run.truth_t[j], t2) & (run.truth_t[j] >= t_kill * _NS)
        tj = run.truth_t[j][m]
        closest[j] = float(np.linalg.norm(run.truth_p[j][m] - p2[np.isin(t2, tj)], axis=1).min())
    print("crash: closest approach to robot 2's vehicle after the kill (m)",
          {k: round(v, 3) for k, v in closest.items()},
          file=sys.stderr)
    assert min(closest.values()) >= scen.min_separation_m, closest
    assert [e["details"]["robots"] for e in _events(run, "separation_leader") if e["details"]["avoiding"]] == [[2]]
    assert p2[-1, 2] < 0.06 and np.linalg.norm(p2[-1, :2] - p2[np.searchsorted(t2, t_kill * _NS), :2]) > 0.2, \
        "it came down, away from where it died"
    d = min_pair_distances(run)
    assert min(v for k, v in d.items() if 2 not in k) >= scen.min_separation_m, d
    by = lambda kind: sorted(e["source"] for e in _events(run, kind))  # noqa: E731
    assert by("separation_infeasible") == by("separation_recovered"), "every infeasible run recovered"
