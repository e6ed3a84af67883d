"""Our plant against RotorPy (an independent simulator): same parameters, same rotor-speed inputs.

Thresholds are about 1.5x what was measured (docs/plant.md, "Cross-validation"); the differences come
from the integrators (MuJoCo's 1 ms semi-implicit Euler against RotorPy's RK45 over each step).
"""

from __future__ import annotations

import numpy as np
import pytest

from formflight.wire.vehicle import VehicleParams
from formflight.world.aero import RotorAero

rotorpy = pytest.importorskip("rotorpy")
from formflight.tools.validate import closed_loop, open_loop, plant_world, rotorpy_params  # noqa: E402
from formflight.wire.scenario import load_scenario  # noqa: E402


def test_body_wrench_equals_rotorpy_compute_body_wrench():
    from rotorpy.vehicles.multirotor import Multirotor

    v = VehicleParams()
    world = plant_world(aero=True)
    rp = Multirotor(rotorpy_params(v, world), aero=True)
    a = world.aero
    ours = RotorAero(np.array([v.arm_m]), np.full((1, 4), world.rotor.k_F), np.full((1, 4), world.rotor.k_F * 0.0245),
                     k_d=a.k_d, k_z=a.k_z, k_h=a.k_h, k_flap=1e-6, c_D=a.c_D)
    rp.k_flap = 1e-6  # exercise the flapping term too
    rng = np.random.default_rng(0)
    for _ in range(20):
        w, vb, om = rng.uniform(200, 700, 4), rng.normal(0, 3, 3), rng.normal(0, 2, 3)
        F, M = rp.compute_body_wrench(om, w, vb)
        np.testing.assert_allclose(ours.body_wrench(w[None], vb[None], om[None])[0], np.r_[F, M], rtol=1e-12,
                                   atol=1e-14)


@pytest.mark.parametrize("aero, limits, travel", [
    # measured: pos 3.08 mm, vel 1.48 mm/s, att 0.94 mrad, rate 0.76 mrad/s; 4.79 m travelled, 4.2 m/s
    (False, dict(pos_m=4.6e-3, vel_mps=2.2e-3, att_rad=1.4e-3, rate_radps=1.15e-3), (4.0, 5.5)),
    # measured: pos 1.08 mm, vel 0.59 mm/s, att 0.82 mrad, rate 1.21 mrad/s; 1.71 m travelled, 0.85 m/s
    (True, dict(pos_m=1.6e-3, vel_mps=0.9e-3, att_rad=1.2e-3, rate_radps=1.8e-3), (1.4, 2.0)),
])
def test_open_loop_agreement(aero, limits, travel):
    r = open_loop(aero)
    for k, lim in limits.items():
        assert getattr(r, k) < lim, (k, getattr(r, k))
    assert r.rotor_radps < 1e-9  # the same first-order lag in speed: equal to rounding
    # The manoeuvre is not trivial (tilts of 0.17-0.4 rad), and the aerodynamics change it far more than
    # the two simulators differ: the same script travels 4.8 m without them, 1.7 m with them.
    assert travel[0] < r.travel_m < travel[1] and r.tilt_rad > 0.15


def test_closed_loop_tracking_agrees_on_the_paper_course():
    # The Sect. 5.2 course of single.toml in 6 s (the speed study's T6 trial on the shipped course).
    s = load_scenario("single", ["leader.duration_s=6.0"])
    r = closed_loop(s, aero=True, trial="T6")
    # measured with the fleet's gains (docs/control.md: ω_n = 5, the firmware at 25 rad/s with its motor-lag
    # lead; the bare SE(3) loop, no predictor): ours 1.865 cm median / 2.427 cm p95, RotorPy 1.862 / 2.411
    # (peak 1.79 m/s, 5.5 m/s²); 0.28 cm without aero
    assert r.peak_speed_mps > 1.5 and r.peak_accel_mps2 > 5.0
    assert abs(r.ours_median_m - r.rotorpy_median_m) < 3.5e-5
    assert abs(r.ours_p95_m - r.rotorpy_p95_m) < 2.4e-4
    assert 0.0124 < r.ours_median_m < 0.028  # the aerodynamics' share: 0.28 cm without them
