"""The SE(3) position loop of the paper's eq. (2), run by the off-board computer (the agent) at 100 Hz.

The agent sends the vehicle a collective thrust f (N), a desired attitude R_d (as a quaternion
[w, x, y, z], world-from-body) and a desired body rate Ω_d (rad/s); the vehicle's firmware closes
the attitude loop (the moment line of eq. (2)) at 1 kHz.

Position loop (eq. 2)::

    F_des = −k_r e_r − k_v e_v + m g e3 + m r̈_d,   f = F_des · R e3

Desired attitude (Sect. 2, after eq. 2), x_c = [cos ψ_d, sin ψ_d, 0]::

    r3 = F_des / ‖F_des‖,  r2 = (r3 × x_c) / ‖r3 × x_c‖,  r1 = r2 × r3,  R_d = [r1 r2 r3]

Note that with this construction x_c lies in the body x–z plane (r2 ⊥ x_c): ψ_d is the yaw of a
Z-X-Y Euler sequence, so the horizontal projection of r2 (not of r1) points along
[−sin ψ_d, cos ψ_d, 0]. The projection of r1 points along ψ_d only when the roll is zero.

Desired body rate by differential flatness (Mellinger & Kumar 2011), derived for this R_d. With
Ṙ = R Ω̂ one has Ω1 = −ṙ3·r2, Ω2 = ṙ3·r1, Ω3 = ṙ1·r2. Feeding forward Ḟ_des ≈ m j (the derivative of
the feedback terms is dropped)::

    h_Ω = ṙ3 = (m/‖F_des‖)(j − (r3·j) r3),  Ω1 = −h_Ω·r2,  Ω2 = h_Ω·r1

and, because x_c = (x_c·r1) r1 + (x_c·r3) r3 with x_c·r1 = ‖r3 × x_c‖ > 0,
differentiating r2 gives the exact yaw component::

    Ω3 = (ψ̇_d (y_c·r2) + (x_c·r3) Ω1) / (x_c·r1),   y_c = [−sin ψ_d, cos ψ_d, 0]

which equals Mellinger's approximation ψ̇_d (e3·r3) at hover but differs from it when tilted.

Beyond the paper (docs/control.md has the analysis and the numbers):

* **Predicted state and disturbance.** The loop is fed the state predicted to the instant its command
  acts (agent/predictor.py) and subtracts the disturbance estimate d̂ (m/s², world frame) from the
  acceleration it asks for: F_des = m(−K_p e_r − K_v e_v − d̂ + r̈_d) + m g e3 with K = k/m. The thrust
  f = F_des · b3 is projected on the predicted thrust axis b3 (the measured R e3 is as old as the sample).
* **Inverting the inner loop's lag for the plan.** The firmware's roll/pitch loop tracks R_d behind
  the rotors' lag: with Ω_d fed forward, θ/θ_d ≈ 1 − s²/ω_a² at low frequency (ω_a² = k_R/2), and the
  thrust magnitude lags by τ. So the planned part of F_des is sent ahead of the plan: its direction
  b = F_ref/‖F_ref‖ as b + b̈/ω_a², its magnitude n = ‖F_ref‖ as n + τ ṅ (F_ref = m(r̈_d + g e3);
  ḃ, b̈, ṅ from jerk and snap). Feedback terms are not led (their derivatives are noisy and their
  phase is the loop's, see docs/control.md).
* **Thrust-direction-first saturation** (:func:`saturate_force`): the direction of F_des is decided
  first — tilted back to ``max_tilt_rad`` keeping its azimuth and vertical part if it leans further —
  and the magnitude is then limited along that direction; F_des is never clipped per component
  (that would turn the thrust), and the thrust limit never changes the attitude asked for.

Gains are in force units, as in the paper: k_r in N/m, k_v in N·s/m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from formflight.agent.predictor import InnerLoopModel
from formflight.wire.geometry import rot_to_quat_scalars, vee
from formflight.wire.vehicle import GRAVITY_MPS2, VehicleParams

__all__ = [
    "PositionGains",
    "FlatReference",
    "AttitudeCommand",
    "SE3PositionController",
    "attitude_error",
    "rate_error",
    "limit_tilt",
    "saturate_force",
    "lead_force",
    "desired_rotation",
    "desired_body_rate",
]

_E3 = np.array([0.0, 0.0, 1.0])
_EPS = 1e-9


# ----------------------------------------------------------------------------- SO(3) helpers


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b for two 3-vectors (np.cross carries a large fixed overhead)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def attitude_error(R: np.ndarray, R_d: np.ndarray) -> np.ndarray:
    """e_R = (R_dᵀR − RᵀR_d)^∨ / (2√(1 + tr(R_dᵀR))), the paper's attitude error (eq. 2).

    For a rotation of angle θ about unit axis n between R_d and R it equals sin(θ/2) n. Undefined
    at an exact inversion (θ = π); there the denominator is floored. Broadcasts over leading axes.
    """
    R = np.asarray(R, dtype=float)
    R_d = np.asarray(R_d, dtype=float)
    E = np.swapaxes(R_d, -1, -2) @ R
    tr = np.trace(E, axis1=-2, axis2=-1)
    return vee(E - np.swapaxes(E, -1, -2)) / (2.0 * np.sqrt(np.maximum(1.0 + tr, _EPS)))[..., None]


def rate_error(R: np.ndarray, R_d: np.ndarray, w: np.ndarray, w_d: np.ndarray) -> np.ndarray:
    """e_Ω = Ω − RᵀR_d Ω_d (eq. 2), body rates in rad/s. Broadcasts over leading axes."""
    R = np.asarray(R, dtype=float)
    R_d = np.asarray(R_d, dtype=float)
    w_d_in_body = (np.swapaxes(R, -1, -2) @ R_d @ np.asarray(w_d, dtype=float)[..., None])[..., 0]
    return np.asarray(w, dtype=float) - w_d_in_body


# ----------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class PositionGains:
    """Gains and limits of the position loop (eq. 2), in force units.

    Attributes:
        k_r: position gain per world axis (N/m).
        k_v: velocity gain per world axis (N·s/m).
        max_tilt_rad: largest angle between r3 and e3 the loop will ask for (must be < π/2 so r3
            never becomes horizontal and R_d stays well defined).
        thrust_min_n: lower thrust limit (N).
        thrust_max_n: upper thrust limit (N); None means 4 · VehicleParams.thrust_max_n.
        rate_feedback: β, the fraction of the feedback terms' derivative fed forward in Ω_d
            (d/dt of −k_r e_r − k_v e_v from the predicted velocity and acceleration); 0 is the
            paper's eq. (2), where Ω_d follows the plan's jerk only. It takes phase lag out of the
            attitude loop beneath (docs/control.md); it needs the predicted acceleration.

    Defaults (what the fleet flies, ``[control]`` in wire/scenario.py): ω_n = 5 rad/s, ζ = 0.9 for a
    0.5 kg vehicle (k_r = m ω_n², k_v = 2 ζ ω_n m), β = 0.7. Chosen for the margins with the firmware's
    attitude loop beneath (ω_a = 25 rad/s, ζ 0.8, motor-lag compensation to 15 ms) and the disturbance
    pole at 4 /s: delay margin ≥ 60 ms, phase margin ≥ 26°, gain margin ≥ 4.8 dB at the lab's delays and
    the issue's 45 + 10 ms (docs/control.md §4; agent/margins.py).
    """

    k_r: tuple[float, float, float] = (12.5, 12.5, 12.5)
    k_v: tuple[float, float, float] = (4.5, 4.5, 4.5)
    max_tilt_rad: float = 0.8
    thrust_min_n: float = 0.0
    thrust_max_n: float | None = None
    rate_feedback: float = 0.7

    def __post_init__(self) -> None:
        if len(self.k_r) != 3 or len(self.k_v) != 3:
            raise ValueError("k_r and k_v need three entries (x, y, z)")
        if min(self.k_r) < 0 or min(self.k_v) < 0:
            raise ValueError("gains must be nonnegative")
        if not 0.0 < self.max_tilt_rad < math.pi / 2:
            raise ValueError(f"max_tilt_rad must be in (0, π/2), got {self.max_tilt_rad}")
        if self.thrust_max_n is not None and self.thrust_max_n <= self.thrust_min_n:
            raise ValueError("thrust_max_n must exceed thrust_min_n")
        if not 0.0 <= self.rate_feedback <= 1.0:
            raise ValueError(f"rate_feedback must be in [0, 1], got {self.rate_feedback}")

    @classmethod
    def from_bandwidth(
        cls, mass_kg: float, omega_n: float = 5.0, zeta: float = 0.9, **kwargs: float
    ) -> PositionGains:
        """Gains giving each axis the error dynamics ë + 2ζω_n ė + ω_n² e = 0 for a vehicle of ``mass_kg``."""
        k_r = mass_kg * omega_n**2
        k_v = 2.0 * zeta * omega_n * mass_kg
        return cls(k_r=(k_r,) * 3, k_v=(k_v,) * 3, **kwargs)


@dataclass(frozen=True, eq=False)
class FlatReference:
    """The flat outputs x_d = [r_d, ψ_d] (eq. 1) and their derivatives at one instant.

    Attributes: position (m), velocity (m/s), acceleration (m/s²), jerk (m/s³), snap (m/s⁴),
    all shape (3,) in the world frame; yaw ψ_d (rad), yaw_rate ψ̇_d (rad/s), yaw_acc ψ̈_d (rad/s²).
    """

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray
    snap: np.ndarray
    yaw: float
    yaw_rate: float = 0.0
    yaw_acc: float = 0.0

    @classmethod
    def from_derivatives(cls, d: np.ndarray) -> FlatReference:
        """From ``PiecewisePolynomial.derivatives(t_ns, 4)``: rows are derivative orders 0..4 (at least
        0..3), columns the axes (x, y, z, ψ)."""
        d = np.asarray(d, dtype=float)
        if d.ndim != 2 or d.shape[0] < 4 or d.shape[1] != 4:
            raise ValueError(f"expected derivatives of shape (4 or 5, 4), got {d.shape}")
        snap = d[4, :3].copy() if d.shape[0] > 4 else np.zeros(3)
        return cls(
            position=d[0, :3].copy(),
            velocity=d[1, :3].copy(),
            acceleration=d[2, :3].copy(),
            jerk=d[3, :3].copy(),
            snap=snap,
            yaw=float(d[0, 3]),
            yaw_rate=float(d[1, 3]),
            yaw_acc=float(d[2, 3]),
        )

    @classmethod
    def hover(cls, position: np.ndarray, yaw: float = 0.0) -> FlatReference:
        """A reference at rest at ``position`` with heading ``yaw``."""
        z = np.zeros(3)
        return cls(np.asarray(position, dtype=float).copy(), z, z, z, z, float(yaw))


@dataclass(frozen=True, eq=False)
class AttitudeCommand:
    """What the agent sends the vehicle firmware: thrust f (N), q_d [w, x, y, z], Ω_d (rad/s, body)."""

    thrust_n: float
    q_d: np.ndarray
    w_d: np.ndarray


# ----------------------------------------------------------------------------- the loop


def _floats3(x) -> list[float]:
    return x.tolist() if isinstance(x, np.ndarray) else [float(c) for c in x]


# The loop runs in plain floats: on 3-vectors a numpy call costs ~1 µs of overhead for a few flops,
# and the public helpers below share these float cores, so they and the controller cannot drift apart.


def _limit_tilt_f(f0: float, f1: float, f2: float, cos_max: float, sin_max: float):
    n = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
    if n > _EPS and f2 >= n * cos_max:
        return (f0 / n, f1 / n, f2 / n), False
    h = math.hypot(f0, f1)
    if h <= _EPS * max(n, 1.0):
        return (0.0, 0.0, 1.0), True
    return (sin_max * f0 / h, sin_max * f1 / h, cos_max), True


def _desired_rotation_f(r3, yaw: float):
    """Columns (r1, r2, r3) of R_d, as float triples."""
    a0, a1, a2 = r3
    cy, sy = math.cos(yaw), math.sin(yaw)
    u0, u1, u2 = -a2 * sy, a2 * cy, a0 * sy - a1 * cy  # r3 × x_c, x_c = [cos ψ, sin ψ, 0]
    nu = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    if nu < 1e-6:
        yr = -sy * a0 + cy * a1  # y_c · r3
        u0, u1, u2 = -sy - yr * a0, cy - yr * a1, -yr * a2
        nu = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    b0, b1, b2 = u0 / nu, u1 / nu, u2 / nu
    return (b1 * a2 - b2 * a1, b2 * a0 - b0 * a2, b0 * a1 - b1 * a0), (b0, b1, b2), (a0, a1, a2)


def _body_rate_f(r1, r2, r3, force_norm_n, j, yaw, yaw_rate, mass_kg, use_jerk) -> list[float]:
    if use_jerk and force_norm_n > _EPS:
        j0, j1, j2 = j
        s = r3[0] * j0 + r3[1] * j1 + r3[2] * j2
        k = mass_kg / force_norm_n
        h0, h1, h2 = k * (j0 - s * r3[0]), k * (j1 - s * r3[1]), k * (j2 - s * r3[2])
    else:
        h0 = h1 = h2 = 0.0
    w1 = -(h0 * r2[0] + h1 * r2[1] + h2 * r2[2])
    w2 = h0 * r1[0] + h1 * r1[1] + h2 * r1[2]
    cy, sy = math.cos(yaw), math.sin(yaw)
    den = cy * r1[0] + sy * r1[1]  # x_c · r1 = ‖r3 × x_c‖ > 0 while r3 is not horizontal
    if den > 1e-6:
        w3 = (yaw_rate * (-sy * r2[0] + cy * r2[1]) + (cy * r3[0] + sy * r3[1]) * w1) / den
    else:
        w3 = 0.0
    return [w1, w2, w3]


def _saturate_f(f0: float, f1: float, f2: float, cos_max: float, sin_max: float, f_max: float):
    """Direction first, then magnitude: (F_sat, tilt_limited, magnitude_limited) as floats."""
    n = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
    tilted = False
    if not (n > _EPS and f2 >= n * cos_max):
        tilted = True
        h = math.hypot(f0, f1)
        if f2 <= _EPS or h <= _EPS * max(n, 1.0):
            # Nothing upward to keep (free fall asked for) or no horizontal part: point up, keep |F_z|.
            f0, f1, f2 = 0.0, 0.0, max(f2, 0.0)
        else:
            # Keep the vertical part and the azimuth, lean back to the cone: |F_h| = F_z tan(max).
            k = f2 * sin_max / (cos_max * h)
            f0, f1 = f0 * k, f1 * k
        n = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
    if n > f_max:
        k = f_max / n
        return (f0 * k, f1 * k, f2 * k), tilted, True
    return (f0, f1, f2), tilted, False


def saturate_force(F: np.ndarray, max_tilt_rad: float, f_max_n: float) -> tuple[np.ndarray, bool, bool]:
    """Thrust-direction-first saturation of F_des (N): (F_sat, tilt_limited, magnitude_limited).

    The direction is decided first: a force leaning further than ``max_tilt_rad`` from e3 keeps its
    vertical component and azimuth and loses horizontal magnitude down to the cone; one with no upward
    part becomes vertical. Then the magnitude is scaled to ``f_max_n`` along that direction. A per-
    component clip would turn the thrust, and a pure magnitude clip of a too-tilted force would give
    up altitude to keep a lean the vehicle cannot hold — both are avoided.
    """
    f0, f1, f2 = _floats3(np.asarray(F, dtype=float))
    out, tilted, mag = _saturate_f(f0, f1, f2, math.cos(max_tilt_rad), math.sin(max_tilt_rad), float(f_max_n))
    return np.array(out), tilted, mag


def _lead_force_f(a, j, s, m: float, tau: float, w2: float):
    """The planned force m(a + g e3) sent ahead of the inner loop's lag (see the module docstring)."""
    F0, F1, F2 = m * a[0], m * a[1], m * (a[2] + GRAVITY_MPS2)
    D0, D1, D2 = m * j[0], m * j[1], m * j[2]
    S0, S1, S2 = m * s[0], m * s[1], m * s[2]
    n = math.sqrt(F0 * F0 + F1 * F1 + F2 * F2)
    if n < _EPS:
        return F0, F1, F2
    b0, b1, b2 = F0 / n, F1 / n, F2 / n
    nd = b0 * D0 + b1 * D1 + b2 * D2  # ṅ = b · Ḟ
    bd0, bd1, bd2 = (D0 - nd * b0) / n, (D1 - nd * b1) / n, (D2 - nd * b2) / n  # ḃ = (Ḟ − ṅ b)/n
    ndd = bd0 * D0 + bd1 * D1 + bd2 * D2 + b0 * S0 + b1 * S1 + b2 * S2  # n̈ = ḃ·Ḟ + b·F̈
    # b̈ = (F̈ − n̈ b − 2 ṅ ḃ)/n
    k = 1.0 / (n * w2) if w2 > 0 else 0.0
    c0 = b0 + k * (S0 - ndd * b0 - 2.0 * nd * bd0)
    c1 = b1 + k * (S1 - ndd * b1 - 2.0 * nd * bd1)
    c2 = b2 + k * (S2 - ndd * b2 - 2.0 * nd * bd2)
    nc = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    mag = (n + tau * nd) / nc
    return c0 * mag, c1 * mag, c2 * mag


def lead_force(ref: FlatReference, mass_kg: float, inner: InnerLoopModel) -> np.ndarray:
    """F_ref = m(r̈_d + g e3) led through the inner loop: direction b + b̈/ω_a², magnitude n + τ ṅ (N).

    With the firmware's θ/θ_d ≈ 1 − s²/ω_a² (rate fed forward) and f/f_d = 1/(τ s + 1), the vehicle then
    produces F_ref itself, to second order in the plan's time scale (docs/control.md).
    """
    return np.array(_lead_force_f(_floats3(ref.acceleration), _floats3(ref.jerk), _floats3(ref.snap),
                                  float(mass_kg), inner.motor_tau_s, inner.omega2_rad_s2))


def limit_tilt(F: np.ndarray, max_tilt_rad: float) -> tuple[np.ndarray, bool]:
    """r3 = F/‖F‖, tilted no further than ``max_tilt_rad`` from e3 (same azimuth); also whether it was
    limited. A force with no upward or horizontal part (free fall asked for) gives r3 = e3."""
    f0, f1, f2 = _floats3(np.asarray(F, dtype=float))
    r3, limited = _limit_tilt_f(f0, f1, f2, math.cos(max_tilt_rad), math.sin(max_tilt_rad))
    return np.array(r3), limited


def desired_rotation(r3: np.ndarray, yaw: float) -> np.ndarray:
    """R_d = [r1, r2, r3] with r2 = (r3 × x_c)/‖r3 × x_c‖, r1 = r2 × r3 (Sect. 2, after eq. 2).

    Degenerate only when r3 ∥ x_c (r3 horizontal); then r2 is taken along y_c projected normal to r3.
    """
    return np.array(_desired_rotation_f(_floats3(np.asarray(r3, dtype=float)), float(yaw))).T


def desired_body_rate(
    R_d: np.ndarray,
    force_norm_n: float,
    jerk: np.ndarray,
    yaw: float,
    yaw_rate: float,
    mass_kg: float,
    use_jerk: bool = True,
) -> np.ndarray:
    """Ω_d = (R_dᵀ Ṙ_d)^∨ for the paper's R_d, from jerk and yaw rate (see the module docstring).

    ``force_norm_n`` is ‖F_des‖; ``use_jerk=False`` drops the jerk feed-forward (h_Ω = 0), used while
    the tilt limit is active (the limited r3 does not follow F_des).
    """
    r1, r2, r3 = np.asarray(R_d, dtype=float).T.tolist()
    return np.array(_body_rate_f(r1, r2, r3, float(force_norm_n), _floats3(np.asarray(jerk, dtype=float)),
                                 float(yaw), float(yaw_rate), float(mass_kg), use_jerk))


class SE3PositionController:
    """The position loop of eq. (2): one :meth:`update` per 100 Hz tick gives an :class:`AttitudeCommand`.

    ``inner``: the nominal inner loop; when given, the plan's force is led through its lag
    (:func:`lead_force`), else sent as is (the paper's eq. 2).
    """

    def __init__(self, params: VehicleParams, gains: PositionGains | None = None,
                 inner: InnerLoopModel | None = None) -> None:
        self.params = params
        self.gains = gains if gains is not None else PositionGains()
        self.inner = inner
        self._k_r = np.asarray(self.gains.k_r, dtype=float)
        self._k_v = np.asarray(self.gains.k_v, dtype=float)
        self._kr_l = [float(k) for k in self.gains.k_r]
        self._kv_l = [float(k) for k in self.gains.k_v]
        self._m = float(params.mass_kg)
        self._cos_max = math.cos(self.gains.max_tilt_rad)
        self._sin_max = math.sin(self.gains.max_tilt_rad)
        self._f_max = (
            self.gains.thrust_max_n if self.gains.thrust_max_n is not None else 4.0 * params.thrust_max_n
        )
        self._last_force = (0.0, 0.0, 0.0)  # F_des of the last update (after saturation): last_force_n
        self.tilt_limited = False  # whether the last update hit max_tilt_rad
        self.thrust_limited = False  # whether the last update hit the thrust limit

    def update(
        self, p: np.ndarray, v: np.ndarray, q: np.ndarray, w: np.ndarray, ref: FlatReference,
        disturbance: np.ndarray | None = None, thrust_axis: np.ndarray | None = None,
        acceleration: np.ndarray | None = None, effectiveness: float = 1.0,
    ) -> AttitudeCommand:
        """Thrust, desired attitude and body rate from the state (p m, v m/s, q [w,x,y,z] world-from-body,
        w body rad/s — unused by the position loop) and the flat reference, all at the instant the
        command acts.

        Args:
            disturbance: d̂, the estimated disturbance acceleration (m/s², world) to cancel.
            thrust_axis: b3 to project F_des on for the thrust (default: R e3 of ``q``).
            acceleration: the vehicle's acceleration (m/s², predicted); with ``rate_feedback`` > 0
                the feedback's derivative joins the plan's jerk in Ω_d.
            effectiveness: κ̂, the estimated thrust per unit of commanded thrust per unit of the
                model's mass (mass, k_F, battery errors); F_des is divided by it.
        """
        f, q_d, w_d = self._loop(
            _floats3(p), _floats3(v), q, _floats3(ref.position), _floats3(ref.velocity), _floats3(ref.acceleration),
            _floats3(ref.jerk), _floats3(ref.snap), float(ref.yaw), float(ref.yaw_rate),
            None if disturbance is None else _floats3(disturbance),
            None if thrust_axis is None else _floats3(thrust_axis),
            None if acceleration is None else _floats3(acceleration), effectiveness)
        return AttitudeCommand(thrust_n=f, q_d=np.array(q_d), w_d=np.array(w_d))

    def update_floats(
        self, p, v, q, derivatives, disturbance=None, thrust_axis=None, acceleration=None, effectiveness: float = 1.0,
    ) -> tuple[float, list[float], list[float]]:
        """:meth:`update` in plain floats (the agent's 100 Hz loop): the same numbers, no arrays.

        ``derivatives`` are the reference's rows of derivative orders 0..4 (at least 0..3) over the axes
        (x, y, z, ψ), as ``PiecewisePolynomial.derivatives_list(t_ns, 4)`` gives them (the rows of
        :meth:`FlatReference.from_derivatives`); p, v, the disturbance, thrust axis and acceleration are
        float triples. Returns (thrust f (N), q_d [w, x, y, z], Ω_d (rad/s)).
        """
        r0, r1, r2, r3 = derivatives[0], derivatives[1], derivatives[2], derivatives[3]
        snap = derivatives[4][:3] if len(derivatives) > 4 else (0.0, 0.0, 0.0)
        return self._loop(p, v, q, r0[:3], r1[:3], r2[:3], r3[:3], snap, float(r0[3]), float(r1[3]),
                          disturbance, thrust_axis, acceleration, effectiveness)

    @property
    def last_force_n(self) -> np.ndarray:
        """F_des of the last update (after saturation, N), for logging."""
        return np.array(self._last_force)

    def _loop(self, p, v, q, ref_p, ref_v, ref_a, ref_j, ref_s, yaw: float, yaw_rate: float,
              disturbance, thrust_axis, acceleration, effectiveness: float) -> tuple[float, list[float], list[float]]:
        """Eq. (2) with its additions (the class docstring), on floats: (f, q_d, Ω_d)."""
        m = self._m
        (kr0, kr1, kr2), (kv0, kv1, kv2) = self._kr_l, self._kv_l
        p0, p1, p2 = p
        v0, v1, v2 = v
        rp0, rp1, rp2 = ref_p
        rv0, rv1, rv2 = ref_v
        if self.inner is not None:
            P0, P1, P2 = _lead_force_f(ref_a, ref_j, ref_s, m, self.inner.motor_tau_s, self.inner.omega2_rad_s2)
        else:
            a0, a1, a2 = ref_a
            P0, P1, P2 = m * a0, m * a1, m * (a2 + GRAVITY_MPS2)
        d0, d1, d2 = (0.0, 0.0, 0.0) if disturbance is None else disturbance
        # F_des = −k_r e_r − k_v e_v + m g e3 + m r̈_d (eq. 2), minus the disturbance m d̂
        F0 = -kr0 * (p0 - rp0) - kv0 * (v0 - rv0) + P0 - m * d0
        F1 = -kr1 * (p1 - rp1) - kv1 * (v1 - rv1) + P1 - m * d1
        F2 = -kr2 * (p2 - rp2) - kv2 * (v2 - rv2) + P2 - m * d2
        if effectiveness != 1.0:
            k = 1.0 / effectiveness
            F0, F1, F2 = F0 * k, F1 * k, F2 * k
        norm_des = math.sqrt(F0 * F0 + F1 * F1 + F2 * F2)
        (F0, F1, F2), limited, mag_limited = _saturate_f(F0, F1, F2, self._cos_max, self._sin_max, self._f_max)
        n = math.sqrt(F0 * F0 + F1 * F1 + F2 * F2)
        r3 = (F0 / n, F1 / n, F2 / n) if n > _EPS else (0.0, 0.0, 1.0)
        r1, r2, r3 = _desired_rotation_f(r3, yaw)
        # f = F_des · R e3 with the vehicle's attitude when the command acts (eq. 2), within range.
        # (The rate feed-forward below is per unit of the model's mass, so m/‖F_des‖ carries κ̂ too.)
        if thrust_axis is not None:
            b0, b1, b2 = thrust_axis
        else:
            qw, qx, qy, qz = _floats3(q) if isinstance(q, np.ndarray) else (float(c) for c in q)
            nq = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            qw, qx, qy, qz = qw / nq, qx / nq, qy / nq, qz / nq
            # R e3 (third column of quat_to_rot(q))
            b0, b1, b2 = 2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy)
        f = F0 * b0 + F1 * b1 + F2 * b2
        f = min(max(f, self.gains.thrust_min_n), self._f_max)
        jerk = ref_j
        beta = self.gains.rate_feedback
        if beta > 0.0 and acceleration is not None:
            # d/dt of the feedback per unit mass: −K_p (v − v_d) − K_v (a − a_d), a fraction β of it.
            e0, e1, e2 = v0 - rv0, v1 - rv1, v2 - rv2
            (c0, c1, c2), (ra0, ra1, ra2) = acceleration, ref_a
            k = beta / m
            jerk = [jerk[0] - k * (kr0 * e0 + kv0 * (c0 - ra0)), jerk[1] - k * (kr1 * e1 + kv1 * (c1 - ra1)),
                    jerk[2] - k * (kr2 * e2 + kv2 * (c2 - ra2))]
        # The rate feed-forward belongs to the unsaturated direction; a limited one does not follow it.
        w_d = _body_rate_f(r1, r2, r3, norm_des, jerk, yaw, yaw_rate, m, not (limited or mag_limited))
        self._last_force = (F0, F1, F2)
        self.tilt_limited = limited
        self.thrust_limited = mag_limited
        q_d = rot_to_quat_scalars(r1[0], r2[0], r3[0], r1[1], r2[1], r3[1], r1[2], r2[2], r3[2])
        return f, q_d, w_d
