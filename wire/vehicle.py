"""Vehicle parameters shared by the world (the real vehicle) and the agent (its model of itself)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["VehicleParams", "FirmwareGains", "ROTOR_MODE_GAINS", "GRAVITY_MPS2", "mixer_matrix", "FAILSAFE_DESCENT_MPS",
           "FAILSAFE_DESCENT_GAIN_PER_S"]

GRAVITY_MPS2 = 9.81


@dataclass(frozen=True)
class VehicleParams:
    """Quadrotor parameters; defaults are the AscTec Hummingbird flown in the paper.

    Rotor layout follows the paper's mixing matrix (Sect. 2): rotor 1 on body +y, rotor 2 on -x,
    rotor 3 on -y, rotor 4 on +x; rotors 1 and 3 give yaw moment -c f, rotors 2 and 4 give +c f.
    """

    mass_kg: float = 0.5
    inertia_kgm2: tuple[float, float, float] = (2.32e-3, 2.32e-3, 4.0e-3)
    arm_m: float = 0.17
    yaw_coeff_m: float = 0.0245
    thrust_max_n: float = 3.1
    motor_tau_s: float = 0.05

    @property
    def inertia(self) -> np.ndarray:
        return np.diag(np.asarray(self.inertia_kgm2, dtype=float))


def mixer_matrix(arm_m: float, yaw_coeff_m: float) -> np.ndarray:
    """[f, M1, M2, M3]^T = A [f1, f2, f3, f4]^T, the paper's mixing matrix (Sect. 2)."""
    d, c = arm_m, yaw_coeff_m
    return np.array(
        [
            [1.0, 1.0, 1.0, 1.0],
            [d, 0.0, -d, 0.0],
            [0.0, d, 0.0, -d],
            [-c, c, -c, c],
        ]
    )


@dataclass(frozen=True)
class FirmwareGains:
    """Attitude gains of eq. (2), scaled by inertia: M = J(−k_R e_R − k_Ω e_Ω) + Ω × JΩ, and the
    firmware's motor-lag compensation.

    ``k_R`` is in rad/s² per unit of e_R, ``k_Omega`` in 1/s (the absolute gains in N·m/rad and
    N·m·s/rad are J·k_R and J·k_Omega). Near R_d, e_R ≈ θ/2 (θ the rotation vector of R_dᵀR), so a
    roll/pitch axis behaves as θ̈ = −(k_R/2)θ − k_Ω θ̇ driving the rotors' lag.

    ``motor_comp_tau_s`` (τ_c): the firmware leads its rotor speed commands through a model of the
    motors' first-order lag (the datasheet's ``motor_tau_s``, 50 ms) so that the rotors follow the
    mixer's speed targets with τ_c instead (``world.firmware``; None or ≥ motor_tau_s: no lead).

    The defaults (docs/control.md §4a, measured in the lab plant): τ_c = 15 ms and roll/pitch at
    ω_n = 25 rad/s, ζ = 0.8 (k_R = 2·25², k_Ω = 2·0.8·25) — closed-loop poles −20.4 ± 34.6j, −25.9: a
    0.1 rad step reaches 90 % in 101 ms with 1 % overshoot and settles to 2 % in 118 ms (ideal plant).
    Before (ω_n = 15, ζ = 1.05, no lead: poles −8.5 and −5.8 ± 22.3j behind the 50 ms lag) it took
    192 / 435 ms, and in the lab plant reached only 81 % of the step after 0.2 s. Yaw is slower
    (ω_n = 6 rad/s, ζ = 1) to respect its small authority.
    """

    k_R: tuple[float, float, float] = (1250.0, 1250.0, 72.0)
    k_Omega: tuple[float, float, float] = (40.0, 40.0, 12.0)
    motor_comp_tau_s: float | None = 0.015

    @classmethod
    def with_overrides(cls, k_R=None, k_Omega=None, motor_comp_tau_s=None) -> FirmwareGains:
        """The defaults with any gain given in the scenario (``world.k_R``, ``world.k_Omega``,
        ``world.motor_comp_tau_s``) in place."""
        d = cls()
        return cls(k_R=tuple(k_R) if k_R is not None else d.k_R,
                   k_Omega=tuple(k_Omega) if k_Omega is not None else d.k_Omega,
                   motor_comp_tau_s=float(motor_comp_tau_s) if motor_comp_tau_s is not None else d.motor_comp_tau_s)

    @classmethod
    def of_world(cls, world) -> FirmwareGains:
        """The gains a scenario's ``[world]`` table configures (its ``k_R``, ``k_Omega``, ``motor_comp_tau_s``)."""
        return cls.with_overrides(world.k_R, world.k_Omega, world.motor_comp_tau_s)

    def rotor_tau_s(self, motor_tau_s: float) -> float:
        """The time constant the rotor speeds follow the firmware's speed targets with: the motor's own
        ``motor_tau_s``, or the faster one its motor-lag compensation gives."""
        c = self.motor_comp_tau_s
        return float(motor_tau_s) if c is None or c <= 0.0 or c >= motor_tau_s else float(c)

    def absolute(self, inertia_kgm2: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """(k_R in N·m/rad, k_Ω in N·m·s/rad) for a vehicle of diagonal inertia ``inertia_kgm2``."""
        j = np.asarray(inertia_kgm2, dtype=float)
        return j * np.asarray(self.k_R, dtype=float), j * np.asarray(self.k_Omega, dtype=float)


# The attitude loop of eq. (2) when the agent runs it (``control.mode = "rotor"``): at 100 Hz on mocap
# attitude and filtered rates 5 ms old it keeps the firmware's former gains (ω_n = 15 rad/s, ζ = 1.05),
# which that loop tolerates; the firmware's own 1 kHz gains (25 rad/s) diverge there (docs/control.md).
ROTOR_MODE_GAINS = FirmwareGains(k_R=(450.0, 450.0, 72.0), k_Omega=(31.5, 31.5, 12.0), motor_comp_tau_s=None)

# The firmware's command-timeout failsafe (world/firmware.py): level, descend at this speed (m/s, positive
# down) through a proportional v_z loop of this gain (1/s). Here because the others' separation predicts where
# a silent robot's vehicle goes (agent/separation.py) from the same figures the firmware flies.
FAILSAFE_DESCENT_MPS = 0.5
FAILSAFE_DESCENT_GAIN_PER_S = 3.0
