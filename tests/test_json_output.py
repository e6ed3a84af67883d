"""``--json`` on the commands a script reads: numbers, not formatted strings (``up --json`` is in
test_foxglove.py, on the watched flight)."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import ROOT


def _json(*args: str, timeout: float = 240) -> object:
    r = subprocess.run([sys.executable, "-m", "formflight", *args], cwd=ROOT, capture_output=True, text=True,
                       timeout=timeout)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)


def _numbers_only(x: object, path: str = "") -> None:
    if isinstance(x, dict):
        for k, v in x.items():
            _numbers_only(v, f"{path}.{k}")
    elif isinstance(x, list):
        for k, v in enumerate(x):
            _numbers_only(v, f"{path}[{k}]")
    else:
        assert isinstance(x, int | float) and not isinstance(x, bool), f"{path}: {x!r} is not a number"


def test_bench_json_is_numbers():
    res = _json("bench", "--only", "se3", "--only", "minsnap", "--json")
    # --only se3 also times the predictor + SE(3) tick and every AgentCore.tick of a 4-grid in process
    assert set(res) == {"se3", "control_tick", "agent_tick", "minsnap"}
    _numbers_only(res)
    assert 0 < res["se3"]["p50_us"] < 1000 and 0 < res["minsnap"]["eq_median_us"] < 100_000
    assert 0 < res["agent_tick"]["follower_p50_us"] < 100_000 and res["agent_tick"]["ticks"] > 1000


def test_experiment_list_json():
    res = _json("experiment", "speed", "--list", "--json", "--set", "fleet.seed=3")
    (exp,) = res["experiments"]
    assert exp["study"] == "speed" and exp["base"].endswith("paper/speed_course.toml")
    assert [t["name"] for t in exp["trials"]][:2] == ["T32", "T24"]
    assert exp["trials"][0]["overrides"] == ["leader.duration_s=32.0", "fleet.seed=3"]
    assert [e["study"] for e in _json("experiment", "paper", "--list", "--json")["experiments"]] == \
        ["speed", "network", "failure", "lab"]


def test_inspect_and_report_json(watched, tmp_path):
    info = _json("inspect", str(watched["out"]), "--json")
    assert info["channels"]["formflight/formation/truth/1"]["count"] == \
        json.loads((watched["out"] / "summary.json").read_text())["messages_per_key"]["formflight/formation/truth/1"]
    rep = _json("report", str(watched["out"]), "--out", str(tmp_path / "rep"), "--json")
    assert rep["markdown"] == str(tmp_path / "rep" / "results.md")
    assert any(f.endswith("fig5a_paths.png") for f in rep["figures"])
    assert rep["claims"] and {"claim", "paper", "ours", "verdict"} == set(rep["claims"][0])
