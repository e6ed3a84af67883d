"""Latency compensation and disturbance estimation for the position loop of eq. (2), with no I/O.

The agent sees its vehicle late and acts on it late: a state sample is ``age`` old when it arrives
(mocap latency, the state link, its jitter: ``State.measured_ns`` says how old) and a command acts
``cmd_delay`` after it is computed (the command radio). Between the two, the vehicle has been
flying on commands the sample does not show yet. This module predicts the state to the moment the
command being computed will act, from the agent's own command history and its NOMINAL model of the
vehicle (the scenario's ``model_params`` and the firmware gains) — the world may differ; whatever it
does differently shows up as a disturbance acceleration that an observer estimates (wind, mass and
thrust-coefficient error). docs/control.md has the design and its numbers.

Three pieces:

* :class:`InnerLoopModel` — what the vehicle does with an attitude command, linearised per world
  axis on the thrust direction b = R e3 (the firmware's attitude loop of eq. (2) behind the motor
  lag; with e_R ≈ θ/2 a roll/pitch axis is θ̈ = ω_a²(θ_d − θ) + c_a(θ̇_d − θ̇), ω_a² = k_R/2, c_a = k_Ω,
  and the moment reaches the body through the rotors' first-order lag τ)::

      b̈ = α,   τ α̇ = ω_a² (b_d − b) + c_a (ḃ_d − ḃ) − α,   τ ḟ = f_d − f,   F = f b/‖b‖

  stepped at 1 ms like the firmware. b_d is R_d e3 of the command, ḃ_d = R_d (Ω_d × e3) its rate
  feed-forward, f_d its thrust.
* :class:`ActuationHistory` — the model above driven by the commands in the order they act, and the
  acceleration a = F/m − g e3 it gives, integrated twice on the 1 ms grid (cumulative V, P), so that
  the model's contribution to the motion between any two instants of the last ``history_s`` is a
  difference of two records.
* :class:`StatePredictor` — an observer on the *measurement* time axis (the estimate at the time the
  last sample was taken) of p, v, the horizontal disturbance d = (d_x, d_y, 0) (wind, drag: a force
  per unit mass) and the thrust effectiveness κ (true thrust per unit of the model's thrust per unit
  of the model's mass: mass error, k_F error, battery sag all scale the thrust the same way). The
  vehicle is taken to move as a = κ F/m − g e3 + d; between samples t₁ → t₂ (Δ = t₂ − t₁, κ and d
  held, A₁, A₂ the once and twice integrated F/m of the history)::

      v₂ = v₁ + κ (A₁(t₂) − A₁(t₁)) + (d − g e3) Δ
      p₂ = p₁ + v₁ Δ + κ (A₂(t₂) − A₂(t₁) − A₁(t₁) Δ) + (d − g e3) Δ²/2

  exact for the model's piecewise-constant thrust. The correction e = p_meas − p̂ updates p̂, v̂ and,
  per axis, the integral state with gains placing the eigenvalues of the error dynamics
  (I − L C) Φ(h) at exp(−ω h) for the design poles ω (:func:`observer_gains`): d_x, d_y directly, κ
  through the vertical channel (δκ F_z/m plays d_z's part, so near hover the loop is the same as with
  an additive d_z, docs/control.md). Positions only: the mocap velocity is a low-passed finite
  difference, ≈ 15 ms older than the position it comes with.
* A drag −D v per axis (rotor drag, parasitic drag, the inflow's thrust loss in a climb: in the lab
  the tracking error was 2–4 cm per m/s horizontally and 10 cm per m/s vertically, all of it
  velocity-proportional) joins d: the velocity-correlated part of each integral correction moves into
  D (normalised LMS, ``drag_rate`` of it per sample), so the integral is left with the slow part and
  −D v follows the velocity at once. D ∈ [0, ``drag_max_per_s``]; learnt only while the integral is.

Anti-windup: the model is driven by the commands actually sent (after saturation), so saturation
does not wind the estimates up; d̂ is clamped to ``disturbance_max_mps2`` per axis and κ̂ to
``effectiveness_range``, and both are frozen while the vehicle is not airborne (on the ground the
floor pushes back; that is no disturbance to fight) or landing (ground effect).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from formflight.wire.vehicle import GRAVITY_MPS2, FirmwareGains, VehicleParams

__all__ = [
    "InnerLoopModel",
    "PredictorConfig",
    "ActuationHistory",
    "Prediction",
    "StatePredictor",
    "observer_gains",
]

_MS = 1_000_000
_DRAG_V0_MPS = 0.3  # below this speed the drag is learnt less (the normalisation's floor)


def _to_ms(t_ns: int) -> int:
    """The 1 ms grid instant nearest ``t_ns`` (the model's resolution)."""
    return (int(t_ns) + _MS // 2) // _MS


@dataclass(frozen=True)
class InnerLoopModel:
    """The nominal vehicle below the position loop: attitude loop, motor lag, mass.

    Attributes:
        mass_kg: m of the agent's model.
        motor_tau_s: τ, the rotors' first-order lag (s).
        omega2_rad_s2: ω_a² = k_R/2 of the roll/pitch loop (1/s²; e_R ≈ θ/2 near R_d).
        damping_per_s: c_a = k_Ω of the roll/pitch loop (1/s).
    """

    mass_kg: float = 0.5
    motor_tau_s: float = 0.05
    omega2_rad_s2: float = 225.0
    damping_per_s: float = 31.5

    def __post_init__(self) -> None:
        for k in ("mass_kg", "motor_tau_s", "omega2_rad_s2", "damping_per_s"):
            if not (math.isfinite(getattr(self, k)) and getattr(self, k) > 0):
                raise ValueError(f"{k} must be finite and > 0, got {getattr(self, k)}")

    @classmethod
    def from_vehicle(cls, params: VehicleParams, gains: FirmwareGains | None = None) -> InnerLoopModel:
        """From the agent's vehicle model and the firmware's attitude gains (roll axis; the gains are
        inertia-scaled, so the closed roll loop does not depend on J) and its motor-lag compensation (the
        rotors then follow the firmware's speed targets with ``gains.rotor_tau_s``, not the motor's τ)."""
        g = gains if gains is not None else FirmwareGains()
        return cls(mass_kg=float(params.mass_kg), motor_tau_s=g.rotor_tau_s(params.motor_tau_s),
                   omega2_rad_s2=0.5 * float(g.k_R[0]), damping_per_s=float(g.k_Omega[0]))

    def tilt_response(self, s: np.ndarray, rate_feedforward: float = 0.0) -> np.ndarray:
        """θ/θ_d at complex frequency s, with a fraction of θ̇_d fed forward as Ω_d (0: none, as for the
        feedback part of the command; 1: all of it, as for the plan)."""
        w2, c, tau = self.omega2_rad_s2, self.damping_per_s, self.motor_tau_s
        return (rate_feedforward * c * s + w2) / (tau * s**3 + s**2 + c * s + w2)

    def thrust_response(self, s: np.ndarray, lead_s: float = 0.0) -> np.ndarray:
        """f/f_d at complex frequency s when f_d carries a derivative lead of ``lead_s``."""
        return (lead_s * s + 1.0) / (self.motor_tau_s * s + 1.0)


@dataclass(frozen=True)
class PredictorConfig:
    """Settings of :class:`StatePredictor`.

    Attributes:
        sample_period_s: h, the nominal interval between state samples (the mocap period).
        observer_poles_rad_s: (ω_p, ω_v, ω_d): continuous-time equivalents of the three error
            eigenvalues of the (p, v, d) observer, per axis (1/s). The slowest is the disturbance's.
        disturbance_max_mps2: clamp on each horizontal axis of d̂ (m/s²): anti-windup.
        effectiveness_range: clamp on κ̂ (anti-windup; 1 is the nominal model).
        drag_rate: how much of the integral's velocity-correlated correction moves into the drag D
            per sample (normalised LMS; 0: no drag model).
        drag_max_per_s: clamp on each D (1/s).
        history_s: how far back the actuation history reaches (s); older samples are refused.
        reset_m: a sample this far from the prediction re-initialises the observer (a teleport).
    """

    sample_period_s: float = 0.01
    observer_poles_rad_s: tuple[float, float, float] = (30.0, 30.0, 4.0)
    disturbance_max_mps2: float = 3.0
    effectiveness_range: tuple[float, float] = (0.7, 1.4)
    drag_rate: float = 0.3
    drag_max_per_s: float = 2.0
    history_s: float = 0.5
    reset_m: float = 0.5

    def __post_init__(self) -> None:
        if not self.sample_period_s > 0:
            raise ValueError(f"sample_period_s must be > 0, got {self.sample_period_s}")
        if len(self.observer_poles_rad_s) != 3 or min(self.observer_poles_rad_s) <= 0:
            raise ValueError(f"observer_poles_rad_s needs three values > 0, got {self.observer_poles_rad_s}")
        if not self.disturbance_max_mps2 >= 0:
            raise ValueError(f"disturbance_max_mps2 must be >= 0, got {self.disturbance_max_mps2}")
        lo, hi = self.effectiveness_range
        if not 0.0 < lo <= 1.0 <= hi:
            raise ValueError(f"effectiveness_range must hold 1, lower end > 0: got {self.effectiveness_range}")
        if not (0.0 <= self.drag_rate <= 2.0 and self.drag_max_per_s >= 0.0):
            raise ValueError(f"drag_rate must be in [0, 2] and drag_max_per_s >= 0, got {self.drag_rate}, "
                             f"{self.drag_max_per_s}")
        if not self.history_s > 0 or not self.reset_m > 0:
            raise ValueError("history_s and reset_m must be > 0")


def observer_gains(h_s: float, poles_rad_s: tuple[float, float, float]) -> tuple[float, float, float]:
    """(L_p, L_v, L_d) of the current-estimate observer of x = (p, v, d) sampled every h.

    Prediction x⁻ = Φ x with Φ = [[1, h, h²/2], [0, 1, h], [0, 0, 1]]; correction x = x⁻ + L (y − C x⁻),
    C = [1, 0, 0]. The error obeys e⁺ = (I − L C) Φ e, whose characteristic polynomial is
    det(zI − Φ) (1 + C Φ (zI − Φ)⁻¹ L) — affine in L, so matching it to Π (z − e^{−ω_i h}) at three
    points z is a 3×3 linear solve.
    """
    h = float(h_s)
    phi = np.array([[1.0, h, 0.5 * h * h], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    c_phi = phi[0]
    want = np.poly(np.exp(-np.asarray(poles_rad_s, dtype=float) * h))
    zs = (2.0, 3.0, -2.0)  # any three points away from the eigenvalue 1 of Φ
    rows, rhs = [], []
    for z in zs:
        rows.append(c_phi @ np.linalg.inv(z * np.eye(3) - phi))
        rhs.append(np.polyval(want, z) / (z - 1.0) ** 3 - 1.0)
    gains = np.linalg.solve(np.array(rows), np.array(rhs))
    return float(gains[0]), float(gains[1]), float(gains[2])


class ActuationHistory:
    """The nominal inner loop driven by the commands as they act, and its thrust integrated.

    Time is the fleet clock on a 1 ms grid. :meth:`command` queues a command that acts from
    ``t_act_ns`` on (kept until the next one acts: a zero-order hold, as the firmware does);
    :meth:`advance` steps the model up to a time; :meth:`at` returns the cumulative integrals
    (A₁, A₂) of F/m (gravity is added analytically by the observer) at a recorded instant.
    """

    def __init__(self, model: InnerLoopModel, history_s: float, t0_ns: int = 0) -> None:
        self.model = model
        self._dt = 1e-3
        self._decay = math.exp(-self._dt / model.motor_tau_s)
        self._cap = int(math.ceil(history_s * 1000.0)) + 4
        self._t0_ms = int(t0_ns // _MS)
        self._now_ms = self._t0_ms  # the model's state is at this instant
        # State: thrust f (N), direction b, its rate, the lagged "angular acceleration" α (per axis).
        self.f = 0.0
        self.b = [0.0, 0.0, 1.0]
        self.bd = [0.0, 0.0, 0.0]
        self.al = [0.0, 0.0, 0.0]
        self._V = [0.0, 0.0, 0.0]
        self._P = [0.0, 0.0, 0.0]
        self._ring: list[tuple[float, ...] | None] = [None] * self._cap
        self._ring[self._now_ms % self._cap] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._queue: list[tuple[int, float, tuple[float, float, float], tuple[float, float, float]]] = []
        self._cmd = (0.0, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))

    @property
    def now_ns(self) -> int:
        return self._now_ms * _MS

    def reset(self, f: float, b: tuple[float, float, float]) -> None:
        """Put the actuation state at rest with thrust f along b (a re-initialisation)."""
        self.f = float(f)
        self.b = list(b)
        self.bd = [0.0, 0.0, 0.0]
        self.al = [0.0, 0.0, 0.0]

    def command(self, t_act_ns: int, thrust_n: float, b_d, bdot_d) -> None:
        """Queue a command: thrust f_d (N), b_d = R_d e3, ḃ_d = R_d(Ω_d × e3) (world frame), from t_act."""
        t_ms = -(-int(t_act_ns) // _MS)  # acts from the first model step at or after t_act
        item = (max(t_ms, self._now_ms), float(thrust_n), (float(b_d[0]), float(b_d[1]), float(b_d[2])),
                (float(bdot_d[0]), float(bdot_d[1]), float(bdot_d[2])))
        if self._queue and item[0] < self._queue[-1][0]:  # a shorter delay than before: keep time order
            self._queue = [c for c in self._queue if c[0] < item[0]]
        self._queue.append(item)

    def advance(self, t_ns: int) -> None:
        """Step the model (1 ms steps) until its time reaches ``t_ns`` (to the nearest ms)."""
        end_ms = (int(t_ns) + _MS // 2) // _MS  # _to_ms
        now = self._now_ms
        if now >= end_ms:
            return
        m = self.model
        w2, c, dt, dec = m.omega2_rad_s2, m.damping_per_s, self._dt, self._decay
        gain = 1.0 - dec
        inv_m = 1.0 / m.mass_kg
        hdt2 = 0.5 * dt * dt
        # Unrolled per axis in local floats (the 100 Hz loop runs ~10 of these steps a tick).
        f = self.f
        b0, b1, b2 = self.b
        bd0, bd1, bd2 = self.bd
        al0, al1, al2 = self.al
        V0, V1, V2 = self._V
        P0, P1, P2 = self._P
        q, ring, cap = self._queue, self._ring, self._cap
        f_d, (x0, x1, x2), (y0, y1, y2) = self._cmd
        nxt = q[0][0] if q else end_ms  # when the next queued command acts
        i = now % cap
        sqrt = math.sqrt
        while now < end_ms:
            if now >= nxt:
                while q and q[0][0] <= now:
                    self._cmd = q.pop(0)[1:]
                f_d, (x0, x1, x2), (y0, y1, y2) = self._cmd
                nxt = q[0][0] if q else end_ms
            # The firmware's step: moments from the current state, through the motor lag, then the
            # body integrates (semi-implicit, as MuJoCo does).
            f = dec * f + gain * f_d
            al0 = dec * al0 + gain * (w2 * (x0 - b0) + c * (y0 - bd0))
            al1 = dec * al1 + gain * (w2 * (x1 - b1) + c * (y1 - bd1))
            al2 = dec * al2 + gain * (w2 * (x2 - b2) + c * (y2 - bd2))
            bd0 += dt * al0
            bd1 += dt * al1
            bd2 += dt * al2
            b0 += dt * bd0
            b1 += dt * bd1
            b2 += dt * bd2
            s = f * inv_m / sqrt(b0 * b0 + b1 * b1 + b2 * b2)
            a0 = s * b0
            a1 = s * b1
            a2 = s * b2
            P0 += dt * V0 + hdt2 * a0
            P1 += dt * V1 + hdt2 * a1
            P2 += dt * V2 + hdt2 * a2
            V0 += dt * a0
            V1 += dt * a1
            V2 += dt * a2
            now += 1
            i += 1
            if i == cap:
                i = 0
            ring[i] = (V0, V1, V2, P0, P1, P2)  # the record of instant `now` (ring index now % cap)
        self._now_ms = now
        self.f = f
        self.b = [b0, b1, b2]
        self.bd = [bd0, bd1, bd2]
        self.al = [al0, al1, al2]
        self._V = [V0, V1, V2]
        self._P = [P0, P1, P2]

    def specific_thrust(self) -> tuple[float, float, float]:
        """The model's thrust per unit mass F/m now (m/s²)."""
        b = self.b
        nb = math.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
        s = self.f / (self.model.mass_kg * nb)
        return (s * b[0], s * b[1], s * b[2])

    def thrust_axis(self) -> tuple[float, float, float]:
        """The model's thrust direction b/‖b‖ now."""
        b = self.b
        nb = math.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
        return (b[0] / nb, b[1] / nb, b[2] / nb)

    def record_ms(self, t_ns: int) -> int:
        """The recorded instant (ms) that stands for ``t_ns``: the nearest ms, within the history (the
        oldest record kept for older times, the newest for later ones)."""
        oldest = max(self._t0_ms, self._now_ms - self._cap + 2)
        return min(max(_to_ms(t_ns), oldest), self._now_ms)

    def at(self, t_ns: int) -> tuple[float, ...]:
        """(A₁, A₂) at the recorded instant :meth:`record_ms` gives for ``t_ns``."""
        rec = self._ring[self.record_ms(t_ns) % self._cap]
        assert rec is not None
        return rec


@dataclass(frozen=True, eq=False)
class Prediction:
    """The predicted state at ``t_ns``: position p (m), velocity v (m/s), acceleration
    a = κ̂ F/m − g e3 + d̂ (m/s²), the disturbance estimate d̂ (m/s², horizontal), the thrust
    effectiveness κ̂ and the model's thrust axis b3."""

    t_ns: int
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    d: np.ndarray
    effectiveness: float
    b3: np.ndarray


class StatePredictor:
    """Observer of (p, v, d, κ) on the measurement time axis and prediction to the command's action time.

    Use per control tick: :meth:`measure` with the newest sample (it ignores one it has seen),
    :meth:`predict` to the time the next command acts, then :meth:`command` with what was sent.
    """

    def __init__(self, model: InnerLoopModel, config: PredictorConfig | None = None, t0_ns: int = 0) -> None:
        self.model = model
        self.config = cfg = config if config is not None else PredictorConfig()
        self.gains = observer_gains(cfg.sample_period_s, cfg.observer_poles_rad_s)
        self.history = ActuationHistory(model, cfg.history_s, t0_ns)
        self._t_obs: int | None = None  # the time the estimate refers to (the last sample's)
        self.p = [0.0, 0.0, 0.0]
        self.v = [0.0, 0.0, 0.0]
        self.d = [0.0, 0.0, 0.0]  # horizontal disturbance (d_z stays 0: κ takes the vertical part)
        self.kappa = 1.0
        self.drag = [0.0, 0.0, 0.0]  # D, per axis (1/s): a velocity-proportional disturbance −D v
        self.resets = 0

    @property
    def initialised(self) -> bool:
        return self._t_obs is not None

    @property
    def estimate_time_ns(self) -> int | None:
        return self._t_obs

    def _propagate(self, t1: int, t2: int, p, v) -> tuple[list[float], list[float], float]:
        """(p, v) at t2 from (p, v) at t1 with κ̂, d̂ held; also the model's F_z/m integrated over the
        interval per second (the vertical channel's input gain for κ)."""
        h = self.history
        # ActuationHistory.record_ms and .at of both times, inline (twice a tick).
        now = h._now_ms
        oldest = max(h._t0_ms, now - h._cap + 2)
        m1 = min(max((int(t1) + _MS // 2) // _MS, oldest), now)
        m2 = min(max((int(t2) + _MS // 2) // _MS, oldest), now)
        ring, cap = h._ring, h._cap
        r1, r2 = ring[m1 % cap], ring[m2 % cap]
        assert r1 is not None and r2 is not None
        # Δ between the two records, not the two times: the cumulative integrals are large (A₁ ≈ g t),
        # so A₁(t₁)·Δ must use exactly the span the records differ by (a 0.3 ms slip was 3 cm in z).
        dt = (m2 - m1) * 1e-3
        kap, (d0, d1, d2), (D0, D1, D2) = self.kappa, self.d, self.drag
        p0, p1, p2 = p
        v0, v1, v2 = v
        # The drag −D v is taken at the interval's start velocity (the intervals are 10-60 ms).
        g0, g1, g2 = d0 - D0 * v0, d1 - D1 * v1, d2 - D2 * v2 - GRAVITY_MPS2
        A0, A1, A2, B0, B1, B2 = r1
        a0, a1, a2, c0, c1, c2 = r2
        pp = [p0 + v0 * dt + kap * (c0 - B0 - A0 * dt) + 0.5 * g0 * dt * dt,
              p1 + v1 * dt + kap * (c1 - B1 - A1 * dt) + 0.5 * g1 * dt * dt,
              p2 + v2 * dt + kap * (c2 - B2 - A2 * dt) + 0.5 * g2 * dt * dt]
        vp = [v0 + kap * (a0 - A0) + g0 * dt, v1 + kap * (a1 - A1) + g1 * dt, v2 + kap * (a2 - A2) + g2 * dt]
        fz = (a2 - A2) / dt if dt > 0 else h.specific_thrust()[2]
        return pp, vp, fz

    def measure(self, t_meas_ns: int, p, v=None, airborne: bool = True, integrate: bool = True) -> bool:
        """A position sample taken at ``t_meas_ns`` (and the mocap velocity, used only to initialise).

        Returns whether it was used (False for a sample no newer than the last one). On the ground
        (``airborne`` False) the estimate follows the sample and d̂, κ̂ are held; with ``integrate``
        False (landing: ground effect is no disturbance to learn) the observer runs with them held.
        """
        t_meas_ns = int(t_meas_ns)
        if self._t_obs is not None and t_meas_ns <= self._t_obs:
            return False
        self.history.advance(max(t_meas_ns, self.history.now_ns))
        pm = p.tolist() if isinstance(p, np.ndarray) else [float(x) for x in p]
        if self._t_obs is None or not airborne:
            self._init(t_meas_ns, pm, v)
            return True
        (pp0, pp1, pp2), (vp0, vp1, vp2), fz = self._propagate(self._t_obs, t_meas_ns, self.p, self.v)
        e0, e1, e2 = pm[0] - pp0, pm[1] - pp1, pm[2] - pp2
        cfg = self.config
        if max(abs(e0), abs(e1), abs(e2)) > cfg.reset_m:
            self.resets += 1
            self._init(t_meas_ns, pm, v)
            return True
        lp, lv, ld = self.gains
        self.p = [pp0 + lp * e0, pp1 + lp * e1, pp2 + lp * e2]
        self.v = v_ = [vp0 + lv * e0, vp1 + lv * e1, vp2 + lv * e2]
        if integrate:
            dmax = cfg.disturbance_max_mps2
            d = self.d
            self.d = [min(max(d[0] + ld * e0, -dmax), dmax), min(max(d[1] + ld * e1, -dmax), dmax), 0.0]
            lifting = fz > 0.5 * GRAVITY_MPS2
            if lifting:  # the vertical channel's input gain δκ·F_z/m: learn κ only when lifting
                lo, hi = cfg.effectiveness_range
                self.kappa = min(max(self.kappa + ld * e2 / fz, lo), hi)
            rate, w0, dmx = cfg.drag_rate, _DRAG_V0_MPS, cfg.drag_max_per_s
            if rate > 0.0:
                # The velocity-correlated part of the integral's correction goes into the drag D
                # (normalised LMS): with −D v modelled, the integral is left the slow part only.
                D, e = self.drag, (e0, e1, e2)
                for k in range(3 if lifting else 2):
                    vk = v_[k]
                    D[k] = min(max(D[k] - rate * ld * e[k] * vk / (vk * vk + w0 * w0), 0.0), dmx)
        self._t_obs = t_meas_ns
        return True

    def _init(self, t_ns: int, p: list[float], v) -> None:
        self.p = list(p)
        self.v = [0.0, 0.0, 0.0] if v is None else [float(x) for x in v]
        self._t_obs = t_ns

    def predict(self, t_ns: int) -> Prediction:
        """The state at ``t_ns`` (≥ the last sample's time) from the estimate and the commands sent."""
        p, v, acc, dist, kap, b3 = self.predict_floats(t_ns)
        return Prediction(t_ns=int(t_ns), p=np.array(p), v=np.array(v), a=np.array(acc), d=np.array(dist),
                          effectiveness=kap, b3=np.array(b3))

    def predict_floats(self, t_ns: int) -> tuple[list[float], list[float], tuple[float, float, float],
                                                 tuple[float, float, float], float, tuple[float, float, float]]:
        """:meth:`predict` as plain floats (the 100 Hz loop): (p, v, a, d, κ̂, b3), the same numbers."""
        if self._t_obs is None:
            raise RuntimeError("no sample yet")
        t_ns = int(t_ns)
        h = self.history
        h.advance(max(t_ns, h.now_ns))
        p, v, _ = self._propagate(self._t_obs, t_ns, self.p, self.v)
        b0, b1, b2 = h.b  # ActuationHistory.specific_thrust and .thrust_axis, sharing ‖b‖
        nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
        sp = h.f / (h.model.mass_kg * nb)
        kap, (d0, d1, d2), (D0, D1, D2) = self.kappa, self.d, self.drag
        dist = (d0 - D0 * v[0], d1 - D1 * v[1], d2 - D2 * v[2])  # at the predicted velocity
        acc = (kap * (sp * b0) + dist[0], kap * (sp * b1) + dist[1], kap * (sp * b2) - GRAVITY_MPS2 + dist[2])
        return p, v, acc, dist, kap, (b0 / nb, b1 / nb, b2 / nb)

    def command(self, t_act_ns: int, thrust_n: float, b_d, bdot_d) -> None:
        """Record the command just sent: it acts from ``t_act_ns`` (see :meth:`ActuationHistory.command`)."""
        self.history.command(t_act_ns, thrust_n, b_d, bdot_d)
