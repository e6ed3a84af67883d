"""The world's simulation core: MuJoCo physics, the plant, vehicle firmware and mocap at 1 kHz for N vehicles.

The process shell owns the clock messages and Zenoh; it calls :class:`WorldCore` to apply commands,
advance time and read truth and mocap samples. Each 1 ms physics step:

1. ``mj_step1``: kinematics and collision of the current state (R is ``data.xmat``, MuJoCo's rotation
   of the normalised free-joint quaternion; the free joint's qvel is [world velocity, body rates]);
2. every ``SLOW_EVERY`` steps (20 ms) the plant refreshes the air at each vehicle, ground effect and
   batteries, and the estimator its accelerometer correction and vertical channel;
3. what the firmware flies on: the truth (``world.estimator.kind = "truth"``, the "ideal" preset) or the
   IMU sampled from the truth and the onboard estimator's output ("mahony", the "lab" preset);
4. the firmware (attitude loop of eq. 2, mixing, failsafe) turns the commands into rotor speed commands;
5. the plant advances the rotor speeds and writes each vehicle's wrench (world frame, at the CoM) into
   ``data.xfrc_applied``;
6. ``mj_step2``: dynamics and integration (semi-implicit Euler), and the new pose goes to the mocap.

All of it is batched numpy over the fleet: no per-vehicle Python loop on the hot path.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import mujoco
import numpy as np

from formflight.wire.scenario import WorldConfig
from formflight.wire.vehicle import FirmwareGains, VehicleParams
from formflight.world.firmware import Firmware, FirmwareConfig
from formflight.world.mocap import MocapConfig, MocapEmulator
from formflight.world.model import REST_HEIGHT_M, TIMESTEP_S, build_mjcf
from formflight.world.plant import IMU_KEY, SLOW_EVERY, Plant, stream
from formflight.world.presets import is_resolved, resolve_world
from formflight.world.sensors import AttitudeEstimator, Imu

__all__ = ["WorldCore", "bench_world", "GROUND_Z_MARGIN_M"]

# A CoM within this of its resting height counts as on the ground even without a contact.
GROUND_Z_MARGIN_M = 0.005


class WorldCore:
    """All vehicles in one MuJoCo model, their plant, firmware and the motion-capture emulation.

    Args:
        vehicles: the world's parameters of each vehicle (the datasheet: the firmware's nominal model;
            the plant adds the unit spread); robot id ``ids[i]`` is index i.
        starts: (N, 4) rows [x, y, z, ψ]; every vehicle starts landed below (x, y) with yaw ψ.
        firmware_gains: attitude gains (defaults if None).
        mocap: mocap configuration (defaults if None).
        rng: the mocap noise's only source of randomness.
        cmd_timeout_s: firmware command timeout before the failsafe (s).
        world: the [world] table (resolved against its preset here); None: the "ideal" preset.
        ids: robot ids of the vehicles (default 1..N), for their spread streams.
        seed: fleet.seed, for the plant's streams (spread, wind, IMU).
    """

    def __init__(
        self,
        vehicles: Sequence[VehicleParams],
        starts: np.ndarray,
        firmware_gains: FirmwareGains | None = None,
        mocap: MocapConfig | None = None,
        rng: np.random.Generator | None = None,
        cmd_timeout_s: float = FirmwareConfig.cmd_timeout_s,
        world: WorldConfig | None = None,
        ids: Sequence[int] | None = None,
        seed: int = 0,
    ) -> None:
        self.vehicles = tuple(vehicles)
        self.n = n = len(self.vehicles)
        self.ids = tuple(ids) if ids is not None else tuple(range(1, n + 1))
        w = world if world is not None else WorldConfig(preset="ideal")
        self.world = w if is_resolved(w) else resolve_world(w)
        self.starts = np.asarray(starts, dtype=float).copy()
        self.plant = Plant(self.vehicles, self.world, self.ids, seed, TIMESTEP_S)
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(self.plant.true_vehicles, self.starts))
        self.data = mujoco.MjData(self.model)
        # Views into MuJoCo's state (no copies): the model holds only the N free joints, in order.
        self._qpos = self.data.qpos.reshape(n, 7)
        self._qvel = self.data.qvel.reshape(n, 6)
        self._acc = self.data.qacc.reshape(n, 6)[:, 0:3]
        self.dt_ns = int(round(self.model.opt.timestep * 1e9))
        if self.dt_ns != int(round(TIMESTEP_S * 1e9)):
            raise RuntimeError("model timestep is not 1 ms")
        m = self.model
        jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"quad{i + 1}_free") for i in range(n)]
        qadr = np.array([m.jnt_qposadr[j] for j in jids])
        vadr = np.array([m.jnt_dofadr[j] for j in jids])
        if not (np.array_equal(qadr, 7 * np.arange(n)) and np.array_equal(vadr, 6 * np.arange(n))
                and m.nq == 7 * n and m.nv == 6 * n):
            raise RuntimeError("unexpected joint layout: expected only the vehicles' free joints")
        self._geom = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"quad{i + 1}_hull") for i in range(n)]
        )
        self._floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self._geom_vehicle = np.full(m.ngeom, -1, dtype=np.int64)
        self._geom_vehicle[self._geom] = np.arange(n)
        bodies = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"quad{i + 1}") for i in range(n)]
        if bodies != list(range(1, n + 1)):
            raise RuntimeError("vehicle bodies are not bodies 1..N")
        # More views, made once: the per-step code then does no slicing.
        self._xmat = self.data.xmat[1:n + 1].reshape(n, 3, 3)
        self._xfrc = self.data.xfrc_applied[1:n + 1]
        self._omega = self._qvel[:, 3:6]
        self._vel = self._qvel[:, 0:3]
        self._z = self._qpos[:, 2]
        self._pos = self._qpos[:, 0:3]
        if not all(np.shares_memory(a, b) for a, b in ((self._xmat, self.data.xmat), (self._omega, self.data.qvel),
                                                        (self._z, self.data.qpos), (self._acc, self.data.qacc),
                                                        (self._xfrc, self.data.xfrc_applied))):
            raise RuntimeError("MuJoCo state arrays are not viewable in place")
        self._geom_vehicle_l = self._geom_vehicle.tolist()
        self._ground_hits: tuple[int, ...] = ()

        # The firmware is part of the vehicle: it knows the vehicle's datasheet (the world parameters and
        # the nominal rotor coefficient), not its true, spread values.
        self.firmware = Firmware(
            self.vehicles,
            firmware_gains,
            FirmwareConfig(cmd_timeout_s=cmd_timeout_s),
            k_F=self.plant.k_F_nominal,
            omega_min_radps=self.plant.omega_min,
            dt_s=TIMESTEP_S,
        )
        self.mocap = MocapEmulator(n, mocap if mocap is not None else MocapConfig(), rng
                                   if rng is not None else np.random.default_rng(0))
        self._t_ns = 0
        self._k = 0
        mujoco.mj_forward(self.model, self.data)
        est = self.world.estimator
        self.imu: Imu | None = None
        self.estimator: AttitudeEstimator | None = None
        if est.kind == "mahony":
            i = self.world.imu
            self.imu = Imu(n, TIMESTEP_S, stream(seed, IMU_KEY), gyro_noise=i.gyro_noise, gyro_bias=i.gyro_bias,
                           gyro_bias_walk=i.gyro_bias_walk, accel_noise=i.accel_noise, accel_bias=i.accel_bias,
                           accel_bias_walk=i.accel_bias_walk, baro_noise_m=i.baro_noise_m)
            self.estimator = AttitudeEstimator(self._xmat.copy(), self._z.copy(), est.k_acc, est.k_bias,
                                               est.accel_gate, est.bias_max, est.k_z, est.k_vz)
        self._ground_contact = np.zeros(n, dtype=bool)
        self._any_ground = False
        self.ground_contact_count = np.zeros(n, dtype=np.int64)  # steps with ground contact
        self.last_ground_contact_ns = np.zeros(n, dtype=np.int64)
        self._contact_pairs: set[tuple[int, int]] = set()
        self._collisions_seen: set[tuple[int, int]] = set()
        self._scan_contacts()
        self.mocap.record_qpos(self._t_ns, self._qpos)

    # ------------------------------------------------------------------ time and commands
    @property
    def t_ns(self) -> int:
        """Fleet time of the current state (ns); starts at 0, advances 1 ms per step."""
        return self._t_ns

    def set_attitude_command(self, idx: int, thrust_n: float, q_d, w_d, t_ns: int | None = None) -> None:
        """Attitude-mode command for vehicle ``idx`` (0-based), arrived at ``t_ns`` (default: now)."""
        self.firmware.set_attitude_command(idx, thrust_n, q_d, w_d, self._t_ns if t_ns is None else t_ns)

    def set_rotor_command(self, idx: int, f4, t_ns: int | None = None) -> None:
        """Rotor-mode command (four thrusts, N) for vehicle ``idx``, arrived at ``t_ns`` (default: now)."""
        self.firmware.set_rotor_command(idx, f4, self._t_ns if t_ns is None else t_ns)

    def kill_vehicle(self, idx: int) -> None:
        """Motors of vehicle ``idx`` off for good (failure injection)."""
        self.firmware.kill(idx)

    def set_state(self, idx: int, p=None, q=None, v=None, w=None, rotor_thrust_n=None) -> None:
        """Teleport vehicle ``idx`` (tests, scenario set-up): position, quaternion [w,x,y,z], world
        velocity, body rates, and optionally the rotors' current thrust (4,) N (motors already spinning,
        e.g. for an airborne start at hover: the rotors spin at the speed whose nominal thrust that is).
        The onboard estimator is put at the new truth (the vehicle was there all along)."""
        if rotor_thrust_n is not None:
            self.plant.set_rotor_thrust(idx, rotor_thrust_n)
            self.firmware.set_rotor_speeds(idx, self.plant.omega[idx])
        if p is not None:
            self._qpos[idx, 0:3] = np.asarray(p, dtype=float)
        if q is not None:
            qq = np.asarray(q, dtype=float)
            self._qpos[idx, 3:7] = qq / np.linalg.norm(qq)
        if v is not None:
            self._qvel[idx, 0:3] = np.asarray(v, dtype=float)
        if w is not None:
            self._qvel[idx, 3:6] = np.asarray(w, dtype=float)
        mujoco.mj_forward(self.model, self.data)
        if self.estimator is not None:
            self.estimator.reset(idx, self._xmat[idx], float(self._z[idx]), float(self._vel[idx, 2]))
        self._scan_contacts()
        self.mocap.record_qpos(self._t_ns, self._qpos)

    # ------------------------------------------------------------------ stepping
    def _scan_contacts(self) -> None:
        """Ground contacts and vehicle pairs in contact, from the contacts of the last forward pass."""
        ncon = self.data.ncon
        if ncon == 0:
            if self._any_ground:
                self._ground_contact[:] = False
                self._any_ground = False
                self._ground_hits = ()
            if self._contact_pairs:
                self._contact_pairs = set()
            return
        # A handful of contacts (vehicles resting on the floor) is cheaper to walk in Python.
        gv, floor = self._geom_vehicle_l, self._floor
        hits: list[int] = []
        pairs: set[tuple[int, int]] = set()
        for g1, g2 in self.data.contact.geom[:ncon].tolist():
            if g1 == floor or g2 == floor:
                v = gv[g2] if g1 == floor else gv[g1]
                if v >= 0:
                    hits.append(v)
            else:
                a, b = gv[g1], gv[g2]
                if a >= 0 and b >= 0:
                    pairs.add((a + 1, b + 1) if a < b else (b + 1, a + 1))
        key = tuple(sorted(set(hits)))
        if key != self._ground_hits:
            self._ground_contact[:] = False
            self._ground_contact[list(key)] = True
            self._ground_hits = key
        self._any_ground = bool(key)
        self._contact_pairs = pairs
        if pairs:
            self._collisions_seen |= pairs

    def step(self, n_steps: int = 1, rotor_speed_cmd: np.ndarray | None = None) -> None:
        """Advance physics, plant and firmware ``n_steps`` × 1 ms.

        ``rotor_speed_cmd`` (N, 4) rad/s, for open-loop studies (``formflight validate``), replaces the
        firmware's output for these steps (clipped to [0, ω_max] as the motor controllers do)."""
        m, d, fw, mocap, plant = self.model, self.data, self.firmware, self.mocap, self.plant
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        xmat, omega, vel, z, qpos, xfrc = self._xmat, self._omega, self._vel, self._z, self._qpos, self._xfrc
        imu, est = self.imu, self.estimator
        z_ground = REST_HEIGHT_M + GROUND_Z_MARGIN_M
        dt_ns, dt_s = self.dt_ns, TIMESTEP_S
        override = None
        if rotor_speed_cmd is not None:
            override = np.clip(np.asarray(rotor_speed_cmd, dtype=float).reshape(self.n, 4), 0.0,
                               plant.omega_max[:, None])
        for _ in range(int(n_steps)):
            step1(m, d)  # xmat (and contacts) of the current state
            if self._k % SLOW_EVERY == 0:
                self._slow_update()
            if override is not None:
                cmd = override
            elif est is None:
                cmd = fw.update(self._t_ns, xmat, omega, vel, self._ground_contact | (z < z_ground))
            else:
                R_hat, rate = est.update(imu.sample(xmat, omega, self._acc), dt_s)
                cmd = fw.update(self._t_ns, R_hat, rate, est.v, est.landed)
            plant.world_wrench(plant.rotor_step(cmd), xmat, vel, omega, xfrc)
            step2(m, d)
            self._t_ns += dt_ns
            self._k += 1
            # d.contact still describes the state this step started from (1 ms old): close enough.
            self._scan_contacts()
            if self._any_ground:
                self.ground_contact_count += self._ground_contact
                self.last_ground_contact_ns[self._ground_contact] = self._t_ns
            mocap.record_qpos(self._t_ns, qpos)

    def _slow_update(self) -> None:
        dt = SLOW_EVERY * TIMESTEP_S
        self.plant.slow_update(self._t_ns * 1e-9, self._pos, self._xmat, self._vel)
        if self.imu is not None:
            self.imu.walk(dt)
            a_mean = self.imu.accel_mean()
            self.estimator.correct(a_mean, dt)
            self.estimator.vertical(a_mean, self.imu.baro(self._z), dt)

    # ------------------------------------------------------------------ readouts
    def truth(self) -> dict[str, np.ndarray]:
        """Ground truth now: p (N,3) m, v (N,3) m/s world, q (N,4) [w,x,y,z], w (N,3) rad/s body,
        f (N,4) rotor thrusts along b₃ (N); air (N,3) the air velocity at each vehicle and downwash (N,3)
        its downwash part (world, m/s); rotor (N,4) rotor speeds (rad/s); battery_v (N,) pack voltage
        (V; NaN without a battery model)."""
        b = self.plant.battery
        return {
            "p": self._qpos[:, 0:3].copy(),
            "v": self._qvel[:, 0:3].copy(),
            "q": self._qpos[:, 3:7].copy(),
            "w": self._qvel[:, 3:6].copy(),
            "f": np.array(self.plant.aero.rotor_axial_n, dtype=float),
            "air": self.plant.air.copy(),
            "downwash": self.plant.downwash_mps.copy(),
            "rotor": self.plant.omega.copy(),
            "battery_v": b.voltage_v.copy() if b is not None else np.full(self.n, np.nan),
        }

    def describe(self) -> dict:
        """The plant as built (JSON-ready): the preset, the resolved [world.*] tables and each vehicle's
        true (spread) parameters by robot id."""
        w, pl = self.world, self.plant
        tables = {k: dataclasses.asdict(getattr(w, k)) for k in
                  ("rotor", "aero", "wind", "interaction", "imu", "estimator", "battery", "spread")}
        units = {str(rid): {"mass_kg": v.mass_kg, "inertia_kgm2": list(v.inertia_kgm2),
                            "k_F": pl.k_F[k].tolist(), "k_M": pl.k_M[k].tolist(), "motor_tau_s": pl.tau_s[k].tolist()}
                 for k, (rid, v) in enumerate(zip(self.ids, pl.true_vehicles, strict=True))}
        return {"preset": w.preset, "vehicle_links": w.vehicle_links, **tables, "vehicles": units}

    def mocap_sample(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Motion-capture measurement (p, v, q, w) at the current time; call at the mocap rate."""
        return self.mocap.sample(self._t_ns)

    @property
    def on_ground(self) -> np.ndarray:
        """(N,) bool: hull touching the floor, or CoM within a few mm of its resting height."""
        z = self._qpos[:, 2]
        return self._ground_contact | (z < REST_HEIGHT_M + GROUND_Z_MARGIN_M)

    @property
    def ground_contact(self) -> np.ndarray:
        """(N,) bool: hull touching the floor (contact only)."""
        return self._ground_contact.copy()

    def collisions(self) -> list[tuple[int, int]]:
        """Vehicle pairs (i, j), 1-based robot ids with i < j, in contact now."""
        return sorted(self._contact_pairs)

    def pop_collisions(self) -> list[tuple[int, int]]:
        """Vehicle pairs that touched at any step since the last call (so brief contacts are not lost)."""
        seen = sorted(self._collisions_seen)
        self._collisions_seen = set()
        return seen

    @property
    def failsafe_active(self) -> np.ndarray:
        return self.firmware.failsafe_active.copy()

    @property
    def killed(self) -> np.ndarray:
        return self.firmware.killed.copy()


def bench_world(ns: Sequence[int] = (1, 4, 16, 64), steps: int = 1000,
                presets: Sequence[str] = ("ideal", "lab")) -> dict[str, dict[int, float]]:
    """CPU time of ``WorldCore.step`` per physics step (µs), ``{preset: {N: µs}}``.

    Vehicles sit on a 0.5 m grid, airborne at 1 m, under hover attitude commands refreshed at 100 Hz.
    CPU time of this thread (``time.thread_time``), so other processes on a shared host count less.
    """
    out: dict[str, dict[int, float]] = {}
    for preset in presets:
        out[preset] = {}
        for n in ns:
            side = int(np.ceil(np.sqrt(n)))
            starts = np.array([[0.5 * (i % side), 0.5 * (i // side), 0.0, 0.0] for i in range(n)])
            core = WorldCore([VehicleParams()] * n, starts, rng=np.random.default_rng(1),
                             world=WorldConfig(preset=preset), seed=1)
            for i in range(n):
                core.set_state(i, p=(starts[i, 0], starts[i, 1], 1.0), rotor_thrust_n=core.vehicles[i].mass_kg
                               * 9.81 / 4)
            hover = core.firmware.hover_thrust_n
            t_total = 0.0
            for k in range(0, steps, 10):
                for i in range(n):
                    core.set_attitude_command(i, hover[i], (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
                t0 = time.thread_time()
                core.step(min(10, steps - k))
                t_total += time.thread_time() - t0
            out[preset][n] = t_total / steps * 1e6
    return out
