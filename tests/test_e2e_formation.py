"""End to end, real processes, lockstep: the four fly `formation.toml`.

Every figure is read back from the run's MCAP: shape error from truth, weights from the followers'
``status/<i>``, events from ``event/*``.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from formflight.tools.metrics import formation_shape, pair_shape_error
from formflight.tools.rundata import load_run
from formflight.wire.scenario import load_scenario
from tests.conftest import SCENARIOS

_NS = 1_000_000_000


def _fly(children, tmp_path, name, overrides=(), scenario="formation.toml", up_args=()):
    out = tmp_path / name
    args = ["-m", "formflight", "up", str(SCENARIOS / scenario), "--out", str(out), "--no-progress", *up_args]
    for o in overrides:
        args += ["--set", o]
    p = children.start(args, log=tmp_path / f"{name}.log")
    rc = p.wait(timeout=500)
    assert rc == 0, (tmp_path / f"{name}.log").read_text()[-6000:]
    return load_scenario(SCENARIOS / scenario, list(overrides)), load_run(out)


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(600)
def test_formation_holds_and_survives_a_killed_follower(children, tmp_path):
    t_kill_s = 11.0
    scen, run = _fly(children, tmp_path, "kill", ["failure=[{robot = 4, t_s = 11.0, kind = \"crash\"}]"])
    t0 = int((scen.leader.start_s + 2.0) * _NS)
    t1 = int(scen.track_end_s * _NS)
    t_kill = int(t_kill_s * _NS)
    rms = {}
    for i, j in [(1, 2), (1, 3), (2, 3), (1, 4), (2, 4), (3, 4)]:
        end = t1 if 4 not in (i, j) else t_kill
        _, e, _ = pair_shape_error(run, formation_shape(scen), i, j, t0, end)
        rms[(i, j)] = float(np.sqrt(np.mean(e**2)))
        assert len(e) > 100
    print("shape error RMS (cm):", {k: round(v * 100, 2) for k, v in rms.items()}, file=sys.stderr)
    # 0.83 cm worst pair measured (lab plant); the kill lands at the launcher's wall-clock reaction, so a little more
    assert max(rms.values()) < 0.015, rms

    # The survivors gave robot 4 weight 0 within the failure timeout plus one replan (plus the
    # launcher's reaction: it kills when it sees the clock pass t_kill, and one status period).
    f = scen.formation
    limit = f.failure_timeout_s + 1.0 / f.replan_hz + 0.1 + 0.2
    lost = {}
    for i in (2, 3):
        st = sorted(run.status[i], key=lambda d: d["t_ns"])
        before = [d for d in st if t0 <= d["t_ns"] < t_kill]
        assert before and all(d["weights"].get("4", 0) > 0 for d in before)
        zero = next(d["t_ns"] for d in st if d["t_ns"] >= t_kill and d["weights"].get("4", 1) == 0)
        lost[i] = (zero - t_kill) / _NS
        assert 0 < lost[i] <= limit, (i, lost[i], limit)
        after = [d for d in st if zero <= d["t_ns"] <= t1]
        assert all(d["weights"].get("4", 0) == 0 for d in after)
        assert abs(sum(after[-1]["weights"].values()) - 1.0) < 1e-9
        ev = [e for e in run.events if e.get("source") == f"agent/{i}" and e["kind"] == "neighbour_lost"
              and e["details"]["neighbour"] == 4]
        assert ev and ev[0]["t_ns"] >= t_kill
    print("weight of robot 4 reached 0 after (s):", lost, file=sys.stderr)
    assert not [e for e in run.events if e.get("kind") == "collision"]


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(600)
def test_large_initial_shape_error_converges(children, tmp_path):
    err = "[0.5, -0.4, 0.3, 0.4]"
    scen, run = _fly(children, tmp_path, "converge", [f"robot[1].initial_error={err}", "leader.duration_s=8"])
    t_start = int(scen.leader.start_s * _NS)
    t, e, ey = pair_shape_error(run, formation_shape(scen), 1, 2, t_start, int(scen.track_end_s * _NS))
    assert e[0] > 0.6, "the run really started with a large shape error"
    early, late = e[t < t_start + _NS // 10], e[t > t_start + 4 * _NS]
    print(f"shape error 1-2: start {early.mean():.3f} m, after 4 s {late.max():.4f} m; yaw {ey[-1]:.4f}",
          file=sys.stderr)
    assert late.max() < 0.027 and ey[t > t_start + 4 * _NS].max() < 0.05  # 1.81 cm measured (lab plant)
    # decays, not just ends small: the error at 1 s is below the start
    mid = e[(t > t_start + _NS) & (t < t_start + _NS + _NS // 10)]
    assert mid.mean() < 0.8 * early.mean()


def _in_force_error(run, i, t0_ns, t1_ns):
    """‖truth − plan in force‖ while airborne (a landed vehicle rests 2.5 cm below the descent's end)."""
    t = run.truth_t[i]
    m = (t >= t0_ns) & (t <= t1_ns) & (run.truth_p[i][:, 2] > 0.07)
    return np.linalg.norm(run.truth_p[i][m] - run.plan_in_force(i, t[m])[:, :3], axis=1)


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(600)
def test_plan_topic_is_the_plan_in_force_in_every_phase(children, tmp_path):
    """plan/<i> carries what robot i flies in every phase: from takeoff to touchdown its truth stays
    near the latest plan it sent, and after the track every robot's last plan ends on the ground."""
    scen, run = _fly(children, tmp_path, "inforce", ["leader.duration_s=8"])
    sch = scen.schedule
    takeoff = int((sch.takeoff_at_s + 0.05) * _NS)
    after_track = int((scen.track_end_s + 0.05) * _NS)
    for i in scen.robot_ids:
        whole = _in_force_error(run, i, takeoff, scen.duration_ns)
        landing = _in_force_error(run, i, after_track, scen.duration_ns)
        last_plan = run.plans[i][-1][1]
        end_z = float(last_plan.evaluate(last_plan.t_end_ns)[2])
        print(f"robot {i}: truth vs plan in force p99 {np.percentile(whole, 99) * 100:.2f} cm whole flight, "
              f"max {landing.max() * 100:.2f} cm after the track; last plan ends at z = {end_z:.3f} m",
              file=sys.stderr)
        # Measured (lab plant): p99 6.45 cm over the flight, max 6.46 cm after the track — ground effect holds
        # each vehicle 8.5 cm up while its descent's plan is already at 2 cm, until the off at the end; before
        # the track's end the p99 is 4.8-5.8 cm (takeoff through ground effect). Before plan/<i> was the plan in
        # force in every phase: 95 cm.
        assert np.percentile(whole, 99) < 0.09 and landing.max() < 0.095, i
        assert end_z < 0.05, (i, end_z)
