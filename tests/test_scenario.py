"""The scenario loader: validated on load, every refusal names the key; overrides; refusal before start."""

from __future__ import annotations

import subprocess
import sys

import pytest

from formflight.wire.scenario import ScenarioError, apply_overrides, load_scenario, parse_override
from tests.conftest import ROOT, SCENARIOS


def test_shipped_scenarios_load():
    s = load_scenario(SCENARIOS / "single.toml")
    assert s.robot_ids == [1] and s.leader_id == 1 and len(s.leader.keyframes) == 8
    f = load_scenario(SCENARIOS / "formation.toml")
    assert f.robot_ids == [1, 2, 3, 4] and f.formation is not None
    assert f.duration_s == f.leader.start_s + f.leader.duration_s + f.schedule.hover_s + f.schedule.land_s + 0.5


def test_course_polyline_is_five_metres():
    import numpy as np

    kf = np.asarray(load_scenario(SCENARIOS / "single.toml").leader.keyframes)
    assert abs(np.linalg.norm(np.diff(kf[:, :3], axis=0), axis=1).sum() - 5.0) < 1e-4


@pytest.mark.parametrize(
    "override, path",
    [
        ("leader.bogus=1", "leader.bogus: unknown key"),
        ("bogus.x=1", "bogus: unknown section"),
        ("leader.duration_s=-1", "leader.duration_s: must be > 0"),
        ("leader.duration_s=\"ten\"", "leader.duration_s: must be a number"),
        ("robot[0].start=[0,0,1]", "robot[0].start: must have 4 elements"),
        ("robot[0].role=\"boss\"", "robot[0].role: must be one of"),
        ("fleet.clock=\"sometimes\"", "fleet.clock"),
        ("vehicle.thrust_max_n=0.5", "vehicle.thrust_max_n: 4 × 0.5 N cannot lift"),
        ("leader.keyframes=[[0,0,1,0]]", "leader.keyframes: needs at least 2"),
        ("leader.keyframes=[[0,0,1,0],[1,0,0.0,0]]", "leader.keyframes[1]: z = 0.0 m is below 0.1 m"),
        ("leader.start_s=1.0", "leader.start_s: 1.0 s is before the fleet is at its start points"),
        ("world.mocap_hz=300", "world.mocap_hz: must divide"),
        ("robot[0].vehicle.mass_kg=-1", "robot[0].vehicle.mass_kg: must be > 0"),
        ("failure=[{robot = 9, t_s = 1.0}]", "failure[0].robot: no robot with id 9"),
        ("failure=[{robot = 1, t_s = 1.0, kind = \"explode\"}]", "failure[0].kind"),
        # the probes: 0.001 Hz ran zero ticks and printed "RTF 42227"; 10 000 keyframes died allocating
        ("control.rate_hz=0.001", "control.rate_hz: a command every 1000 s never beats the firmware's command "
                                  "timeout"),
        ("control.rate_hz=3", "control.rate_hz: must divide the 1 kHz"),
        ("control.rate_hz=2000", "control.rate_hz: must divide the 1 kHz"),
        ("control.rate_hz=2", "control.rate_hz: a command every 0.5 s never beats"),
        ("leader.keyframes=" + str([[0, 0, 1, 0]] * 10_000), "leader.keyframes: 10000 keyframes, at most 1025"),
        ("guard.plan_jump_m=0", "guard.plan_jump_m: must be > 0"),
        ("guard.distrust_after=0", "guard.distrust_after: must be >= 1"),
        ("guard.bogus=1", "guard.bogus: unknown key"),
    ],
)
def test_bad_values_refused_with_their_path(override, path):
    with pytest.raises(ScenarioError) as ei:
        load_scenario(SCENARIOS / "single.toml", [override])
    assert path in str(ei.value)


@pytest.mark.parametrize(
    "override, path",
    [
        ("formation.shape.2=[0.5,0,0]", "formation.shape.2: must have 4 elements"),
        ("formation.shape.9=[0.5,0,0,0]", "formation.shape.9: no robot with id 9"),
        ("formation.pairs={\"2-3\" = [0.0, -1.0, 0.0, 0.0]}", "formation.pairs '2-3'"),
        ("formation.confidence=[[1,0,0,0],[0.5,0,0.5,0],[0.3,0.3,0,0.4],[0.2,0.2,0.2,0.2]]",
         "formation.confidence row 4"),
        ("formation.replan_hz=0", "formation.replan_hz: must be > 0"),
        ("formation.replan_hz=30", "formation.replan_hz: plans go out on a grid of whole control ticks"),
        ("netem.success_prob=1.5", "netem.success_prob"),
        ("netem.bogus=1", "netem.bogus"),
    ],
)
def test_bad_formation_and_netem_refused(override, path):
    with pytest.raises(ScenarioError) as ei:
        load_scenario(SCENARIOS / "formation.toml", [override])
    assert path in str(ei.value), str(ei.value)


def test_inconsistent_pair_names_the_residual():
    with pytest.raises(ScenarioError) as ei:
        load_scenario(SCENARIOS / "formation.toml", ["formation.pairs={\"2-3\" = [0.0, -1.0, 0.0, 0.0]}"])
    assert "residual 0.2" in str(ei.value)  # s_23 = s_13 - s_12 = [0, -1.2, 0, 0]


def test_overrides_take_toml_values_and_bare_strings():
    s = load_scenario(SCENARIOS / "single.toml", ["leader.duration_s=10", "fleet.clock=realtime",
                                                   "leader.keyframes=[[0,0,1,0],[1,0,1,0]]"])
    assert s.leader.duration_s == 10.0 and s.fleet.clock == "realtime" and len(s.leader.keyframes) == 2
    assert parse_override("a.b=[1, 2]") == (["a", "b"], [1, 2])
    d = apply_overrides({"robot": [{"id": 1}, {"id": 2}]}, ["robot[1].start=[1,2,3,4]", "netem.success_prob=0.4"])
    assert d["robot"][1]["start"] == [1, 2, 3, 4] and d["netem"] == {"success_prob": 0.4}
    with pytest.raises(ScenarioError, match="robot\\[5\\] does not exist"):
        apply_overrides({"robot": [{"id": 1}]}, ["robot[5].id=3"])
    with pytest.raises(ScenarioError, match="expected KEY=VALUE"):
        parse_override("leader.duration_s")


def test_up_refuses_a_bad_scenario_before_any_process_starts(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "formflight", "up", str(SCENARIOS / "single.toml"), "--out", str(out),
                        "--set", "leader.duration_s=-3"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "leader.duration_s: must be > 0" in r.stderr
    assert not out.exists()


@pytest.mark.parametrize("command", [["world"], ["agent", "--id", "2"], ["netem"], ["record", "--out", "x.mcap"]])
def test_every_process_refuses_a_bad_scenario_with_one_line_and_exit_2(tmp_path, command):
    r = subprocess.run([sys.executable, "-m", "formflight", *command, "--scenario", "formation",
                        "--set", "formation.horizon_s=-1"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "scenario refused: formation.horizon_s: must be > 0" in lines[0], r.stderr


@pytest.mark.parametrize("command", ["world", "agent", "netem", "record", "replay", "router"])
def test_every_fleet_command_takes_the_same_transport_flags(command):
    r = subprocess.run([sys.executable, "-m", "formflight", command, "--help"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    for flag in ("--connect", "--listen", "--mode", "--zenoh-config", "--log-level"):
        assert flag in r.stdout, (command, flag)
