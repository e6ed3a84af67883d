"""The report's measures: which trials there are, and what each figure and claim is computed from.

Pure functions of run data (tools.rundata.RunData, read from each run's MCAP) and the resolved
scenario; nothing here draws or writes. The errors themselves are tools.metrics' (the same as
``summary.json``'s); what each measure means is in tools.report's docstring. Times are fleet-clock
ns (``t_ns``) or seconds from the track start (``t_s``); errors in m.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from formflight.tools.metrics import (
    formation_target,
    pair_distances,
    pair_shape_error,
    planned_peaks,
    planned_speed_accel,
    stats,
    tracked_positions,
    tracking_error,
)
from formflight.tools.rundata import RunData
from formflight.wire.formation import Shape
from formflight.wire.formation_change import ShapeSchedule
from formflight.wire.scenario import Scenario, parse_scenario

__all__ = ["BREAKDOWN_P95_M", "PAPER_MEDIAN_M", "Trial", "Study", "discover", "median_tracking_error",
           "trial_row", "motion_samples", "motion_slopes", "formation_error", "fit_decay", "formation_decay",
           "pair_decay", "binned", "slope", "ground_contacts_while_tracking", "failure_detected_s", "has_schedule",
           "change_windows", "pair_distance_series", "moving_shape_series", "shape_reached_s"]

_NS = 1_000_000_000
BREAKDOWN_P95_M = 0.10
"""A trial "breaks down" when any robot's p95 tracking error exceeds this (m), or on a collision or a
ground contact while tracking."""
PAPER_MEDIAN_M = 0.027
"""The paper's median 3-D tracking error of the leader on its 16 s trial (m, Fig. 5b)."""
_END_SAMPLES = 50  # the "final" error is the median of the last 50 samples (0.5 s at 100 Hz)


@dataclass
class Trial:
    """One run of a study: its folder, resolved scenario and MCAP data, with the track window bound."""

    name: str
    study: str
    folder: Path
    scen: Scenario
    run: RunData

    @property
    def t0_ns(self) -> int:
        return int(round(self.scen.leader.start_s * _NS))

    @property
    def t1_ns(self) -> int:
        return int(round(self.scen.track_end_s * _NS))

    @property
    def rho(self) -> float:
        return float((self.scen.netem or {}).get("success_prob", 1.0))

    @property
    def end_ns(self) -> int:
        """Last truth sample of the run (a run that died early ends before the track does)."""
        return max((int(t[-1]) for t in self.run.truth_t.values() if len(t)), default=0)

    @property
    def complete(self) -> bool:
        return self.end_ns >= self.t1_ns

    @property
    def ids(self) -> list[int]:
        return [r.id for r in self.scen.vehicle_robots if r.id in self.run.truth_t]

    @cached_property
    def shape(self) -> Shape | ShapeSchedule:
        """The shape errors' target: the fixed shape, or the moving s(t) of a formation that changes."""
        return formation_target(self.scen, self.run)

    def paths(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t_ns, p_truth (n, 3), p_plan (n, 3)) of robot i over the track window."""
        return tracked_positions(self.run, i, self.t0_ns, self.t1_ns)

    def tracking_error(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(t_ns, tracking error in m) of robot i over the track window."""
        return tracking_error(self.run, i, self.t0_ns, self.t1_ns)

    def pair_error(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """(t_ns, position shape error in m) of pair {i, j} over the track window."""
        t, e, _ = pair_shape_error(self.run, self.shape, i, j, self.t0_ns, self.t1_ns)
        return t, e


@dataclass
class Study:
    name: str
    kind: str  # speed | network | failure | custom | single
    trials: list[Trial] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------
# Discovery


def _load_trial(folder: Path, study: str, name: str | None = None) -> Trial:
    mcap = folder / "run.mcap"
    if not mcap.exists():
        raise FileNotFoundError(f"{folder}: no run.mcap")
    run = RunData(mcap)
    # The world records the resolved scenario in its run_start event; scenario.json is the fallback
    # for runs recorded before it did.
    start = next((e for e in run.events if e.get("kind") == "run_start" and "scenario" in e.get("details", {})), None)
    if start is not None:
        scen = parse_scenario(start["details"]["scenario"], source=str(mcap))
    else:
        sj = folder / "scenario.json"
        if not sj.exists():
            raise FileNotFoundError(f"{folder}: neither a run_start scenario in run.mcap nor scenario.json")
        scen = parse_scenario(json.loads(sj.read_text()), source=str(sj))
    return Trial(name or folder.name, study, folder, scen, run)


def _infer_kind(trials: list[Trial]) -> str:
    if any(t.scen.failure for t in trials):
        return "failure"
    if any(t.scen.netem is not None for t in trials):
        return "network"
    return "speed" if len(trials) > 1 else "single"


def _load_study(folder: Path) -> Study:
    meta = json.loads((folder / "experiment.json").read_text())
    trials = [_load_trial(folder / t["name"], meta.get("study", "custom"), t["name"])
              for t in meta.get("trials", []) if (folder / t["name"] / "run.mcap").exists()]
    kind = meta.get("study", "custom")
    return Study(meta.get("name", folder.name), _infer_kind(trials) if kind == "custom" else kind, trials)


def discover(source: Path) -> list[Study]:
    """The studies under ``source`` (a run folder, an experiment folder, or a folder of them)."""
    source = Path(source)
    if (source / "run.mcap").exists():
        t = _load_trial(source, "single")
        return [Study(source.name, "single", [t])]
    if (source / "experiment.json").exists():
        return [_load_study(source)]
    studies = []
    for sub in sorted(p for p in source.iterdir() if p.is_dir()):
        if (sub / "experiment.json").exists():
            studies.append(_load_study(sub))
    if not studies:
        runs = [_load_trial(sub, "custom") for sub in sorted(source.iterdir()) if (sub / "run.mcap").exists()]
        if runs:
            studies.append(Study(source.name, _infer_kind(runs), runs))
    if not studies:
        raise FileNotFoundError(f"{source}: neither a run folder (run.mcap), an experiment folder "
                                "(experiment.json) nor a folder of those")
    order = {"speed": 0, "network": 1, "failure": 2}
    return sorted(studies, key=lambda s: order.get(s.kind, 3))


# ---------------------------------------------------------------------------------------------
# Tracking (Figs. 5, 6 and the per-trial table)


def median_tracking_error(trials: Sequence[Trial], i: int) -> float:
    """Median tracking error (m) of robot i over the track windows of ``trials``, samples merged; NaN
    when there is none."""
    errs = [tr.tracking_error(i)[1] for tr in trials]
    return stats(np.concatenate(errs) if errs else np.zeros(0)).get("median", float("nan"))


def _events(tr: Trial, kind: str) -> list[dict[str, Any]]:
    return [e for e in tr.run.events if e.get("kind") == kind]


def ground_contacts_while_tracking(tr: Trial) -> list[int]:
    """The robots that touched the ground during the track window."""
    return sorted({int(e.get("details", {}).get("robot", e.get("robot", -1))) for e in _events(tr, "ground_contact")
                   if tr.t0_ns <= int(e.get("t_ns", 0)) <= tr.t1_ns})


def trial_row(tr: Trial) -> dict[str, Any]:
    """A trial's line of the per-trial table: the leader's planned peaks ``vmax`` (m/s) and ``amax``
    (m/s²), its median tracking error, the worst robot's ``p95`` and ``max`` (m), the median formation
    shape error, collisions, ground contacts while tracking, and whether it ``broken`` down."""
    lid = tr.scen.leader_id
    vmax, amax = planned_peaks(tr.run, lid, tr.t0_ns, tr.t1_ns)
    st = {i: stats(tr.tracking_error(i)[1]) for i in tr.ids}
    nan = float("nan")
    p95 = float(np.max([s.get("p95", nan) for s in st.values()]))
    mx = float(np.max([s.get("max", nan) for s in st.values()]))
    _, fe = formation_error(tr)
    coll = len(_events(tr, "collision"))
    ground = ground_contacts_while_tracking(tr)
    return {"trial": tr.name, "duration_s": tr.scen.leader.duration_s, "vmax": vmax, "amax": amax,
            "leader_median": st[lid].get("median", nan), "p95": p95, "max": mx,
            "shape_median": stats(fe).get("median", nan), "collisions": coll, "ground": ground,
            "broken": p95 > BREAKDOWN_P95_M or coll > 0 or bool(ground)}


def motion_samples(tr: Trial) -> dict[str, np.ndarray]:
    """Per robot-sample over the track window: planned ``speed`` (m/s), planned ``accel`` (m/s²),
    ``track`` (tracking error, m), ``shape`` (the mean over the robot's pairs, m) and ``robot``."""
    out: dict[str, list[np.ndarray]] = {"speed": [], "accel": [], "track": [], "shape": [], "robot": []}
    ids = tr.ids
    for i in ids:
        t, err = tr.tracking_error(i)
        speed, accel = planned_speed_accel(tr.run, i, t)
        shp = np.zeros(len(t))
        n = 0
        for j in ids:
            if j == i:
                continue
            tj, e = tr.pair_error(i, j)
            # Align on i's samples (they share the world's ticks; missing ones stay NaN).
            idx = np.searchsorted(tj, t)
            ok = (idx < len(tj)) & (tj[np.minimum(idx, len(tj) - 1)] == t)
            col = np.full(len(t), np.nan)
            col[ok] = e[idx[ok]]
            shp += col
            n += 1
        out["speed"].append(speed)
        out["accel"].append(accel)
        out["track"].append(err)
        out["shape"].append(shp / max(n, 1))
        out["robot"].append(np.full(len(t), i))
    res = {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}
    keep = np.isfinite(res["speed"]) & np.isfinite(res["track"]) & np.isfinite(res["shape"])
    return {k: v[keep] for k, v in res.items()}


def slope(x: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope dy/dx of a line through (x, y); NaN for fewer than 3 points or constant x."""
    if len(x) < 3 or np.ptp(x) == 0:
        return float("nan")
    return float(np.polyfit(x, y, 1)[0])


def motion_slopes(samples: dict[str, np.ndarray]) -> dict[str, float]:
    """Slopes of the tracking and shape errors against planned speed and acceleration (Fig. 6):
    ``{track,shape}_slope_per_{speed,accel}`` in m per m/s and m per m/s²."""
    return {f"{what}_slope_per_{key}": slope(samples[key], samples[what])
            for key in ("speed", "accel") for what in ("track", "shape")}


def binned(x: np.ndarray, y: np.ndarray, edges: np.ndarray, min_n: int = 20):
    """(centres, mean, std, n) of y in bins of x; bins with fewer than min_n samples are NaN."""
    k = np.digitize(x, edges) - 1
    nb = len(edges) - 1
    mean, std, n = np.full(nb, np.nan), np.full(nb, np.nan), np.zeros(nb, int)
    for b in range(nb):
        yy = y[k == b]
        n[b] = yy.size
        if yy.size >= min_n:
            mean[b], std[b] = yy.mean(), yy.std()
    return 0.5 * (edges[:-1] + edges[1:]), mean, std, n


# ---------------------------------------------------------------------------------------------
# Convergence to the shape (Figs. 7, 8)


def formation_error(tr: Trial, pairs: Sequence[tuple[int, int]] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(t_s from the track start, mean pair shape error in m) over the track window, on the samples
    every pair has (all pairs of the trial's robots unless ``pairs`` is given)."""
    ids = tr.ids
    pairs = [(a, b) for k, a in enumerate(ids) for b in ids[k + 1:]] if pairs is None else list(pairs)
    cols, ts = [], None
    for i, j in pairs:
        t, e = tr.pair_error(i, j)
        if ts is None:
            ts = t
        common, ia, ib = np.intersect1d(ts, t, return_indices=True)
        cols = [c[ia] for c in cols] + [e[ib]]
        ts = common
    if ts is None:
        return np.zeros(0), np.zeros(0)
    return (ts - tr.t0_ns) * 1e-9, np.mean(cols, axis=0)


def fit_decay(t_s: np.ndarray, e: np.ndarray) -> dict[str, float]:
    """Fit e(t) = A·exp(−t/τ) + C (least squares); ``tau_s`` NaN when there is no decay to fit."""
    from scipy.optimize import curve_fit

    nan = {"A": float("nan"), "tau_s": float("nan"), "C": float("nan"), "r2": float("nan")}
    if len(t_s) < 10 or not np.all(np.isfinite(e)):
        return nan
    e0, e_end = float(np.mean(e[:5])), float(np.median(e[-max(5, len(e) // 10):]))
    if e0 <= e_end * 1.5:
        return nan  # nothing decays (already in shape, or diverging)
    # p0: τ where the error first falls below the 1/e point between its start and its end.
    below = np.nonzero(e < e_end + (e0 - e_end) / np.e)[0]
    tau0 = max(0.05, float(t_s[below[0]] - t_s[0]) if below.size else 1.0)

    def model(t, a, tau, c):
        return a * np.exp(-(t - t_s[0]) / tau) + c

    try:
        (a, tau, c), _ = curve_fit(model, t_s, e, p0=(e0 - e_end, tau0, e_end),
                                   bounds=([0.0, 1e-3, 0.0], [np.inf, 1e3, np.inf]), maxfev=20000)
    except (RuntimeError, ValueError):
        return nan
    res = e - model(t_s, a, tau, c)
    r2 = 1.0 - float(np.sum(res**2) / max(np.sum((e - e.mean()) ** 2), 1e-30))
    return {"A": float(a), "tau_s": float(tau), "C": float(c), "r2": r2}


def _decay(t_s: np.ndarray, e: np.ndarray) -> dict[str, float]:
    """:func:`fit_decay` plus the error at the first sample (``e0_m``) and at the end (``e_end_m``)."""
    return {**fit_decay(t_s, e), "e0_m": float(e[0]) if len(e) else float("nan"),
            "e_end_m": float(np.median(e[-_END_SAMPLES:])) if len(e) else float("nan")}


def formation_decay(tr: Trial) -> dict[str, float]:
    """The decay fit of the formation shape error (Fig. 7) with the trial's ``rho``, ``e0_m``, ``e_end_m``."""
    return {**_decay(*formation_error(tr)), "rho": tr.rho}


def pair_decay(tr: Trial, i: int, j: int) -> dict[str, float]:
    """The decay fit of pair {i, j}'s shape error from the track start (Fig. 8), with ``e0_m``, ``e_end_m``."""
    t, e = tr.pair_error(i, j)
    return _decay((t - tr.t0_ns) * 1e-9, e)


def failure_detected_s(tr: Trial, failed: int, t_fail_ns: int) -> dict[int, float]:
    """Per remaining robot: seconds from the failure until its confidence weight for ``failed`` is 0."""
    out: dict[int, float] = {}
    for i, rows in tr.run.status.items():
        if i == failed:
            continue
        for d in rows:
            w = d.get("weights", {})
            if int(d.get("t_ns", 0)) >= t_fail_ns and float(w.get(str(failed), w.get(failed, 1.0))) == 0.0:
                out[i] = (int(d["t_ns"]) - t_fail_ns) * 1e-9
                break
    return out


# ---------------------------------------------------------------------------------------------
# Formation changes and separation (issue 13; docs/formation.md)


def has_schedule(tr: Trial) -> bool:
    """Whether the trial's formation changed shape (scheduled or at run time)."""
    return isinstance(tr.shape, ShapeSchedule) and bool(tr.shape.phases)


def change_windows(tr: Trial) -> list[tuple[float, float]]:
    """(start, end) of every change of the trial's schedule, in s from the track start."""
    if not has_schedule(tr):
        return []
    return [((a - tr.t0_ns) * 1e-9, (b - tr.t0_ns) * 1e-9) for a, b in tr.shape.boundaries_ns()]


def pair_distance_series(tr: Trial) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """``{(i, j): (t_s from the track start, centre distance in m)}`` over the whole run, from truth."""
    return {k: ((t - tr.t0_ns) * 1e-9, d) for k, (t, d) in pair_distances(tr.run).items()}


def moving_shape_series(tr: Trial) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """``{(i, j): (t_s from the track start, position shape error in m against s_ij(t))}`` over the track."""
    ids = tr.ids
    return {(i, j): ((t - tr.t0_ns) * 1e-9, e) for a, i in enumerate(ids) for j in ids[a + 1:]
            for t, e in [tr.pair_error(i, j)]}


def shape_reached_s(tr: Trial, tol_m: float) -> list[float]:
    """Per change: seconds from the end of its transition until every pair stays within ``tol_m`` of the
    moving target s(t) (to the next change or the track's end); negative when reached before the end;
    NaN when never."""
    series = moving_shape_series(tr)
    if not series:
        return []
    t = next(iter(series.values()))[0]
    worst = np.max([np.interp(t, ts, e) for ts, e in series.values()], axis=0)
    wins = change_windows(tr)
    out = []
    for k, (a, b) in enumerate(wins):
        stop = wins[k + 1][0] if k + 1 < len(wins) else t[-1]
        m = (t >= a) & (t <= stop)
        tt, ww = t[m], worst[m]
        bad = np.nonzero(ww >= tol_m)[0]
        if bad.size == 0:
            out.append(a - b)
        elif bad[-1] + 1 < tt.size:
            out.append(float(tt[bad[-1] + 1] - b))
        else:
            out.append(float("nan"))
    return out
