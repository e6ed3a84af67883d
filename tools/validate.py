"""``formflight validate rotorpy``: our plant against RotorPy, an independent simulator (docs/plant.md).

Two comparisons, with the same parameters in both simulators (our Hummingbird: mass, inertia, arm,
k_F, k_M = k_F·c, τ, ω_max; the rotors laid out as the paper's mixing matrix; RotorPy's Hummingbird
aerodynamic coefficients for "aero on", all zero for "aero off"):

- **open loop**: the same scripted rotor-speed commands (hover, climb, roll, yaw, pitch into forward
  flight, brake) drive our ``WorldCore`` (MuJoCo, 1 ms semi-implicit Euler, the plant's wrench) and
  RotorPy's ``Multirotor`` (its own wrench, ``scipy`` RK45 over each 1 ms step); the table gives the
  largest difference of position, velocity, attitude, body rates and rotor speeds over the manoeuvre.
- **closed loop**: the agent's SE(3) position controller (``formflight.agent.se3``, 100 Hz, on the true
  state) and our firmware (eq. 2 at 1 kHz, on the true attitude) fly both plants along the leader's
  minimum-snap course of every trial of the speed study (``deploy/scenarios/paper/speed.toml``); the table
  gives the leader's tracking error, median and 95th percentile, in each simulator.

RotorPy is pinned in the ``test`` extra (``pip install -e '.[test]'``).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from formflight.wire.geometry import quat_conjugate, quat_log, quat_multiply, quat_to_rot
from formflight.wire.scenario import AeroConfig, Scenario, WorldConfig, load_scenario
from formflight.wire.vehicle import GRAVITY_MPS2, VehicleParams
from formflight.world.model import rotor_positions, rotor_yaw_signs
from formflight.world.presets import PRESETS, resolve_world

__all__ = ["OpenLoopResult", "ClosedLoopResult", "plant_world", "rotorpy_params", "manoeuvre", "open_loop",
           "closed_loop", "speed_trials", "main", "cli"]

_DT = 0.001


def plant_world(aero: bool) -> WorldConfig:
    """Our plant for the comparison: the "ideal" preset (no wind, battery, spread, sensors) with the lab's
    (RotorPy's Hummingbird) aerodynamic coefficients when ``aero``."""
    table = AeroConfig(**PRESETS["lab"]["aero"]) if aero else AeroConfig()
    return resolve_world(WorldConfig(preset="ideal", aero=table))


def rotorpy_params(v: VehicleParams, world: WorldConfig) -> dict:
    """RotorPy ``quad_params`` for our vehicle ``v`` and the (resolved) plant tables of ``world``."""
    k_F = world.rotor.k_F
    a = world.aero
    r = rotor_positions(v.arm_m)
    return {
        "mass": v.mass_kg, "Ixx": v.inertia_kgm2[0], "Iyy": v.inertia_kgm2[1], "Izz": v.inertia_kgm2[2],
        "Ixy": 0.0, "Iyz": 0.0, "Ixz": 0.0, "num_rotors": 4, "rotor_radius": a.rotor_radius_m,
        "rotor_pos": {f"r{k + 1}": r[k] for k in range(4)}, "rotor_directions": rotor_yaw_signs(),
        "rI": np.zeros(3), "c_Dx": a.c_D[0], "c_Dy": a.c_D[1], "c_Dz": a.c_D[2],
        "k_eta": k_F, "k_m": k_F * v.yaw_coeff_m, "k_d": a.k_d, "k_z": a.k_z, "k_h": a.k_h, "k_flap": a.k_flap,
        "tau_m": v.motor_tau_s, "rotor_speed_min": 0.0, "rotor_speed_max": float(np.sqrt(v.thrust_max_n / k_F)),
        "motor_noise_std": 0.0,
    }


def manoeuvre(v: VehicleParams, k_F: float) -> list[tuple[float, np.ndarray]]:
    """The open-loop script: (duration s, four rotor-speed commands rad/s) from hover.

    Rotor 1 (+y) and 3 (−y) roll the vehicle, 2 (−x) and 4 (+x) pitch it; the pairs yaw it."""
    h = np.sqrt(v.mass_kg * GRAVITY_MPS2 / 4.0 / k_F)
    one = np.ones(4)
    return [
        (0.3, h * one),                                    # hover
        (0.4, 1.05 * h * one),                             # climb
        (0.1, h * np.array([1.03, 1.0, 0.97, 1.0])),       # roll right …
        (0.1, h * np.array([0.97, 1.0, 1.03, 1.0])),       # … stop the roll
        (0.3, h * one),                                    # rolled: accelerate sideways
        (0.1, h * np.array([0.97, 1.0, 1.03, 1.0])),       # roll back …
        (0.1, h * np.array([1.03, 1.0, 0.97, 1.0])),
        (0.5, h * np.array([0.96, 1.04, 0.96, 1.04])),     # yaw
        (0.15, h * np.array([1.0, 1.03, 1.0, 0.97])),      # pitch into forward flight …
        (0.15, h * np.array([1.0, 0.97, 1.0, 1.03])),
        (1.5, 1.03 * h * one),                             # forward flight
        (0.15, h * np.array([1.0, 0.97, 1.0, 1.03])),      # pitch back (brake) …
        (0.15, h * np.array([1.0, 1.03, 1.0, 0.97])),
        (0.6, h * one),                                    # coast
    ]


def _to_rotorpy_q(q_wxyz: np.ndarray) -> np.ndarray:
    return np.array([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]])


def _from_rotorpy_q(q_xyzw: np.ndarray) -> np.ndarray:
    q = np.array([q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]])
    return q / np.linalg.norm(q)


def _import_rotorpy():
    try:
        from rotorpy.vehicles.multirotor import Multirotor
    except ImportError as e:  # pragma: no cover - the test extra installs it
        raise SystemExit(f"formflight validate: RotorPy is not installed ({e}); pip install -e '.[test]'") from None
    return Multirotor


def _airborne_core(v: VehicleParams, world: WorldConfig, p0, yaw: float = 0.0, gains=None):
    from formflight.world.core import WorldCore

    core = WorldCore([v], np.array([[p0[0], p0[1], 0.0, yaw]]), firmware_gains=gains, world=world)
    core.set_state(0, p=p0, q=(np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)),
                   rotor_thrust_n=v.mass_kg * GRAVITY_MPS2 / 4.0)
    return core


def _rotorpy_vehicle(v: VehicleParams, world: WorldConfig, p0, yaw: float, aero: bool, rtol: float):
    Multirotor = _import_rotorpy()
    h = np.sqrt(v.mass_kg * GRAVITY_MPS2 / 4.0 / world.rotor.k_F)
    q0 = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    state = {"x": np.array(p0, float), "v": np.zeros(3), "q": _to_rotorpy_q(q0), "w": np.zeros(3),
             "wind": np.zeros(3), "rotor_speeds": np.full(4, h)}
    veh = Multirotor(rotorpy_params(v, world), initial_state=state, control_abstraction="cmd_motor_speeds",
                     aero=aero, enable_ground=False, integrator_kwargs={"method": "RK45", "rtol": rtol,
                                                                         "atol": rtol * 1e-3})
    return veh, state


@dataclass(frozen=True)
class OpenLoopResult:
    """Largest differences between the two simulators over the manoeuvre (and its end state)."""

    aero: bool
    duration_s: float
    pos_m: float
    vel_mps: float
    att_rad: float
    rate_radps: float
    rotor_radps: float
    travel_m: float  # how far the vehicle went (scale of the position error)
    speed_mps: float  # its peak speed
    tilt_rad: float  # its peak tilt


def open_loop(aero: bool, vehicle: VehicleParams | None = None, rtol: float = 1e-8) -> OpenLoopResult:
    """Run :func:`manoeuvre` open loop in both simulators and compare them every 1 ms."""
    v = vehicle or VehicleParams()
    world = plant_world(aero)
    p0 = (0.0, 0.0, 5.0)
    core = _airborne_core(v, world, p0)
    rp, st = _rotorpy_vehicle(v, world, p0, 0.0, aero, rtol)
    err = np.zeros(5)
    travel = speed = tilt = 0.0
    t = 0.0
    for dur, w in manoeuvre(v, world.rotor.k_F):
        for _ in range(int(round(dur / _DT))):
            core.step(1, rotor_speed_cmd=w[None, :])
            st = rp.step(st, {"cmd_motor_speeds": w}, _DT)
            t += _DT
            tr = core.truth()
            q_rp = _from_rotorpy_q(st["q"])
            d_att = np.linalg.norm(quat_log(quat_multiply(quat_conjugate(tr["q"][0]), q_rp)))
            err = np.maximum(err, [np.linalg.norm(tr["p"][0] - st["x"]), np.linalg.norm(tr["v"][0] - st["v"]),
                                   d_att, np.linalg.norm(tr["w"][0] - st["w"]),
                                   np.abs(tr["rotor"][0] - st["rotor_speeds"]).max()])
            travel = max(travel, float(np.linalg.norm(tr["p"][0] - p0)))
            speed = max(speed, float(np.linalg.norm(tr["v"][0])))
            tilt = max(tilt, float(np.arccos(np.clip(quat_to_rot(tr["q"][0])[2, 2], -1.0, 1.0))))
    return OpenLoopResult(aero, t, *map(float, err), travel, speed, tilt)


@dataclass(frozen=True)
class ClosedLoopResult:
    trial: str
    duration_s: float
    peak_speed_mps: float
    peak_accel_mps2: float
    aero: bool
    ours_median_m: float
    ours_p95_m: float
    rotorpy_median_m: float
    rotorpy_p95_m: float


def speed_trials(path: str | Path = "speed") -> list[tuple[str, Scenario]]:
    """(name, scenario) of every trial of an experiment file (default: the shipped speed study)."""
    from formflight.tools.experiment import load_experiment, resolve_name

    exp = load_experiment(resolve_name(str(path)))
    return [(t.name, load_scenario(exp.base, t.overrides)) for t in exp.trials]


def closed_loop(s: Scenario, aero: bool, trial: str = "", rtol: float = 1e-6) -> ClosedLoopResult:
    """Fly the leader's course of scenario ``s`` with the SE(3) controller and our firmware in both plants."""
    from formflight.agent.minsnap import MinimumSnapPlanner, MinSnapOptions, peak_speed_accel
    from formflight.agent.se3 import FlatReference, PositionGains, SE3PositionController
    from formflight.wire.vehicle import FirmwareGains
    from formflight.world.firmware import Firmware

    lid = s.leader_id
    v = s.model_params(lid)
    world = plant_world(aero)
    opts = MinSnapOptions(free_end_derivatives=s.leader.free_end_derivatives, max_speed_mps=s.leader.max_speed_mps,
                          max_accel_mps2=s.leader.max_accel_mps2)
    kf = np.asarray(s.leader.keyframes, float)
    plan = MinimumSnapPlanner(opts).plan(kf, s.leader.duration_s, t0_ns=0)
    vmax, amax = peak_speed_accel(plan)
    gains = PositionGains.from_bandwidth(v.mass_kg, omega_n=s.control.omega_n_rad_s,
                                         zeta=s.control.zeta)  # as the agent does (agent/core.py)
    if s.control.k_r or s.control.k_v:
        gains = PositionGains(k_r=s.control.k_r or gains.k_r, k_v=s.control.k_v or gains.k_v)
    fw_gains = FirmwareGains.of_world(s.world)
    p0, yaw0 = tuple(kf[0, :3]), float(kf[0, 3])
    core = _airborne_core(v, world, p0, yaw0, fw_gains)
    rp, st = _rotorpy_vehicle(v, world, p0, yaw0, aero, rtol)
    fw_rp = Firmware([v], fw_gains, k_F=world.rotor.k_F)
    fw_rp.set_rotor_speeds(0, st["rotor_speeds"])  # its motor-lag lead starts from the hovering rotors
    ctl = {"ours": SE3PositionController(v, gains), "rotorpy": SE3PositionController(v, gains)}
    errs: dict[str, list[float]] = {"ours": [], "rotorpy": []}
    n_ticks = int(round(s.leader.duration_s * s.control.rate_hz))
    steps = int(round(1000 / s.control.rate_hz))
    for k in range(n_ticks + 1):
        t_ns = int(round(k * 1e9 / s.control.rate_hz))
        ref = FlatReference.from_derivatives(plan.derivatives(t_ns, 4))
        tr = core.truth()
        states = {"ours": (tr["p"][0], tr["v"][0], tr["q"][0], tr["w"][0]),
                  "rotorpy": (st["x"], st["v"], _from_rotorpy_q(st["q"]), st["w"])}
        for name, (p, vel, q, w) in states.items():
            errs[name].append(float(np.linalg.norm(p - ref.position)))
            c = ctl[name].update(p, vel, q, w, ref)
            (core.firmware if name == "ours" else fw_rp).set_attitude_command(0, c.thrust_n, c.q_d, c.w_d, t_ns)
        if k == n_ticks:
            break
        core.step(steps)
        for j in range(steps):
            R = quat_to_rot(_from_rotorpy_q(st["q"]))[None]
            cmd = fw_rp.update(t_ns + j * 1_000_000, R, st["w"][None], st["v"][None], np.zeros(1, bool))
            st = rp.step(st, {"cmd_motor_speeds": cmd[0]}, _DT)
    e_o, e_r = np.asarray(errs["ours"]), np.asarray(errs["rotorpy"])
    return ClosedLoopResult(trial, s.leader.duration_s, vmax, amax, aero, float(np.median(e_o)),
                            float(np.percentile(e_o, 95)), float(np.median(e_r)), float(np.percentile(e_r, 95)))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formflight validate", description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=["rotorpy"], help="the simulator to compare against")
    ap.add_argument("--experiment", default="speed", help="experiment file whose trials give the courses")
    ap.add_argument("--only", action="append", default=[], metavar="TRIAL", help="closed loop: only these trials")
    ap.add_argument("--no-closed-loop", action="store_true", help="open loop only (a few seconds)")
    a = ap.parse_args(argv)
    _import_rotorpy()
    print("Open loop: scripted rotor speeds (hover, climb, roll, yaw, pitch into forward flight), largest "
          "difference ours - RotorPy over the manoeuvre")
    print(f"{'aero':<5} {'T s':>5} {'pos mm':>8} {'vel mm/s':>9} {'att mrad':>9} {'rate mrad/s':>12} "
          f"{'rotor rad/s':>12} | {'travel m':>8} {'v max':>6} {'tilt':>6}")
    for aero in (False, True):
        r = open_loop(aero)
        print(f"{'on' if aero else 'off':<5} {r.duration_s:5.2f} {1e3 * r.pos_m:8.3f} {1e3 * r.vel_mps:9.3f} "
              f"{1e3 * r.att_rad:9.4f} {1e3 * r.rate_radps:12.4f} {r.rotor_radps:12.2e} | {r.travel_m:8.2f} "
              f"{r.speed_mps:6.2f} {r.tilt_rad:6.3f}", flush=True)
    if a.no_closed_loop:
        return 0
    trials = [t for t in speed_trials(a.experiment) if not a.only or t[0] in a.only]
    print("\nClosed loop: SE(3) controller + our firmware on the true state, the leader's minimum-snap course "
          "of each trial; tracking error (cm)")
    print(f"{'trial':<6} {'T s':>5} {'v max':>6} {'a max':>6} {'aero':>5} | {'ours med':>8} {'p95':>6} | "
          f"{'RotorPy med':>11} {'p95':>6}")
    t0 = time.monotonic()
    for name, s in trials:
        for aero in (False, True):
            r = closed_loop(s, aero, name)
            print(f"{name:<6} {r.duration_s:5.1f} {r.peak_speed_mps:6.2f} {r.peak_accel_mps2:6.2f} "
                  f"{'on' if aero else 'off':>5} | {100 * r.ours_median_m:8.3f} {100 * r.ours_p95_m:6.3f} | "
                  f"{100 * r.rotorpy_median_m:11.3f} {100 * r.rotorpy_p95_m:6.3f}", flush=True)
    print(f"({time.monotonic() - t0:.0f} s wall)", file=sys.stderr)
    return 0


def cli(argv: Sequence[str] | None = None) -> int:
    return main(argv)

