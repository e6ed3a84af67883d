"""Separation in the horizon QP and the shape schedule in flight (issue 13), pure and in process.

The constrained QP (agent/separation.py) with the configuration the fleet flies: its null space, the
fast path, a head-on pass checked against the full QP handed to PIQP, infeasibility and the brake
fallback, silent neighbours; a moving shape in eq. (7); then real AgentCores flying their references
exactly (tests/fleet_kinematic.py): the swap with a third robot in the crossing, a run-time change
equal to the scheduled one, a silent robot drifting in. Figures in docs/formation.md.
"""

from __future__ import annotations

import numpy as np
import piqp
import pytest

from formflight.agent.core import AgentCore
from formflight.agent.fsm import hold
from formflight.agent.horizon import HorizonConfig, RecedingHorizonPlanner
from formflight.agent.neighbours import NeighbourTable
from formflight.agent.separation import (
    Obstacle,
    SeparationConfig,
    SeparationInfeasible,
    failsafe_coast,
    obstacles_from,
)
from formflight.wire.formation_change import FormationChange
from formflight.wire.keys import Keys, parse_key
from formflight.wire.messages import FormationChangeRequest, WireError
from formflight.wire.poly import PiecewisePolynomial
from formflight.wire.scenario import load_scenario
from tests.fleet_kinematic import S, fly_kinematic

KEEP = SeparationConfig().keep_m  # 0.64 m: what the plans keep (min_separation 0.59 + margin 0.05)
_SHAPE = '{"2" = [-1.2, 0.75, 0.0, 0.0], "3" = [-1.2, -0.75, 0.0, 0.0], "4" = [-2.4, 0.0, 0.0, 0.0]}'
SWAPPED = {"2": (-1.2, -0.75, 0.0, 0.0), "3": (-1.2, 0.75, 0.0, 0.0), "4": (-1.2, 0.0, 0.0, 0.0)}
COURSE = ["leader.keyframes=[[0.0, 0.0, 1.0, 0.0], [1.5, 0.0, 1.0, 0.0]]", "leader.duration_s=6.0",
          "leader.start_s=3.0", "schedule.takeoff_s=1.5", "schedule.goto_s=1.0", "fleet.duration_s=9.2"]
SWAP_BASE = [*COURSE, f"formation.shape={_SHAPE}", "robot[1].start=[-1.2, 0.75, 0.0, 0.0]",
             "robot[2].start=[-1.2, -0.75, 0.0, 0.0]", "robot[3].start=[-2.4, 0.0, 0.0, 0.0]"]
SWAP_CHANGE = ("formation.change=[{t_s = 4.0, transition_s = 3.0, shape = {"
               + ", ".join(f'"{k}" = {list(v)}' for k, v in SWAPPED.items()) + "}}]")


def _planner() -> RecedingHorizonPlanner:
    return RecedingHorizonPlanner(HorizonConfig(separation=SeparationConfig()))


def _at_rest(x) -> np.ndarray:
    d = np.zeros((4, 4))
    d[0] = x
    return d


def _moving(x, v) -> np.ndarray:
    d = _at_rest(x)
    d[1, :3] = v
    return d


# ----------------------------------------------------------------------------- the constrained QP


def test_null_space_is_h_orthonormal_and_keeps_the_initial_state():
    pl = _planner()
    sep = pl.separation
    n_leg = np.linalg.solve(pl._to_seconds, sep.null)  # the basis in the planner's Legendre coefficients
    np.testing.assert_allclose(n_leg.T @ pl._hess @ n_leg, np.eye(sep.r), atol=1e-8)
    np.testing.assert_allclose(pl._amat @ n_leg, 0.0, atol=1e-9)
    assert sep.r == 8  # degree 11 with position, velocity, acceleration and jerk fixed at t_c
    assert sep.tau_s[0] >= 0.15 and np.diff(sep.tau_s).min() >= 0.045 - 1e-12 and sep.tau_s[-1] <= 1.5


def test_no_neighbour_in_reach_is_the_unconstrained_plan_exactly():
    pl = _planner()
    target = hold(0, [2.0, 0.0, 1.0, 0.0])
    far = Obstacle(3, hold(0, [0.0, 3.0, 1.0, 0.0]))
    free = pl.update(0, _at_rest([0.0, 0.0, 1.0, 0.0]), {1: target}, {1: 1.0}, {1: np.zeros(4)})
    assert pl.last_separation == "off"
    with_obstacle = pl.update(0, _at_rest([0.0, 0.0, 1.0, 0.0]), {1: target}, {1: 1.0}, {1: np.zeros(4)},
                              obstacles=[far], own_id=2)
    assert pl.last_separation == "free" and pl.separation.last_rows == 0
    np.testing.assert_array_equal(free.coeffs, with_obstacle.coeffs)


def _full_qp(pl, t_c, initial, plans, weights, shape_to, obstacle, lin_p, lin_v, own_id):
    """The same linearised problem without the null-space reduction: eq. (7)'s cost and equalities in the
    planner's Legendre coefficients, the separation rows on the wire's coefficients, all to PIQP."""
    sep = pl.separation
    d = pl._initial(initial)
    lin = pl._lin @ pl._samples(t_c, d, plans, weights, shape_to)  # (nv, 4)
    nv = pl._hess.shape[0]
    obs_p = obstacle.plan.evaluate(t_c + sep.tau_ns)[None, :, :3]
    obs_v = obstacle.plan.evaluate(t_c + sep.tau_ns, 1)[None, :, :3]
    n = sep._normals(lin_p, lin_v, obs_p, obs_v, own_id, np.array([obstacle.id]))[0]  # (K, 3)
    rows = sep.rows[0] @ pl._to_seconds  # positions at the samples per Legendre coefficient
    g = np.hstack([n[:, a:a + 1] * rows for a in range(3)])  # (K, 3 nv)
    h = KEEP + np.einsum("ka,ka->k", n, obs_p[0])
    solver = piqp.DenseSolver()
    solver.settings.verbose = False
    solver.settings.eps_abs = solver.settings.eps_rel = 1e-10
    solver.setup(np.asfortranarray(np.kron(np.eye(3), 2.0 * pl._hess)), -2.0 * lin[:, :3].T.reshape(-1),
                 np.asfortranarray(np.kron(np.eye(3), pl._amat)),
                 np.concatenate([np.r_[d[:, a], np.zeros(pl._amat.shape[0] - d.shape[0])] for a in range(3)]),
                 np.asfortranarray(g), h, np.full(h.size, np.inf))
    assert solver.solve() == piqp.PIQP_SOLVED
    return pl._to_seconds @ np.asarray(solver.result.x).reshape(3, nv).T  # (nv, 3) wire coefficients


def test_head_on_pass_keeps_the_distance_keeps_right_and_is_the_full_qps_optimum():
    """Asked to fly straight through a hovering robot, the plan keeps KEEP from it at every sample, starts
    from the same state, passes on its right (heading +x: to −y), and equals the full QP's answer."""
    pl = _planner()
    target = {1: hold(0, [2.0, 0.0, 1.0, 0.0])}
    wall = Obstacle(3, hold(0, [1.0, 0.0, 1.0, 0.0]))
    initial = _moving([0.0, 0.0, 1.0, 0.0], [0.6, 0.0, 0.0])
    prev = None
    for _ in range(4):  # replans at the same instant: the linearisation settles (sequential convex programming)
        plan = pl.update(0, initial, target, {1: 1.0}, {1: np.zeros(4)}, obstacles=[wall], previous=prev, own_id=2)
        assert pl.last_separation == "constrained"
        prev_used, prev = prev, plan
    tau = pl.separation.tau_ns
    gaps = np.linalg.norm(plan.evaluate(tau)[:, :3] - [1.0, 0.0, 1.0], axis=1)
    assert gaps.min() >= KEEP - 1e-6
    np.testing.assert_allclose(plan.derivatives(0, 3), initial, atol=1e-9)
    near = np.argmin(np.abs(plan.evaluate(tau)[:, 0] - 1.0))
    assert plan.evaluate(tau)[near, 1] < -0.3, "keeps right of the robot it meets"
    lin = prev_used.evaluate(tau)[:, :3], prev_used.evaluate(tau, 1)[:, :3]
    full = _full_qp(pl, 0, initial, target, {1: 1.0}, {1: np.zeros(4)}, wall, *lin, own_id=2)
    ours = plan.coeffs.transpose(0, 2, 1).reshape(-1, 4)[:, :3]
    np.testing.assert_allclose(ours, full, atol=1e-5 * np.abs(full).max())


def test_no_separated_plan_raises_and_the_fallback_brakes_along_the_previous_plan():
    pl = _planner()
    v = 1.0
    c = np.zeros((1, 4, 12))
    c[0, :, 0] = [0.0, 0.0, 1.0, 0.0]
    c[0, 0, 1] = v
    previous = PiecewisePolynomial(-50_000_000, np.array([1.5]), c)  # flying +x at 1 m/s
    initial = previous.derivatives(0, 3)
    blocker = Obstacle(3, hold(0, [0.3, 0.0, 1.0, 0.0]))  # 0.3 m ahead: inside KEEP before it can turn
    with pytest.raises(SeparationInfeasible):
        pl.update(0, initial, {1: previous}, {1: 1.0}, {1: np.zeros(4)}, obstacles=[blocker], previous=previous,
                  own_id=2)
    assert pl.last_separation == "infeasible"
    brake = pl.brake(0, initial, previous)
    np.testing.assert_allclose(brake.derivatives(0, 3), initial, atol=1e-9)
    end = brake.derivatives(int(1.5 * S), 1)
    assert np.linalg.norm(end[1, :3]) < 0.02, "at rest at the end of the horizon"
    T = 2.1875 * v / 2.5
    assert end[0, 0] == pytest.approx(initial[0, 0] + 0.5 * v * T, abs=0.005), "stops T/2 along the previous plan"
    ts = np.linspace(0, 1.5 * S, 31).astype(np.int64)
    assert np.abs(brake.evaluate(ts)[:, 1:3] - [0.0, 1.0]).max() < 1e-3, "stays on the previous plan's path"
    assert np.all(np.diff(brake.evaluate(ts)[:, 0]) > -1e-3), "never backs up"


def test_a_silent_neighbour_becomes_its_failsafe_column_with_a_capped_radius_and_is_never_forgotten():
    """Heard: its plan. Silent past silent_after_s: its plan with a growing radius (a lossy link) and its
    failsafe column near term (it may be dead). Past dead_after_s: the column only, all samples; the radius
    stops at silent_radius_max_m and the robot is never forgotten."""
    cfg = SeparationConfig()
    p = hold(0, [0.0, 0.0, 1.0, 0.0])
    heard = {2: (p, 0), 3: (p, 900_000_000)}

    def at(t):
        out: dict = {}
        for o in obstacles_from(heard, int(t * S), cfg):
            out.setdefault(o.id, []).append((o.plan is p, round(o.radius_m, 6), o.floor_m, o.lookahead_s))
        return out

    r1 = round(cfg.silent_growth_mps * (1.0 - cfg.silent_after_s), 6)
    assert at(0.2) == {2: [(True, 0.0, None, None)], 3: [(True, 0.0, None, None)]}
    assert at(1.0) == {2: [(True, r1, None, None), (False, r1, cfg.ground_z_m, cfg.column_lookahead_s)],
                       3: [(True, 0.0, None, None)]}
    assert at(1.2) == {2: [(False, 0.2375, cfg.ground_z_m, None)],
                       3: [(True, 0.0125, None, None), (False, 0.0125, cfg.ground_z_m, cfg.column_lookahead_s)]}
    assert at(1.5)[3] == [(True, 0.0875, None, None), (False, 0.0875, cfg.ground_z_m, cfg.column_lookahead_s)]
    assert at(30.0)[2] == [(False, cfg.silent_radius_max_m, cfg.ground_z_m, None)], "capped, never forgotten"
    assert {o.id for o in obstacles_from(heard, int(1.0 * S), cfg, exclude=[3])} == {2}
    cache: dict = {}
    first = obstacles_from(heard, int(1.2 * S), cfg, predictions=cache)[0].plan
    assert obstacles_from(heard, int(2.0 * S), cfg, predictions=cache)[0].plan is first, "built once"


def test_the_failsafe_coast_is_the_model_it_states_and_lands():
    """failsafe_coast against its closed form: level coast p0 + v0 τ (1 − e^(−Δ/τ)), the failsafe's
    descent through its v_z loop down to the ground, continuous in position and velocity."""
    cfg = SeparationConfig()
    c = np.zeros((1, 4, 8))
    c[0, :, 0] = [1.0, 2.0, 1.2, 0.3]
    c[0, 0, 1], c[0, 2, 1] = 0.8, 0.4  # flying +x at 0.8 m/s, climbing at 0.4 m/s when it falls silent
    last = PiecewisePolynomial(0, np.array([1.5]), c)
    coast = failsafe_coast(last, 0, cfg)
    t_f = int(cfg.silent_after_s * S)
    assert coast.t0_ns == t_f
    dt = np.linspace(0.0, 3.0, 61)
    got = coast.evaluate(t_f + np.round(dt * S).astype(np.int64))
    x0 = 1.0 + 0.8 * cfg.silent_after_s
    np.testing.assert_allclose(got[:, 0], x0 + 0.8 * cfg.coast_tau_s * (1 - np.exp(-dt / cfg.coast_tau_s)), atol=1e-3)
    r, k = cfg.descent_mps, cfg.descent_gain_per_s
    z = 1.2 + 0.4 * cfg.silent_after_s - r * dt + (0.4 + r) * (1 - np.exp(-k * dt)) / k
    np.testing.assert_allclose(got[:, 2], z, atol=1e-3)
    np.testing.assert_allclose(got[:, [1, 3]], [[2.0, 0.3]] * len(dt), atol=1e-12)
    end = coast.evaluate(coast.t_end_ns)
    assert end[2] == pytest.approx(cfg.ground_z_m, abs=1e-9), "it comes down"
    assert end[0] == pytest.approx(x0 + 0.8 * cfg.coast_tau_s, abs=0.02), "and stops after v0 τ"


def test_a_column_is_kept_clear_of_beside_it_and_above_its_top_only():
    """A robot level with a silent robot's column, or below it, is kept beside it (the plane is vertical:
    no path under a descending vehicle); one well above its top may pass over."""
    pl = _planner()
    cfg = pl.separation.cfg
    wreck = hold(0, [0.3, 0.0, 0.6, 0.0])  # a silent robot's predicted position, held
    col = Obstacle(2, wreck, 0.1, floor_m=0.0)
    for z0, beside in ((0.3, True), (1.0, True), (2.0, False)):  # asked to hover 0.3 m beside it
        x_to = hold(0, [0.6, 0.0, z0, 0.0])
        plan = pl.update(0, _at_rest([0.6 + 0.7, 0.0, z0, 0.0]), {1: x_to}, {1: 1.0}, {1: np.zeros(4)},
                         obstacles=[col], own_id=3)
        ps = plan.evaluate(np.round(pl.separation.tau_s * S).astype(np.int64))[:, :3]
        horiz = np.linalg.norm(ps[:, :2] - [0.3, 0.0], axis=1)
        if beside:
            assert horiz.min() >= cfg.keep_m + 0.1 - 1e-6, (z0, horiz.min())
        else:
            assert horiz.min() < 0.4 and ps[:, 2].min() >= 0.6 + 0.1 + cfg.keep_m - 1e-6 - 0.05, (z0, ps[:, 2].min())


def test_a_robot_inside_a_keep_that_appeared_around_it_gets_a_way_out():
    """An obstacle 0.4 m away (inside the 0.64 m keep: it appeared, or its radius grew): no SeparationInfeasible
    and no brake in place, but a plan whose distance grows at exit_speed_mps up to the keep."""
    pl = _planner()
    cfg = pl.separation.cfg
    wreck = Obstacle(2, hold(0, [0.4, 0.0, 1.0, 0.0]), 0.0, floor_m=0.0)
    stay = hold(0, [0.0, 0.0, 1.0, 0.0])  # asked to hold where it is, inside the keep
    plan = pl.update(0, _at_rest([0.0, 0.0, 1.0, 0.0]), {1: stay}, {1: 1.0}, {1: np.zeros(4)},
                     obstacles=[wreck], own_id=3)
    assert pl.last_separation == "constrained" and pl.last_way_out
    tau = pl.separation.tau_s
    gap = np.linalg.norm(plan.evaluate(np.round(tau * S).astype(np.int64))[:, :2] - [0.4, 0.0], axis=1)
    assert np.all(gap >= np.minimum(cfg.keep_m, 0.4 + cfg.exit_speed_mps * tau) - 1e-6), gap
    assert gap[-1] >= cfg.keep_m - 1e-6 and gap[0] < cfg.keep_m, "out by the horizon's end, not at once"


def test_a_moving_shape_enters_eq7_with_its_derivatives():
    """x_d⁽ʳ⁾ = x_j⁽ʳ⁾ − s_ij⁽ʳ⁾ at every sample while the shape moves (ShapeSchedule.s_samples)."""
    s = load_scenario("formation", [SWAP_CHANGE.replace("t_s = 4.0", "t_s = 0.5")])
    sch = s.shape_schedule()
    pl = _planner()
    c = np.zeros((1, 4, 8))
    c[0, :, 0] = [0.0, 0.0, 1.0, 0.2]
    c[0, 0, 1] = 0.5
    lead = PiecewisePolynomial(0, np.array([5.0]), c)
    t_c = int(1.2 * S)
    times = t_c + np.round(pl.sample_offsets_s * S).astype(np.int64)
    k = len(pl.config.kappa)
    shape_to = {1: sch.s_samples(2, 1, times, k)}
    got = pl._desired_samples(t_c, pl.sample_offsets_s, {1: lead}, {1: 1.0}, shape_to, 0.0)
    want = lead.derivatives(times, k).transpose(1, 0, 2) - sch.s_samples(2, 1, times, k)
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert np.abs(want[:, 1, 1]).max() > 0.3, "the shape really moves (ṡ in the velocity term)"


# ----------------------------------------------------------------------------- the fleet, in process


def _recovered(run) -> None:
    """Every run of infeasible replans (braking along the previous plan) ended within 0.5 s."""
    for t, i, _ in run.kinds("separation_infeasible"):
        back = [u for u, j, _ in run.kinds("separation_recovered") if j == i and u > t]
        assert back and back[0] - t <= 0.5 * S, (i, t / S)


def test_swap_with_a_third_in_the_crossing_keeps_apart_and_reaches_the_new_shape():
    run = fly_kinematic([*SWAP_BASE, SWAP_CHANGE])
    closest = {(a, b): run.min_distance(a, b, after_s=3.0) for a in run.p for b in run.p if a < b}
    assert min(closest.values()) >= KEEP - 0.005, closest  # the plans keep KEEP at the samples
    assert closest[(2, 3)] < 0.8, "2 and 3 really passed each other"
    assert run.worst_shape_error(8.0, 9.0) < 0.006  # the new shape within transition_s + 1 s (0.37 cm measured)
    for phase, at in (("start", 4.0), ("end", 7.0)):
        marks = [(t, i) for t, i, d in run.kinds("formation_change") if d["phase"] == phase]
        assert sorted(i for _, i in marks) == [1, 2, 3, 4] and {t for t, _ in marks} == {int(at * S)}
    _recovered(run)
    constrained = [a.separation_counts["constrained"] for i, a in run.agents.items() if i != 1]
    assert min(constrained) > 10, "the separation rows were active while they crossed"
    # without the separation rows the same change puts 2 and 3 at one point
    off = fly_kinematic([*SWAP_BASE, SWAP_CHANGE, "formation.separation=false"], until_s=7.0)
    assert off.min_distance(2, 3) < 0.05


def test_a_run_time_change_flies_as_the_scheduled_one():
    ch = FormationChange(4.0, 3.0, SWAPPED)

    def inject(t_ns, agents):
        if t_ns == 2 * S:
            for a in agents.values():
                assert a.on_formation_change(ch, t_ns, sender=0)

    live = fly_kinematic(SWAP_BASE, until_s=8.0, inject=inject)
    planned = fly_kinematic([*SWAP_BASE, SWAP_CHANGE], until_s=8.0)
    for i in live.p:
        np.testing.assert_allclose(live.p[i], planned.p[i], atol=1e-9)
    assert sorted(i for _, i, _ in live.kinds("formation_change_accepted")) == [1, 2, 3, 4]


def test_a_run_time_change_that_cannot_be_held_or_comes_too_late_is_refused():
    s = load_scenario("formation", SWAP_BASE)
    core = AgentCore(s, 2)
    same = dict(SWAPPED, **{"3": SWAPPED["2"]})
    assert not core.on_formation_change(FormationChange(4.0, 3.0, same), 2 * S)
    assert not core.on_formation_change(FormationChange(2.2, 3.0, SWAPPED), 2 * S)  # starts 0.2 s after arriving
    assert not core.on_formation_change(FormationChange(4.0, 3.0, SWAPPED), 2 * S, sender=3)  # a follower
    assert core.on_formation_change(FormationChange(4.0, 3.0, SWAPPED), 2 * S)
    assert not core.on_formation_change(FormationChange(6.0, 1.0, SWAPPED), 2 * S)  # overlaps the one accepted
    tight = dict(SWAPPED, **{"4": (-1.2, -0.3, 0.0, 0.0)})
    assert not core.on_formation_change(FormationChange(8.0, 1.0, tight), 2 * S)
    out = core.tick(2 * S + 10_000_000, None)
    got = [(k, d.get("reason", "")) for k, d in out.events if k.startswith("formation_change_")]
    assert [k for k, _ in got] == ["formation_change_refused"] * 3 + ["formation_change_accepted"] + [
        "formation_change_refused"] * 2
    assert "robots 2 and 3 are asked for the same point" in got[0][1]
    assert "less than 0.5 s after it arrived" in got[1][1]
    assert "from robot 3: only the leader (1) or an operator (0)" in got[2][1]
    assert "before the previous change has ended" in got[4][1]
    assert "robots 2 and 4 would be 0.450 m apart" in got[5][1]
    assert len(core.schedule.phases) == 1


def test_a_silent_robot_drifting_into_the_formation_touches_nobody():
    run = fly_kinematic([*COURSE, "failure=[{robot = 4, t_s = 4.0, kind = \"silent\", park = [1.2, 0.0, 1.0]}]"])
    closest = {(a, b): run.min_distance(a, b, after_s=3.0) for a in run.p for b in run.p if a < b}
    assert min(closest.values()) >= KEEP - 0.005, closest
    lead, p4 = run.p[1], run.p[4]
    late = run.t_ns >= 5 * S
    # it pressed into the formation, between 2 and 3 (1.2 m apart: no room to pass beside either)
    assert np.linalg.norm(p4[late] - lead[late], axis=1).min() < 1.0 and max(closest[(2, 4)], closest[(3, 4)]) < 0.7
    assert run.agents[4].separation_counts["constrained"] > 10, "its transfer was replanned around the others"


# ----------------------------------------------------------------------------- bookkeeping and the wire


def test_the_neighbour_table_keeps_every_robots_plan_and_follows_a_new_row():
    table = NeighbourTable(3, {1: 1.0}, failure_timeout_s=0.5, others=[1, 2, 4])
    for j in (1, 2, 4):
        assert table.on_plan(j, hold(0, [j, 0, 1, 0]), 0)
    table.update(0)
    assert table.weights == {1: 1.0} and set(table.plans) == {1} and set(table.heard()) == {1, 2, 4}
    table.set_row({1: 0.5, 2: 0.5})
    table.update(10)
    assert table.weights == {1: 0.5, 2: 0.5} and set(table.plans) == {1, 2}
    table.set_row({2: 1.0})  # robot 1 leaves the row: its plan is still kept for separation
    table.update(20)
    assert table.weights == {2: 1.0} and 1 in table.heard() and table.on_plan(1, hold(30, [1, 0, 1, 0]), 30)
    assert not table.isolated


def test_the_formation_change_message_and_key():
    keys = Keys("formation")
    assert keys.formation_change == "formflight/formation/formation/change"
    assert parse_key(keys.formation_change).kind == "formation/change"
    req = FormationChangeRequest(id=1, t_ns=5, t_s=4.0, transition_s=3.0, shape=SWAPPED, confidence="equal",
                                 graph={"2": (1,), "3": (1,), "4": (2, 3)})
    back = FormationChangeRequest.from_bytes(req.to_bytes())
    assert back.shape == SWAPPED and back.graph == {"2": (1,), "3": (1,), "4": (2, 3)} and back.t_s == 4.0
    import msgpack

    good = msgpack.unpackb(req.to_bytes())
    for change, field in ((lambda d: d.pop("shape"), "shape"), (lambda d: d.update(transition_s=0.0), "transition_s"),
                          (lambda d: d["shape"].update({"2": [0, 0, float("nan"), 0]}), "shape.2"),
                          (lambda d: d.update(graph={"4": "2"}), "graph"),
                          (lambda d: d.update(confidence=[[1.0, 0.0]]), "confidence")):
        bad = msgpack.unpackb(req.to_bytes())
        change(bad)
        with pytest.raises(WireError, match=f"FormationChangeRequest.{field}"):
            FormationChangeRequest.from_bytes(msgpack.packb(bad))
    assert good["id"] == 1
