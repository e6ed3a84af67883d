"""`formflight experiment` + `formflight report` on a short real run, and the experiment files.

The multi-process test runs a one-trial experiment (formation.toml, leader.duration_s = 4: a real
world, recorder and four agents through tools.launch), reports on the experiment folder and on the
trial's run folder alone, and recomputes the leader's median tracking error straight from the MCAP
(tools.mcaplog + wire.messages, none of the report code) to check the number in results.md.
"""

from __future__ import annotations

import itertools
import re
import subprocess
import sys

import msgpack
import numpy as np
import pytest

from formflight.tools.analysis import fit_decay
from formflight.tools.experiment import ExperimentError, load_experiment, resolve_name
from formflight.tools.mcaplog import iter_messages
from formflight.wire.messages import Plan
from tests.conftest import ROOT, SCENARIOS

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _independent_leader_median(mcap, fleet: str, t0_ns: int, t1_ns: int) -> float:
    plans = [(t, Plan.from_bytes(p, expect_id=1).to_polynomial())
             for _, t, p in iter_messages(mcap, topics=[f"formflight/{fleet}/plan/1"])]
    sent = np.array([t for t, _ in plans])
    errs = []
    for _, _, payload in iter_messages(mcap, topics=[f"formflight/{fleet}/truth/1"]):
        d = msgpack.unpackb(payload)
        t = d["t_ns"]
        if t0_ns <= t <= t1_ns:
            k = int(np.searchsorted(sent, t, side="right")) - 1
            want = plans[k][1].evaluate(np.array([t], dtype=np.int64))[0, :3]
            errs.append(np.linalg.norm(np.asarray(d["p"]) - want))
    return float(np.median(errs))


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(240)
def test_experiment_and_report_on_a_short_real_run(children, tmp_path):
    exp = tmp_path / "short.toml"
    exp.write_text(f'[experiment]\nname = "short"\nstudy = "speed"\nbase = "{SCENARIOS / "formation.toml"}"\n'
                   'set = ["fleet.progress=false"]\n\n[[trial]]\nname = "T4"\nset = ["leader.duration_s=4.0"]\n')
    out = tmp_path / "exp"
    p = children.start(["-m", "formflight", "experiment", str(exp), "--out", str(out), "--no-progress"],
                       log=tmp_path / "experiment.log")
    p.wait(timeout=200)
    mcap = out / "T4" / "run.mcap"
    assert mcap.exists(), (tmp_path / "experiment.log").read_text()[-3000:]
    assert (out / "experiment.json").exists()

    for src, figs in ((out, ("fig5a_paths", "fig5b_leader_error_icdf", "fig6_error_vs_speed_accel")),
                      (out / "T4", ("fig5a_paths", "fig5b_leader_error_icdf", "fig6_error_vs_speed_accel",
                                    "fig7_shape_error_vs_rho"))):
        rep = tmp_path / f"report-{src.name}"
        r = subprocess.run([sys.executable, "-m", "formflight", "report", str(src), "--out", str(rep)],
                           capture_output=True, text=True, cwd=ROOT, timeout=180)
        assert r.returncode == 0, r.stderr
        for f in figs:
            png = rep / f"{f}.png"
            assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 10_000, f
        assert not (rep / "fig8_failure_pairs.png").exists()  # no failure in this run: not applicable
        md = (rep / "results.md").read_text()
        assert "| claim | paper | ours | verdict |" in md
        row = next(ln for ln in md.splitlines() if ln.startswith("| T4 |"))
        reported_cm = float(re.findall(r"([0-9.]+) cm", row)[0])  # the "leader median" column
        want = _independent_leader_median(mcap, "formation", 5_000_000_000, 9_000_000_000)
        assert reported_cm == pytest.approx(want * 100, abs=0.006), (row, want)
        assert f"{want * 100:.2f} cm (T4)" in md  # the same number in the claims table
    # The same runs beside themselves: two more columns, each row's second verdict its first.
    rep = tmp_path / "report-beside"
    r = subprocess.run([sys.executable, "-m", "formflight", "report", str(out), "--out", str(rep),
                        "--beside", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=180)
    assert r.returncode == 0, r.stderr
    lines = (rep / "results.md").read_text().splitlines()
    head = "| claim | paper | ours (lab world) | verdict | lab world"
    at = lines.index(next(ln for ln in lines if ln.startswith(head)))
    table = list(itertools.takewhile(lambda ln: ln.startswith("| "), lines[at + 2:]))
    rows = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in table]
    assert rows and all(len(c) == 6 and c[2:4] == c[4:6] for c in rows), rows


def test_paper_experiment_files_load_every_trial():
    speed = load_experiment(resolve_name("speed"))
    assert [t.name for t in speed.trials][:5] == ["T32", "T24", "T16", "T12", "T10"]
    assert len(speed.trials) > 5
    net = load_experiment(resolve_name("network"))
    assert [o for t in net.trials for o in t.overrides if "success_prob" in o] == [
        f"netem.success_prob={r}" for r in ("0.4", "0.6", "0.8", "1.0")]
    fail = load_experiment(resolve_name("failure"))
    assert [t.name for t in fail.trials] == ["failure", "baseline"]


def test_fastest_speed_trial_exceeds_the_papers_peaks():
    from formflight.agent.minsnap import MinimumSnapPlanner, peak_speed_accel
    from formflight.wire.scenario import load_scenario

    speed = load_experiment(resolve_name("speed"))
    scen = load_scenario(speed.base, speed.trials[-1].overrides)
    v, a = peak_speed_accel(MinimumSnapPlanner().plan(np.array(scen.leader.keyframes), scen.leader.duration_s))
    assert v > 3.0 and a > 6.0


@pytest.mark.parametrize("text, message", [
    ('[experiment]\nbase = "BASE"\n[[trial]]\nname = "a"\nset = ["leader.duration_z=3"]\n',
     "trial 'a'"),
    ('[experiment]\nbase = "BASE"\nbogus = 1\n[[trial]]\nname = "a"\n', "bogus"),
    ('[experiment]\nbase = "BASE"\n[[trial]]\nname = "a/b"\n', "trial[0].name"),
    ('[experiment]\nbase = "BASE"\n', "at least one [[trial]]"),
    ('[experiment]\nbase = "BASE"\n[[trial]]\nname = "a"\n[[trial]]\nname = "a"\n', "repeats"),
])
def test_bad_experiment_files_are_refused_naming_the_key(tmp_path, text, message):
    p = tmp_path / "bad.toml"
    p.write_text(text.replace("BASE", str(SCENARIOS / "formation.toml")))
    with pytest.raises(ExperimentError, match=re.escape(message)):
        load_experiment(p)


def test_fit_decay_recovers_a_known_time_constant():
    rng = np.random.default_rng(3)
    t = np.linspace(0, 10, 1001)
    e = 0.4 * np.exp(-t / 1.3) + 0.02 + rng.normal(0, 0.002, t.size)
    f = fit_decay(t, e)
    assert f["tau_s"] == pytest.approx(1.3, rel=0.03)
    assert f["C"] == pytest.approx(0.02, abs=0.002)
    assert np.isnan(fit_decay(t, 0.02 + rng.normal(0, 0.002, t.size))["tau_s"])  # nothing to fit
