"""The scenario file: one TOML document → frozen dataclasses, validated on load (DESIGN.md).

Every key is documented in ``docs/scenario.md``. Unknown keys, wrong types, values out of range and
wrong shapes are refused with the key's path (``robot[2].start``) before any process starts.
``--set a.b=VALUE`` overrides take a TOML value (``--set leader.duration_s=10``,
``--set 'leader.keyframes=[[0,0,1,0],[1,0,1,0]]'``); a VALUE that is not valid TOML is taken as a
bare string (``--set fleet.clock=realtime``).
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import tomllib
import types
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from formflight.wire.config import ScenarioError, convert, one_of, positive, to_plain
from formflight.wire.formation import FormationError, Shape, confidence_matrix
from formflight.wire.formation_change import FormationChange, ShapeSchedule, default_min_separation_m
from formflight.wire.netem_config import (
    LAB_VEHICLE_LINKS,
    LINKS_BY_PRESET,
    LinkParams,
    NetemConfig,
    config_from_mapping,
    vehicle_links_from_mapping,
)
from formflight.wire.vehicle import VehicleParams

__all__ = [
    "ScenarioError",
    "Scenario",
    "FleetConfig",
    "RobotConfig",
    "LeaderConfig",
    "FormationConfig",
    "WorldConfig",
    "RotorConfig",
    "AeroConfig",
    "WindConfig",
    "InteractionConfig",
    "ImuConfig",
    "EstimatorConfig",
    "BatteryConfig",
    "SpreadConfig",
    "PLANT_PRESETS",
    "ControlConfig",
    "ScheduleConfig",
    "FailureConfig",
    "GuardConfig",
    "MAX_KEYFRAMES",
    "load_scenario",
    "parse_scenario",
    "scenario_path",
    "shipped_scenarios",
    "DEFAULT_SCENARIO",
    "apply_overrides",
    "parse_override",
    "ROLES",
]

ROLES = ("leader", "virtual-leader", "follower")
# The leader's plan has one segment per pair of keyframes, and a plan at most PLAN_MAX_SEGMENTS
# (wire/messages.py): 1 025 keyframes. Minimum snap plans them in memory linear in the count
# (agent/minsnap.py, banded solve above 64 keyframes).
MAX_KEYFRAMES = 1025


# ----------------------------------------------------------------------------------------------
# Sections. Field docs live in docs/scenario.md; ranges are checked in each ``_check``.


@dataclass(frozen=True)
class FleetConfig:
    name: str = "formflight"
    clock: str = "lockstep"
    duration_s: float | None = None  # None: derived from the schedule (see Scenario.duration_s)
    seed: int = 0
    lockstep_timeout_s: float = 2.0
    # lockstep: the world steps the physics this tick's commands cannot reach yet (the command link's least
    # delay) while the agents compute them; the flight is the same to the last bit either way.
    lockstep_overlap: bool = True
    progress: bool = True
    clock_offset_warn_ms: float = 10.0  # realtime: warn when an agent's clock is further off the world's

    def _check(self, p: str) -> None:
        one_of(f"{p}.clock", self.clock, ("lockstep", "realtime"))
        if not self.name or any(c in self.name for c in "/*?$# "):
            raise ScenarioError(f"{p}.name: {self.name!r} must be non-empty with no '/', '*', '?', '$', '#', ' '")
        if self.duration_s is not None:
            positive(f"{p}.duration_s", self.duration_s)
        positive(f"{p}.lockstep_timeout_s", self.lockstep_timeout_s)
        positive(f"{p}.clock_offset_warn_ms", self.clock_offset_warn_ms)
        if self.seed < 0:
            raise ScenarioError(f"{p}.seed: must be >= 0, got {self.seed}")


@dataclass(frozen=True)
class VehicleTable:
    """Any subset of VehicleParams' fields (for per-robot overrides)."""

    mass_kg: float | None = None
    inertia_kgm2: tuple[float, float, float] | None = None
    arm_m: float | None = None
    yaw_coeff_m: float | None = None
    thrust_max_n: float | None = None
    motor_tau_s: float | None = None

    def apply(self, base: VehicleParams) -> VehicleParams:
        upd = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if getattr(self, f.name) is not None}
        return dataclasses.replace(base, **upd)


@dataclass(frozen=True)
class RobotConfig:
    id: int
    role: str = "follower"
    start: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    vehicle: VehicleTable = field(default_factory=VehicleTable)  # overrides for world *and* agent model
    world_vehicle: VehicleTable = field(default_factory=VehicleTable)  # world only: model mismatch
    initial_error: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # offset of the goto target

    def _check(self, p: str) -> None:
        if self.id < 1:
            raise ScenarioError(f"{p}.id: robot ids start at 1, got {self.id}")
        one_of(f"{p}.role", self.role, ROLES)

    @property
    def has_vehicle(self) -> bool:
        return self.role != "virtual-leader"


@dataclass(frozen=True)
class LeaderConfig:
    keyframes: tuple[tuple[float, float, float, float], ...] = ()
    duration_s: float = 16.0
    start_s: float = 5.0  # fleet time at which the leader's trajectory begins (after takeoff, goto)
    free_end_derivatives: bool = False
    max_speed_mps: float | None = None
    max_accel_mps2: float | None = None
    rebroadcast_hz: float = 10.0
    radio_kbps: float | None = None  # the radio's rate (57.6: the paper's XBee) the re-sends keep to; None: off

    def _check(self, p: str) -> None:
        if len(self.keyframes) < 2:
            raise ScenarioError(f"{p}.keyframes: needs at least 2 keyframes [x, y, z, yaw], got {len(self.keyframes)}")
        if len(self.keyframes) > MAX_KEYFRAMES:
            raise ScenarioError(f"{p}.keyframes: {len(self.keyframes)} keyframes, at most {MAX_KEYFRAMES} (a plan "
                                f"carries at most {MAX_KEYFRAMES - 1} segments)")
        positive(f"{p}.duration_s", self.duration_s)
        if self.start_s < 0:
            raise ScenarioError(f"{p}.start_s: must be >= 0 s, got {self.start_s}")
        for k in ("max_speed_mps", "max_accel_mps2"):
            if getattr(self, k) is not None:
                positive(f"{p}.{k}", getattr(self, k))
        positive(f"{p}.rebroadcast_hz", self.rebroadcast_hz)
        if self.radio_kbps is not None:
            positive(f"{p}.radio_kbps", self.radio_kbps)
        if (self.max_speed_mps is not None or self.max_accel_mps2 is not None) and len(self.keyframes) > 65:
            raise ScenarioError(f"{p}.max_speed_mps / max_accel_mps2: bounds need at most 65 keyframes (dense "
                                f"KKT), got {len(self.keyframes)}")
        for i, kf in enumerate(self.keyframes):
            if kf[2] < 0.1:
                raise ScenarioError(f"{p}.keyframes[{i}]: z = {kf[2]} m is below 0.1 m (the ground is z = 0)")


@dataclass(frozen=True)
class FormationConfig:
    shape: Mapping[str, tuple[float, float, float, float]] = field(default_factory=dict)
    pairs: Mapping[str, tuple[float, float, float, float]] = field(default_factory=dict)
    confidence: Any = "equal"  # "equal" or an N×N matrix in robot-id order
    graph: Mapping[str, tuple[int, ...]] = field(default_factory=dict)  # who hears whom; all-to-all if empty
    horizon_s: float = 1.5
    replan_hz: float = 20.0
    failure_timeout_s: float = 1.0
    kappa: tuple[float, ...] = ()  # empty: the planner's defaults
    degree: int = 11  # of every segment of a follower's horizon plan (docs/control.md: 310 B at 20 Hz)
    knots_s: tuple[float, ...] = ()  # interior knots of the horizon plan (s from t_c); empty: one segment
    continuity: int = 3  # derivatives 0..continuity continuous at those knots
    listen: str = "auto"  # "auto": rx/<me>/plan/* when [netem] exists, else plan/*; or "netem" / "direct"
    min_separation_m: float | None = None  # None: 2 (arm + rotor radius) + 5 cm of the vehicle
    change: tuple[FormationChange, ...] = ()  # the shape schedule (wire/formation_change.py)
    # Separation in the horizon QP (docs/formation.md): plans keep min_separation_m + separation_margin_m
    # from the neighbours' plans; a neighbour unheard for longer than silent_after_s is kept clear of where
    # its failsafe would fly its vehicle (a column to the ground: coasting at silent_coast_tau_s, descending
    # at silent_descent_mps) with a radius growing at silent_growth_mps up to silent_radius_max_m.
    separation: bool = True
    separation_margin_m: float = 0.05
    silent_after_s: float = 0.25
    silent_growth_mps: float = 0.25
    silent_radius_max_m: float = 0.25
    silent_coast_tau_s: float = 1.5
    silent_descent_mps: float | None = None  # None: the firmware failsafe's as flown (0.34 m/s; docs/formation.md)
    # The robots whose plans a follower keeps clear of: those whose slot comes within this of its own at
    # some time of the schedule, besides the ones it hears (traffic flat in N; docs/formation.md).
    separation_range_m: float = 1.5

    def _check(self, p: str) -> None:
        positive(f"{p}.horizon_s", self.horizon_s)
        if self.min_separation_m is not None:
            positive(f"{p}.min_separation_m", self.min_separation_m)
        positive(f"{p}.separation_range_m", self.separation_range_m)
        for k in ("separation_margin_m", "silent_after_s", "silent_growth_mps", "silent_radius_max_m"):
            if not getattr(self, k) >= 0:
                raise ScenarioError(f"{p}.{k}: must be >= 0, got {getattr(self, k)}")
        positive(f"{p}.silent_coast_tau_s", self.silent_coast_tau_s)
        if self.silent_descent_mps is not None:
            positive(f"{p}.silent_descent_mps", self.silent_descent_mps)
        positive(f"{p}.replan_hz", self.replan_hz)
        positive(f"{p}.failure_timeout_s", self.failure_timeout_s)
        one_of(f"{p}.listen", self.listen, ("auto", "netem", "direct"))
        if any(k < 0 for k in self.kappa):
            raise ScenarioError(f"{p}.kappa: weights must be >= 0, got {list(self.kappa)}")
        if self.degree < 5 or self.degree > 13:
            raise ScenarioError(f"{p}.degree: must be in 5..13, got {self.degree}")
        k = list(self.knots_s)
        if k and (k[0] <= 0.0 or k[-1] >= self.horizon_s or any(b <= a for a, b in zip(k, k[1:], strict=False))):
            raise ScenarioError(f"{p}.knots_s: must ascend strictly inside (0, horizon_s = {self.horizon_s}), "
                                f"got {k}")
        if not 0 <= self.continuity < self.degree:
            raise ScenarioError(f"{p}.continuity: must be in 0..degree-1 = {self.degree - 1}, got {self.continuity}")
        if not (isinstance(self.confidence, str) and self.confidence == "equal") and not isinstance(
            self.confidence, list | tuple
        ):
            raise ScenarioError(f"{p}.confidence: must be \"equal\" or an N×N matrix, got {self.confidence!r}")


# [world.*] plant tables. A value left out (None) takes the preset's default (world.presets.PRESETS);
# the tables are resolved into complete ones by world.presets.resolve_world before the plant is built.
# Units and sources of every key: docs/plant.md.

PLANT_PRESETS = ("ideal", "lab")


def _nonneg(path: str, v: float | None) -> None:
    if v is not None and not v >= 0:
        raise ScenarioError(f"{path}: must be >= 0, got {v}")


def _check_fields(obj: Any, p: str, nonneg: Sequence[str] = (), pos: Sequence[str] = (),
                  fraction: Sequence[str] = ()) -> None:
    for k in nonneg:
        v = getattr(obj, k)
        for i, x in enumerate(v if isinstance(v, tuple) else (v,)):
            _nonneg(f"{p}.{k}" + (f"[{i}]" if isinstance(v, tuple) else ""), x)
    for k in pos:
        if getattr(obj, k) is not None:
            positive(f"{p}.{k}", getattr(obj, k))
    for k in fraction:
        v = getattr(obj, k)
        if v is not None and not 0.0 <= v <= 1.0:
            raise ScenarioError(f"{p}.{k}: must be in [0, 1], got {v}")


@dataclass(frozen=True)
class RotorConfig:
    """``[world.rotor]``: rotor speed as the motor state (thrust k_F ω², yaw moment k_M ω²)."""

    k_F: float | None = None  # N/(rad/s)²; k_M = k_F · vehicle.yaw_coeff_m, ω_max = √(thrust_max_n / k_F)
    omega_min_radps: float | None = None  # idle speed of a running motor

    def _check(self, p: str) -> None:
        _check_fields(self, p, nonneg=("omega_min_radps",), pos=("k_F",))


@dataclass(frozen=True)
class AeroConfig:
    """``[world.aero]``: forces from the airspeed (RotorPy's rotor drag, inflow, lift, parasitic drag)."""

    k_d: float | None = None  # rotor drag (H-force), N per (rad/s · m/s)
    k_z: float | None = None  # induced inflow, N per (rad/s · m/s)
    k_h: float | None = None  # translational lift, N per (m/s)²
    k_flap: float | None = None  # flapping moment, N·m per (rad/s · m/s)
    c_D: tuple[float, float, float] | None = None  # parasitic drag, N per (m/s)², body x, y, z
    air_density_kgm3: float | None = None
    rotor_radius_m: float | None = None

    def _check(self, p: str) -> None:
        _check_fields(self, p, nonneg=("k_d", "k_z", "k_h", "k_flap") + (("c_D",) if self.c_D else ()),
                      pos=("air_density_kgm3", "rotor_radius_m"))


@dataclass(frozen=True)
class WindConfig:
    """``[world.wind]``: mean wind and spatially coherent Dryden gusts."""

    mean_mps: tuple[float, float, float] | None = None
    gust_std_mps: float | None = None  # σ of each horizontal gust component
    gust_vertical_ratio: float | None = None  # σ_w / σ_u
    gust_length_m: float | None = None  # L: spatial correlation exp(−r/L)
    gust_time_s: float | None = None  # T: correlation exp(−τ/T) at a fixed point; None: L / gust_std_mps
    modes: int | None = None  # random Fourier modes per component

    def _check(self, p: str) -> None:
        _check_fields(self, p, nonneg=("gust_std_mps", "gust_vertical_ratio"),
                      pos=("gust_length_m", "gust_time_s"))
        if self.modes is not None and not 1 <= self.modes <= 4096:
            raise ScenarioError(f"{p}.modes: must be in 1..4096, got {self.modes}")


@dataclass(frozen=True)
class InteractionConfig:
    """``[world.interaction]``: the downwash jet below each vehicle and ground effect."""

    downwash: bool | None = None
    downwash_spread: float | None = None  # S = d(half-width)/d(distance) of the round jet
    ground_effect: bool | None = None

    def _check(self, p: str) -> None:
        _check_fields(self, p, pos=("downwash_spread",))


@dataclass(frozen=True)
class ImuConfig:
    """``[world.imu]``: gyro, accelerometer and barometer errors (noise densities are per √Hz)."""

    gyro_noise: float | None = None  # rad/s/√Hz
    gyro_bias: float | None = None  # rad/s, σ of the residual bias per axis at power-up
    gyro_bias_walk: float | None = None  # rad/s/√s
    accel_noise: float | None = None  # m/s²/√Hz
    accel_bias: float | None = None  # m/s², σ per axis
    accel_bias_walk: float | None = None  # m/s²/√s
    baro_noise_m: float | None = None  # σ per sample

    def _check(self, p: str) -> None:
        _check_fields(self, p, nonneg=tuple(f.name for f in dataclasses.fields(self)))


@dataclass(frozen=True)
class EstimatorConfig:
    """``[world.estimator]``: what the firmware flies on: ``"truth"`` or the onboard ``"mahony"`` filter."""

    kind: str | None = None
    k_acc: float | None = None  # rad/s per rad of accelerometer direction error
    k_bias: float | None = None  # 1/s, gyro-bias gain on the weighted correction (k_I = k_bias·k_acc)
    accel_gate: float | None = None  # 0: off; else the correction fades out as | |a|/g − 1 | → gate
    bias_max: float | None = None  # rad/s, clamp of the bias estimate
    k_z: float | None = None  # 1/s, vertical channel: baro correction of the height
    k_vz: float | None = None  # 1/s², vertical channel: baro correction of the vertical speed

    def _check(self, p: str) -> None:
        if self.kind is not None:
            one_of(f"{p}.kind", self.kind, ("truth", "mahony"))
        _check_fields(self, p, nonneg=("k_acc", "k_bias", "accel_gate", "bias_max", "k_z", "k_vz"))


@dataclass(frozen=True)
class BatteryConfig:
    """``[world.battery]``: a LiPo pack whose voltage sag lowers the speed (and thrust) a command gives."""

    enabled: bool | None = None
    cells: int | None = None
    capacity_ah: float | None = None
    soc0: float | None = None  # state of charge at fleet time 0
    r_int_ohm: float | None = None  # pack internal resistance
    efficiency: float | None = None  # shaft power / electrical power of motors and controllers
    avionics_w: float | None = None  # constant draw of the rest of the vehicle

    def _check(self, p: str) -> None:
        _check_fields(self, p, nonneg=("r_int_ohm", "avionics_w"), pos=("capacity_ah",),
                      fraction=("soc0",))
        if self.cells is not None and not 1 <= self.cells <= 12:
            raise ScenarioError(f"{p}.cells: must be in 1..12, got {self.cells}")
        if self.efficiency is not None and not 0.0 < self.efficiency <= 1.0:
            raise ScenarioError(f"{p}.efficiency: must be in (0, 1], got {self.efficiency}")
        if self.soc0 is not None and self.soc0 < 0.05:
            raise ScenarioError(f"{p}.soc0: a pack below 5 % cannot fly, got {self.soc0}")


@dataclass(frozen=True)
class SpreadConfig:
    """``[world.spread]``: unit-to-unit spread, relative σ of a Gaussian clipped at ±3σ (0.02 = 2 %)."""

    mass: float | None = None
    inertia: float | None = None  # per axis
    k_F: float | None = None  # per rotor
    k_M: float | None = None  # per rotor
    motor_tau: float | None = None  # per rotor

    def _check(self, p: str) -> None:
        for k in ("mass", "inertia", "k_F", "k_M", "motor_tau"):
            v = getattr(self, k)
            if v is not None and not 0.0 <= v <= 0.3:
                raise ScenarioError(f"{p}.{k}: a relative σ in [0, 0.3] is expected, got {v}")


@dataclass(frozen=True)
class WorldConfig:
    preset: str = "lab"  # "lab": the paper's lab (docs/plant.md); "ideal": every plant effect off (debugging)
    mocap_hz: float = 100.0
    mocap_noise_m: float = 2e-4
    mocap_att_noise_rad: float = 1e-3
    mocap_latency_ms: float = 5.0
    mocap_vel_cutoff_hz: float = 15.0
    cmd_timeout_s: float = 0.25
    k_R: tuple[float, float, float] | None = None  # firmware attitude gains (N·m/rad); None: defaults
    k_Omega: tuple[float, float, float] | None = None
    motor_comp_tau_s: float | None = None  # firmware motor-lag compensation: rotor response (s); None: default
    collisions: bool = True
    vehicle_links: bool | None = None  # the preset's command/state links when [netem.vehicle] is absent
    rotor: RotorConfig = field(default_factory=RotorConfig)
    aero: AeroConfig = field(default_factory=AeroConfig)
    wind: WindConfig = field(default_factory=WindConfig)
    interaction: InteractionConfig = field(default_factory=InteractionConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    battery: BatteryConfig = field(default_factory=BatteryConfig)
    spread: SpreadConfig = field(default_factory=SpreadConfig)

    def _check(self, p: str) -> None:
        one_of(f"{p}.preset", self.preset, PLANT_PRESETS)
        positive(f"{p}.mocap_hz", self.mocap_hz)
        if 1000.0 % self.mocap_hz != 0 and abs(1000.0 / self.mocap_hz - round(1000.0 / self.mocap_hz)) > 1e-9:
            raise ScenarioError(f"{p}.mocap_hz: must divide the 1 kHz physics rate, got {self.mocap_hz}")
        for k in ("mocap_noise_m", "mocap_att_noise_rad", "mocap_latency_ms"):
            if getattr(self, k) < 0:
                raise ScenarioError(f"{p}.{k}: must be >= 0, got {getattr(self, k)}")
        if self.mocap_latency_ms > 500:
            raise ScenarioError(f"{p}.mocap_latency_ms: {self.mocap_latency_ms} ms is beyond the 500 ms buffer")
        positive(f"{p}.mocap_vel_cutoff_hz", self.mocap_vel_cutoff_hz)
        positive(f"{p}.cmd_timeout_s", self.cmd_timeout_s)
        if self.motor_comp_tau_s is not None and not 0.0 <= self.motor_comp_tau_s <= 1.0:
            raise ScenarioError(f"{p}.motor_comp_tau_s: must be in [0, 1] s (0: no compensation), "
                                f"got {self.motor_comp_tau_s}")


@dataclass(frozen=True)
class ControlConfig:
    rate_hz: float = 100.0
    mode: str = "attitude"  # "attitude": firmware runs the attitude loop; "rotor": the agent does (slower)
    omega_n_rad_s: float = 5.0  # position loop: ë + 2ζω_n ė + ω_n² e = 0 (docs/control.md)
    zeta: float = 0.9
    k_r: tuple[float, float, float] | None = None  # position gains (N/m); None: from omega_n_rad_s, zeta
    k_v: tuple[float, float, float] | None = None  # velocity gains (N·s/m)
    rate_feedback: float = 0.7  # β: share of the feedback's derivative fed forward as Ω_d
    # Latency compensation and disturbance observer (agent/predictor.py, docs/control.md).
    predict: bool = True  # predict the state to when the command acts; false: the paper's eq. (2) as is
    cmd_delay_ms: float | None = None  # command path delay the agent assumes; None: from [netem.vehicle].cmd
    state_latency_ms: float | None = None  # age of a sample at measured_ns; None: world.mocap_latency_ms
    observer_poles_rad_s: tuple[float, float, float] = (30.0, 30.0, 4.0)  # (p, v, d) error poles, 1/s
    disturbance_max_mps2: float = 3.0  # anti-windup clamp of the disturbance estimate, per axis
    drag_rate: float = 0.3  # share of the integral's velocity-correlated correction learnt as drag D v
    lead: bool = True  # send the plan's force ahead of the inner loop's lag (motors, attitude loop)
    max_tilt_rad: float = 0.8  # thrust-direction-first saturation: largest tilt asked for

    def _check(self, p: str) -> None:
        positive(f"{p}.rate_hz", self.rate_hz)
        one_of(f"{p}.mode", self.mode, ("attitude", "rotor"))
        if self.rate_hz > 1000.0 or abs(1000.0 / self.rate_hz - round(1000.0 / self.rate_hz)) > 1e-9:
            raise ScenarioError(f"{p}.rate_hz: must divide the 1 kHz physics rate (1000/rate_hz a whole number "
                                f"of 1 ms steps), got {self.rate_hz}")
        for k in ("omega_n_rad_s", "zeta"):
            if not getattr(self, k) > 0:
                raise ScenarioError(f"{p}.{k}: must be > 0, got {getattr(self, k)}")
        if not 0.0 <= self.rate_feedback <= 1.0:
            raise ScenarioError(f"{p}.rate_feedback: must be in [0, 1], got {self.rate_feedback}")
        for k in ("k_r", "k_v"):
            if getattr(self, k) is not None and min(getattr(self, k)) < 0:
                raise ScenarioError(f"{p}.{k}: gains must be >= 0, got {list(getattr(self, k))}")
        for k in ("cmd_delay_ms", "state_latency_ms"):
            v = getattr(self, k)
            if v is not None and not 0.0 <= v <= 250.0:
                raise ScenarioError(f"{p}.{k}: must be in [0, 250] ms, got {v}")
        if min(self.observer_poles_rad_s) <= 0:
            raise ScenarioError(f"{p}.observer_poles_rad_s: every pole must be > 0 (1/s), "
                                f"got {list(self.observer_poles_rad_s)}")
        if not 0.0 <= self.drag_rate <= 2.0:
            raise ScenarioError(f"{p}.drag_rate: must be in [0, 2], got {self.drag_rate}")
        if self.disturbance_max_mps2 < 0:
            raise ScenarioError(f"{p}.disturbance_max_mps2: must be >= 0, got {self.disturbance_max_mps2}")
        if not 0.0 < self.max_tilt_rad < 0.5 * np.pi:
            raise ScenarioError(f"{p}.max_tilt_rad: must be in (0, π/2), got {self.max_tilt_rad}")


@dataclass(frozen=True)
class ScheduleConfig:
    takeoff_at_s: float = 0.5
    takeoff_s: float = 2.0
    goto_s: float = 2.0
    hover_s: float = 1.0
    land_s: float = 4.5

    def _check(self, p: str) -> None:
        if self.takeoff_at_s < 0:
            raise ScenarioError(f"{p}.takeoff_at_s: must be >= 0, got {self.takeoff_at_s}")
        for k in ("takeoff_s", "goto_s", "hover_s", "land_s"):
            positive(f"{p}.{k}", getattr(self, k))


@dataclass(frozen=True)
class FailureConfig:
    robot: int
    t_s: float
    kind: str = "silent"  # "silent": stops transmitting and parks; "crash": the process is killed
    park: tuple[float, float, float] | None = None  # where a silent robot flies; None: 2 m aside, same z

    def _check(self, p: str) -> None:
        one_of(f"{p}.kind", self.kind, ("silent", "crash"))
        if self.t_s < 0:
            raise ScenarioError(f"{p}.t_s: must be >= 0, got {self.t_s}")


@dataclass(frozen=True)
class GuardConfig:
    """What a receiver believes (docs/security.md): the stated windows, envelope and distances."""

    stamp_tolerance_ms: float = 100.0  # a stamp may be this far ahead of the receiver's fleet time
    plan_max_lead_s: float = 0.5  # a plan starts at most this far after the receiver's now
    max_speed_mps: float = 10.0  # the plausibility envelope of any plan (sampled over its span)
    max_accel_mps2: float = 40.0
    max_jerk_mps3: float = 2000.0
    plan_jump_m: float = 0.3  # a new plan's position at the switch vs the sender's previous plan ...
    plan_drift_mps: float = 3.0  # ... plus this per second since that plan was sent
    distrust_after: int = 3  # consecutive implausible plans from a neighbour: weight 0 until one is taken
    cmd_window_ms: float = 250.0  # realtime: a command answers a state at most this old (the command timeout)
    max_rtf: float = 50.0  # lockstep: fleet time never runs faster than this against wall time
    clock_tolerance_s: float = 1.0  # realtime: the world's clock vs this host's synchronised wall clock

    def _check(self, p: str) -> None:
        for k in ("stamp_tolerance_ms", "plan_max_lead_s", "max_speed_mps", "max_accel_mps2", "max_jerk_mps3",
                  "plan_jump_m", "cmd_window_ms", "max_rtf", "clock_tolerance_s"):
            positive(f"{p}.{k}", getattr(self, k))
        if self.plan_drift_mps < 0:
            raise ScenarioError(f"{p}.plan_drift_mps: must be >= 0, got {self.plan_drift_mps}")
        if self.distrust_after < 1:
            raise ScenarioError(f"{p}.distrust_after: must be >= 1, got {self.distrust_after}")


@dataclass(frozen=True)
class Scenario:
    fleet: FleetConfig = field(default_factory=FleetConfig)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    robot: tuple[RobotConfig, ...] = ()
    leader: LeaderConfig = field(default_factory=LeaderConfig)
    formation: FormationConfig | None = None
    netem: Mapping[str, Any] | None = None  # the [netem] table; typed as netem_config
    world: WorldConfig = field(default_factory=WorldConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    failure: tuple[FailureConfig, ...] = ()
    guard: GuardConfig = field(default_factory=GuardConfig)
    source: str = ""  # where it was loaded from (not a TOML key)

    @property
    def netem_config(self) -> NetemConfig:
        """The ``[netem]`` table as the link model's typed configuration (ideal links when absent).

        Without ``[netem].neighbours`` netem forwards along the formation's graph: robot j's plans go to
        the robots that hear j at some time of the schedule (:meth:`listening`) — all-to-all stays
        ``None``, as before."""
        cfg = config_from_mapping(self.netem or {}, self.robot_ids)
        if cfg.neighbours is None and "neighbours" not in (self.netem or {}):
            dests = self.plan_destinations()
            if any(len(v) < len(self.robot) - 1 for v in dests.values()):
                cfg = dataclasses.replace(cfg, neighbours=dests)
        return cfg

    def listening(self, schedule: ShapeSchedule | None = None) -> dict[int, tuple[int, ...]]:
        """``{i: robots whose plans i takes}``: every robot i has a weight on at some time of the formation's
        schedule (``ShapeSchedule.hears``) and, with separation on, every robot whose slot comes within
        ``formation.separation_range_m`` of i's (``ShapeSchedule.near``); a leader with a vehicle takes only
        the latter (it keeps clear of a dead robot only, docs/formation.md), a virtual one none. What a robot
        subscribes to (plans, done markers) and what its lockstep inputs wait for: traffic that follows the
        graph (issue 11). ``schedule``: another schedule than the scenario's (a run-time change's)."""
        return _listening(self, schedule)

    def plan_destinations(self) -> dict[int, tuple[int, ...]]:
        """``{j: robots that take j's plans}`` (the transpose of :meth:`listening`): netem's edges."""
        out: dict[int, list[int]] = {j: [] for j in self.robot_ids}
        for i, js in self.listening().items():
            for j in js:
                out[j].append(i)
        return {j: tuple(sorted(v)) for j, v in out.items()}

    @property
    def vehicle_links(self) -> dict[str, LinkParams]:
        """The vehicle links the world emulates (``cmd``, ``state``): ``[netem.vehicle]`` when given, else the
        lab's radio and state path (``LAB_VEHICLE_LINKS``) when ``world.vehicle_links`` is on — by default in "lab"."""
        if self.netem and "vehicle" in self.netem:
            return dict(self.netem_config.vehicle)
        on = self.world.vehicle_links if self.world.vehicle_links is not None else LINKS_BY_PRESET[self.world.preset]
        return vehicle_links_from_mapping({"vehicle": LAB_VEHICLE_LINKS}) if on else {}

    @property
    def min_separation_m(self) -> float:
        """``formation.min_separation_m``, or two vehicles' discs side by side plus a margin."""
        f = self.formation
        if f is not None and f.min_separation_m is not None:
            return f.min_separation_m
        return default_min_separation_m(max(self.model_params(r.id).arm_m for r in self.robot))

    def shape_schedule(self) -> ShapeSchedule:
        """The formation in force at any time: shape vectors, their derivatives, confidence rows."""
        f = self.formation
        assert f is not None
        shape = Shape.from_leader(self.leader_id, {int(k): np.asarray(v) for k, v in f.shape.items()})
        graph = {int(k): tuple(v) for k, v in f.graph.items()} or None
        return ShapeSchedule.build(self.robot_ids, self.leader_id, shape, f.confidence, graph, f.change,
                                   self.min_separation_m)

    @property
    def robot_ids(self) -> list[int]:
        return [r.id for r in self.robot]

    @property
    def leader_id(self) -> int:
        return next(r.id for r in self.robot if r.role != "follower")

    @property
    def vehicle_robots(self) -> list[RobotConfig]:
        """Robots with a body in the world (a virtual leader has none)."""
        return [r for r in self.robot if r.has_vehicle]

    def robot_by_id(self, i: int) -> RobotConfig:
        for r in self.robot:
            if r.id == i:
                return r
        raise KeyError(i)

    def model_params(self, i: int) -> VehicleParams:
        """The agent's model of robot i."""
        return self.robot_by_id(i).vehicle.apply(self.vehicle)

    def world_params(self, i: int) -> VehicleParams:
        """The physical robot i in the world (may differ from the agent's model)."""
        r = self.robot_by_id(i)
        return r.world_vehicle.apply(r.vehicle.apply(self.vehicle))

    @property
    def track_end_s(self) -> float:
        return self.leader.start_s + self.leader.duration_s

    @property
    def duration_s(self) -> float:
        """Fleet time the run lasts: given, or the track's end plus hover, landing and 0.5 s."""
        if self.fleet.duration_s is not None:
            return self.fleet.duration_s
        return self.track_end_s + self.schedule.hover_s + self.schedule.land_s + 0.5

    @property
    def duration_ns(self) -> int:
        return int(round(self.duration_s * 1e9))

    @property
    def tick_ns(self) -> int:
        """The control tick (ns): 1 / control.rate_hz, the lockstep's step of fleet time."""
        return int(round(1e9 / self.control.rate_hz))

    @property
    def plan_slot_ns(self) -> int:
        """The radio's slot (ns): plans go on the radio only at the ticks of this grid of fleet time, and in
        lockstep each slot is closed by the robot's done marker ``done/<i>`` (docs/wire.md). A follower's
        replan period (1 / formation.replan_hz); without a [formation], the leader's rebroadcast period."""
        hz = self.formation.replan_hz if self.formation is not None else self.leader.rebroadcast_hz
        return int(round(1e9 / hz))

    def shape_vector(self, i: int) -> np.ndarray:
        """s_1i, from the leader to robot i (zeros for the leader)."""
        if i == self.leader_id or self.formation is None:
            return np.zeros(4)
        return np.asarray(self.formation.shape[str(i)], dtype=float)

    def to_dict(self) -> dict[str, Any]:
        """A JSON/TOML-ready dict of the resolved scenario (for the run folder)."""
        d = to_plain(self)
        d.pop("source", None)
        return d


# ----------------------------------------------------------------------------------------------
# Whole-scenario checks.

_SECTIONS = {"fleet", "vehicle", "robot", "leader", "formation", "netem", "world", "control", "schedule", "failure",
             "guard"}


def _check_vehicle(path: str, v: VehicleParams) -> None:
    for k in ("mass_kg", "arm_m", "yaw_coeff_m", "thrust_max_n", "motor_tau_s"):
        positive(f"{path}.{k}", getattr(v, k))
    if any(j <= 0 for j in v.inertia_kgm2):
        raise ScenarioError(f"{path}.inertia_kgm2: every entry must be > 0, got {list(v.inertia_kgm2)}")
    if 4 * v.thrust_max_n <= v.mass_kg * 9.81 * 1.1:
        raise ScenarioError(
            f"{path}.thrust_max_n: 4 × {v.thrust_max_n} N cannot lift {v.mass_kg} kg with a 10 % margin")


def _check_scenario(s: Scenario) -> None:
    _check_vehicle("vehicle", s.vehicle)
    if not s.robot:
        raise ScenarioError("robot: at least one [[robot]] is required")
    ids = [r.id for r in s.robot]
    for i, r in enumerate(s.robot):
        if ids.count(r.id) > 1:
            raise ScenarioError(f"robot[{i}].id: robot id {r.id} appears more than once")
        _check_vehicle(f"robot[{i}].vehicle", s.model_params(r.id))
        _check_vehicle(f"robot[{i}].world_vehicle", s.world_params(r.id))
        if not r.has_vehicle and (r.vehicle != VehicleTable() or r.world_vehicle != VehicleTable()):
            raise ScenarioError(f"robot[{i}]: a virtual-leader has no vehicle to configure")
    leaders = [i for i, r in enumerate(s.robot) if r.role != "follower"]
    if len(leaders) != 1:
        raise ScenarioError(f"robot: exactly one leader or virtual-leader is required, found {len(leaders)}")
    followers = [r for r in s.robot if r.role == "follower"]
    if followers and s.formation is None:
        raise ScenarioError(f"formation: robots {[r.id for r in followers]} are followers but [formation] is missing")
    if s.formation is not None:
        for k in s.formation.shape:
            if not k.isdigit() or int(k) not in ids:
                raise ScenarioError(f"formation.shape.{k}: no robot with id {k}")
        try:
            vectors = {int(k): np.asarray(v) for k, v in s.formation.shape.items()}
            pairs = {}
            for k, v in s.formation.pairs.items():
                a, _, b = k.partition("-")
                if not (a.isdigit() and b.isdigit()):
                    raise ScenarioError(f"formation.pairs.{k}: pair keys are \"i-j\", e.g. \"2-3\"")
                pairs[(int(a), int(b))] = np.asarray(v)
            shape = Shape.from_leader(s.leader_id, vectors, pairs)
            missing = [r.id for r in followers if r.id not in shape.ids]
            if missing:
                raise ScenarioError(f"formation.shape: followers {missing} have no shape vector from the leader")
            graph = {int(k): tuple(v) for k, v in s.formation.graph.items()} or None
            for k, v in (graph or {}).items():
                if k not in ids or any(j not in ids for j in v):
                    raise ScenarioError(f"formation.graph.{k}: names a robot that does not exist ({list(v)})")
            confidence_matrix(ids, s.leader_id, s.formation.confidence, graph)
            ShapeSchedule.build(ids, s.leader_id, shape, s.formation.confidence, graph, s.formation.change,
                                s.min_separation_m)
        except FormationError as e:
            raise ScenarioError(str(e) if str(e).startswith("formation") else f"formation: {e}") from None
    if s.netem is not None:
        config_from_mapping(s.netem, ids)
    for i, f in enumerate(s.failure):
        if f.robot not in ids:
            raise ScenarioError(f"failure[{i}].robot: no robot with id {f.robot}")
        if f.robot == s.leader_id and f.kind == "silent":
            pass  # allowed: the followers see the leader go silent
    sch = s.schedule
    ready_s = sch.takeoff_at_s + sch.takeoff_s + sch.goto_s
    if s.leader.start_s < ready_s - 1e-9:
        raise ScenarioError(
            f"leader.start_s: {s.leader.start_s} s is before the fleet is at its start points "
            f"(schedule.takeoff_at_s + takeoff_s + goto_s = {ready_s} s)")
    if s.duration_s <= s.leader.start_s:
        raise ScenarioError(f"fleet.duration_s: {s.duration_s} s ends before the leader starts ({s.leader.start_s} s)")
    period_s = 1.0 / s.control.rate_hz
    if period_s >= s.world.cmd_timeout_s:
        raise ScenarioError(f"control.rate_hz: a command every {period_s:g} s never beats the firmware's command "
                            f"timeout (world.cmd_timeout_s = {s.world.cmd_timeout_s} s)")
    if period_s > s.duration_s:
        raise ScenarioError(f"control.rate_hz: a period of {period_s:g} s gives no tick in a {s.duration_s} s run")
    slot_key = "formation.replan_hz" if s.formation is not None else "leader.rebroadcast_hz"
    if s.plan_slot_ns % s.tick_ns:  # (else two neighbours' slots fall on different ticks and wait for each other)
        raise ScenarioError(f"{slot_key}: plans go out on a grid of whole control ticks; 1 / {slot_key} = "
                            f"{s.plan_slot_ns * 1e-9:g} s is not a multiple of 1 / control.rate_hz = {period_s:g} s")


def parse_scenario(data: Mapping[str, Any], source: str = "") -> Scenario:
    """Build and validate a Scenario from a parsed TOML mapping."""
    for k in data:
        if k not in _SECTIONS:
            raise ScenarioError(f"{k}: unknown section (known: {', '.join(sorted(_SECTIONS))})")
    d = dict(data)
    if "robot" in d and not isinstance(d["robot"], list):
        raise ScenarioError("robot: must be an array of tables ([[robot]])")
    if "failure" in d and not isinstance(d["failure"], list):
        raise ScenarioError("failure: must be an array of tables ([[failure]])")
    kwargs: dict[str, Any] = {}
    if "fleet" in d:
        kwargs["fleet"] = convert("fleet", FleetConfig, d["fleet"])
    if "vehicle" in d:
        kwargs["vehicle"] = convert("vehicle", VehicleParams, d["vehicle"])
    if "robot" in d:
        kwargs["robot"] = tuple(convert(f"robot[{i}]", RobotConfig, r) for i, r in enumerate(d["robot"]))
    if "failure" in d:
        kwargs["failure"] = tuple(convert(f"failure[{i}]", FailureConfig, r) for i, r in enumerate(d["failure"]))
    for k, cls in (("leader", LeaderConfig), ("formation", FormationConfig), ("world", WorldConfig),
                   ("control", ControlConfig), ("schedule", ScheduleConfig), ("guard", GuardConfig)):
        if k in d:
            kwargs[k] = convert(k, cls, d[k])
    if "leader" not in d:
        raise ScenarioError("leader: the [leader] table (keyframes, duration_s) is required")
    if "netem" in d:
        if not isinstance(d["netem"], Mapping):
            raise ScenarioError("netem: must be a table")
        kwargs["netem"] = types.MappingProxyType(dict(d["netem"]))
    s = Scenario(**kwargs, source=source)
    _check_scenario(s)
    return s


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b.c=VALUE`` → (["a","b","c"], value); VALUE is TOML, or a bare string if it does not parse."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError(f"--set {text!r}: expected KEY=VALUE, e.g. leader.duration_s=10")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    parts = key.split(".")
    if any(not p for p in parts):
        raise ScenarioError(f"--set {text!r}: empty part in key {key!r}")
    return parts, value


def apply_overrides(data: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Apply ``--set`` overrides to a parsed TOML dict (in place, and returned).

    ``robot[2].start=[0,1,1,0]`` or ``robot.2.start`` index arrays of tables (0-based).
    """
    for text in overrides:
        parts, value = parse_override(text)
        node: Any = data
        path = ""
        for n, part in enumerate(parts):
            name, idx = part, None
            if "[" in part and part.endswith("]"):
                name, _, rest = part.partition("[")
                idx = rest[:-1]
            last = n == len(parts) - 1
            path = f"{path}.{name}" if path else name
            if isinstance(node, list):
                if not name.isdigit() or int(name) >= len(node):
                    raise ScenarioError(f"--set {text!r}: {path} is not an index of an array of {len(node)}")
                node = node[int(name)]
                continue
            if idx is not None:
                arr = node.get(name)
                if not isinstance(arr, list) or not idx.isdigit() or int(idx) >= len(arr):
                    raise ScenarioError(f"--set {text!r}: {path}[{idx}] does not exist")
                path = f"{path}[{idx}]"
                if last:
                    arr[int(idx)] = value
                else:
                    node = arr[int(idx)]
                continue
            if last:
                node[name] = value
            else:
                nxt = node.get(name)
                if nxt is None:
                    nxt = node[name] = {}
                if not isinstance(nxt, dict | list):
                    raise ScenarioError(f"--set {text!r}: {path} is a value, not a table")
                node = nxt
    return data


DEFAULT_SCENARIO = "formation"  # what ``formflight up`` flies when given no scenario


def _shipped_root() -> Path:
    return Path(str(importlib.resources.files("formflight.scenarios")))


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped as package data (``formation``, ``paper/speed``, ...)."""
    root = _shipped_root()
    return sorted(str(p.relative_to(root).with_suffix("")) for p in root.rglob("*.toml"))


def scenario_path(name: str | Path | None = None) -> Path:
    """A scenario file from a path, or from the name of a shipped one (``formation``, ``paper/speed``,
    ``single.toml``); None is the default scenario. Works from any directory after a wheel install."""
    if name is None:
        name = DEFAULT_SCENARIO
    p = Path(name)
    if p.exists():
        return p
    root = _shipped_root()
    for cand in (root / p, root / p.with_suffix(".toml")):
        if cand.is_file():
            return cand
    raise ScenarioError(f"scenario {str(name)!r}: no such file, and no shipped scenario of that name "
                        f"(shipped: {', '.join(shipped_scenarios())})")


def load_scenario(path: str | Path, overrides: Sequence[str] = ()) -> Scenario:
    """Read a TOML scenario (a path or a shipped name), apply ``--set`` overrides, validate;
    ScenarioError names the key."""
    p = scenario_path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ScenarioError(f"scenario {str(p)!r}: cannot read ({e.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"scenario {str(p)!r}: not valid TOML: {e}") from None
    apply_overrides(data, overrides)
    return parse_scenario(data, source=str(p))


def _listening(s: Scenario, sched: ShapeSchedule | None) -> dict[int, tuple[int, ...]]:
    f = s.formation
    if f is None:
        return {r.id: () for r in s.robot}
    sched = sched if sched is not None else s.shape_schedule()

    def near(i: int) -> set[int]:
        return sched.near(i, max(f.separation_range_m, s.min_separation_m)) if f.separation else set()

    def takes(r) -> set[int]:  # a flying leader: only whom it must not hit should they die
        return (sched.hears(r.id) | near(r.id)) if r.role == "follower" else near(r.id) if r.has_vehicle else set()

    return {r.id: tuple(sorted(takes(r))) for r in s.robot}
