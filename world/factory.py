"""The world's simulation core built from a scenario (shared by the world process, tests and the bench)."""

from __future__ import annotations

import numpy as np

from formflight.wire.scenario import Scenario
from formflight.wire.vehicle import FirmwareGains
from formflight.world.core import WorldCore
from formflight.world.mocap import MocapConfig
from formflight.world.presets import resolve_world

__all__ = ["build_core"]


def build_core(s: Scenario) -> WorldCore:
    """The simulation core for a scenario (pure; also used by tests and the bench): the world's vehicle
    parameters, the [world] plant tables resolved against ``world.preset``, streams from ``fleet.seed``."""
    robots = s.vehicle_robots
    gains = FirmwareGains.of_world(s.world)
    mocap = MocapConfig(rate_hz=s.world.mocap_hz, noise_pos_m=s.world.mocap_noise_m,
                        noise_att_rad=s.world.mocap_att_noise_rad, latency_ms=s.world.mocap_latency_ms,
                        velocity_cutoff_hz=s.world.mocap_vel_cutoff_hz,
                        rate_cutoff_hz=s.world.mocap_vel_cutoff_hz,
                        buffer_s=max(0.1, s.world.mocap_latency_ms * 1e-3 + 0.05))
    rng = np.random.default_rng(np.random.SeedSequence(s.fleet.seed, spawn_key=(0x574F524C,)))
    return WorldCore([s.world_params(r.id) for r in robots], np.array([r.start for r in robots], float),
                     gains, mocap, rng, cmd_timeout_s=s.world.cmd_timeout_s, world=resolve_world(s.world),
                     ids=[r.id for r in robots], seed=s.fleet.seed)
