"""``formflight experiment NAME --out DIR``: run one of the paper's studies (Sect. 5), trial by trial.

An experiment file (format in docs/experiments.md) names a base scenario and a list of trials, each
a set of ``--set`` overrides over it::

    [experiment]
    name = "speed"
    study = "speed"              # speed | network | failure | lab | custom: which figures apply
    base = "../formation.toml"   # relative to this file
    set = ["..."]                # overrides for every trial

    [[trial]]
    name = "T16"                 # the trial's run folder: DIR/T16/
    set = ["leader.duration_s=16.0"]

``NAME`` is ``speed``, ``network``, ``failure``, ``lab`` (``deploy/scenarios/paper/<NAME>.toml``), ``paper``
(all four) or a path.
Every trial's scenario is loaded (and refused, naming the trial and key) before the first one runs.
Each trial is a full ``formflight up`` run folder ``DIR/<trial>/``; ``DIR/experiment.json`` lists
the trials, their overrides and exit statuses, so ``formflight report DIR`` knows the study.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from formflight.wire.scenario import ScenarioError, load_scenario, scenario_path

__all__ = ["STUDIES", "Experiment", "ExperimentConfig", "ExperimentError", "Trial",
           "cli", "load_experiment", "main", "resolve_name"]

STUDIES = ("speed", "network", "failure", "lab", "custom")
PAPER_STUDIES = STUDIES[:4]  # `formflight experiment paper`: the paper's Sect. 5 and the lab's targets
_NAME_OK = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")


class ExperimentError(ValueError):
    """An experiment file that cannot be run; the message names the file and key."""


@dataclass(frozen=True)
class Trial:
    name: str
    overrides: tuple[str, ...]


@dataclass(frozen=True)
class Experiment:
    name: str
    study: str
    base: Path
    trials: tuple[Trial, ...]
    source: Path


@dataclass(frozen=True)
class ExperimentConfig:
    experiment: Experiment
    out_dir: Path
    only: tuple[str, ...] = ()  # trial names to run (empty: all)
    extra_overrides: tuple[str, ...] = ()  # appended to every trial's overrides
    progress: bool = True
    log_level: str = "WARNING"


def resolve_name(name: str) -> Path:
    """``speed`` → the shipped paper/speed.toml; anything with a suffix or a slash is a path."""
    if name in PAPER_STUDIES:
        return scenario_path(f"paper/{name}")
    return Path(name)


def _str_list(v: object, where: str) -> tuple[str, ...]:
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise ExperimentError(f"{where}: must be a list of \"key=value\" strings, got {v!r}")
    return tuple(v)


def load_experiment(path: Path) -> Experiment:
    """Read and check an experiment file (every trial's scenario is loaded, so bad keys fail here)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise ExperimentError(f"experiment {str(path)!r}: cannot read ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise ExperimentError(f"experiment {str(path)!r}: not valid TOML: {e}") from None
    unknown = set(data) - {"experiment", "trial"}
    if unknown:
        raise ExperimentError(f"{path}: unknown top-level key(s) {sorted(unknown)} (expected [experiment], [[trial]])")
    head = data.get("experiment")
    if not isinstance(head, dict):
        raise ExperimentError(f"{path}: missing the [experiment] table")
    bad = set(head) - {"name", "study", "base", "set"}
    if bad:
        raise ExperimentError(f"{path}: experiment: unknown key(s) {sorted(bad)}")
    if not isinstance(head.get("base"), str):
        raise ExperimentError(f"{path}: experiment.base: required, the base scenario path (relative to this file)")
    study = head.get("study", "custom")
    if study not in STUDIES:
        raise ExperimentError(f"{path}: experiment.study: must be one of {STUDIES}, got {study!r}")
    base = (path.parent / head["base"]).resolve()
    common = _str_list(head.get("set", []), f"{path}: experiment.set")
    rows = data.get("trial")
    if not isinstance(rows, list) or not rows:
        raise ExperimentError(f"{path}: needs at least one [[trial]]")
    trials: list[Trial] = []
    for k, row in enumerate(rows):
        where = f"{path}: trial[{k}]"
        if not isinstance(row, dict) or set(row) - {"name", "set"}:
            raise ExperimentError(f"{where}: a trial has only `name` and `set`, got {row!r}")
        name = row.get("name")
        if not isinstance(name, str) or not name or set(name) - _NAME_OK:
            raise ExperimentError(f"{where}.name: a folder name of [A-Za-z0-9._-] is required, got {name!r}")
        if any(t.name == name for t in trials):
            raise ExperimentError(f"{where}.name: {name!r} repeats an earlier trial")
        trials.append(Trial(name, common + _str_list(row.get("set", []), f"{where}.set")))
    for t in trials:
        try:
            load_scenario(base, t.overrides)
        except ScenarioError as e:
            raise ExperimentError(f"{path}: trial {t.name!r}: {e}") from None
    return Experiment(str(head.get("name", path.stem)), study, base, tuple(trials), path.resolve())


def main(cfg: ExperimentConfig) -> int:
    """Run the trials one after another; returns 0 when every trial left a readable run.mcap."""
    from formflight.tools.launch import LaunchConfig, launch

    exp = cfg.experiment
    trials = [t for t in exp.trials if not cfg.only or t.name in cfg.only]
    missing = set(cfg.only) - {t.name for t in exp.trials}
    if missing:
        print(f"formflight experiment: no trial(s) {sorted(missing)} in {exp.source}", file=sys.stderr)
        return 2
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    index = {"name": exp.name, "study": exp.study, "source": str(exp.source), "base": str(exp.base),
             "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "trials": []}
    failed = []
    t_wall = time.monotonic()
    for k, t in enumerate(trials):
        overrides = t.overrides + cfg.extra_overrides
        scen = load_scenario(exp.base, overrides)
        bar = "#" * (k * 20 // len(trials))
        print(f"[{bar:<20}] trial {k + 1}/{len(trials)} {t.name}: {scen.duration_s:.1f} s fleet time "
              f"({time.monotonic() - t_wall:.0f} s elapsed)", file=sys.stderr, flush=True)
        run_dir = cfg.out_dir / t.name
        t0 = time.monotonic()
        error = None
        try:
            status = launch(LaunchConfig(scenario_path=exp.base, out_dir=run_dir, overrides=overrides,
                                         progress=cfg.progress, log_level=cfg.log_level))
        except (RuntimeError, TimeoutError, OSError) as e:  # one broken trial does not stop the study
            status, error = 1, f"{type(e).__name__}: {e}"
            print(f"formflight experiment: trial {t.name} failed to run: {error} (logs in {run_dir / 'logs'})",
                  file=sys.stderr)
        ok = (run_dir / "run.mcap").exists()
        if not ok:
            failed.append(t.name)
        index["trials"].append({"name": t.name, "overrides": list(overrides), "status": status,
                                "wall_s": round(time.monotonic() - t0, 2), "run_mcap": ok, "error": error})
        # Written after each trial so an interrupted study still reports what it has.
        (cfg.out_dir / "experiment.json").write_text(json.dumps(index, indent=2))
        if status == 130:
            print("formflight experiment: interrupted", file=sys.stderr)
            return 130
    print(f"[{'#' * 20}] {len(trials)} trial(s) in {time.monotonic() - t_wall:.0f} s wall; "
          f"report: formflight report {cfg.out_dir}", file=sys.stderr)
    if failed:
        print(f"formflight experiment: no run.mcap for trial(s) {failed}", file=sys.stderr)
        return 1
    return 0


def cli(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formflight experiment",
                                 description="run one of the paper's studies (Sect. 5), one run folder per trial")
    ap.add_argument("name", help="speed | network | failure | lab | paper (all four), or an experiment TOML")
    ap.add_argument("--out", default=None, help="experiment folder (one run folder per trial inside); required "
                    "unless --list")
    ap.add_argument("--trial", dest="only", action="append", default=[], help="run only this trial (repeatable)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="an extra override applied to every trial")
    ap.add_argument("--list", action="store_true", help="print the trials and their overrides, run nothing")
    ap.add_argument("--json", dest="as_json", action="store_true", help="with --list: print them as JSON")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--log-level", default="WARNING")
    ap.add_argument("--report", default=None, metavar="DIR",
                    help="afterwards draw the figures into DIR and write DIR/../results.md (formflight report)")
    a = ap.parse_args(argv)
    if a.out is None and not a.list:
        ap.error("--out is required (unless --list)")
    if a.name == "paper" and a.list:
        return _list([load_experiment(resolve_name(study)) for study in PAPER_STUDIES], a.as_json)
    if a.name == "paper":
        # The whole of Sect. 5 in one command: every study into OUT/<study>, then the report.
        rest = [x for x in (argv if argv is not None else sys.argv[1:]) if x != "paper"]
        rest = _drop_option(_drop_option(rest, "--out"), "--report")
        for study in PAPER_STUDIES:
            rc = cli([study, "--out", str(Path(a.out) / study), *rest])
            if rc != 0:
                return rc
        return _report(Path(a.out), a.report)
    try:
        exp = load_experiment(resolve_name(a.name))
        if a.overrides:  # check the extra overrides against every trial before anything runs
            for t in exp.trials:
                load_scenario(exp.base, t.overrides + tuple(a.overrides))
    except (ExperimentError, ScenarioError) as e:
        print(f"formflight experiment: {e}", file=sys.stderr)
        return 2
    if a.list:
        return _list([exp], a.as_json, tuple(a.overrides))
    rc = main(ExperimentConfig(exp, Path(a.out), tuple(a.only), tuple(a.overrides), not a.no_progress,
                               a.log_level))
    return rc if rc != 0 or a.report is None else _report(Path(a.out), a.report)


def _list(exps: list, as_json: bool, extra: tuple[str, ...] = ()) -> int:
    """``--list``: each experiment's trials and their overrides (``--json``: one JSON object)."""
    if as_json:
        print(json.dumps({"experiments": [
            {"name": e.name, "study": e.study, "base": str(e.base),
             "trials": [{"name": t.name, "overrides": list(t.overrides) + list(extra)} for t in e.trials]}
            for e in exps]}, indent=2))
        return 0
    for exp in exps:
        print(f"{exp.name} ({exp.study}) on {exp.base}")
        for t in exp.trials:
            print(f"  {t.name}: {' '.join(t.overrides + extra)}")
    return 0


def _drop_option(args: list[str], name: str) -> list[str]:
    out, skip = [], False
    for x in args:
        if skip:
            skip = False
        elif x == name:
            skip = True
        elif not x.startswith(name + "="):
            out.append(x)
    return out


def _report(source: Path, fig_dir: str | None) -> int:
    if fig_dir is None:
        return 0
    from formflight.tools.report import cli as report_cli

    d = Path(fig_dir)
    return report_cli([str(source), "--out", str(d), "--markdown", str(d.parent / "results.md")])


if __name__ == "__main__":
    raise SystemExit(cli())
