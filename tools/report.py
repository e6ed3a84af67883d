"""``formflight report DIR``: the paper's Sect. 5 figures and claims, drawn from run MCAPs alone.

What is read: each run's ``run.mcap`` (truth, plans, events, through :class:`tools.rundata.RunData`)
for every measured number, and the run folder's ``scenario.json`` (the resolved scenario the
launcher wrote before the run) for the *configuration* only: shape vectors, track window, failure
time, ρ. Nothing is re-simulated and ``summary.json`` is never read.

The work is split three ways: tools.analysis finds the trials and computes every measure (the errors
through tools.metrics, the same definitions as ``summary.json``), tools.figures draws each figure and
returns it, and this module saves the figures and writes ``results.md`` with the verdicts.

``DIR`` may be one run folder (``DIR/run.mcap``: draws what applies), an experiment folder
(``DIR/experiment.json`` from ``formflight experiment``: its study's figures over all trials), or a
folder of experiment folders (the full reproduction: every study, one ``results.md``).

Definitions (docs/results.md repeats them beside the numbers):

- tracking error of robot i at truth sample t: ‖p_i(t) − p_i,d(t)‖ in ℝ³, p_i,d = the robot's own
  plan in force at t (the leader's minimum-snap plan, eq. 3; a follower's horizon plan, eq. 7),
  over the track window [leader.start_s, leader.start_s + leader.duration_s].
- shape error of pair {i, j}: ‖(p_j − p_i) − s_ij‖ (position part of s_ij, Sect. 3), from truth.
- shape error of robot i (Fig. 6): the mean over the other robots j of the pair errors {i, j}.
- formation shape error (Fig. 7): the mean over all pairs.
- decay time constant τ: least-squares fit of E(t) = A·exp(−t/τ) + C over the track window, t from
  the track start (Figs. 7, 8).
- planned speed and acceleration (Fig. 6, the per-trial table): ‖v‖ and ‖a‖ of the robot's plan in
  force; the table's peaks are the leader's maxima over the track window.
- with a shape schedule (``[[formation.change]]`` or run-time changes; docs/formation.md): the shape
  error is against the moving target s_ij(t); pair distance ‖p_j − p_i‖ between centres from truth,
  against ``formation.min_separation_m``; a change's new shape is "reached" when every pair stays within
  ``_REACHED_TOL_M`` of s(t) (to the next change or the track's end), counted from the end of its
  transition.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from formflight.tools import figures
from formflight.tools.analysis import (
    BREAKDOWN_P95_M,
    LAB_TARGETS,
    PAPER_MEDIAN_M,
    Study,
    Trial,
    discover,
    failure_detected_s,
    formation_decay,
    has_schedule,
    lab_row,
    median_tracking_error,
    motion_samples,
    motion_slopes,
    pair_decay,
    pair_distance_series,
    shape_reached_s,
    trial_row,
)

__all__ = ["ReportConfig", "main", "cli"]

_NS = 1_000_000_000
_PAPER_SPEED_TRIALS = (32.0, 24.0, 16.0, 12.0, 10.0)
_SAME_RATE_RATIO = 1.5  # decay constants within this factor count as "the same rate"
_NO_BASELINE = {"tau_s": float("nan"), "e0_m": float("nan"), "e_end_m": float("nan")}
_REACHED_TOL_M = 0.05  # a new shape is reached once every pair stays within this of s(t) (lab: 2-3.5 cm held)
_REACHED_WITHIN_S = 1.0  # issue 13: the new shape within transition_s + 1 s


@dataclass(frozen=True)
class ReportConfig:
    source: Path
    out_dir: Path
    markdown: Path | None = None  # results.md path (default out_dir/results.md); image links relative to it
    dpi: int = 110
    command: str = ""  # the command line that made the report, printed in results.md
    beside: Path | None = None  # other runs (e.g. the ideal world) whose claims go beside these


def _fmt_cm(x: float) -> str:
    return "—" if not np.isfinite(x) else f"{x * 100:.2f} cm"


def _fmt_s(x: float) -> str:
    return "no decay" if not np.isfinite(x) else f"{x:.2f} s"


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parent, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return (f"{platform.node()}, {cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}" + (f", commit {commit}" if commit else ""))


def _run_dates(studies: list[Study]) -> str:
    stamps = []
    for st in studies:
        for tr in st.trials:
            stamps.append((tr.folder / "run.mcap").stat().st_mtime)
    if not stamps:
        return "?"
    lo, hi = time.strftime("%Y-%m-%d %H:%M", time.localtime(min(stamps))), time.strftime(
        "%Y-%m-%d %H:%M", time.localtime(max(stamps)))
    return lo if lo == hi else f"{lo} – {hi}"


class _Md:
    def __init__(self) -> None:
        self.lines: list[str] = []
        self.claims: list[tuple[str, str, str, str]] = []  # claim, paper, ours, verdict

    def __call__(self, s: str = "") -> None:
        self.lines.append(s)

    def claim(self, claim: str, paper: str, ours: str, verdict: str) -> None:
        self.claims.append((claim, paper, ours, verdict))


def _per_trial_table(md: _Md, trials: list[Trial]) -> list[dict[str, Any]]:
    rows = []
    md("| trial | course | leader peak v (m/s) | peak ‖a‖ (m/s²) | leader median | worst robot p95 | "
       "worst max | median shape error | collisions | ground contact while tracking |")
    md("|---|---|---|---|---|---|---|---|---|---|")
    for tr in trials:
        row = trial_row(tr)
        rows.append(row)
        md(f"| {tr.name} | {tr.scen.leader.duration_s:g} s | {row['vmax']:.2f} | {row['amax']:.2f} | "
           f"{_fmt_cm(row['leader_median'])} | {_fmt_cm(row['p95'])} | {_fmt_cm(row['max'])} | "
           f"{_fmt_cm(row['shape_median'])} | {row['collisions']} | {', '.join(map(str, row['ground'])) or '—'} |")
    md()
    return rows


def _why_smaller(tr: Trial) -> str:
    """Why a leader median below the paper's is no surprise, for the plant the trial flew."""
    if tr.scen.world.preset == "ideal":
        return " (smaller: the ideal world — no air, no estimator, identical vehicles)"
    return (" (smaller: the lab plant flown with latency compensation and a disturbance observer; the paper's "
            "eq. (2) alone in the same plant: the lab study's paper_controller trial)")


def _speed_section(md: _Md, st: Study, fig_dir: Path, rel: str, dpi: int) -> None:
    trials = sorted(st.trials, key=lambda t: -t.scen.leader.duration_s)
    md(f"## Sect. 5.2 — speed study ({st.name}: {len(trials)} trial(s))")
    md()
    rows = _per_trial_table(md, trials)
    t16 = min(trials, key=lambda t: abs(t.scen.leader.duration_s - 16.0))
    figures.fig5a_paths(t16).savefig(fig_dir / "fig5a_paths.png", dpi=dpi)
    figures.fig5b_leader_error_icdf(trials, t16).savefig(fig_dir / "fig5b_leader_error_icdf.png", dpi=dpi)
    md(f"![Fig. 5a]({rel}fig5a_paths.png)")
    md()
    md(f"![Fig. 5b]({rel}fig5b_leader_error_icdf.png)")
    md()
    lid = t16.scen.leader_id
    med16 = median_tracking_error([t16], lid)
    paper = [t for t in trials if any(abs(t.scen.leader.duration_s - T) < 1e-6 for T in _PAPER_SPEED_TRIALS)]
    med_all = median_tracking_error(paper, lid)
    ok = med16 <= 2 * PAPER_MEDIAN_M
    md.claim("Leader's median 3-D tracking error (Fig. 5b)", "2.7 cm (16 s trial)",
             f"{_fmt_cm(med16)} ({t16.name}); {_fmt_cm(med_all)} over the paper's {len(paper)} trials merged",
             ("holds" if ok else "does not hold") + (_why_smaller(t16) if med16 < PAPER_MEDIAN_M else ""))
    # Followers similar to the leader.
    fol = {i: median_tracking_error([t16], i) for i in t16.ids if i != lid}
    if fol:
        worst = max(fol.values())
        md.claim("All followers track about as well as the leader", "similar errors for every trial",
                 f"{t16.name}: follower medians " + ", ".join(f"{i}: {_fmt_cm(v)}" for i, v in fol.items()),
                 "holds" if worst <= 2 * med16 + 0.005 else "does not hold (followers worse than 2× the leader)")
    samples = [motion_samples(t) for t in trials]
    merged_s = {k: np.concatenate([s[k] for s in samples]) for k in samples[0]}
    title = f"Fig. 6: error vs planned speed and acceleration, {len(trials)} trials merged"
    figures.fig6_error_vs_speed_accel(merged_s, title).savefig(fig_dir / "fig6_error_vs_speed_accel.png", dpi=dpi)
    slopes = motion_slopes(merged_s)
    md(f"![Fig. 6]({rel}fig6_error_vs_speed_accel.png)")
    md()
    # The claim is about the speeds the formation flies: fit over the trials that do not break down
    # (the figure shows all trials; the broken ones are where the claim cannot hold).
    good = [s for s, r in zip(samples, rows, strict=True) if not r["broken"]] or samples
    gs = motion_slopes({k: np.concatenate([s[k] for s in good]) for k in samples[0]})
    ts, ss = gs["track_slope_per_speed"], gs["shape_slope_per_speed"]
    ta, sa = gs["track_slope_per_accel"], gs["shape_slope_per_accel"]
    n_good = len(good)
    md.claim("Tracking error grows with speed and acceleration (Fig. 6)", "increases substantially",
             f"{ts * 100:.2f} cm per m/s; {ta * 100:.2f} cm per m/s² ({n_good} trials that fly)",
             "holds" if ts > 0 and ta > 0 else "does not hold")
    flat = np.isfinite(ss) and abs(ss) < 0.5 * abs(ts)
    md.claim("Shape error stays relatively constant (Fig. 6)", "flat while tracking error grows",
             f"{n_good} trials that fly: shape slope {ss * 100:.2f} cm per m/s vs tracking {ts * 100:.2f} "
             f"(ratio {ss / ts:.2f}); per m/s²: {sa * 100:.2f} vs {ta * 100:.2f}; all trials: "
             f"{slopes['shape_slope_per_speed'] * 100:.2f} vs {slopes['track_slope_per_speed'] * 100:.2f} cm per m/s",
             "holds" if flat else "does not hold (shape error grows at least half as fast as tracking error)")
    broken = [r for r in rows if r["broken"]]
    fine = [r for r in rows if not r["broken"]]
    if broken:
        b = broken[0]
        last = max((r for r in fine if r["duration_s"] > b["duration_s"]), key=lambda r: -r["duration_s"],
                   default=None)
        where = (f"first at {b['trial']} (peak {b['vmax']:.2f} m/s, {b['amax']:.1f} m/s²: p95 {_fmt_cm(b['p95'])}, "
                 f"{b['collisions']} collision(s), ground contact {b['ground'] or 'none'})")
        if last is not None:
            where += f"; last good {last['trial']} ({last['vmax']:.2f} m/s, {last['amax']:.1f} m/s²)"
    else:
        where = (f"nowhere up to {rows[-1]['vmax']:.2f} m/s, {rows[-1]['amax']:.1f} m/s² "
                 f"(p95 ≤ {BREAKDOWN_P95_M * 100:g} cm)")
    fastest = max(rows, key=lambda r: r["vmax"])
    md.claim("Formation flies > 3 m/s and > 6 m/s² (Fig. 4)", "yes, in close formation",
             f"fastest trial {fastest['trial']}: {fastest['vmax']:.2f} m/s, {fastest['amax']:.1f} m/s² planned; "
             f"tracking breaks down {where}",
             "holds" if fastest["vmax"] > 3 and fastest["amax"] > 6 and not fastest["broken"]
             else "does not hold at the fastest trial (see the breakdown)")


def _network_section(md: _Md, st: Study, fig_dir: Path, rel: str, dpi: int) -> None:
    trials = sorted(st.trials, key=lambda t: t.rho)
    md(f"## Sect. 5.3 — degraded network ({st.name}: {len(trials)} trial(s))")
    md()
    fits = {tr.name: formation_decay(tr) for tr in trials}
    figures.fig7_shape_error_vs_rho(trials, fits).savefig(fig_dir / "fig7_shape_error_vs_rho.png", dpi=dpi)
    md(f"![Fig. 7]({rel}fig7_shape_error_vs_rho.png)")
    md()
    md("| trial | ρ | initial shape error | fitted τ | A | C (floor) | R² | final shape error |")
    md("|---|---|---|---|---|---|---|---|")
    for name, f in fits.items():
        md(f"| {name} | {f['rho']:g} | {_fmt_cm(f['e0_m'])} | {_fmt_s(f['tau_s'])} | {_fmt_cm(f['A'])} | "
           f"{_fmt_cm(f['C'])} | {f['r2']:.3f} | {_fmt_cm(f['e_end_m'])} |")
    md()
    taus = np.array([f["tau_s"] for f in fits.values()])
    ok = bool(np.all(np.isfinite(taus))) and taus.max() / taus.min() <= _SAME_RATE_RATIO
    ours = ", ".join(f"ρ={f['rho']:g}: {_fmt_s(f['tau_s'])}" for f in fits.values())
    md.claim("Same decay rate for every ρ (Fig. 7)", "same decay, ρ = 0.4 … 1.0", ours,
             ("holds" if ok else "does not hold") + (f" (max/min τ = {taus.max() / taus.min():.2f})"
                                                    if np.all(np.isfinite(taus)) else ""))
    conv = all(f["e_end_m"] < 0.25 * f["e0_m"] for f in fits.values())
    md.claim("Converges to the shape even on very unreliable networks", "converges for every ρ",
             ", ".join(f"ρ={f['rho']:g}: {_fmt_cm(f['e0_m'])} → {_fmt_cm(f['e_end_m'])}" for f in fits.values()),
             "holds" if conv else "does not hold (final error ≥ 25 % of the initial one)")


def _failure_section(md: _Md, st: Study, fig_dir: Path, rel: str, dpi: int) -> None:
    fail = next((t for t in st.trials if t.scen.failure), None)
    base = next((t for t in st.trials if not t.scen.failure), None)
    md(f"## Sect. 5.4 — critical failure ({st.name})")
    md()
    if fail is None:
        md("No trial with a `[[failure]]`: nothing to compare.")
        md()
        return
    f = fail.scen.failure[0]
    figures.fig8_failure_pairs(fail, base, f.robot).savefig(fig_dir / "fig8_failure_pairs.png", dpi=dpi)
    md(f"![Fig. 8]({rel}fig8_failure_pairs.png)")
    md()
    det = failure_detected_s(fail, f.robot, int(round(f.t_s * _NS)))
    remaining = [i for i in fail.ids if i != f.robot]
    pairs = [(a, b) for k, a in enumerate(remaining) for b in remaining[k + 1:]]
    md(f"Robot {f.robot} fails ({f.kind}) at fleet time {f.t_s:g} s "
       f"({f.t_s - fail.scen.leader.start_s:g} s after the track start). Its weight fell to 0 at robots "
       + (", ".join(f"{i} after {s:.2f} s" for i, s in sorted(det.items())) or "— (never)") + ".")
    md()
    md("| pair | τ with failure | τ baseline | ratio | error at track start (failure / baseline) | final |")
    md("|---|---|---|---|---|---|")
    ratios = []
    for i, j in pairs:
        fd = pair_decay(fail, i, j)
        bd = pair_decay(base, i, j) if base is not None else _NO_BASELINE
        r = fd["tau_s"] / bd["tau_s"]
        ratios.append(r)
        md(f"| {{{i}, {j}}} | {_fmt_s(fd['tau_s'])} | {_fmt_s(bd['tau_s'])} | {r:.2f} | "
           f"{_fmt_cm(fd['e0_m'])} / {_fmt_cm(bd['e0_m'])} | {_fmt_cm(fd['e_end_m'])} / {_fmt_cm(bd['e_end_m'])} |")
    md()
    rr = np.array(ratios)
    fin = rr[np.isfinite(rr)]
    ok = fin.size == len(rr) and fin.size > 0 and np.all((fin <= _SAME_RATE_RATIO) & (fin >= 1 / _SAME_RATE_RATIO))
    md.claim("Remaining pairs decay at the same rate with and without the failure (Fig. 8)", "same rate",
             "τ ratio failure/baseline: " + ", ".join(f"{{{i},{j}}}: {r:.2f}" for (i, j), r in zip(pairs, ratios,
                                                                                              strict=True)),
             "holds" if ok else "does not hold (a ratio outside "
             f"[{1 / _SAME_RATE_RATIO:.2f}, {_SAME_RATE_RATIO:.2f}] or no decay to fit)")
    md.claim("The remaining robots detect the failure and drop its weight", "c_i2 → 0 after a long silence",
             ", ".join(f"robot {i}: {s:.2f} s" for i, s in sorted(det.items())) or "not detected",
             # the leader's row is c_11 = 1: only the remaining followers have a weight to drop
             "holds" if set(det) >= {i for i in remaining if i != fail.scen.leader_id} else "does not hold")


_LAB_WHAT = {"baseline": "the lab as it is", "latency": "40 (+0-5) ms state latency, 10 ms command delay, 10 % loss",
             "mass": "vehicles 10 % heavier than the model", "wind": "3 m/s wind, 1 m/s Dryden gusts",
             "paper_controller": "the lab flown by the paper's eq. (2) (no predictor, no observer)"}
_LAB_STAT = {"leader_median": "leader median", "worst_median": "worst robot's median",
             "worst_pair_rms": "worst pair's shape RMS"}


def _lab_section(md: _Md, st: Study, fig_dir: Path, rel: str, dpi: int) -> None:
    """Issue 10's targets under the lab plant (paper/lab.toml): one row per trial, each target met or not."""
    md(f"## The lab plant against issue 10's targets ({st.name}: {len(st.trials)} trial(s), "
       f"world.preset = {st.trials[0].scen.world.preset!r})")
    md()
    md("| trial | case | leader median / p95 | worst robot median / p95 | worst pair shape RMS |")
    md("|---|---|---|---|---|")
    for tr in st.trials:
        r = lab_row(tr)
        md(f"| {tr.name} | {_LAB_WHAT.get(tr.name, '—')} | {_fmt_cm(r['leader_median'])} / {_fmt_cm(r['leader_p95'])} "
           f"| {_fmt_cm(r['worst_median'])} / {_fmt_cm(r['worst_p95'])} | {_fmt_cm(r['worst_pair_rms'])} |")
        for stat, lo, hi in LAB_TARGETS.get(tr.name, ()):
            x = r[stat]
            want = f"{lo * 100:g}-{hi * 100:g} cm" if lo > 0 else f"≤ {hi * 100:g} cm"
            md.claim(f"{tr.scen.world.preset.capitalize()} plant, {_LAB_WHAT[tr.name]}: {_LAB_STAT[stat]} "
                     "(issue 10)", want, _fmt_cm(x),
                     "met" if lo <= x <= hi else "not met")
    md()


def _single_section(md: _Md, st: Study, fig_dir: Path, rel: str, dpi: int) -> None:
    tr = st.trials[0]
    md(f"## Run {tr.name}")
    md()
    _per_trial_table(md, [tr])
    figures.fig5a_paths(tr).savefig(fig_dir / "fig5a_paths.png", dpi=dpi)
    figures.fig5b_leader_error_icdf([tr], tr).savefig(fig_dir / "fig5b_leader_error_icdf.png", dpi=dpi)
    md(f"![Fig. 5a]({rel}fig5a_paths.png)\n\n![Fig. 5b]({rel}fig5b_leader_error_icdf.png)\n")
    med = median_tracking_error([tr], tr.scen.leader_id)
    md.claim("Leader's median 3-D tracking error (Fig. 5b)", "2.7 cm (16 s trial)", f"{_fmt_cm(med)} ({tr.name})",
             "holds" if med <= 2 * PAPER_MEDIAN_M else "does not hold")
    if len(tr.ids) > 1 and tr.scen.formation is not None:
        title = f"Fig. 6: error vs planned speed and acceleration, {tr.name}"
        fig6 = figures.fig6_error_vs_speed_accel(motion_samples(tr), title)
        fig6.savefig(fig_dir / "fig6_error_vs_speed_accel.png", dpi=dpi)
        f = formation_decay(tr)
        figures.fig7_shape_error_vs_rho([tr], {tr.name: f}).savefig(fig_dir / "fig7_shape_error_vs_rho.png", dpi=dpi)
        md(f"![Fig. 6]({rel}fig6_error_vs_speed_accel.png)\n\n![Fig. 7]({rel}fig7_shape_error_vs_rho.png)\n")
        md.claim("Shape error decays (Fig. 7)", "exponential decay", f"τ = {_fmt_s(f['tau_s'])}, "
                 f"{_fmt_cm(f['e0_m'])} → {_fmt_cm(f['e_end_m'])}", "measured (one ρ only)")
    if tr.scen.failure:
        _failure_section(md, Study(st.name, "failure", [tr]), fig_dir, rel, dpi)


def _change_section(md: _Md, tr: Trial, fig_dir: Path, rel: str, dpi: int) -> None:
    """Formation changes and separation (issue 13): the changes, when each new shape was reached, every
    pair's closest approach against min_separation, and the two figures."""
    md(f"## Formation changes and separation ({tr.name})")
    md()
    sch = tr.shape
    reached = shape_reached_s(tr, _REACHED_TOL_M)
    md("| change | starts (fleet s) | transition | new shape reached (after the transition's end) |")
    md("|---|---|---|---|")
    for k, (ph, r) in enumerate(zip(sch.phases, reached, strict=True)):
        md(f"| {k} | {ph.start_ns / _NS:g} | {ph.dur_s:g} s | {'never' if not np.isfinite(r) else f'{r:+.2f} s'} |")
    md()
    d_min = tr.scen.min_separation_m
    closest = {k: float(d.min()) for k, (_, d) in pair_distance_series(tr).items()}
    md("| pair | closest approach of the centres | min_separation |")
    md("|---|---|---|")
    for (i, j), d in sorted(closest.items()):
        md(f"| {{{i}, {j}}} | {d:.3f} m | {d_min:.3f} m |")
    md()
    name = tr.name.replace("/", "_")
    figures.fig_pair_distances(tr).savefig(fig_dir / f"pair_distances_{name}.png", dpi=dpi)
    figures.fig_moving_shape_error(tr).savefig(fig_dir / f"shape_error_moving_{name}.png", dpi=dpi)
    md(f"![pair distances]({rel}pair_distances_{name}.png)\n\n![shape error against s(t)]({rel}"
       f"shape_error_moving_{name}.png)\n")
    worst = min(closest.values()) if closest else float("nan")
    pair = min(closest, key=closest.get) if closest else None
    infeasible = sum(1 for e in tr.run.events if e.get("kind") == "separation_infeasible")
    md.claim(f"No two centres closer than min_separation ({tr.name})", "— (beyond the paper)",
             f"closest {worst:.3f} m (pair {pair}) vs {d_min:.3f} m; {infeasible} infeasible replan run(s)",
             "holds" if worst >= d_min else "does not hold")
    ok = bool(reached) and all(np.isfinite(r) and r <= _REACHED_WITHIN_S for r in reached)
    md.claim(f"New shape reached within transition_s + 1 s ({tr.name})", "— (the paper's future work)",
             ", ".join("never" if not np.isfinite(r) else f"{r:+.2f} s" for r in reached)
             + f" after the transition (every pair within {_REACHED_TOL_M * 100:g} cm of s(t))",
             "holds" if ok else "does not hold")


def _body(studies: list[Study], fig_dir: Path, rel: str, dpi: int) -> _Md:
    """Every study's section (figures into ``fig_dir``) and the claims they make."""
    md = _Md()
    for st in studies:
        short = [t for t in st.trials if not t.complete]
        for t in short:
            md(f"**Trial {st.name}/{t.name} is left out: its run ends at {t.end_ns * 1e-9:.2f} s of fleet time, "
               f"before the track ends ({t.t1_ns * 1e-9:.2f} s); see its logs/.**")
            md()
            md.claim(f"(trial {st.name}/{t.name})", "—", f"run ended at {t.end_ns * 1e-9:.2f} s, before the track end",
                     "not measured")
        st.trials = [t for t in st.trials if t.complete]
        if not st.trials:
            md(f"## {st.name}: no trial with a run.mcap\n")
            continue
        section = {"speed": _speed_section, "network": _network_section, "failure": _failure_section,
                   "lab": _lab_section}.get(st.kind, _single_section)
        section(md, st, fig_dir, rel, dpi)
        for tr in st.trials:
            if has_schedule(tr):
                _change_section(md, tr, fig_dir, rel, dpi)
    return md


def _preset(studies: list[Study]) -> str:
    presets = sorted({t.scen.world.preset for st in studies for t in st.trials})
    return "/".join(presets) or "?"


def _claims_table(md: _Md, beside: _Md | None, beside_name: str, ours_name: str) -> list[str]:
    """The claims table; with ``beside``, its verdicts as two more columns, matched by claim position
    (the same experiments give the same claims in the same order) or, failing that, by text."""
    if beside is None:
        return ["| claim | paper | ours | verdict |", "|---|---|---|---|"] + [
            f"| {c} | {p} | {o} | {v} |" for c, p, o, v in md.claims]
    rows = [f"| claim | paper | ours ({ours_name}) | verdict | {beside_name} | verdict |", "|---|---|---|---|---|---|"]
    by_text = {c: (o, v) for c, _, o, v in beside.claims}
    same_order = len(md.claims) == len(beside.claims)
    for k, (c, p, o, v) in enumerate(md.claims):
        o2, v2 = (beside.claims[k][2], beside.claims[k][3]) if same_order else by_text.get(c, ("—", "—"))
        rows.append(f"| {c} | {p} | {o} | {v} | {o2} | {v2} |")
    return rows


def main(cfg: ReportConfig) -> int:
    """Draw the figures into ``cfg.out_dir`` and write results.md; returns 0 on success."""
    studies = discover(cfg.source)
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    md_path = cfg.markdown or cfg.out_dir / "results.md"
    md_path.parent.mkdir(parents=True, exist_ok=True)
    rel = os.path.relpath(cfg.out_dir, md_path.parent)
    rel = "" if rel == "." else rel.rstrip("/") + "/"
    md = _body(studies, cfg.out_dir, rel, cfg.dpi)
    beside, beside_name = None, ""
    if cfg.beside is not None:
        other = discover(cfg.beside)
        with tempfile.TemporaryDirectory() as tmp:  # only its claims: its figures are its own report's
            beside = _body(other, Path(tmp), "", 40)
        beside_name = f"{_preset(other)} world (`{cfg.beside}`)"
    head = ["# formflight: the paper's Sect. 5, reproduced", "",
            f"Runs: {_run_dates(studies)} on {_machine()}.",
            f"Report drawn {time.strftime('%Y-%m-%d %H:%M')} from the runs' MCAP files"
            + (f" by `{cfg.command}`" if cfg.command else "") + f"; source `{cfg.source}`.",
            "The whole reproduction (every trial, then this page and its figures) is one command: "
            "`formflight experiment paper --out runs/paper --report docs/figures` (18 minutes on 2 cores, shared);"
            " the ideal world beside it: the same with `--set world.preset=\\\"ideal\\\"` into runs/paper-ideal (10 "
            "minutes), then `formflight report runs/paper --beside runs/paper-ideal`.", "",
            "Tracking error: ‖p − p_d‖ in ℝ³ against the robot's own plan in force, over the track window. "
            "Shape error: ‖(p_j − p_i) − s_ij‖ from truth. τ: fit of A·exp(−t/τ) + C from the track start. "
            f"A trial breaks down when a robot's p95 tracking error exceeds {BREAKDOWN_P95_M * 100:g} cm, or on a "
            "collision or ground contact while tracking.", "",
            "## Claims", ""]
    head += _claims_table(md, beside, beside_name, f"{_preset(studies)} world")
    md_path.write_text("\n".join(head + [""] + md.lines) + "\n")
    print(f"report: {md_path} and {len(list(cfg.out_dir.glob('*.png')))} figure(s) in {cfg.out_dir}",
          file=sys.stderr)
    return 0


def cli(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formflight report",
                                 description="the paper's figures and results.md from run folders (MCAP only)")
    ap.add_argument("source", help="a run folder, an experiment folder, or a folder of experiment folders")
    ap.add_argument("--out", default=None, help="figure folder (default: SOURCE/report)")
    ap.add_argument("--markdown", default=None, help="where results.md goes (default: OUT/results.md)")
    ap.add_argument("--dpi", type=int, default=110)
    ap.add_argument("--beside", default=None, help="other runs of the same experiments (e.g. flown with "
                    "world.preset=\"ideal\"): their claims as two more columns of the claims table")
    a = ap.parse_args(argv)
    src = Path(a.source)
    out = Path(a.out) if a.out else src / "report"
    command = "formflight report " + " ".join(argv if argv is not None else sys.argv[1:])
    try:
        return main(ReportConfig(src, out, Path(a.markdown) if a.markdown else None, a.dpi, command,
                                 Path(a.beside) if a.beside else None))
    except FileNotFoundError as e:
        print(f"formflight report: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(cli())
