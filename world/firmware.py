"""The vehicles' onboard processors at 1 kHz, vectorised over the fleet (paper Sect. 2, eq. 2).

Per vehicle, the firmware holds the last command it received (attitude mode: collective thrust f,
q_d, Ω_d; or rotor mode: the four rotor thrusts) and, every tick, computes

    M = J(−k_R e_R − k_Ω e_Ω) + Ω × JΩ                                        (eq. 2)
    e_R = (R_dᵀR − RᵀR_d)^∨ / (2√(1 + tr(R_dᵀR))),   e_Ω = Ω − RᵀR_d Ω_d

maps [f, M] to rotor thrusts through the inverse of the paper's mixing matrix with the vehicle's
*nominal* coefficients, saturates them to the running rotors' range [f_min, f_max] = k_F [ω_min², ω_max²]
and turns them into rotor speed commands ω_c = √(f_k / k_F). The speed commands go to the motor
controllers (``world.plant``): the rotor speeds follow them with the motor lag, and what each rotor
really produces depends on its own coefficients, the battery and the air, not on the firmware's model.

Saturation priority (attitude first): roll and pitch moments are kept by shifting the collective
thrust (down when a rotor would exceed f_max, up when one would go below f_min); only when the
roll/pitch demand alone spans more than [f_min, f_max] are those moments scaled down. The yaw moment,
which has little authority (c ≈ 2.5 cm), gets whatever headroom is left and is clipped to it.
A commanded collective below ``FirmwareConfig.idle_thrust_n`` stops the motors (a thrust cut).

Command-timeout failsafe: a vehicle whose last command is older than ``cmd_timeout_s`` levels
(R_d = yaw-only rotation at its current yaw), descends at ``descent_rate_mps`` with a proportional
loop on v_z, and stops its motors once on the ground; a fresh command ends the failsafe. Before any
command has ever arrived the motors are off.

Implementation: batched numpy over the fleet, no per-vehicle Python loop on the hot path. What the
tick derives from the commands (modes, the earliest time a command can go stale, the motors-off mask)
is recomputed only when a command arrives, so a tick with no stale command never builds a mask.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from formflight.wire.geometry import quat_to_rot, yaw_rotation
from formflight.wire.vehicle import (
    FAILSAFE_DESCENT_GAIN_PER_S,
    FAILSAFE_DESCENT_MPS,
    GRAVITY_MPS2,
    FirmwareGains,
    VehicleParams,
    mixer_matrix,
)

__all__ = [
    "FirmwareConfig",
    "Firmware",
    "MODE_NONE",
    "MODE_ATTITUDE",
    "MODE_ROTOR",
    "attitude_errors",
]

MODE_NONE = 0
MODE_ATTITUDE = 1
MODE_ROTOR = 2


@dataclass(frozen=True)
class FirmwareConfig:
    """Failsafe and housekeeping options of the firmware.

    cmd_timeout_s: a command older than this (fleet time) starts the failsafe.
    descent_rate_mps: failsafe descent speed (positive down).
    descent_gain_per_s: proportional gain of the failsafe's v_z loop (thrust = m(g + k(v_zd − v_z))).
    idle_thrust_n: commanded collective thrust below which the motors are stopped.
    """

    cmd_timeout_s: float = 0.25
    descent_rate_mps: float = FAILSAFE_DESCENT_MPS
    descent_gain_per_s: float = FAILSAFE_DESCENT_GAIN_PER_S
    idle_thrust_n: float = 1e-3


def attitude_errors(
    R: np.ndarray, R_d: np.ndarray, Omega: np.ndarray, Omega_d: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(e_R, e_Ω) of eq. (2), batched over the leading axis: R, R_d (N,3,3); Ω, Ω_d (N,3)."""
    E = np.matmul(np.swapaxes(R_d, 1, 2), R)  # R_dᵀR
    Ef = E.reshape(-1, 9)
    vee = Ef[:, _VEE_POS] - Ef[:, _VEE_NEG]  # (E − Eᵀ)^∨
    tr = Ef[:, 0] + Ef[:, 4] + Ef[:, 8]
    # 1 + tr vanishes only at an exact inversion; clamp so the error stays finite there.
    e_R = vee / (2.0 * np.sqrt(np.maximum(1.0 + tr, 1e-9)))[:, None]
    e_Omega = Omega - np.matmul(Omega_d[:, None, :], E)[:, 0, :]  # Ω − (R_dᵀR)ᵀΩ_d
    return e_R, e_Omega


# Flat indices of (S)_21, (S)_02, (S)_10 and their transposes, for S^∨ with S = E − Eᵀ.
_VEE_POS = np.array([7, 2, 3])
_VEE_NEG = np.array([5, 6, 1])
_CYC1 = np.array([1, 2, 0])
_min_reduce = np.minimum.reduce
_max_reduce = np.maximum.reduce
_any = np.logical_or.reduce
_CYC2 = np.array([2, 0, 1])




class Firmware:
    """Attitude loop, mixing, saturation, speed commands and failsafe of N vehicles, vectorised.

    ``params`` are the vehicles' own parameters as the firmware knows them (inertia for eq. 2,
    arm length and yaw coefficient for mixing, f_max, mass for the failsafe's hover thrust), ``k_F``
    the nominal thrust coefficient (N/(rad/s)², scalar or (N,)) and ``omega_min_radps`` the idle speed.
    Commands go through the ``set_*``/``kill`` methods
    (the command arrays are public for reading; the update caches what it derives from them).
    """

    def __init__(
        self,
        params: Sequence[VehicleParams],
        gains: FirmwareGains | None = None,
        config: FirmwareConfig | None = None,
        cmd_timeout_s: float | None = None,
        k_F: float | np.ndarray = 5.57e-6,
        omega_min_radps: float | np.ndarray = 0.0,
        dt_s: float = 1e-3,
    ) -> None:
        if len(params) == 0:
            raise ValueError("need at least one vehicle")
        self.gains = gains if gains is not None else FirmwareGains()
        cfg = config if config is not None else FirmwareConfig()
        if cmd_timeout_s is not None:
            cfg = replace(cfg, cmd_timeout_s=float(cmd_timeout_s))
        self.config = cfg
        n = len(params)
        self.n = n
        self.mass_kg = np.array([p.mass_kg for p in params], dtype=float)
        self.J = np.array([p.inertia_kgm2 for p in params], dtype=float)  # diagonal, (N, 3)
        self._dJ = self.J[:, _CYC2] - self.J[:, _CYC1]
        self.f_max = np.array([p.thrust_max_n for p in params], dtype=float)
        self.k_F = np.broadcast_to(np.asarray(k_F, dtype=float), (n,)).copy()
        self.omega_max = np.sqrt(self.f_max / self.k_F)  # the speed of thrust_max_n (rad/s)
        self.omega_min = np.broadcast_to(np.asarray(omega_min_radps, dtype=float), (n,)).copy()
        if np.any(self.omega_min >= self.omega_max):
            raise ValueError("the idle speed must be below the speed of thrust_max_n")
        self.f_min = self.k_F * self.omega_min**2  # thrust of a running rotor at idle (N)
        kr, kw = zip(*(self.gains.absolute(p.inertia_kgm2) for p in params), strict=True)
        self.k_R = np.array(kr)  # N·m/rad, (N, 3)
        self.k_Omega = np.array(kw)  # N·m·s/rad, (N, 3)
        A = np.stack([mixer_matrix(p.arm_m, p.yaw_coeff_m) for p in params])
        self.A_inv = np.linalg.inv(A)  # (N, 4, 4): rotor thrusts from [f, M1, M2, M3]
        # Commands.
        self.mode = np.full(n, MODE_NONE, dtype=np.int8)
        self.cmd_t_ns = np.zeros(n, dtype=np.int64)
        self.cmd_thrust_n = np.zeros(n)
        self.cmd_R_d = np.tile(np.eye(3), (n, 1, 1))
        self.cmd_Omega_d = np.zeros((n, 3))
        self.cmd_rotor_n = np.zeros((n, 4))
        self.killed = np.zeros(n, dtype=bool)
        # Internal state.
        self.rotor_setpoint_n = np.zeros((n, 4))  # saturated rotor thrusts the speed commands aim at (N)
        self.speed_target = np.zeros((n, 4))  # speeds of those thrusts, √(f / k_F) (rad/s)
        self.speed_cmd = np.zeros((n, 4))  # rotor speed commands: the targets led through the motor lag (rad/s)
        self.failsafe_active = np.zeros(n, dtype=bool)
        self.failsafe_landed = np.zeros(n, dtype=bool)
        # Constants of the hot path.
        self._A_rp = np.ascontiguousarray(self.A_inv[:, :, 1:3])
        self._A_f = np.ascontiguousarray(self.A_inv[:, :, 0])
        self._col = np.ascontiguousarray(self.A_inv[:, :, 3])
        self._inv_col = 1.0 / self._col
        # The mixer works on thrust above idle: u − f_min ∈ [0, f_span] (A⁻¹ gives each rotor f/4).
        self._f_span = self.f_max - self.f_min
        self._f_span4 = self._f_span[:, None]
        self._f_min4 = self.f_min[:, None]
        self._f_max4 = self.f_max[:, None]
        self._inv_kF4 = (1.0 / self.k_F)[:, None]
        self._f_neg = np.where(self._col < 0.0, self._f_span4, 0.0)
        self._yaw_span = self._f_span4 * np.abs(self._inv_col)
        self._timeout_ns = int(round(cfg.cmd_timeout_s * 1e9))
        self._no_stale = np.zeros(n, dtype=bool)
        self._wrench4 = np.zeros((n, 4, 1))
        # Motor-lag compensation: the firmware's model of each rotor's speed (the nominal first-order lag
        # of the datasheet's motor_tau_s, stepped like the motor controllers) and the lead that makes the
        # modelled speed follow its target with the faster time constant of gains.rotor_tau_s.
        tau = np.array([p.motor_tau_s for p in params], dtype=float)
        tau_c = np.array([self.gains.rotor_tau_s(t) for t in tau])
        self._motor_a = (1.0 - np.exp(-dt_s / tau))[:, None]
        self._lead = ((1.0 - np.exp(-dt_s / tau_c))[:, None] / self._motor_a)
        self._compensate = bool(np.any(tau_c < tau))
        self.omega_model = np.zeros((n, 4))  # the firmware's model of the rotor speeds (rad/s)
        self._lead_buf = np.zeros((n, 4))
        self._omega_max4 = self.omega_max[:, None]
        self._omega_min4 = self.omega_min[:, None]
        self._dirty = True
        self._refresh()

    def set_rotor_speeds(self, idx: int, omega) -> None:
        """The rotors of vehicle ``idx`` are spinning at ``omega`` (4,) rad/s (an airborne start): the
        motor-lag compensation's model starts there."""
        self.omega_model[idx] = np.broadcast_to(np.asarray(omega, dtype=float), (4,))

    # ------------------------------------------------------------------ commands
    @property
    def hover_thrust_n(self) -> np.ndarray:
        """Collective thrust m·g holding each vehicle in hover (N), shape (N,)."""
        return self.mass_kg * GRAVITY_MPS2

    def set_attitude_command(self, idx: int, thrust_n: float, q_d, w_d, t_ns: int) -> None:
        """Attitude-mode command for vehicle ``idx`` (0-based) arrived at fleet time ``t_ns``."""
        if isinstance(q_d, np.ndarray) or isinstance(w_d, np.ndarray):
            q_d = np.asarray(q_d, dtype=float).reshape(4).tolist()
            w_d = np.asarray(w_d, dtype=float).reshape(3).tolist()
        if len(q_d) != 4 or len(w_d) != 3:
            raise ValueError("attitude command needs q_d of 4 and w_d of 3 components")
        w, x, y, z = (float(c) for c in q_d)
        w_d = [float(c) for c in w_d]
        f = float(thrust_n)
        nq = math.sqrt(w * w + x * x + y * y + z * z)
        if not (math.isfinite(f) and math.isfinite(nq) and all(map(math.isfinite, w_d)) and nq > 1e-9):
            raise ValueError("attitude command must be finite with a nonzero quaternion")
        self.cmd_thrust_n[idx] = f
        self.cmd_R_d[idx] = quat_to_rot(np.array([w, x, y, z]))
        self.cmd_Omega_d[idx] = w_d
        self.mode[idx] = MODE_ATTITUDE
        self.cmd_t_ns[idx] = int(t_ns)
        self._dirty = True

    def set_rotor_command(self, idx: int, f4, t_ns: int) -> None:
        """Rotor-mode command (four rotor thrusts, N) for vehicle ``idx`` arrived at ``t_ns``."""
        f = np.asarray(f4, dtype=float).reshape(4)
        if not np.all(np.isfinite(f)):
            raise ValueError("rotor command must be finite")
        self.cmd_rotor_n[idx] = f
        self.mode[idx] = MODE_ROTOR
        self.cmd_t_ns[idx] = int(t_ns)
        self._dirty = True

    def kill(self, idx: int) -> None:
        """Stop vehicle ``idx``'s motors for good (failure injection); the rotors spin down with τ."""
        self.killed[idx] = True
        self._dirty = True

    def _refresh(self) -> None:
        """Re-derive what the update needs from the command arrays (once per batch of commands)."""
        has = self.mode != MODE_NONE
        # Earliest fleet time at which some command is stale (strictly older than the timeout).
        self._stale_after_ns = int(self.cmd_t_ns[has].min()) + self._timeout_ns if has.any() else None
        self._att = self.mode == MODE_ATTITUDE
        self._rotor = self.mode == MODE_ROTOR
        self._any_rotor = bool(self._rotor.any())
        self._off_fresh = ~(self._att | self._rotor) | self.killed | (self._att & (self.cmd_thrust_n <
                                                                                   self.config.idle_thrust_n))
        self._any_off_fresh = bool(self._off_fresh.any())
        self._dirty = False

    # ------------------------------------------------------------------ the loop
    def mix(self, f: np.ndarray, M: np.ndarray) -> np.ndarray:
        """Saturated rotor thrusts (N, 4) in [f_min, f_max] for collective f (N,) and moments M (N, 3),
        attitude first."""
        # Feasible for every vehicle (the usual case): the exact allocation A⁻¹[f, M] is the answer.
        w = self._wrench4
        w[:, 0, 0] = f
        w[:, 1:, 0] = M
        u = (self.A_inv @ w)[:, :, 0]
        if not ((u < self._f_min4).any() or (u > self._f_max4).any()):
            return u
        return self._mix_saturated(f, M)

    def _mix_saturated(self, f: np.ndarray, M: np.ndarray) -> np.ndarray:
        f_max = self._f_span4  # the allocation below runs on thrust above idle
        span = self._f_span
        # Roll/pitch part of the allocation (columns 1, 2 of A⁻¹), zero-mean over the rotors.
        delta = self._A_rp[:, :, 0] * M[:, 0:1] + self._A_rp[:, :, 1] * M[:, 1:2]
        d_lo, d_hi = _min_reduce(delta, axis=1), _max_reduce(delta, axis=1)
        spread = d_hi - d_lo
        if _any(spread > span):
            scale = np.minimum(1.0, span / np.maximum(spread, 1e-12))
            delta *= scale[:, None]
            d_lo *= scale
            d_hi *= scale
        collective = self._A_f * f[:, None]
        collective -= self._f_min4
        np.maximum(collective, -d_lo[:, None], out=collective)
        np.minimum(collective, (span - d_hi)[:, None], out=collective)
        u = collective
        u += delta
        # Yaw gets the headroom left: col·M3 ∈ [−u, f_max − u] for every rotor, i.e.
        # M3 ∈ [lo, lo + f_max/|col|] with lo = (f_max·[col < 0] − u)/col.
        lo = (self._f_neg - u) * self._inv_col
        m3_lo = _max_reduce(lo, axis=1)
        lo += self._yaw_span
        m3_hi = _min_reduce(lo, axis=1)
        m3 = np.minimum(np.maximum(M[:, 2], m3_lo), m3_hi)
        u += self._col * m3[:, None]
        np.maximum(u, 0.0, out=u)
        np.minimum(u, f_max, out=u)
        u += self._f_min4
        return u

    def update(
        self, t_ns: int, R: np.ndarray, Omega: np.ndarray, v: np.ndarray, on_ground: np.ndarray
    ) -> np.ndarray:
        """One firmware tick at fleet time ``t_ns``; returns the rotor speed commands (N, 4) in rad/s
        (0 for a stopped motor, else within [ω_min, ω_max]).

        Args: what the vehicle believes — the truth in "ideal", its estimator's output in "lab":
            R: (N, 3, 3) body-to-world rotations; Omega: (N, 3) body rates (rad/s);
            v: (N, 3) world velocity (m/s; the failsafe uses only v_z); on_ground: (N,) bool, landed.
        """
        t_ns = int(t_ns)
        if self._dirty:
            self._refresh()
        any_stale = self._stale_after_ns is not None and t_ns > self._stale_after_ns
        cfg = self.config
        R = np.asarray(R, dtype=float)
        f_cmd, R_d, Omega_d = self.cmd_thrust_n, self.cmd_R_d, self.cmd_Omega_d
        att, rotor = self._att, self._rotor
        if any_stale:
            stale = (self.mode != MODE_NONE) & ((t_ns - self.cmd_t_ns) > self._timeout_ns)
            # Failsafe setpoint: level at the current yaw, descend at a gentle rate.
            self.failsafe_landed &= stale  # a fresh command ends the failsafe
            self.failsafe_landed |= stale & np.asarray(on_ground, dtype=bool)
            psi = np.arctan2(R[:, 1, 0], R[:, 0, 0])
            tilt_cos = np.maximum(R[:, 2, 2], 0.5)
            f_fs = self.mass_kg * (GRAVITY_MPS2 + cfg.descent_gain_per_s * (-cfg.descent_rate_mps - v[:, 2]))
            f_fs = np.maximum(f_fs, 0.0) / tilt_cos
            att = att | stale
            rotor = rotor & ~stale
            f_cmd = np.where(stale, f_fs, f_cmd)
            R_d = np.where(stale[:, None, None], yaw_rotation(psi), R_d)
            Omega_d = np.where(stale[:, None], 0.0, Omega_d)
            self.failsafe_active = stale
        else:
            if self.failsafe_active is not self._no_stale:
                self.failsafe_active = self._no_stale
                self.failsafe_landed = np.zeros(self.n, dtype=bool)

        e_R, e_Omega = attitude_errors(R, R_d, Omega, Omega_d)
        # Ω × JΩ for diagonal J: ((J_z − J_y) Ω_y Ω_z, (J_x − J_z) Ω_z Ω_x, (J_y − J_x) Ω_x Ω_y)
        gyro = Omega[:, _CYC1] * Omega[:, _CYC2]
        gyro *= self._dJ
        gyro -= self.k_R * e_R
        gyro -= self.k_Omega * e_Omega
        u = self.mix(f_cmd, gyro)  # M = Ω × JΩ − k_R e_R − k_Ω e_Ω (eq. 2)

        if self._any_rotor and _any(rotor):
            u_rot = np.minimum(np.maximum(self.cmd_rotor_n, self._f_min4), self._f_max4)
            u = np.where(rotor[:, None], u_rot, u)
        stopped = None
        if any_stale:
            off = ~(att | rotor) | self.killed | self.failsafe_landed | (att & (f_cmd < cfg.idle_thrust_n))
            if _any(off):
                u[off] = 0.0
                stopped = off
        elif self._any_off_fresh:
            u[self._off_fresh] = 0.0
            stopped = self._off_fresh
        self.rotor_setpoint_n = u
        # ω_t = √(f / k_F) with the nominal coefficient; a stopped motor (u = 0) is commanded 0.
        target = np.sqrt(u * self._inv_kF4)
        self.speed_target = target
        if not self._compensate:
            self.speed_cmd = target
            return target
        # Lead on the speed command: ω_c = ω̂ + g (ω_t − ω̂), g = (1 − e^{−dt/τ_c})/(1 − e^{−dt/τ}), so that the
        # modelled speed ω̂ (and the real one, as far as the model holds) follows ω_t with τ_c instead of τ;
        # ω_c within the motor's [ω_min, ω_max] (0 for a stopped motor), and ω̂ advanced with the command sent.
        om = self.omega_model
        cmd = np.subtract(target, om)
        cmd *= self._lead
        cmd += om
        np.maximum(cmd, self._omega_min4, out=cmd)
        np.minimum(cmd, self._omega_max4, out=cmd)
        if stopped is not None:
            cmd[stopped] = 0.0
        step = np.subtract(cmd, om, out=self._lead_buf)
        step *= self._motor_a
        om += step
        self.speed_cmd = cmd
        return cmd
