"""More end-to-end runs through real processes: determinism, the virtual leader, a silent failure."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from formflight.tools.mcaplog import iter_messages
from tests.test_e2e_formation import _fly

_NS = 1_000_000_000


@pytest.mark.timeout(300)
def test_lockstep_runs_with_the_same_seed_are_identical(children, tmp_path):
    """The same seed, the same bytes — whichever CPUs the processes ran on, and whether the world steps ahead
    of the commands or not: the formation (followers' QPs, the lab plant) once pinned one process per CPU with
    the world's physics overlapping the agents' tick (fleet.lockstep_overlap, 8 of 10 steps before the
    commands) and once left to the scheduler without (the launcher gives every process one linear-algebra
    thread: shell.runtime.MATH_THREADS_ENV)."""
    o = ["leader.duration_s=3", "fleet.seed=7"]
    runs = [_fly(children, tmp_path, f"det_{pin}", o + [f"fleet.lockstep_overlap={overlap}"],
                 up_args=("--pin-cpus", pin)) for pin, overlap in (("on", "true"), ("off", "false"))]
    ends = [next(e["details"] for e in run.events if e["kind"] == "run_end") for _, run in runs]
    assert [d["steps_ahead"] for d in ends] == [8, 0]  # the lab's command radio: 7.8 ms at least
    # Every tick announced before the physics got there but the first two (no sample through the state path
    # yet: 10 ms + U[0, 5] ms); none without the overlap.
    ticks = ends[0]["steps"] // 10
    assert ticks - 3 <= ends[0]["announced_ticks"] < ticks and ends[1]["announced_ticks"] == 0
    streams = []
    for _, run in runs:
        msgs = [(topic, t, payload) for topic, t, payload in iter_messages(run.path)
                if topic.rsplit("/", 2)[-2] in ("truth", "state", "cmd", "plan")]
        streams.append(sorted(msgs))
    assert len(streams[0]) > 10000
    assert streams[0] == streams[1]
    other = _fly(children, tmp_path, "det_other_seed", ["leader.duration_s=3", "fleet.seed=8"], scenario="single.toml")
    state = [p for topic, _, p in sorted(iter_messages(other[1].path, topic_glob="**/state/1"))]
    assert state != [p for topic, _, p in streams[0] if topic.endswith("/state/1")], "the seed must matter"


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(400)
def test_virtual_leader_leads_three_followers(children, tmp_path):
    scen, run = _fly(children, tmp_path, "virtual", ["robot[0].role=\"virtual-leader\"", "leader.duration_s=10"])
    assert 1 not in run.truth_t, "a virtual leader has no vehicle"
    t0, t1 = int((scen.leader.start_s + 2) * _NS), int(scen.track_end_s * _NS)
    for i in (2, 3, 4):
        t = run.truth_t[i]
        m = (t >= t0) & (t <= t1)
        want = run.planned_derivative(1, t[m], 0)[:, :3] + scen.shape_vector(i)[:3]  # its plan in force
        err = np.linalg.norm(run.truth_p[i][m] - want, axis=1)
        print(f"robot {i} vs virtual leader + s_1{i}: RMS {np.sqrt(np.mean(err**2)) * 100:.2f} cm", file=sys.stderr)
        assert np.sqrt(np.mean(err**2)) < 0.0105  # 0.57-0.69 cm measured (lab plant)


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(400)
def test_silent_robot_parks_and_the_others_drop_it(children, tmp_path):
    t_f = 8.0
    scen, run = _fly(children, tmp_path, "silent", [f"failure=[{{robot = 2, t_s = {t_f}, kind = \"silent\"}}]",
                                                     "leader.duration_s=8"])
    sent_after = [t for t, _ in run.plans[2] if t >= t_f * _NS]
    assert not sent_after, "a silent robot transmits nothing"
    timeout = scen.formation.failure_timeout_s
    for i in (3, 4):
        st = sorted(run.status[i], key=lambda d: d["t_ns"])
        zero = next(d["t_ns"] for d in st if d["t_ns"] >= t_f * _NS and d["weights"].get("2", 1) == 0)
        assert (zero - t_f * _NS) / _NS <= timeout + 0.05 + 0.1
    # robot 2 flew to its parking point, out of the formation, and kept clear of everyone: it holds the
    # point unless a robot of the formation comes within reach (then its replanned hover gives way,
    # docs/formation.md), and never comes closer than min_separation
    ev = next(e for e in run.events if e.get("source") == "agent/2" and e["kind"] == "failure")
    park = np.asarray(ev["details"]["park"])
    t = run.truth_t[2]
    others = np.stack([run.truth_p[j][np.isin(run.truth_t[j], t)] for j in (1, 3, 4)])  # (3, n, 3)
    off_park = np.linalg.norm(run.truth_p[2] - park, axis=1)[(t >= (t_f + 3) * _NS) & (t <= scen.track_end_s * _NS)]
    print(f"parked robot off its park point: min {off_park.min():.3f} m, max {off_park.max():.3f} m, "
          f"at the track's end {off_park[-1]:.3f} m", file=sys.stderr)
    assert off_park.min() < 0.05 and off_park.max() < 0.3 and off_park[-1] < 0.05  # 3.2, 21.6, 3.5 cm measured
    after = t >= t_f * _NS
    gaps = np.linalg.norm(others[:, after] - run.truth_p[2][after][None], axis=2).min(axis=1)
    print("closest approach of the parked robot (m):", [round(float(g), 2) for g in gaps], file=sys.stderr)
    assert gaps.min() >= scen.min_separation_m
    assert not [e for e in run.events if e.get("kind") == "collision"]


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(300)
def test_rotor_mode_runs_eq2_in_the_agent(children, tmp_path):
    from formflight.tools.mcaplog import load_msgpack
    from formflight.tools.metrics import tracking_error

    # The lab plant without its radio and state path: an attitude loop closed over ~25 ms of links at
    # 100 Hz does not fly (36 cm median in process) — which is why the paper's vehicles ran eq. (2) on board.
    scen, run = _fly(children, tmp_path, "rotor", ["control.mode=\"rotor\"", "leader.duration_s=8",
                                                   "world.vehicle_links=false"], scenario="single.toml")
    modes = {d["mode"] for _, _, d in load_msgpack(run.path, "*/*/cmd/1")}
    assert "rotor" in modes and "attitude" not in modes
    _, err = tracking_error(run, 1, int(scen.leader.start_s * _NS), int(scen.track_end_s * _NS))
    print(f"rotor mode: median {np.median(err) * 100:.2f} cm, p95 {np.percentile(err, 95) * 100:.2f} cm",
          file=sys.stderr)
    assert np.median(err) < 0.023  # 1.54 cm measured (p95 3.0 cm): eq. (2) at 100 Hz on 5 ms old mocap


def test_a_virtual_leaders_core_broadcasts_the_course_without_a_vehicle():
    """The virtual leader's core (what test_virtual_leader_leads_three_followers flies through the processes,
    in the extended suite): no vehicle, no command, and the plans it broadcasts fly the paper's course from
    start_s, through every keyframe."""
    from formflight.agent.core import AgentCore
    from formflight.wire.scenario import load_scenario
    from tests.conftest import SCENARIOS

    s = load_scenario(SCENARIOS / "formation.toml", ['robot[0].role="virtual-leader"', "leader.duration_s=10"])
    core = AgentCore(s, 1)
    assert not core.has_vehicle and core.is_leader
    plans = []
    for k in range(int((s.leader.start_s + s.leader.duration_s) * 100) + 1):
        out = core.tick(k * s.tick_ns, None)
        assert out.mode == "off"
        if out.plan is not None:
            plans.append(out.plan)
    assert len(plans) >= s.leader.duration_s * 2  # re-sent through the track
    # Every keyframe of the course is passed through (within 1 cm of a 10 ms sampling of the plans in force: at
    # ~1 m/s a sample lies within 5 mm), the track begins on the first at start_s and ends on the last.
    t = np.arange(int(s.leader.start_s * 100), int((s.leader.start_s + s.leader.duration_s) * 100) + 1) * s.tick_ns
    p = np.array([next(q for q in reversed(plans) if q.t0_ns <= tk <= q.t_end_ns).evaluate(int(tk))[:3] for tk in t])
    for want in np.asarray(s.leader.keyframes, float):
        assert np.min(np.linalg.norm(p - want[:3], axis=1)) < 0.01, want
    assert np.allclose(p[0], s.leader.keyframes[0][:3], atol=1e-6)
    assert np.allclose(p[-1], s.leader.keyframes[-1][:3], atol=1e-6)
