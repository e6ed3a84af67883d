"""The flight state machine of the paper's experiments (Sect. 5.1): it places a robot at its initial
condition, hands it over to the formation planner, and brings it down again.

Phases, in order::

    idle → takeoff → goto_start → track → hover → land → landed

Design:

* Everything the position loop tracks is a :class:`~wire.poly.PiecewisePolynomial`, so the
  controller has one code path: :meth:`FlightStateMachine.update` returns the polynomial to track
  now. In ``idle`` and ``landed`` it is a constant hold and the agent sends zero thrust
  (:attr:`FlightStateMachine.thrust_enabled` is False).
* ``idle → takeoff`` at the first update with ``t ≥ takeoff_at_ns``: a degree-7 rest-to-rest
  polynomial from the *measured* ground position straight up to the takeoff altitude (the start
  point's z unless ``takeoff_altitude_m`` is given; 1 m if neither is known), keeping the yaw.
* ``takeoff → goto_start`` once the takeoff polynomial has ended and a start point is known: a
  rest-to-rest transfer to ``start_point`` (x, y, z, ψ). It lasts ``goto_s``, shortened so it ends
  by ``track_start_ns`` but never below ``min_goto_s``; it then holds the start point.
* ``goto_start → track`` once the transfer has ended, ``t ≥ track_start_ns`` and a track plan is
  given. In ``track`` the latest ``track_plan`` passed to ``update`` is returned as is (a follower
  replaces it at every replan).
* ``track → hover`` at ``track_end_ns`` if set, else when the current track plan ends. Hover keeps
  the last tracked plan, which holds its end value.
* ``hover → land`` after ``hover_s``; ``land → landed`` when the descent polynomial ends.
* Every transfer after takeoff starts from the *reference's* state (position, velocity,
  acceleration, jerk) at the switch time, not from the measured state, so the reference is
  continuous up to jerk at every switch. A transfer that starts moving brakes to the point
  x₀ + v₀T/2 (where a smooth stop from speed v₀ in time T naturally ends).
* Landing descends to ``ground_z_m + ground_margin_m`` at the reference's x, y, taking
  ``max(land_s, (35/16)·h/land_speed_mps)`` (35/16 is the peak-to-mean speed ratio of the degree-7
  rest-to-rest profile, so ``land_speed_mps`` bounds the peak descent speed). The touchdown point is
  moved out of any keep-out disc :attr:`~FlightStateMachine.touchdown_keepouts` gives (a silent robot's
  predicted wreck, agent/core.py): to the nearest point outside them all; the robot then first moves
  there at its hover height, then descends.
* Abort paths: :meth:`~FlightStateMachine.command_hover` brakes to a hover from takeoff,
  goto_start or track (a follower that has no neighbour left), or follows a given plan such as a
  transfer to a parking point, and holds it for ``hold_s`` (default ``hover_s``; ``math.inf``
  holds until :meth:`~FlightStateMachine.command_land`), then lands.
  :meth:`~FlightStateMachine.command_land` lands from any airborne phase, and from idle goes
  straight to landed (the robot never flies).
* Followers replan a receding-horizon plan that always ends t_h ahead: give them
  ``track_end_ns`` (the leader's plan end), or they never leave ``track``.
* Several transitions may fall in one update (e.g. a late first update); each produces its own
  :class:`PhaseEvent`, stamped with the update's time. Yaw is continuous modulo 2π.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

from formflight.wire.geometry import wrap_angle
from formflight.wire.poly import PiecewisePolynomial

__all__ = [
    "FlightPhase",
    "PhaseEvent",
    "FlightSchedule",
    "FlightStateMachine",
    "smooth_transfer",
    "transfer_from_state",
    "hold",
    "clear_of",
]

_DEGREE = 7
_PEAK_TO_MEAN_SPEED = 35.0 / 16.0  # degree-7 rest-to-rest profile
_DEFAULT_ALTITUDE_M = 1.0


class FlightPhase(Enum):
    IDLE = "idle"
    TAKEOFF = "takeoff"
    GOTO_START = "goto_start"
    TRACK = "track"
    HOVER = "hover"
    LAND = "land"
    LANDED = "landed"


_N_PHASES = len(FlightPhase)


@dataclass(frozen=True)
class PhaseEvent:
    """A phase switch at fleet time ``t_ns`` (ns)."""

    t_ns: int
    old: FlightPhase
    new: FlightPhase
    reason: str


@dataclass(frozen=True)
class FlightSchedule:
    """When and how the FSM moves between phases. Times are fleet-clock ns, durations s.

    Attributes:
        takeoff_at_ns: take off at the first update at or after this time.
        track_start_ns: the track plan's start (its t0); goto_start ends by then.
        takeoff_altitude_m: takeoff altitude (m); None uses the start point's z.
        takeoff_s, goto_s: durations of the takeoff and goto transfers (s).
        min_goto_s: goto is never shortened below this (s); track then starts late.
        track_end_ns: when tracking ends; None means when the current track plan ends.
        hover_s: hover time after tracking before landing (s).
        land_s: shortest descent (s); land_speed_mps bounds the peak descent speed (m/s).
        brake_s: duration of the braking transfer of command_hover (s).
        ground_z_m, ground_margin_m: the ground height and how far above it the descent ends (m).
    """

    takeoff_at_ns: int
    track_start_ns: int
    takeoff_altitude_m: float | None = None
    takeoff_s: float = 2.0
    goto_s: float = 2.0
    min_goto_s: float = 0.5
    track_end_ns: int | None = None
    hover_s: float = 1.0
    land_s: float = 2.0
    land_speed_mps: float = 0.5
    brake_s: float = 1.0
    ground_z_m: float = 0.0
    ground_margin_m: float = 0.02

    def __post_init__(self) -> None:
        for name in ("takeoff_s", "goto_s", "min_goto_s", "land_s", "land_speed_mps", "brake_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FlightSchedule.{name} must be > 0, got {getattr(self, name)}")
        if self.hover_s < 0 or self.ground_margin_m < 0:
            raise ValueError("hover_s and ground_margin_m must be >= 0")
        if self.track_end_ns is not None and self.track_end_ns < self.track_start_ns:
            raise ValueError("track_end_ns must not precede track_start_ns")


# ----------------------------------------------------------------------------- polynomials


def _falling(k: int, r: int) -> float:
    return float(math.perm(k, r))


# End conditions x(1) = x1, x'(1) = x''(1) = x'''(1) = 0 on the free coefficients b4..b7 of the
# normalised polynomial Σ b_k s^k, s = τ/T; constant, so inverted once.
_A_FREE_INV = np.linalg.inv(np.array([[_falling(k, r) for k in range(4, 8)] for r in range(4)]))
_A_FIXED = np.array([[_falling(k, r) for k in range(4)] for r in range(4)])


def transfer_from_state(
    t0_ns: int, duration_s: float, d0: np.ndarray, x_to: np.ndarray
) -> PiecewisePolynomial:
    """One degree-7 segment from the state ``d0`` (shape (4, axes): value, velocity, acceleration,
    jerk at ``t0_ns``) to rest at ``x_to`` (axes,) after ``duration_s``. Angles are not wrapped here."""
    T = float(duration_s)
    if not T > 0:
        raise ValueError(f"duration must be > 0, got {T}")
    d0 = np.asarray(d0, dtype=float)
    x_to = np.asarray(x_to, dtype=float)
    scale = np.array([T**k / math.factorial(k) for k in range(4)])
    b_fixed = d0[:4] * scale[:, None]  # (4, axes), normalised-time Taylor coefficients
    rhs = -_A_FIXED @ b_fixed
    rhs[0] += x_to
    b_free = _A_FREE_INV @ rhs
    b = np.vstack([b_fixed, b_free])  # (8, axes)
    c = b / (T ** np.arange(_DEGREE + 1))[:, None]
    return PiecewisePolynomial(t0_ns=int(t0_ns), durations_s=np.array([T]), coeffs=c.T[None, :, :])


def smooth_transfer(
    t0_ns: int, duration_s: float, x_from: np.ndarray, x_to: np.ndarray
) -> PiecewisePolynomial:
    """Rest-to-rest degree-7 segment from ``x_from`` to ``x_to`` (x, y, z, ψ), zero velocity,
    acceleration and jerk at both ends. The yaw travels the wrapped difference in (−π, π], so the end
    yaw equals ``x_to[3]`` modulo 2π."""
    x_from = np.asarray(x_from, dtype=float).reshape(4)
    x_to = np.asarray(x_to, dtype=float).reshape(4).copy()
    x_to[3] = x_from[3] + wrap_angle(x_to[3] - x_from[3])
    d0 = np.zeros((4, 4))
    d0[0] = x_from
    return transfer_from_state(t0_ns, duration_s, d0, x_to)


def hold(t0_ns: int, x: np.ndarray) -> PiecewisePolynomial:
    """A constant plan at ``x`` (x, y, z, ψ)."""
    c = np.zeros((1, 4, _DEGREE + 1))
    c[0, :, 0] = np.asarray(x, dtype=float).reshape(4)
    return PiecewisePolynomial(t0_ns=int(t0_ns), durations_s=np.array([1.0]), coeffs=c)


def clear_of(xy: np.ndarray, discs: Sequence[tuple[float, float, float]]) -> np.ndarray:
    """The point nearest ``xy`` outside every disc (x, y, radius): ``xy`` itself when outside all, else
    the nearest of the discs' edge points (each disc's radial projection of ``xy`` and 32 points round
    it) outside all of them; a point at a disc's very centre leaves along +y."""
    out = np.array(xy, dtype=float)
    disc = np.asarray(discs, dtype=float).reshape(-1, 3)

    def outside(q: np.ndarray) -> np.ndarray:  # (M, 2) → (M,)
        return (np.hypot(q[:, None, 0] - disc[:, 0], q[:, None, 1] - disc[:, 1]) >= disc[:, 2] - 1e-9).all(axis=1)

    if outside(out[None])[0]:
        return out
    ang = np.linspace(0.0, 2.0 * math.pi, 32, endpoint=False)
    cands = []
    for cx, cy, r in disc:
        d = out - (cx, cy)
        n = math.hypot(d[0], d[1])
        u = d / n if n > 1e-9 else np.array([0.0, 1.0])
        cands.append(np.array([[cx, cy]]) + r * np.vstack([u, np.stack([np.cos(ang), np.sin(ang)], axis=1)]))
    q = np.concatenate(cands)
    q = q[outside(q)]
    if not len(q):
        return out
    dist = np.hypot(q[:, 0] - out[0], q[:, 1] - out[1])
    return q[np.flatnonzero(dist <= dist.min() + 1e-9)[0]]  # ties: the radial projection (listed first)


def _ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


# ----------------------------------------------------------------------------- the machine


class FlightStateMachine:
    """The per-robot flight state machine; call :meth:`update` once per control tick."""

    def __init__(self, schedule: FlightSchedule) -> None:
        self.schedule = schedule
        self._phase = FlightPhase.IDLE
        self._events: list[PhaseEvent] = []
        self._ref: PiecewisePolynomial | None = None
        self._last_plan: PiecewisePolynomial | None = None
        self._phase_end_ns: int | None = None  # end of the current transfer, or of the hover
        # Called when a landing begins, with its time: discs (x, y, radius) the touchdown must be outside.
        self.touchdown_keepouts: Callable[[int], Sequence[tuple[float, float, float]]] | None = None

    # -- public state

    @property
    def phase(self) -> FlightPhase:
        return self._phase

    @property
    def events(self) -> list[PhaseEvent]:
        """Events not yet drained (a copy)."""
        return list(self._events)

    def pop_events(self) -> list[PhaseEvent]:
        """Return and clear the pending events."""
        out, self._events = self._events, []
        return out

    @property
    def reference(self) -> PiecewisePolynomial | None:
        """The polynomial returned by the last update (None before the first)."""
        return self._ref

    def reference_derivatives(self, t_ns: int, up_to: int = 3) -> np.ndarray:
        """Derivatives 0..up_to of the current reference at ``t_ns``, shape (up_to+1, 4). Valid after
        the first update."""
        return self._ref.derivatives(int(t_ns), up_to)

    @property
    def thrust_enabled(self) -> bool:
        """False in idle and landed, where the agent sends zero thrust."""
        return self._phase not in (FlightPhase.IDLE, FlightPhase.LANDED)

    # -- the tick

    def update(
        self,
        t_ns: int,
        p: np.ndarray,
        yaw: float,
        track_plan: PiecewisePolynomial | None = None,
        start_point: np.ndarray | None = None,
    ) -> PiecewisePolynomial:
        """Advance the machine to ``t_ns`` given the measured position ``p`` (m) and yaw (rad), the
        current track plan and the start point (x, y, z, ψ); return the polynomial to track now."""
        t_ns = int(t_ns)
        if self._phase is FlightPhase.IDLE or self._ref is None:
            self._ref = hold(t_ns, np.append(np.asarray(p, dtype=float), yaw))
        yaw = float(yaw)
        for _ in range(_N_PHASES):  # transitions may cascade within one tick
            if not self._step(t_ns, p, yaw, track_plan, start_point):  # (p is read only on takeoff)
                break
        if self._phase is FlightPhase.TRACK and track_plan is not None:
            self._ref = self._last_plan = track_plan
        return self._ref

    def command_hover(
        self,
        t_ns: int,
        reason: str,
        hold_s: float | None = None,
        plan: PiecewisePolynomial | None = None,
    ) -> bool:
        """Switch to hover from takeoff, goto_start or track, then land after ``hold_s`` (default
        ``schedule.hover_s``; ``math.inf`` holds until :meth:`command_land`).

        Without ``plan`` the reference brakes smoothly (``brake_s``) from its current state and hovers
        where it stops; with ``plan`` (e.g. a transfer to a parking point) hover follows that plan,
        which holds its end value, and ``hold_s`` counts from the plan's end. Returns whether the
        phase changed.
        """
        if self._phase not in (FlightPhase.TAKEOFF, FlightPhase.GOTO_START, FlightPhase.TRACK):
            return False
        t_ns = int(t_ns)
        if plan is None:
            T = self.schedule.brake_s
            d0 = self._ref.derivatives(t_ns, 3)
            plan = transfer_from_state(t_ns, T, d0, d0[0] + 0.5 * T * d0[1])
        self._ref = plan
        hold_s = self.schedule.hover_s if hold_s is None else float(hold_s)
        stop_ns = max(plan.t_end_ns, t_ns)
        self._phase_end_ns = None if math.isinf(hold_s) else stop_ns + _ns(hold_s)
        self._switch(t_ns, FlightPhase.HOVER, reason)
        return True

    def follow(self, plan: PiecewisePolynomial) -> bool:
        """In a commanded hover, follow ``plan`` instead (a parking transfer replanned around the others);
        the hover's end is unchanged. Returns whether the plan was taken (False outside hover)."""
        if self._phase is not FlightPhase.HOVER:
            return False
        self._ref = plan
        return True

    def resume_track(self, t_ns: int, reason: str, plan: PiecewisePolynomial) -> bool:
        """Back from a commanded hover to tracking ``plan`` (a follower that hears its neighbours
        again), unless the track window has ended. Returns whether the phase changed."""
        s = self.schedule
        if self._phase is not FlightPhase.HOVER or (s.track_end_ns is not None and t_ns >= s.track_end_ns):
            return False
        self._ref = self._last_plan = plan
        self._phase_end_ns = None
        self._switch(int(t_ns), FlightPhase.TRACK, reason)
        return True

    def command_land(self, t_ns: int, reason: str) -> bool:
        """Land now from any airborne phase; from idle go straight to landed. Returns whether the
        phase changed."""
        t_ns = int(t_ns)
        if self._phase is FlightPhase.IDLE:
            self._switch(t_ns, FlightPhase.LANDED, reason)
            return True
        if self._phase in (FlightPhase.LAND, FlightPhase.LANDED):
            return False
        self._begin_land(t_ns, reason)
        return True

    # -- internals

    def _switch(self, t_ns: int, new: FlightPhase, reason: str) -> None:
        self._events.append(PhaseEvent(t_ns, self._phase, new, reason))
        self._phase = new

    def _begin_land(self, t_ns: int, reason: str) -> None:
        s = self.schedule
        d0 = self._ref.derivatives(t_ns, 3)
        ground = s.ground_z_m + s.ground_margin_m
        T = max(s.land_s, _PEAK_TO_MEAN_SPEED * max(float(d0[0, 2]) - ground, 0.0) / s.land_speed_mps)
        target = d0[0] + 0.5 * T * d0[1]  # x, y and ψ brake to a stop if still moving
        target[2] = ground
        aside = target[:2].copy()
        if self.touchdown_keepouts is not None:
            aside = clear_of(target[:2], self.touchdown_keepouts(t_ns))
        if np.allclose(aside, target[:2]):
            self._ref = transfer_from_state(t_ns, T, d0, target)
        else:  # a wreck below: move aside at this height first, then descend (never diagonally past it)
            over = target.copy()
            over[:2], over[2] = aside, d0[0, 2]
            t_side = max(s.land_s, _PEAK_TO_MEAN_SPEED * float(np.linalg.norm(aside - d0[0, :2])) / s.land_speed_mps)
            side = transfer_from_state(t_ns, t_side, d0, over)
            target[:2] = aside
            down = smooth_transfer(side.t_end_ns, T, over, target)
            self._ref = PiecewisePolynomial(t_ns, np.concatenate([side.durations_s, down.durations_s]),
                                            np.concatenate([side.coeffs, down.coeffs]))
        self._phase_end_ns = self._ref.t_end_ns
        self._switch(t_ns, FlightPhase.LAND, reason)

    def _step(
        self,
        t_ns: int,
        p: np.ndarray,
        yaw: float,
        track_plan: PiecewisePolynomial | None,
        start_point: np.ndarray | None,
    ) -> bool:
        """Take at most one transition; return whether one was taken."""
        s = self.schedule
        ph = self._phase
        if ph is FlightPhase.IDLE:
            if t_ns < s.takeoff_at_ns:
                return False
            if s.takeoff_altitude_m is not None:
                alt = s.takeoff_altitude_m
            elif start_point is not None:
                alt = float(start_point[2])
            else:
                alt = _DEFAULT_ALTITUDE_M
            p = np.asarray(p, dtype=float)
            x_from = np.array([p[0], p[1], p[2], yaw])
            x_to = np.array([p[0], p[1], alt, yaw])
            self._ref = smooth_transfer(t_ns, s.takeoff_s, x_from, x_to)
            self._phase_end_ns = self._ref.t_end_ns
            self._switch(t_ns, FlightPhase.TAKEOFF, "scheduled takeoff")
            return True
        if ph is FlightPhase.TAKEOFF:
            if t_ns < self._phase_end_ns or start_point is None:
                return False
            goto_s = max(min(s.goto_s, (s.track_start_ns - t_ns) * 1e-9), s.min_goto_s)
            d0 = self._ref.derivatives(t_ns, 3)
            x_to = np.asarray(start_point, dtype=float).reshape(4).copy()
            x_to[3] = d0[0, 3] + wrap_angle(x_to[3] - d0[0, 3])
            self._ref = transfer_from_state(t_ns, goto_s, d0, x_to)
            self._phase_end_ns = self._ref.t_end_ns
            self._switch(t_ns, FlightPhase.GOTO_START, "takeoff complete")
            return True
        if ph is FlightPhase.GOTO_START:
            if t_ns < self._phase_end_ns or t_ns < s.track_start_ns or track_plan is None:
                return False
            self._ref = self._last_plan = track_plan
            self._switch(t_ns, FlightPhase.TRACK, "at start, plan begins")
            return True
        if ph is FlightPhase.TRACK:
            plan = track_plan if track_plan is not None else self._last_plan
            end_ns = s.track_end_ns if s.track_end_ns is not None else plan.t_end_ns
            if t_ns < end_ns:
                return False
            self._ref = self._last_plan = plan
            self._phase_end_ns = t_ns + _ns(s.hover_s)
            self._switch(t_ns, FlightPhase.HOVER, "plan ended")
            return True
        if ph is FlightPhase.HOVER:
            if self._phase_end_ns is None or t_ns < self._phase_end_ns:
                return False
            self._begin_land(t_ns, "hover done")
            return True
        if ph is FlightPhase.LAND:
            if t_ns < self._phase_end_ns:
                return False
            self._ref = hold(t_ns, self._ref.evaluate(t_ns))
            self._switch(t_ns, FlightPhase.LANDED, "touchdown")
            return True
        return False
