"""The paper's findings (Sect. 5) as tests, under the lab plant (``world.preset = "lab"``, what the shipped
scenarios fly), through the real processes in lockstep (deterministic: the same runs give the same numbers).

Each figure's measure is the report's own (formflight.tools.analysis, on the run's MCAP), so a test and
docs/results.md cannot disagree about what a finding means. Thresholds are about 1.5x what these runs
measure (the figures in each docstring), with the paper's claim beside them where it is looser.

Economy: five short runs shared between the assertions, each ended 0.5 s after its track (no landing:
nothing after the track is measured): the paper's course in 16 s (formation.toml: Figs. 5b, 6), the speed
study's figure-eight in 9 s (3.47 m/s, 6.24 m/s² planned: Figs. 4, 6), and the network study's start with
large shape errors on a 6 s track at ρ = 1 and ρ = 0.4, and at ρ = 1 with robot 2 failing half a second
into the track, while the errors still decay (Figs. 7, 8; the ρ = 1 run is the failure's baseline).
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from formflight.tools.analysis import (
    Trial,
    discover,
    failure_detected_s,
    formation_decay,
    median_tracking_error,
    motion_samples,
    motion_slopes,
    pair_decay,
)
from formflight.tools.experiment import load_experiment, resolve_name
from formflight.tools.metrics import pair_shape_error, planned_peaks
from tests.conftest import SCENARIOS, Children

_NS = 1_000_000_000
_END = "fleet.duration_s={:g}"  # the track's end + 0.5 s
_FAIL_T_S = 5.5  # robot 2 falls silent 0.5 s into the track (paper/failure.toml: 3 s, after the decay)


def _network(rho: float) -> list[str]:
    """The network study's trial at ``rho`` (paper/network.toml: initial errors, 10 ± 5 ms), on a 6 s track."""
    exp = load_experiment(resolve_name("network"))
    trial = next(t for t in exp.trials if t.name == f"rho{rho:.1f}")
    return [*trial.overrides, "leader.duration_s=6.0", _END.format(5.0 + 6.0 + 0.5)]


_RUNS: dict[str, tuple[str, list[str]]] = {
    "T16": ("formation.toml", [_END.format(5.0 + 16.0 + 0.5)]),
    "S9": ("paper/speed_course.toml", ["leader.duration_s=9.0", _END.format(5.0 + 9.0 + 0.5)]),
    "rho1": ("formation.toml", _network(1.0)),
    "rho0.4": ("formation.toml", _network(0.4)),
    "failure": ("formation.toml", [*_network(1.0), f'failure=[{{robot = 2, t_s = {_FAIL_T_S}, kind = "silent"}}]']),
    # Fig. 7 over the loss's realisations (the extended suite): fleet.seed draws netem's losses (and the lab's
    # draughts and unit spread, which move the ρ = 1 decay by < 0.2 %: 0.681 / 0.680 s at seeds 1 / 2).
    **{f"rho0.4-seed{k}": ("formation.toml", [*_network(0.4), f"fleet.seed={k}"]) for k in (2, 3, 4, 5)},
}


class _Fleet:
    """Flies each of ``_RUNS`` once, on first use, and hands out its analysis Trial."""

    def __init__(self, root) -> None:
        self.root = root
        self.kids = Children()
        self.trials: dict[str, Trial] = {}

    def __call__(self, name: str) -> Trial:
        if name not in self.trials:
            out = self.root / name
            scenario, overrides = _RUNS[name]
            args = ["-m", "formflight", "up", str(SCENARIOS / scenario), "--out", str(out), "--no-progress"]
            for o in overrides:
                args += ["--set", o]
            log = self.root / f"{name}.log"
            rc = self.kids.start(args, log=log).wait(timeout=400)
            assert rc == 0, log.read_text()[-6000:]
            (study,) = discover(out)
            (trial,) = study.trials
            assert trial.complete and trial.scen.world.preset == "lab"
            self.trials[name] = trial
        return self.trials[name]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    f = _Fleet(tmp_path_factory.mktemp("findings"))
    try:
        yield f
    finally:
        f.kids.kill_all()


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(600)
def test_fig5b_leader_median_on_the_16_s_trial(fleet):
    """Fig. 5b: the leader's median 3-D tracking error on the paper's course in 16 s. Measured 0.280 cm (the
    paper: 2.7 cm; what is left is mostly the aerodynamics' lag behind the learnt drag, docs/control.md §6a).
    Bounded from below too: the ideal plant gives 0.01 cm, so a run that lost the lab's physics fails here."""
    tr = fleet("T16")
    med = median_tracking_error([tr], tr.scen.leader_id)
    print(f"Fig. 5b: leader median {med * 100:.3f} cm", file=sys.stderr)
    assert 0.0019 < med < 0.0042


@pytest.mark.timeout(600)
def test_fig4_formation_past_3_mps_and_6_mps2(fleet):
    """Fig. 4: the formation on the figure-eight in 9 s, planned 3.47 m/s and 6.24 m/s². Measured: every
    robot's p95 3.48-3.75 cm, worst pair's shape RMS 0.45 cm (from 2 s into the track, as summary.json; the
    issue's targets: 10 cm and 5 cm)."""
    tr = fleet("S9")
    vmax, amax = planned_peaks(tr.run, tr.scen.leader_id, tr.t0_ns, tr.t1_ns)
    p95 = {i: float(np.percentile(tr.tracking_error(i)[1], 95)) for i in tr.ids}
    shape = {}
    for k, i in enumerate(tr.ids):
        for j in tr.ids[k + 1:]:
            _, e, _ = pair_shape_error(tr.run, tr.shape, i, j, tr.t0_ns + 2 * _NS, tr.t1_ns)
            shape[(i, j)] = float(np.sqrt(np.mean(e**2)))
    print(f"Fig. 4: {vmax:.2f} m/s, {amax:.2f} m/s²; p95 (cm) { {i: round(v * 100, 2) for i, v in p95.items()} }; "
          f"worst pair shape RMS {max(shape.values()) * 100:.2f} cm", file=sys.stderr)
    assert vmax > 3.0 and amax > 6.0
    assert max(p95.values()) < 0.056 and max(shape.values()) < 0.0068


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(600)
def test_fig6_shape_error_stays_flat_while_tracking_error_grows(fleet):
    """Fig. 6: the paper's course in 16 s and the figure-eight in 9 s merged, every robot-sample (the report's
    motion_samples): the slopes of the tracking error and of the shape error against planned speed and
    acceleration. Measured: tracking 0.79 cm per m/s and 0.47 cm per m/s², shape 0.37 and 0.20 (ratios 0.47
    and 0.42; the same at the start of stop 17: the 0.40 and 0.35 written here before were older). The
    report's verdict "relatively constant" is a ratio below 0.5 (tighter than 1.5x here)."""
    samples = [motion_samples(fleet(n)) for n in ("T16", "S9")]
    merged = {k: np.concatenate([s[k] for s in samples]) for k in samples[0]}
    sl = motion_slopes(merged)
    ts, ss = sl["track_slope_per_speed"], sl["shape_slope_per_speed"]
    ta, sa = sl["track_slope_per_accel"], sl["shape_slope_per_accel"]
    print(f"Fig. 6: tracking {ts * 100:.3f} cm per m/s, shape {ss * 100:.3f} (ratio {ss / ts:.3f}); "
          f"per m/s²: {ta * 100:.3f} vs {sa * 100:.3f} (ratio {sa / ta:.3f})", file=sys.stderr)
    assert 0.0053 < ts < 0.012 and 0.0031 < ta < 0.0071  # it grows, by about what it measured
    assert abs(ss / ts) < 0.5 and abs(sa / ta) < 0.5


def _fig7(fits: dict) -> str:
    return ", ".join(f"{n}: τ {f['tau_s']:.3f} s, {f['e0_m'] * 100:.1f} → {f['e_end_m'] * 100:.2f} cm"
                     for n, f in fits.items())


@pytest.mark.timeout(600)
def test_fig7_decay_time_is_the_same_for_every_rho(fleet):
    """Fig. 7: the formation's shape error from a large initial error decays at ρ = 0.4 about as fast as at ρ = 1
    (τ of A·exp(−t/τ) + C, the report's formation_decay), and converges. One realisation of the losses (seed 1):
    measured τ 0.681 s and 1.050 s, max/min 1.541, asserted below 1.81 (1.5x the spread); 71.1 cm → 0.49 cm
    and 2.26 cm (asserted below 3.4 cm). The decay at ρ = 0.4 depends on which plans are lost: τ 0.77-1.05 s
    over five seeds (the extended suite's test below holds the paper's claim on their mean). Before stop 18
    this realisation gave 0.746 s — the ground hold went out 5x as often then, shifting every later loss
    draw (docs/performance.md); the flight itself is the same to the bit."""
    fits = {n: formation_decay(fleet(n)) for n in ("rho1", "rho0.4")}
    taus = np.array([f["tau_s"] for f in fits.values()])
    ratio = taus.max() / taus.min()
    print(f"Fig. 7: {_fig7(fits)}; max/min τ {ratio:.3f}", file=sys.stderr)
    assert np.all(np.isfinite(taus)) and ratio < 1.0 + 1.5 * 0.541
    assert np.all((taus > 0.45) & (taus < 1.6))
    for f in fits.values():
        assert f["e_end_m"] < 0.034 < 0.25 * f["e0_m"]


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(900)
def test_fig7_the_same_decay_over_five_realisations_of_the_losses(fleet):
    """Fig. 7 over the losses' realisations: at ρ = 0.4, seeds 1-5, against ρ = 1. Measured τ 1.050, 1.036, 0.944,
    0.817, 0.766 s against 0.681 s: the mean's ratio 1.355, asserted below 1.5 (the report's "same rate"; the
    paper: "the same decay rate ... regardless of the rate of communications failure" — here within 1.5, slower
    by a third on average); every seed converges (end 0.32-2.26 cm, asserted below 3.4 cm)."""
    base = formation_decay(fleet("rho1"))
    fits = {n: formation_decay(fleet(n)) for n in ("rho0.4", *(f"rho0.4-seed{k}" for k in (2, 3, 4, 5)))}
    taus = np.array([f["tau_s"] for f in fits.values()])
    print(f"Fig. 7 over seeds: ρ = 1 τ {base['tau_s']:.3f} s; {_fig7(fits)}; mean τ / τ(ρ = 1) "
          f"{taus.mean() / base['tau_s']:.3f}", file=sys.stderr)
    assert np.all(np.isfinite(taus)) and taus.mean() / base["tau_s"] < 1.5
    assert all(f["e_end_m"] < 0.034 < 0.25 * f["e0_m"] for f in fits.values())


@pytest.mark.timeout(600)
def test_fig8_decay_ratio_with_and_without_the_failure(fleet):
    """Fig. 8: robot 2 falls silent 0.5 s into the track, while the errors still decay; the remaining pairs'
    errors decay at the same rate as in the same run without the failure (the report's pair_decay), and stay
    as small afterwards. Measured τ ratios (failure/baseline) {1,3}: 1.0011, {1,4}: 1.0046, {3,4}: 0.9998; mean
    error from the failure to the track end, failure/baseline: 1.000-1.008. Asserted: within 2 % of 1 (1.5x the
    largest deviation would be 0.7 %; the report's "same rate" is within [1/1.5, 1.5]). Robots 3 and 4 drop
    robot 2's weight after the failure timeout (1 s, measured 1.00 s)."""
    fail, base = fleet("failure"), fleet("rho1")
    t_f = int(_FAIL_T_S * _NS)
    ratios, after = {}, {}
    for i, j in ((1, 3), (1, 4), (3, 4)):
        ratios[(i, j)] = pair_decay(fail, i, j)["tau_s"] / pair_decay(base, i, j)["tau_s"]
        means = []
        for tr in (fail, base):
            t, e = tr.pair_error(i, j)
            means.append(float(np.mean(e[t >= t_f])))
        after[(i, j)] = means[0] / means[1]
    det = failure_detected_s(fail, 2, t_f)
    print("Fig. 8: τ ratios " + ", ".join(f"{{{i},{j}}}: {r:.4f}" for (i, j), r in ratios.items())
          + "; mean error after the failure, ratio " + ", ".join(f"{{{i},{j}}}: {r:.3f}" for (i, j), r in after.items())
          + f"; weight of robot 2 dropped after {det} s", file=sys.stderr)
    for r in ratios.values():
        assert abs(r - 1.0) < 0.02
    for r in after.values():
        assert r < 1.02
    timeout = fail.scen.formation.failure_timeout_s
    assert set(det) >= {3, 4} and all(timeout <= det[i] <= timeout + 0.15 for i in (3, 4))
