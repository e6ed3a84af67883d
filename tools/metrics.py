"""The errors of a run and their statistics: the one definition behind ``summary.json`` and the report.

- **tracking error** of robot i at its truth sample t: ‖p_i(t) − p_i,plan(t)‖ in ℝ³ (m), where
  p_i,plan is the latest plan robot i had sent by t (:meth:`RunData.plan_in_force`: the leader's
  minimum-snap plan, eq. 3, a follower's horizon plan, eq. 7). NaN before its first plan.
- **pair shape error** of {i, j} at a truth sample both robots have: position ‖(p_j − p_i) − s_ij‖ (m,
  the position part of s_ij, Sect. 3) and yaw |wrap(ψ_j − ψ_i − s_ij,ψ)| (rad, in [0, π]; wrapped
  to (−π, π] first, so 179° and −179° are 2° apart), from truth. When the scenario has a shape schedule
  (``[[formation.change]]``), s_ij is the moving target s_ij(t) at that sample (:func:`formation_target`
  returns the schedule then); run-time changes are read back from the agents' ``formation_change_accepted``
  events (:func:`run_schedule`).
- **pair distance** of {i, j}: ‖p_j − p_i‖ between centres (m), from truth; compared with
  ``formation.min_separation_m``.
- **planned speed / acceleration** of robot i at t: ‖v_i,plan(t)‖ (m/s) and ‖a_i,plan(t)‖ (m/s²) in ℝ³,
  derivatives of the same plan in force; a plan's **peaks** are their maxima on a 10 ms grid.
- **statistics**: median, p95, max, mean, rms and n of the finite samples.

Windows ``[t0_ns, t1_ns]`` are fleet-clock nanoseconds, both ends included. Pure: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np

from formflight.tools.rundata import RunData
from formflight.wire.config import ScenarioError
from formflight.wire.formation import Shape
from formflight.wire.formation_change import FormationChange, ShapeSchedule
from formflight.wire.geometry import wrap_angle, yaw_of
from formflight.wire.scenario import Scenario

__all__ = ["stats", "formation_shape", "shape_error", "tracked_positions", "tracking_error", "pair_shape_error",
           "planned_speed_accel", "planned_peaks", "formation_target", "run_schedule", "pair_distances",
           "min_pair_distances", "moving_shape_error"]

_PEAK_STEP_NS = 10_000_000  # the grid the planned peaks are taken on (the control period)


def stats(x: np.ndarray) -> dict[str, float]:
    """``median``, ``p95``, ``max``, ``mean``, ``rms`` (units of x) and ``n`` of the finite samples of x;
    ``{}`` when there is none."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {}
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "max": float(np.max(x)),
            "mean": float(np.mean(x)), "rms": float(np.sqrt(np.mean(x**2))), "n": int(x.size)}


def formation_shape(scen: Scenario) -> Shape:
    """The scenario's shape vectors s_ij at the start (the leader alone when it has no ``[formation]``)."""
    f = scen.formation
    return Shape.from_leader(scen.leader_id, {} if f is None else {int(k): v for k, v in f.shape.items()})


def formation_target(scen: Scenario, run: RunData | None = None) -> Shape | ShapeSchedule:
    """What the shape error is measured against: the fixed shape, or the shape schedule (the moving
    target s_ij(t)) when the formation changes — scheduled, or at run time in ``run`` (:func:`run_schedule`)."""
    f = scen.formation
    if f is not None and (f.change or (run is not None and _accepted(run))):
        return run_schedule(scen, run)
    return formation_shape(scen)


def _accepted(run: RunData) -> list[dict]:
    """The run-time changes the fleet adopted, once each (every agent reports the same one)."""
    seen, out = set(), []
    for ev in run.events:
        d = ev.get("details", {})
        if ev.get("kind") == "formation_change_accepted" and d.get("change") not in seen:
            seen.add(d.get("change"))
            out.append(d)
    return out


def run_schedule(scen: Scenario, run: RunData | None) -> ShapeSchedule:
    """The shape schedule the fleet flew: the scenario's, with the run-time changes the agents accepted."""
    sch = scen.shape_schedule()
    for d in sorted(_accepted(run) if run is not None else [], key=lambda d: d["change"]):
        shape = {str(k): tuple(v) for k, v in d["shape"].items()}
        ch = FormationChange(float(d["t_s"]), float(d["transition_s"]), shape)
        try:
            sch = sch.with_change(ch, 0)
        except ScenarioError:
            continue
    return sch


def shape_error(p_i: np.ndarray, q_i: np.ndarray, p_j: np.ndarray, q_j: np.ndarray,
                s_ij: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(‖(p_j − p_i) − s_ij[:3]‖ in m, |wrap(ψ_j − ψ_i − s_ij[3])| in rad) per row.

    ``p_*`` (n, 3) m, ``q_*`` (n, 4) ``[w, x, y, z]`` of the same instants, ``s_ij`` ``[dx, dy, dz, dψ]``.
    """
    s = np.asarray(s_ij, dtype=float)
    dp = np.asarray(p_j, dtype=float) - np.asarray(p_i, dtype=float) - s[:3]
    dyaw = wrap_angle(yaw_of(np.asarray(q_j, dtype=float)) - yaw_of(np.asarray(q_i, dtype=float)) - s[3])
    return np.linalg.norm(dp, axis=1), np.abs(dyaw)


def _window(t: np.ndarray, t0_ns: int, t1_ns: int) -> np.ndarray:
    return (t >= t0_ns) & (t <= t1_ns)


def tracked_positions(run: RunData, i: int, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_ns (n,), p_truth (n, 3) m, p_plan (n, 3) m) of robot i at its truth samples in the window;
    empty when robot i has no truth."""
    t = run.truth_t.get(i)
    if t is None:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    m = _window(t, t0_ns, t1_ns)
    return t[m], run.truth_p[i][m], run.plan_in_force(i, t[m])[:, :3]


def tracking_error(run: RunData, i: int, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns, ‖p_truth − p_plan‖ in m) of robot i over the window, against the plan in force."""
    t, p, d = tracked_positions(run, i, t0_ns, t1_ns)
    return t, np.linalg.norm(p - d, axis=1)


def pair_shape_error(run: RunData, shape: Shape | ShapeSchedule, i: int, j: int, t0_ns: int,
                     t1_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_ns, position error in m, yaw error in rad) of pair {i, j} (:func:`shape_error` against
    ``shape.s(i, j)``, or a schedule's moving s_ij(t) at each sample) on the truth samples both robots
    have in the window."""
    common, ia, ja = np.intersect1d(run.truth_t[i], run.truth_t[j], return_indices=True)
    m = _window(common, t0_ns, t1_ns)
    ia, ja = ia[m], ja[m]
    if isinstance(shape, ShapeSchedule):
        s = shape.s_samples(i, j, common[m])[:, 0, :]
        dp = run.truth_p[j][ja] - run.truth_p[i][ia] - s[:, :3]
        dyaw = wrap_angle(yaw_of(run.truth_q[j][ja]) - yaw_of(run.truth_q[i][ia]) - s[:, 3])
        return common[m], np.linalg.norm(dp, axis=1), np.abs(dyaw)
    e, ey = shape_error(run.truth_p[i][ia], run.truth_q[i][ia], run.truth_p[j][ja], run.truth_q[j][ja],
                        shape.s(i, j))
    return common[m], e, ey


def _pairs(run: RunData) -> list[tuple[int, int]]:
    ids = sorted(run.truth_t)
    return [(a, b) for k, a in enumerate(ids) for b in ids[k + 1:]]


def pair_distances(run: RunData, t0_ns: int | None = None,
                   t1_ns: int | None = None) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """``{(i, j): (t_ns, ‖p_j − p_i‖ in m)}`` for every pair of robots with truth, on the samples both
    have (within the window when given)."""
    out = {}
    for i, j in _pairs(run):
        common, ia, ja = np.intersect1d(run.truth_t[i], run.truth_t[j], return_indices=True)
        m = _window(common, -1 if t0_ns is None else t0_ns, np.iinfo(np.int64).max if t1_ns is None else t1_ns)
        out[(i, j)] = (common[m], np.linalg.norm(run.truth_p[j][ja[m]] - run.truth_p[i][ia[m]], axis=1))
    return out


def min_pair_distances(run: RunData, t0_ns: int | None = None,
                       t1_ns: int | None = None) -> dict[tuple[int, int], float]:
    """The closest approach of every pair's centres (m, from truth) over the run or the window."""
    return {k: float(d.min()) if d.size else float("nan") for k, (_, d) in pair_distances(run, t0_ns, t1_ns).items()}


def moving_shape_error(run: RunData, scen: Scenario, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns, the worst pair's position shape error in m) against the moving target s(t) of the run's
    schedule (:func:`run_schedule`), on the samples every pair has in the window."""
    sch = run_schedule(scen, run)
    ts, worst = None, None
    for i, j in _pairs(run):
        t, e, _ = pair_shape_error(run, sch, i, j, t0_ns, t1_ns)
        if ts is None:
            ts, worst = t, e
            continue
        common, ia, ib = np.intersect1d(ts, t, return_indices=True)
        ts, worst = common, np.maximum(worst[ia], e[ib])
    if ts is None:
        return np.zeros(0, np.int64), np.zeros(0)
    return ts, worst


def planned_speed_accel(run: RunData, i: int, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(‖v‖ in m/s, ‖a‖ in m/s²) of robot i's plan in force at each time (NaN before its first plan)."""
    v = run.planned_derivative(i, t_ns, 1)[:, :3]
    a = run.planned_derivative(i, t_ns, 2)[:, :3]
    return np.linalg.norm(v, axis=1), np.linalg.norm(a, axis=1)


def planned_peaks(run: RunData, i: int, t0_ns: int, t1_ns: int) -> tuple[float, float]:
    """(peak planned speed in m/s, peak planned acceleration in m/s²) of robot i over the window, on a
    10 ms grid; NaN when no plan of robot i is in force there."""
    v, a = planned_speed_accel(run, i, np.arange(t0_ns, t1_ns + 1, _PEAK_STEP_NS, dtype=np.int64))
    if not np.isfinite(v).any():
        return float("nan"), float("nan")
    return float(np.nanmax(v)), float(np.nanmax(a))
