"""The plant presets, ``world.preset = "ideal" | "lab"``: every [world.*] plant key's default (docs/plant.md).

A scenario gives any subset of the keys; :func:`resolve_world` fills the rest from the preset, so the
plant is always built from complete tables. ``"ideal"`` switches every effect off (no aerodynamics, no
wind, no interaction, perfect sensing — the firmware reads the true attitude — no battery sag, identical
vehicles, no vehicle links). ``"lab"`` is the paper's lab as well as it can be sourced: AscTec Hummingbird
aerodynamics (RotorPy's coefficients), still indoor air with light turbulence, downwash and ground effect,
an AutoPilot-class IMU with an onboard complementary filter, a 3S 2.1 Ah LiPo, a few per cent unit spread,
the ZigBee command radio and the VICON → ROS → MATLAB state path. The source of every number is in
docs/plant.md.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from formflight.wire.netem_config import LINKS_BY_PRESET
from formflight.wire.scenario import (
    AeroConfig,
    BatteryConfig,
    EstimatorConfig,
    ImuConfig,
    InteractionConfig,
    RotorConfig,
    SpreadConfig,
    WindConfig,
    WorldConfig,
)

__all__ = ["PRESETS", "resolve_world", "is_resolved"]

# Shared by both presets: the Hummingbird's rotor (RotorPy hummingbird_params: k_eta, rotor_radius) and
# the air of a room at about 20 °C (ISA density 1.225 kg/m³ at 15 °C → 1.20 at 20 °C).
_ROTOR_COMMON = dict(k_F=5.57e-6)
_AIR = dict(air_density_kgm3=1.2, rotor_radius_m=0.10)
# Gains of the onboard filter: PX4's attitude_estimator_q defaults (ATT_W_ACC = 0.2, ATT_W_GYRO_BIAS =
# 0.1, ATT_BIAS_MAX = 0.05 rad/s); the vertical channel's are ours (ω_n = 1.5 rad/s, ζ = 1).
_ESTIMATOR_GAINS = dict(k_acc=0.2, k_bias=0.1, accel_gate=0.0, bias_max=0.05, k_z=3.0, k_vz=2.25)
# AscTec Hummingbird pack: 3S LiPo, 2100 mAh.
_BATTERY = dict(cells=3, capacity_ah=2.1, soc0=0.95, r_int_ohm=0.05, efficiency=0.7, avionics_w=5.0)

PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "ideal": {
        "rotor": dict(_ROTOR_COMMON, omega_min_radps=0.0),
        "aero": dict(_AIR, k_d=0.0, k_z=0.0, k_h=0.0, k_flap=0.0, c_D=(0.0, 0.0, 0.0)),
        "wind": dict(mean_mps=(0.0, 0.0, 0.0), gust_std_mps=0.0, gust_vertical_ratio=0.5, gust_length_m=5.0,
                     gust_time_s=None, modes=32),
        "interaction": dict(downwash=False, downwash_spread=0.094, ground_effect=False),
        "imu": dict(gyro_noise=0.0, gyro_bias=0.0, gyro_bias_walk=0.0, accel_noise=0.0, accel_bias=0.0,
                    accel_bias_walk=0.0, baro_noise_m=0.0),
        "estimator": dict(_ESTIMATOR_GAINS, kind="truth"),
        "battery": dict(_BATTERY, enabled=False),
        "spread": dict(mass=0.0, inertia=0.0, k_F=0.0, k_M=0.0, motor_tau=0.0),
    },
    "lab": {
        # Idle: 10 % of ω_max (0.031 N per rotor) — an order-of-magnitude ESC idle, see docs/plant.md.
        "rotor": dict(_ROTOR_COMMON, omega_min_radps=75.0),
        # RotorPy hummingbird_params: k_d, k_z, k_h, k_flap, c_Dx/y/z.
        "aero": dict(_AIR, k_d=1.19e-4, k_z=2.32e-4, k_h=3.39e-3, k_flap=0.0, c_D=(0.5e-2, 0.5e-2, 1e-2)),
        # Still indoor air: no mean wind, 0.1 m/s draughts (half ASHRAE 55's 0.2 m/s comfort limit).
        "wind": dict(mean_mps=(0.0, 0.0, 0.0), gust_std_mps=0.1, gust_vertical_ratio=0.5, gust_length_m=5.0,
                     gust_time_s=None, modes=32),
        # Round turbulent jet spreading rate (Pope 2000, Turbulent Flows, §5.1: S ≈ 0.094).
        "interaction": dict(downwash=True, downwash_spread=0.094, ground_effect=True),
        # ADXRS610-class gyros (0.05 °/s/√Hz) and LIS344-class accelerometer (50 µg/√Hz); biases are the
        # residuals after the power-up calibration on the ground (docs/plant.md).
        "imu": dict(gyro_noise=8.7e-4, gyro_bias=5e-4, gyro_bias_walk=4e-5, accel_noise=4.9e-4, accel_bias=0.05,
                    accel_bias_walk=1e-4, baro_noise_m=0.05),
        "estimator": dict(_ESTIMATOR_GAINS, kind="mahony"),
        "battery": dict(_BATTERY, enabled=True),
        "spread": dict(mass=0.02, inertia=0.03, k_F=0.03, k_M=0.03, motor_tau=0.05),
    },
}


_TABLES = {"rotor": RotorConfig, "aero": AeroConfig, "wind": WindConfig, "interaction": InteractionConfig,
           "imu": ImuConfig, "estimator": EstimatorConfig, "battery": BatteryConfig, "spread": SpreadConfig}


def _fill(table: Any, defaults: dict[str, Any]) -> Any:
    upd = {f.name: defaults[f.name] for f in dataclasses.fields(table) if getattr(table, f.name) is None}
    return dataclasses.replace(table, **upd)


def resolve_world(w: WorldConfig) -> WorldConfig:
    """``w`` with every plant key the scenario left out set to its preset's default.

    The only key that may stay None is ``wind.gust_time_s`` when there is no gust (it defaults to the
    eddy-turnover time ``gust_length_m / gust_std_mps``).
    """
    preset = PRESETS[w.preset]
    tables = {k: _fill(getattr(w, k), preset[k]) for k in _TABLES}
    wind = tables["wind"]
    if wind.gust_time_s is None and wind.gust_std_mps > 0:
        tables["wind"] = dataclasses.replace(wind, gust_time_s=wind.gust_length_m / wind.gust_std_mps)
    links = w.vehicle_links if w.vehicle_links is not None else LINKS_BY_PRESET[w.preset]
    return dataclasses.replace(w, vehicle_links=links, **tables)


def is_resolved(w: WorldConfig) -> bool:
    """True when no plant key is left to its preset (see :func:`resolve_world`)."""
    for k in _TABLES:
        t = getattr(w, k)
        for f in dataclasses.fields(t):
            if getattr(t, f.name) is None and not (k == "wind" and f.name == "gust_time_s"):
                return False
    return w.vehicle_links is not None
