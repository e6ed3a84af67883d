"""Everything one robot decides at each control tick, with no I/O: the agent process shell feeds it
states and neighbours' plans and publishes what it returns (DESIGN.md: pure cores, thin shells).

Per tick (100 Hz): neighbour bookkeeping (followers), replanning (followers at ``replan_hz``: the
receding-horizon QP of eq. 7), the flight state machine (which polynomial to track now), and the
SE(3) position loop of eq. (2). The leader plans once by minimum snap (eq. 3) and re-broadcasts its
whole trajectory at ``leader.rebroadcast_hz``.

Beyond the paper (docs/formation.md): the shape vectors and confidence rows follow the scenario's
shape schedule (and run-time changes, :meth:`AgentCore.on_formation_change`), every agent marks each
change's start and end with a ``formation_change`` event; a follower's QP keeps its separation from
every robot's plan (and from a silent one's last plan, with a growing radius), brakes along its
previous plan when no separated plan exists (``separation_infeasible``), and a silent failed follower
replans its transfer to its park point around the others' plans.
"""

from __future__ import annotations

import math
from bisect import bisect_left, insort
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formflight.agent.fsm import FlightPhase, FlightSchedule, FlightStateMachine, smooth_transfer
from formflight.agent.horizon import HorizonConfig, RecedingHorizonPlanner
from formflight.agent.minsnap import MinimumSnapPlanner, MinSnapOptions
from formflight.agent.neighbours import NeighbourTable
from formflight.agent.predictor import InnerLoopModel, PredictorConfig, StatePredictor
from formflight.agent.se3 import (
    AttitudeCommand,
    PositionGains,
    SE3PositionController,
    attitude_error,
    rate_error,
)
from formflight.agent.separation import SeparationConfig, SeparationInfeasible, obstacles_from
from formflight.wire.config import ScenarioError
from formflight.wire.formation_change import FormationChange, ShapeSchedule
from formflight.wire.geometry import quat_to_rot, quat_to_rot_rows, wrap_angle, yaw_of
from formflight.wire.messages import Plan
from formflight.wire.poly import PiecewisePolynomial
from formflight.wire.scenario import Scenario
from formflight.wire.vehicle import ROTOR_MODE_GAINS, FirmwareGains, mixer_matrix

__all__ = ["AgentCore", "TickOutput", "StateEstimate", "command_path_delay_s"]

_NS = 1_000_000_000
_CLEAR_OF_GROUND_M = 0.15  # above its ground height a taking-off robot counts as airborne
# A wreck slides in its own ground effect as it comes down (0.15 m measured, docs/formation.md): the touchdown
# keeps this much more from where its failsafe would bring it down than the separation keeps in flight.
_TOUCHDOWN_MARGIN_M = 0.15
# A broadcast plan covers this far ahead (s): a follower's horizon (1.5 s) after the failure timeout (1 s) of
# silence, beyond which it drops the sender anyway, with a margin.
_BROADCAST_SPAN_S = 3.0
# A leader goes back onto its course when its replan has converged this close (m, m/s): no step in its reference.
_BACK_ON_COURSE = 0.002


_SOLVE_WINDOW = 10_000  # solve times the status percentiles are over (8 min of replans at 20 Hz)
_END_SOLVES = 2_000  # the last solve times agent_end reports


def _floats(x) -> list[float]:
    """A 3- or 4-vector as a list of floats (the 100 Hz loop's currency)."""
    return x.tolist() if isinstance(x, np.ndarray) else [float(c) for c in x]


def _thrust_axis_and_rate(q_d, w_d) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """b_d = R_d e3 and ḃ_d = R_d(Ω_d × e3) of a command (q_d [w, x, y, z], Ω_d body rad/s), in floats."""
    r0, r1, r2 = quat_to_rot_rows(q_d)
    u0, u1 = w_d[1], -w_d[0]  # Ω_d × e3 = (Ω_y, −Ω_x, 0): only R_d's first two columns act on it
    return (r0[2], r1[2], r2[2]), (r0[0] * u0 + r0[1] * u1, r1[0] * u0 + r1[1] * u1, r2[0] * u0 + r2[1] * u1)


def _percentile_us(ranked: list[float], q: float) -> float:
    """``np.percentile(np.asarray(x) * 1e6, q)`` of the ascending list ``ranked`` (numpy's default, linear
    method, with its float operations: the same number) without sorting at every status."""
    n = len(ranked)
    vi = (n - 1) * (q / 100)
    if vi >= n - 1:
        return ranked[-1] * 1e6
    k = math.floor(vi)
    g = vi - k
    a, b = ranked[k] * 1e6, ranked[k + 1] * 1e6
    d = b - a
    return b - d * (1 - g) if g >= 0.5 else a + d * g


def command_path_delay_s(s: Scenario) -> float:
    """The command path delay the agent assumes (s): ``control.cmd_delay_ms`` if given, else the
    expected delay of the emulated command radio (``[netem.vehicle].cmd``, or the "lab" preset's
    radio: latency + mean jitter + airtime of one command), else 0 (in lockstep the world applies a
    command at the tick it answers).
    """
    if s.control.cmd_delay_ms is not None:
        return s.control.cmd_delay_ms * 1e-3
    cmd = s.vehicle_links.get("cmd")  # [netem.vehicle].cmd, or the lab preset's radio
    if cmd is None:
        return 0.0
    from formflight.wire.messages import Command

    mean_jitter = {"uniform": 0.5, "exponential": 1.0}.get(cmd.jitter_dist, 0.0) * cmd.jitter_ms
    airtime = 0.0
    if cmd.bandwidth_bps:
        size = len(Command(id=1, seq=1, t_ns=0, mode="attitude", thrust=5.0, q_d=np.array([1.0, 0, 0, 0]),
                           w_d=np.zeros(3), f=np.zeros(4)).to_bytes())
        airtime = 8.0 * (size + cmd.overhead_bytes) / cmd.bandwidth_bps
    return (cmd.delay_ms + mean_jitter) * 1e-3 + airtime


@dataclass(frozen=True, eq=False)
class StateEstimate:
    """What the robot knows of itself this tick (from ``state/<i>``): ``t_ns`` the tick it answers,
    ``measured_ns`` when the sample was taken if older (``State.measured_ns``; None: at ``t_ns``)."""

    t_ns: int
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    w: np.ndarray
    measured_ns: int | None = None


@dataclass(eq=False)
class TickOutput:
    """What the shell publishes after a tick, in this order: plan, events, status, then the command."""

    mode: str  # "attitude" | "rotor" | "off"
    thrust_n: float = 0.0
    q_d: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    w_d: np.ndarray = field(default_factory=lambda: np.zeros(3))
    f: np.ndarray = field(default_factory=lambda: np.zeros(4))
    plan: PiecewisePolynomial | None = None  # to broadcast on plan/<i> this tick
    slot: bool = False  # this tick is a radio slot: the plan (if any) went out, then done/<i> (lockstep)
    events: list[tuple[str, dict[str, Any]]] = field(default_factory=list)
    status: dict[str, Any] | None = None


class AgentCore:
    """One robot's planner, FSM and position loop (leader, virtual leader or follower)."""

    def __init__(self, scenario: Scenario, robot_id: int) -> None:
        s = self.s = scenario
        self.id = robot_id
        self.robot = s.robot_by_id(robot_id)
        self.role = self.robot.role
        self.is_leader = self.role != "follower"
        self.has_vehicle = self.robot.has_vehicle
        self.params = s.model_params(robot_id)
        self.tick_ns = s.tick_ns
        self.status_ns = 100_000_000  # status at 10 Hz
        # Periodic work is due at the first tick at or after its time (a realtime agent that fell
        # behind skips ticks, and must not skip the work with them).
        self._due: dict[str, int] = {"status": 0, "rebroadcast": 0, "slot": 0}
        # Plans go on the radio only in the slots of this grid (a follower's replans are its ticks), so a
        # neighbour in lockstep waits for this robot only once a slot (docs/wire.md, done/<i>).
        self.slot_ns = s.plan_slot_ns
        c = s.control
        beta = c.rate_feedback if c.predict else 0.0  # needs the predicted acceleration
        gains = PositionGains.from_bandwidth(self.params.mass_kg, omega_n=c.omega_n_rad_s, zeta=c.zeta,
                                             max_tilt_rad=c.max_tilt_rad, rate_feedback=beta)
        if c.k_r is not None or c.k_v is not None:
            gains = PositionGains(k_r=c.k_r or gains.k_r, k_v=c.k_v or gains.k_v, max_tilt_rad=c.max_tilt_rad,
                                  rate_feedback=beta)
        firmware = FirmwareGains.of_world(s.world)
        # The agent's NOMINAL model of what sits below its loop (the world's vehicle may differ).
        self.inner = InnerLoopModel.from_vehicle(self.params, firmware)
        # (The lead models the firmware's attitude loop; in rotor mode the agent runs that loop itself.)
        self.controller = SE3PositionController(self.params, gains,
                                                self.inner if c.lead and c.mode == "attitude" else None)
        self.mixer_inv = np.linalg.inv(mixer_matrix(self.params.arm_m, self.params.yaw_coeff_m))
        # Rotor mode runs eq. (2)'s attitude loop here at 100 Hz, with gains for that rate (the firmware's
        # 1 kHz ones are too fast for a 10 ms hold on 5 ms old, filtered mocap rates).
        self._att_kR, self._att_kW = ROTOR_MODE_GAINS.absolute(self.params.inertia_kgm2)
        # Latency compensation (attitude mode: the predictor models the firmware's attitude loop).
        self.cmd_delay_ns = int(round(command_path_delay_s(s) * _NS))
        lat_ms = c.state_latency_ms if c.state_latency_ms is not None else s.world.mocap_latency_ms
        self.state_latency_ns = int(round(lat_ms * 1e6))
        self.predictor: StatePredictor | None = None
        if c.predict and c.mode == "attitude" and self.has_vehicle:
            self.predictor = StatePredictor(self.inner, PredictorConfig(
                sample_period_s=1.0 / s.world.mocap_hz, observer_poles_rad_s=tuple(c.observer_poles_rad_s),
                disturbance_max_mps2=c.disturbance_max_mps2, drag_rate=c.drag_rate))
        self.ground_z = math.nan  # measured height on the ground before takeoff
        sch = s.schedule
        self.track_start_ns = int(round(s.leader.start_s * _NS))
        self.track_end_ns = int(round(s.track_end_s * _NS))
        self.resume_pending = False
        self.fsm = FlightStateMachine(FlightSchedule(
            takeoff_at_ns=int(round(sch.takeoff_at_s * _NS)), takeoff_s=sch.takeoff_s, goto_s=sch.goto_s,
            track_start_ns=self.track_start_ns, track_end_ns=self.track_end_ns,
            hover_s=sch.hover_s, land_s=sch.land_s))
        # Solve times (s) of the last _SOLVE_WINDOW plans, so an hour's flight holds no more than a minute's;
        # solve_s also kept sorted, for the status percentiles.
        self.solve_s: deque[float] = deque(maxlen=_SOLVE_WINDOW)
        self._solve_sorted: list[float] = []
        self.solves = 0  # every plan solved, the window's or not
        self.solve_cpu_s: deque[float] = deque(maxlen=_END_SOLVES)  # the follower's QPs in CPU time (a loaded
        # host preempts the wall clock)
        self.plan_seq = 0
        self.last_plan: PiecewisePolynomial | None = None  # the plan this robot tracks (and broadcasts)
        self.transmitting = True
        self.failure = next((f for f in s.failure if f.robot == robot_id and f.kind == "silent"), None)
        self.failed = False
        kf = np.asarray(s.leader.keyframes, dtype=float)
        # Where the FSM brings the robot before tracking: its place in the shape, plus an optional
        # deliberate error (the paper's "large initial error" runs, Sect. 5.3).
        self.start_point = kf[0] + s.shape_vector(robot_id) + np.asarray(self.robot.initial_error, float)
        self.start_point[3] = wrap_angle(self.start_point[3])
        if self.is_leader:
            opts = MinSnapOptions(free_end_derivatives=s.leader.free_end_derivatives,
                                  max_speed_mps=s.leader.max_speed_mps, max_accel_mps2=s.leader.max_accel_mps2)
            self.minsnap = MinimumSnapPlanner(opts)
            self.last_plan = self.minsnap.plan(kf, s.leader.duration_s, t0_ns=self.track_start_ns)
            self._record_solve(self.minsnap.last_solve_s)
            self.rebroadcast_ns = int(round(_NS / s.leader.rebroadcast_hz))
        kbps = s.leader.radio_kbps
        self.radio_bytes_per_s = None if kbps is None else kbps * 1e3 / 8
        self._radio_sent: deque[tuple[int, int]] = deque()  # the leader's plans of the last second: (t_ns, bytes)
        f = s.formation
        self.schedule = s.shape_schedule() if f is not None else None
        self.listens_to: list[int] = []  # the robots whose plans this one takes (all others, for separation)
        self.horizon: RecedingHorizonPlanner | None = None
        self.separation: SeparationConfig | None = None
        if f is not None:
            if f.separation:
                self.separation = SeparationConfig(
                    min_separation_m=s.min_separation_m, margin_m=f.separation_margin_m,
                    silent_after_s=f.silent_after_s, silent_growth_mps=f.silent_growth_mps,
                    silent_radius_max_m=f.silent_radius_max_m, coast_tau_s=f.silent_coast_tau_s,
                    dead_after_s=max(f.failure_timeout_s, f.silent_after_s),
                    **({} if f.silent_descent_mps is None else {"descent_mps": f.silent_descent_mps}))
            hc = HorizonConfig(horizon_s=f.horizon_s, degree=f.degree, knots_s=tuple(f.knots_s),
                               continuity=f.continuity, separation=self.separation,
                               **({"kappa": tuple(f.kappa)} if f.kappa else {}))
            if not self.is_leader:
                self.horizon = RecedingHorizonPlanner(hc)
                self.rebroadcast_ns = self.slot_ns  # a follower's plan goes out at every replan (every slot)
                assert self.schedule is not None
                self.nominal_row = self.schedule.row(robot_id, 0)
                # the robots it hears, and those it keeps clear of (Scenario.listening: flat in N)
                self.listens_to = list(s.listening()[robot_id])
                self.neighbours = NeighbourTable(robot_id, self.nominal_row, f.failure_timeout_s,
                                                 others=self.listens_to)
                if self.separation is not None:
                    self.fsm.touchdown_keepouts = self._wreck_keepouts
            elif self.separation is not None and self.has_vehicle and s.listening()[robot_id]:
                # A flying leader keeps clear of a dead robot only (its course is the formation's reference;
                # the followers keep clear of it): the same QP with its course as x_d, near robots' columns.
                self.horizon = RecedingHorizonPlanner(hc)
                self.listens_to = list(s.listening()[robot_id])
                self.neighbours = NeighbourTable(robot_id, {}, f.failure_timeout_s, others=self.listens_to)
                self.fsm.touchdown_keepouts = self._wreck_keepouts
        self._course = self.last_plan if self.is_leader else None  # the leader's minimum-snap course
        self._avoiding = False  # the leader flies a replan around a dead robot, not its course
        self._changes_marked: set[tuple[int, str]] = set()  # (change, "start" | "end") events emitted
        self._pending_events: list[tuple[str, dict[str, Any]]] = []
        self._park_plan: PiecewisePolynomial | None = None  # a silent follower's transfer to its park point
        self._coasts: dict = {}  # the silent neighbours' failsafe predictions (agent/separation.py), built once
        self._seen: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}  # silent neighbours on the mocap
        self.separation_counts = {"constrained": 0, "infeasible": 0, "way_out": 0}
        self._infeasible_run = 0
        self.constrained_solve_s: deque[float] = deque(maxlen=_END_SOLVES)
        self._published: PiecewisePolynomial | None = None
        self.phase_prev = self.fsm.phase

    # -------------------------------------------------------------------------------- inputs
    def on_plan(self, sender: int, plan: PiecewisePolynomial, t_ns: int) -> None:
        """A neighbour's plan arrived (at fleet time ``t_ns``)."""
        if sender in self.listens_to:
            self.neighbours.on_plan(sender, plan, t_ns)

    def silent_neighbours(self, t_ns: int, ahead_s: float = 0.0) -> list[int]:
        """The robots this one keeps clear of that have sent no plan for ``silent_after_s``: the shell reads
        their mocap states for them (:meth:`on_seen`), and only for them. With ``ahead_s``: those that will
        count as silent within ``ahead_s`` if they stay quiet (the shell starts taking their states then)."""
        if self.separation is None or not self.listens_to:
            return []
        return self.neighbours.quiet(t_ns, int(round(max(0.0, self.separation.silent_after_s - ahead_s) * _NS)))

    def on_seen(self, robot: int, t_ns: int, p: np.ndarray, v: np.ndarray) -> None:
        """A silent robot's vehicle as the mocap saw it at ``t_ns`` (the lab's motion capture sees every
        vehicle, alive or not): its separation column starts there (agent/separation.py)."""
        self._seen[int(robot)] = (int(t_ns), np.asarray(p, float), np.asarray(v, float))

    def distrust(self, sender: int, t_ns: int) -> None:
        """The shell refused ``sender``'s plans repeatedly (shell.guard): weight 0 as for a failure."""
        if not self.is_leader:
            self.neighbours.distrust(sender, t_ns)

    def on_formation_change(self, change: FormationChange, t_ns: int, sender: int = 0) -> bool:
        """A run-time change (``formation/change``) arrived at fleet time ``t_ns``: adopted into the shape
        schedule, or refused (it does not come from the leader or an operator, does not start at least
        RUNTIME_LEAD_S ahead, overlaps a change, is inconsistent or cannot be held) and ignored; either way
        an event goes out with the next tick."""
        if self.schedule is None:
            return False
        try:
            if sender not in (0, self.s.leader_id):  # the ACL enforces it in the secure profile; this says so
                raise ScenarioError(f"formation/change from robot {sender}: only the leader ({self.s.leader_id}) "
                                    "or an operator (0) may change the formation")
            new = self.schedule.with_change(change, int(t_ns))
            self._check_subscribed(new)
            self.schedule = new
        except ScenarioError as e:
            self._pending_events.append(("formation_change_refused", {"reason": str(e)[:300], "from": int(sender),
                                                                      "t_s": float(change.t_s)}))
            return False
        self._pending_events.append(("formation_change_accepted", {
            "from": int(sender), "change": len(self.schedule.phases) - 1, "t_s": float(change.t_s),
            "transition_s": float(change.transition_s),
            "shape": {str(k): [float(x) for x in v] for k, v in change.shape.items()}}))
        return True

    def _check_subscribed(self, sched: ShapeSchedule) -> None:
        """A run-time change may not need a plan some follower does not take: subscriptions follow the
        scenario's schedule and are fixed at start (Scenario.listening). Every robot checks every robot,
        so all accept or all refuse. (A leader's robots taken are those it keeps clear of should they die:
        the ones near its slot in the scenario's schedule; a run-time change does not move them.)"""
        taken, needed = self.s.listening(), self.s.listening(sched)
        followers = {r.id for r in self.s.robot if r.role == "follower"}
        for i in sorted(needed):
            if i not in followers:
                continue
            missing = sorted(set(needed[i]) - set(taken[i]))
            if missing:
                raise ScenarioError(f"formation/change: robot {i} would need the plans of {missing}, which it does "
                                    "not take (put a change of graph or of neighbours in the scenario's "
                                    "formation.change)")

    # -------------------------------------------------------------------------------- one tick
    def tick(self, t_ns: int, est: StateEstimate | None) -> TickOutput:
        out = TickOutput(mode="off")
        out.slot = self._is_due("slot", t_ns, self.slot_ns)
        if est is None:  # virtual leader: no vehicle; it only plans and broadcasts
            p, yaw = self.start_point[:3], float(self.start_point[3])
        else:
            p, yaw = _floats(est.p), yaw_of(est.q)
        out.events.extend(self._pending_events)
        self._pending_events.clear()
        self._mark_changes(t_ns, out)
        self._failures(t_ns, p, yaw, out)
        if not self.is_leader:
            self._follower(t_ns, out)
        elif self.horizon is not None:
            self._leader_clear(t_ns, out)
        ref_poly = self.fsm.update(t_ns, p, yaw, self.last_plan, self.start_point)
        for ev in self.fsm.pop_events():
            out.events.append(("phase", {"old": ev.old.value, "new": ev.new.value, "reason": ev.reason}))
        self._broadcast(t_ns, ref_poly if self.has_vehicle else self.last_plan, out)
        flying = self.fsm.phase not in (FlightPhase.IDLE, FlightPhase.LANDED)
        if est is not None and self.predictor is not None:
            self._measure(est, p)
        if est is not None and flying:
            # State and plan at the instant this command reaches the vehicle (not the middle of its
            # 10 ms hold: with Ω_d fed forward the firmware already leads R_d through the hold, and the
            # middle measured 2x worse on the speed course, docs/control.md).
            # (In plain floats: on 3-vectors a numpy call costs more than its arithmetic, docs/performance.md.)
            t_act = t_ns + self.cmd_delay_ns if self.predictor is not None else t_ns
            ref = ref_poly.derivatives_list(t_act, 4)  # the rows of FlatReference.from_derivatives
            if self.predictor is not None:
                pp, pv, pa, pd, kappa, b3 = self.predictor.predict_floats(t_act)
                thrust, q_d, w_d = self.controller.update_floats(pp, pv, est.q, ref, disturbance=pd, thrust_axis=b3,
                                                                 acceleration=pa, effectiveness=kappa)
                # b_d = R_d e3 and its rate R_d(Ω_d × e3), as the firmware will track them.
                b_d, bdot_d = _thrust_axis_and_rate(q_d, w_d)
                self.predictor.command(t_act, thrust, b_d, bdot_d)
            else:
                thrust, q_d, w_d = self.controller.update_floats(p, _floats(est.v), est.q, ref)
            if self.s.control.mode == "attitude":
                out.mode, out.thrust_n, out.q_d, out.w_d = "attitude", thrust, np.array(q_d), np.array(w_d)
            else:
                cmd = AttitudeCommand(thrust_n=thrust, q_d=np.array(q_d), w_d=np.array(w_d))
                out.mode, out.f = "rotor", self._rotor_thrusts(est, cmd)
        elif self.predictor is not None:
            self.predictor.command(t_ns + self.cmd_delay_ns, 0.0, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
        if out.plan is not None:
            self.plan_seq += 1
        if self._is_due("status", t_ns, self.status_ns):
            out.status = self._status(t_ns)
        return out

    def _broadcast(self, t_ns: int, in_force: PiecewisePolynomial | None, out: TickOutput) -> None:
        """``plan/<i>`` is always the plan in force — what the robot flies now, in every phase (takeoff,
        goto, track, hover, land): sent when it changes and re-sent at the broadcast rate, so a
        neighbour, the recorder and every figure read the trajectory the vehicle really follows."""
        if not out.slot:  # a change made between slots goes out at the next one (at most a slot later)
            return
        due_at = self._due["rebroadcast"]
        due = self._is_due("rebroadcast", t_ns, self.rebroadcast_ns)
        # (On the ground before takeoff the FSM rebuilds its hold from the mocap at every tick: it goes out
        # once a slot, as the constant it is.)
        if self.transmitting and in_force is not None and (due or in_force is not self._published):
            # On the radio: the segments a receiver can use before the next broadcast (a leader's course is
            # ~1.3 kB whole; 57.6 kbps is the radio's), at the lowest exact degree.
            window = in_force.window(t_ns, _BROADCAST_SPAN_S).trimmed()
            if self.is_leader and self.radio_bytes_per_s is not None:
                # The radio's budget (leader.radio_kbps): a re-send that would put more than a second's worth
                # on the radio in the last second waits for a later slot (a 3 s window of a fast course is
                # ~0.9 kB: at 10 Hz, 74 kbps). A changed plan is what the robot flies: it always goes out.
                nbytes = Plan.size_of(window, "leader")
                sent = self._radio_sent
                while sent and sent[0][0] <= t_ns - _NS:
                    sent.popleft()
                if in_force is self._published and sum(n for _, n in sent) + nbytes > self.radio_bytes_per_s:
                    self._due["rebroadcast"] = due_at  # still due: the next slot tries again
                    return
                sent.append((t_ns, nbytes))
            self._published = in_force
            out.plan = window

    def _measure(self, est: StateEstimate, p: list[float]) -> None:
        """Hand the predictor this tick's sample (``p``: est.p as floats), stamped with when it was taken."""
        assert self.predictor is not None
        phase = self.fsm.phase
        if phase is FlightPhase.IDLE:
            self.ground_z = p[2]
        # Airborne once clear of the floor (the floor's push is no disturbance to learn); while
        # landing the estimate is held (ground effect near the floor, then the floor itself).
        clear = not math.isfinite(self.ground_z) or p[2] - self.ground_z > _CLEAR_OF_GROUND_M
        airborne = phase not in (FlightPhase.IDLE, FlightPhase.LANDED) and (phase is not FlightPhase.TAKEOFF or clear)
        t_meas = (est.measured_ns if est.measured_ns is not None else est.t_ns) - self.state_latency_ns
        self.predictor.measure(t_meas, p, est.v, airborne=airborne, integrate=phase is not FlightPhase.LAND)

    def _is_due(self, what: str, t_ns: int, period_ns: int) -> bool:
        """True once per period, at the first tick at or after the due time (on the period's grid)."""
        if t_ns < self._due[what]:
            return False
        self._due[what] = (t_ns // period_ns + 1) * period_ns
        return True

    def _rotor_thrusts(self, est: StateEstimate, cmd) -> np.ndarray:
        """Rotor mode: the whole of eq. (2) in the agent, at the state rate (slower; for study)."""
        R, R_d = quat_to_rot(est.q), quat_to_rot(cmd.q_d)
        J, kR, kW = self.params.inertia, self._att_kR, self._att_kW
        M = -kR * attitude_error(R, R_d) - kW * rate_error(R, R_d, est.w, cmd.w_d) + np.cross(est.w, J @ est.w)
        f = self.mixer_inv @ np.concatenate([[cmd.thrust_n], M])
        return np.clip(f, 0.0, self.params.thrust_max_n)

    def _failures(self, t_ns: int, p: np.ndarray, yaw: float, out: TickOutput) -> None:
        f = self.failure
        if f is None or self.failed or t_ns < int(round(f.t_s * _NS)):
            return
        self.failed, self.transmitting = True, False
        park = np.array(f.park if f.park is not None else self._default_park(t_ns, p), dtype=float)
        target = np.array([*park, yaw])
        cur = np.array([*p, yaw])
        if self.last_plan is not None:
            cur = self.last_plan.evaluate(t_ns)
        self.last_plan = smooth_transfer(t_ns, 3.0, cur, target)
        self._park_plan = self.last_plan
        self.fsm.command_hover(t_ns, "failure: silent, parking", hold_s=math.inf, plan=self.last_plan)
        out.events.append(("failure", {"failure": "silent", "park": park.tolist()}))

    def _mark_changes(self, t_ns: int, out: TickOutput) -> None:
        """The ``formation_change`` events: each change's start and end, once, at the first tick past them."""
        if self.schedule is None:
            return
        for k, (start, end) in enumerate(self.schedule.boundaries_ns()):
            for what, at in (("start", start), ("end", end)):
                if t_ns >= at and (k, what) not in self._changes_marked:
                    self._changes_marked.add((k, what))
                    ph = self.schedule.phases[k]
                    out.events.append(("formation_change", {"phase": what, "change": k, "t_s": start / _NS,
                                                            "transition_s": ph.dur_s,
                                                            "shape": {str(j): v.tolist() for j, v in
                                                                      ph.new_shape.vectors.items()}}))

    def _default_park(self, t_ns: int, p: np.ndarray) -> np.ndarray:
        """2 m further out from the leader, horizontally, at the same altitude: out of the formation."""
        lead = None if self.is_leader else self.neighbours.plans.get(self.s.leader_id)
        away = p[:2] - (lead.evaluate(t_ns)[:2] if lead is not None else np.zeros(2))
        n = float(np.linalg.norm(away))
        away = away / n if n > 1e-6 else np.array([0.0, 1.0])
        return np.array([p[0] + 2.0 * away[0], p[1] + 2.0 * away[1], p[2]])

    def _obstacles(self, t_ns: int) -> list:
        """Every robot this one keeps clear of, as the separation sees it at ``t_ns`` (agent/separation.py)."""
        assert self.separation is not None
        return obstacles_from(self.neighbours.heard(), t_ns, self.separation, predictions=self._coasts,
                              seen=self._seen)

    def _wreck_keepouts(self, t_ns: int) -> list[tuple[float, float, float]]:
        """Where a neighbour presumed dead comes down if its failsafe lands it (its predicted column's foot),
        with the radius the separation keeps from it plus the touchdown margin: no robot lands on a wreck.
        With a wreck about, the others' touchdowns too (where their plans hold: a robot moved off its own
        spot must not land on a neighbour's)."""
        assert self.separation is not None
        keep = self.separation.keep_m
        obstacles = self._obstacles(t_ns)
        wrecks = [(float(x), float(y), keep + o.radius_m + _TOUCHDOWN_MARGIN_M) for o in obstacles
                  if o.floor_m is not None and o.lookahead_s is None
                  for x, y in [o.plan.evaluate(o.plan.t_end_ns)[:2]]]
        if not wrecks:
            return []
        return wrecks + [(float(x), float(y), keep) for o in obstacles if o.floor_m is None
                         for x, y in [o.plan.evaluate(o.plan.t_end_ns)[:2]]]

    def _follower(self, t_ns: int, out: TickOutput) -> None:
        assert self.schedule is not None and self.horizon is not None
        row = self.schedule.row(self.id, t_ns)
        if row != self.nominal_row:  # a change blends the row (and may bring new neighbours in)
            self.nominal_row = row
            self.neighbours.set_row(row)
        for ev in self.neighbours.update(t_ns):
            out.events.append((f"neighbour_{ev.kind}", {"neighbour": ev.neighbour,
                                                        "weights": {str(k): v for k, v in ev.weights.items()}}))
            if ev.kind == "isolated" and not self.failed:
                # Hover in place until a neighbour is heard again (then track again), or until the
                # track window plus the scheduled hover is over (then land as planned).
                hold_s = max(0.0, (self.track_end_ns - t_ns) * 1e-9) + self.s.schedule.hover_s
                if self.fsm.command_hover(t_ns, "no neighbour left", hold_s=hold_s):
                    self.last_plan = None  # the next plan starts from the hover reference
                    self.resume_pending = True
        if self.failed:
            self._park(t_ns, out)
            return
        tracking = self.fsm.phase in (FlightPhase.GOTO_START, FlightPhase.TRACK) or (
            self.resume_pending and self.fsm.phase is FlightPhase.HOVER)
        if (not tracking or not self.track_start_ns <= t_ns < self.track_end_ns
                or not out.slot):
            return
        if self.neighbours.isolated:
            return
        if self.last_plan is not None and self.last_plan.covers(t_ns):
            initial = self.last_plan.derivatives(t_ns, 3)
        else:
            initial = self.fsm.reference_derivatives(t_ns, 3)
        weights = self.neighbours.weights
        plan = self._replan(t_ns, initial, self.neighbours.plans, weights, self._shape_to(t_ns, weights), out)
        self.last_plan = plan
        if self.resume_pending:
            self.resume_pending = False
            self.fsm.resume_track(t_ns, "neighbours heard again", plan)

    def _leader_clear(self, t_ns: int, out: TickOutput) -> None:
        """A leader keeps clear of a dead robot (a silent one's failsafe column) and of nothing else: while
        one comes within reach of its course it flies the horizon QP with its course as x_d (the followers
        follow its replans), and back on the course once that QP is free and it has converged onto it."""
        assert self.horizon is not None and self.separation is not None and self._course is not None
        if (self.fsm.phase is not FlightPhase.TRACK or not self.track_start_ns <= t_ns < self.track_end_ns
                or not out.slot or self.failed):
            return
        columns = [o for o in self._obstacles(t_ns) if o.floor_m is not None]
        if not columns and not self._avoiding:
            return
        src = self.last_plan if self.last_plan is not None and self.last_plan.covers(t_ns) else self._course
        initial = src.derivatives(t_ns, 3)
        plan = self._replan(t_ns, initial, {self.id: self._course}, {self.id: 1.0}, {self.id: np.zeros(4)}, out,
                            obstacles=columns)
        free = self.horizon.last_separation in ("free", "off")
        if not self._avoiding and free:
            return  # within reach of nothing: the course itself
        off = np.abs(initial[:2, :3] - self._course.derivatives(t_ns, 1)[:, :3]).max()
        if self._avoiding and free and off < _BACK_ON_COURSE:
            self.last_plan, self._avoiding = self._course, False
            out.events.append(("separation_leader", {"avoiding": False}))
            return
        if not self._avoiding:
            out.events.append(("separation_leader", {"avoiding": True, "robots": sorted({o.id for o in columns})}))
        self.last_plan, self._avoiding = plan, True

    def _shape_to(self, t_ns: int, weights) -> dict[int, np.ndarray]:
        """``{j: s_ij}`` for the replan at t_ns: constant vectors, or while a change moves the shape within
        the horizon, s_ij and its derivatives at the planner's sample times (eq. 7's derivative terms)."""
        sch = self.schedule
        assert sch is not None and self.horizon is not None
        h = self.horizon
        if sch.moving(t_ns, t_ns + int(round(h.config.horizon_s * _NS))):
            times = t_ns + np.round(h.sample_offsets_s * _NS).astype(np.int64)
            k = len(h.config.kappa)
            return {j: sch.s_samples(self.id, j, times, k) for j in weights}
        return {j: sch.s(self.id, j, t_ns)[0] for j in weights}

    def _replan(self, t_ns: int, initial: np.ndarray, plans, weights, shape_to, out: TickOutput,
                obstacles: list | None = None) -> PiecewisePolynomial:
        """One horizon QP with the separation rows (``obstacles``: these, else every robot it keeps clear
        of); on infeasibility, brake along the previous plan."""
        assert self.horizon is not None
        h = self.horizon
        if obstacles is None:
            obstacles = self._obstacles(t_ns) if self.separation is not None else []
        try:
            plan = h.update(t_ns, initial, plans, weights, shape_to, obstacles=obstacles, previous=self.last_plan,
                            own_id=self.id)
            if self._infeasible_run:
                out.events.append(("separation_recovered", {"replans": self._infeasible_run}))
                self._infeasible_run = 0
        except SeparationInfeasible as e:
            self.separation_counts["infeasible"] += 1
            if not self._infeasible_run:
                out.events.append(("separation_infeasible", {"reason": str(e)[:300],
                                                             "fallback": "brake on the previous plan"}))
            self._infeasible_run += 1
            prev = self.last_plan if self.last_plan is not None and self.last_plan.covers(t_ns) else self.fsm.reference
            assert prev is not None
            plan = h.brake(t_ns, initial, prev)
        if h.last_separation in ("constrained", "infeasible"):
            self.constrained_solve_s.append(h.last_solve_s)
            if h.last_separation == "constrained":
                self.separation_counts["constrained"] += 1
                self.separation_counts["way_out"] += int(h.last_way_out)
        self._record_solve(h.last_solve_s)
        self.solve_cpu_s.append(h.last_solve_cpu_s)
        return plan

    def _record_solve(self, wall_s: float) -> None:
        """One more solve time into the window (the oldest leaves it, and its sorted copy, when full)."""
        ranked = self._solve_sorted
        if len(self.solve_s) == self.solve_s.maxlen:
            del ranked[bisect_left(ranked, self.solve_s[0])]
        self.solve_s.append(wall_s)
        insort(ranked, wall_s)
        self.solves += 1

    def _park(self, t_ns: int, out: TickOutput) -> None:
        """A silent follower replans its transfer to its park point around the others' plans (the
        transfer is its x_d, the others are obstacles as for any replan; it still hears them)."""
        if (self._park_plan is None or self.separation is None or self.fsm.phase is not FlightPhase.HOVER
                or not out.slot):
            return
        ref = self.fsm.reference
        assert ref is not None
        initial = ref.derivatives(t_ns, 3)
        me = {self.id: self._park_plan}
        plan = self._replan(t_ns, initial, me, {self.id: 1.0}, {self.id: np.zeros(4)}, out)
        self.last_plan = plan
        self.fsm.follow(plan)

    def _status(self, t_ns: int) -> dict[str, Any]:
        st: dict[str, Any] = {"mode": self.fsm.phase.value, "weights": {}, "ages": {}, "figures": {}}
        if not self.is_leader:
            st["weights"] = dict(self.neighbours.weights)
            st["ages"] = {j: min(a, 1e6) for j, a in self.neighbours.ages(t_ns).items()}
        if self.solve_s:
            ranked = self._solve_sorted
            p50, p99 = _percentile_us(ranked, 50), _percentile_us(ranked, 99)
            st["figures"] = {"solve_us_p50": p50, "solve_us_p99": p99, "solves": float(self.solves)}
        if self.separation is not None and not self.is_leader:
            st["figures"].update({f"separation_{k}": float(v) for k, v in self.separation_counts.items()})
        return st

    def solve_times_us(self) -> list[float]:
        return [x * 1e6 for x in self.solve_s]

    def end_figures(self) -> dict[str, Any]:
        """What the shell adds to its ``agent_end`` event: the separation counts and the solve times of
        the replans whose separation rows were active (µs)."""
        return {"separation": dict(self.separation_counts), "solve_cpu_us": [x * 1e6 for x in self.solve_cpu_s],
                "constrained_solve_us": [x * 1e6 for x in self.constrained_solve_s]}

    @property
    def finished(self) -> bool:
        return self.fsm.phase == FlightPhase.LANDED

