"""The fleet as one MuJoCo model: every vehicle a free rigid body (paper Sect. 2).

Each vehicle ``quad<i>`` (robot ids 1..N) is a free rigid body whose origin is its centre of mass,
with an explicit inertia, one flat cylinder of arm-length radius as its collision geometry and
four rotor sites laid out as the paper's mixing matrix says (rotor 1 on body +y, 2 on −x, 3 on −y,
4 on +x, all at distance d). The rotors are not MuJoCo actuators: the plant (``world.plant``) computes
each vehicle's whole wrench — rotor thrusts and yaw moments, rotor drag, parasitic drag — and applies it
at the CoM through ``data.xfrc_applied``, which MuJoCo integrates with everything else.

Names (used by ``world.core``): body ``quad<i>`` (body i), free joint ``quad<i>_free``, geom
``quad<i>_hull``, sites ``quad<i>_rotor<k>`` (k = 1..4), the floor geom ``floor``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from formflight.wire.vehicle import GRAVITY_MPS2, VehicleParams

__all__ = [
    "build_mjcf",
    "HULL_HALF_HEIGHT_M",
    "HULL_OFFSET_M",
    "REST_HEIGHT_M",
    "TIMESTEP_S",
    "rotor_positions",
    "rotor_yaw_signs",
]

TIMESTEP_S = 0.001
HULL_HALF_HEIGHT_M = 0.025
# The hull sits slightly below the CoM, so the CoM rests 4.5 cm above the ground.
HULL_OFFSET_M = -0.02
REST_HEIGHT_M = HULL_HALF_HEIGHT_M - HULL_OFFSET_M
# The hull's axis is tilted 20 µrad off the body's z axis. MuJoCo 4.0.1's plane–cylinder collider finds no
# contact when the cylinder's axis is the plane normal to machine precision and the body is yawed (measured:
# about 1 yaw in 100 with roll and pitch below 1e-14 rad), which a noise-free vehicle levelled by its
# firmware reaches: in the "ideal" failsafe landing it fell through the floor. Below ~2 µrad the compiler
# drops the tilt (geom_sameframe); 20 µrad removes every miss of 2000 random yaws and moves the rim 3.4 µm.
_HULL_TILT_QUAT = "1 1e-05 0 0"


def rotor_positions(arm_m: float) -> np.ndarray:
    """Rotor positions in the body frame, rows rotor 1..4 (m), from the paper's mixing matrix."""
    d = arm_m
    return np.array([[0.0, d, 0.0], [-d, 0.0, 0.0], [0.0, -d, 0.0], [d, 0.0, 0.0]])


def rotor_yaw_signs() -> np.ndarray:
    """Sign of each rotor's yaw moment per newton of thrust: rotors 1, 3 give −c·f, rotors 2, 4 +c·f."""
    return np.array([-1.0, 1.0, -1.0, 1.0])


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.atleast_1d(values))


def _vehicle_xml(rid: int, p: VehicleParams, start: np.ndarray) -> str:
    x, y, _, psi = (float(v) for v in start)
    quat = (np.cos(psi / 2.0), 0.0, 0.0, np.sin(psi / 2.0))
    name = f"quad{rid}"
    sites = "\n".join(
        f'      <site name="{name}_rotor{k + 1}" pos="{_fmt(r)}" size="0.01" rgba="0.9 0.2 0.2 1"/>'
        for k, r in enumerate(rotor_positions(p.arm_m))
    )
    body = f"""    <body name="{name}" pos="{_fmt((x, y, REST_HEIGHT_M))}" quat="{_fmt(quat)}">
      <freejoint name="{name}_free"/>
      <inertial pos="0 0 0" mass="{p.mass_kg:.9g}" diaginertia="{_fmt(p.inertia_kgm2)}"/>
      <geom name="{name}_hull" type="cylinder" size="{p.arm_m:.9g} {HULL_HALF_HEIGHT_M:.9g}"
            pos="0 0 {HULL_OFFSET_M:.9g}" quat="{_HULL_TILT_QUAT}" rgba="0.2 0.3 0.8 0.6"/>
      <site name="{name}_front" pos="{p.arm_m:.9g} 0 0.01" size="0.015" rgba="0.1 0.9 0.1 1"/>
{sites}
    </body>"""
    return body


def build_mjcf(vehicles: Sequence[VehicleParams], starts: np.ndarray) -> str:
    """MJCF text of the whole fleet; vehicle i+1 rests on the ground below ``starts[i, :2]`` with yaw ψ.

    Args:
        vehicles: the *world's* parameters of each vehicle (they may differ from the agents' models).
        starts: shape (N, 4), rows [x, y, z, ψ]; z is ignored (every vehicle starts landed).

    Returns:
        MJCF XML string: 1 ms timestep, gravity −9.81 m/s² along z, a ground plane at z = 0, all
        vehicle–vehicle and vehicle–ground contacts enabled.
    """
    starts = np.asarray(starts, dtype=float)
    if starts.ndim != 2 or starts.shape != (len(vehicles), 4):
        raise ValueError(f"starts must be (N, 4) with N = {len(vehicles)}, got {starts.shape}")
    if not np.all(np.isfinite(starts)):
        raise ValueError("starts must be finite")
    bodies = "\n".join(_vehicle_xml(i + 1, p, starts[i]) for i, p in enumerate(vehicles))
    return f"""<mujoco model="formflight">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP_S}" gravity="0 0 {-GRAVITY_MPS2}" integrator="Euler"/>
  <size memory="{4 + len(vehicles) // 4}M"/>
  <visual><global offwidth="1280" offheight="720"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="512" height="512"
             rgb1="0.25 0.28 0.3" rgb2="0.35 0.38 0.4"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0 0 10" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid"/>
{bodies}
  </worldbody>
</mujoco>
"""
