"""The report's figures (the paper's Figs. 5–8, and the formation-change and separation figures of issue 13):
one function per figure, each returning a matplotlib Figure.

The caller saves it (``fig.savefig(path, dpi=...)``): nothing here writes a file, chooses a backend or
changes logging or global rcParams. Figures are built on :class:`matplotlib.figure.Figure` itself, not
through pyplot, so there is no global figure registry to fill and nothing to close. The measures come
from tools.analysis; what each figure shows is defined in tools.report's docstring. Errors are drawn in cm.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from matplotlib.figure import Figure

from formflight.tools.analysis import (
    PAPER_MEDIAN_M,
    Trial,
    binned,
    change_windows,
    fit_decay,
    formation_error,
    moving_shape_series,
    pair_distance_series,
)

__all__ = ["fig5a_paths", "fig5b_leader_error_icdf", "fig6_error_vs_speed_accel", "fig7_shape_error_vs_rho",
           "fig8_failure_pairs", "fig_pair_distances", "fig_moving_shape_error"]

_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink",
            "tab:gray", "tab:olive", "tab:cyan")
_GRID_ALPHA = 0.3


def _colour(k: int) -> str:
    return _COLOURS[k % len(_COLOURS)]


def _grid(*axes) -> None:
    # Set on each axes rather than through rcParams, so a caller's own style is left alone.
    for ax in axes:
        ax.grid(True, alpha=_GRID_ALPHA)


def fig5a_paths(tr: Trial) -> Figure:
    """Fig. 5a: every robot's desired (its plan in force, thin dashed) and actual (truth, bold) path over
    the track window, in 3-D."""
    fig = Figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    for k, i in enumerate(tr.ids):
        _, p, d = tr.paths(i)
        c = _colour(k)
        ax.plot(d[:, 0], d[:, 1], d[:, 2], color=c, lw=0.8, ls="--", alpha=0.9)
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=c, lw=2.2, alpha=0.75, label=f"robot {i}")
    ax.plot([], [], color="k", lw=0.8, ls="--", label="desired (thin)")
    ax.plot([], [], color="k", lw=2.2, label="actual (bold)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(f"Fig. 5a: desired vs actual paths, {tr.name} "
                 f"({tr.scen.leader.duration_s:g} s course)")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return fig


def fig5b_leader_error_icdf(trials: list[Trial], highlight: Trial) -> Figure:
    """Fig. 5b: the inverse CDF of the leader's tracking error, one curve per trial, ``highlight`` bold
    with its median marked; the paper's median as a reference line."""
    fig = Figure(figsize=(7, 4.5))
    ax = fig.subplots()
    _grid(ax)
    for k, tr in enumerate(trials):
        e = np.sort(tr.tracking_error(tr.scen.leader_id)[1]) * 100
        q = (np.arange(1, len(e) + 1) - 0.5) / len(e)
        bold = tr is highlight
        med = float(np.median(e))
        ax.plot(q, e, color=_colour(k), lw=2.4 if bold else 1.0, label=f"{tr.name} (median {med:.2f} cm)")
        if bold:
            ax.plot([0.5], [med], "ko", ms=6, zorder=5)
            ax.annotate(f"{tr.name} median {med:.2f} cm", (0.5, med), xytext=(0.08, med * 4),
                        arrowprops={"arrowstyle": "->"}, fontsize=9)
    ax.axhline(PAPER_MEDIAN_M * 100, color="k", ls=":", lw=1, label="paper's median 2.7 cm")
    ax.axvline(0.5, color="gray", lw=0.6)
    ax.set_xlabel("cumulative probability")
    ax.set_ylabel("leader 3-D tracking error (cm, log)")
    ax.set_xlim(0, 1)
    ax.set_yscale("log")  # trials span three decades of error
    ax.set_title("Fig. 5b: inverse CDF of the leader's tracking error")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


def fig6_error_vs_speed_accel(samples: Mapping[str, np.ndarray], title: str) -> Figure:
    """Fig. 6: mean ± 1 std of the tracking and shape errors in 12 bins of planned speed (left) and
    planned acceleration (right); ``samples`` from :func:`tools.analysis.motion_samples`."""
    fig = Figure(figsize=(11, 4.2))
    axes = fig.subplots(1, 2)
    _grid(*axes)
    for ax, key, unit in ((axes[0], "speed", "planned speed (m/s)"), (axes[1], "accel", "planned acceleration (m/s²)")):
        x = samples[key]
        # Up to the 99.5th percentile: a few samples at the very peak would stretch the axis.
        edges = np.linspace(0.0, max(float(np.percentile(x, 99.5)), 1e-3), 13)
        for what, colour, ls, label in (("track", "tab:blue", "-", "tracking error"),
                                        ("shape", "tab:red", "--", "shape error")):
            c, m, s, _n = binned(x, samples[what], edges)
            ok = np.isfinite(m)
            ax.plot(c[ok], m[ok] * 100, color=colour, ls=ls, lw=2, label=f"{label} (mean)")
            ax.fill_between(c[ok], np.maximum(m[ok] - s[ok], 0) * 100, (m[ok] + s[ok]) * 100, color=colour,
                            alpha=0.2, label=f"{label} (±1 std)")
        ax.set_xlabel(unit)
        ax.set_ylabel("error (cm)")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def fig7_shape_error_vs_rho(trials: list[Trial],
                            fits: Mapping[str, Mapping[str, float]] | None = None) -> Figure:
    """Fig. 7: the formation shape error from the track start, one curve per trial (labelled by ρ), with
    its fitted A·exp(−t/τ) + C dotted; ``fits`` by trial name (:func:`tools.analysis.formation_decay`),
    fitted here when not given."""
    fig = Figure(figsize=(7.5, 4.5))
    ax = fig.subplots()
    _grid(ax)
    for k, tr in enumerate(trials):
        t, e = formation_error(tr)
        f = fits[tr.name] if fits is not None else fit_decay(t, e)
        c = _colour(k)
        tau = f"τ = {f['tau_s']:.2f} s" if np.isfinite(f["tau_s"]) else "no decay fit"
        ax.plot(t, e * 100, color=c, lw=1.6, label=f"ρ = {tr.rho:g} ({tau})")
        if np.isfinite(f["tau_s"]):
            ax.plot(t, (f["A"] * np.exp(-(t - t[0]) / f["tau_s"]) + f["C"]) * 100, color=c, lw=0.8, ls=":")
    ax.set_xlabel("time from the track start (s)")
    ax.set_ylabel("mean shape error over pairs (cm)")
    ax.set_ylim(bottom=0)
    ax.set_title("Fig. 7: convergence to the shape; ρ = message success probability")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def fig8_failure_pairs(failure: Trial, baseline: Trial | None, failed: int) -> Figure:
    """Fig. 8: the shape error of the pairs {leader, failed}, {failed, b} and {leader, b} from the track
    start, with the failure and in the baseline; the failure time dotted."""
    others = [i for i in failure.ids if i != failed]
    a = failure.scen.leader_id
    b = next((i for i in others if i != a), a)
    pairs = [(a, failed), (failed, b), (a, b)]
    fig = Figure(figsize=(13, 3.8))
    axes = fig.subplots(1, 3, sharey=False)
    _grid(*axes)
    t_fail = next(f.t_s for f in failure.scen.failure if f.robot == failed) - failure.scen.leader.start_s
    for ax, (i, j), tag in zip(axes, pairs, "abc", strict=True):
        for tr, colour, label in ((failure, "tab:red", "failure"), (baseline, "tab:blue", "baseline")):
            if tr is None:
                continue
            t, e = tr.pair_error(i, j)
            ax.plot((t - tr.t0_ns) * 1e-9, e * 100, color=colour, lw=1.5, label=label)
        ax.axvline(t_fail, color="k", ls=":", lw=1, label=f"t_s = {t_fail:g} s")
        ax.set_title(f"Fig. 8{tag}: pair {{{i}, {j}}}")
        ax.set_xlabel("time from the track start (s)")
        ax.set_ylabel("error from s (cm)")
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _shade_changes(ax, windows) -> None:
    for k, (a, b) in enumerate(windows):
        ax.axvspan(a, b, color="tab:gray", alpha=0.15, lw=0, label="formation change" if k == 0 else None)


def fig_pair_distances(tr: Trial) -> Figure:
    """Every pair's distance between centres (truth) over the run against ``formation.min_separation_m``
    (and the distance the plans keep, min_separation + margin), formation changes shaded."""
    fig = Figure(figsize=(9, 4.5))
    ax = fig.subplots()
    _grid(ax)
    for k, ((i, j), (t, d)) in enumerate(sorted(pair_distance_series(tr).items())):
        ax.plot(t, d, color=_colour(k), lw=1.3, label=f"{{{i}, {j}}} (closest {d.min():.2f} m)")
    f = tr.scen.formation
    d_min = tr.scen.min_separation_m
    ax.axhline(d_min, color="k", lw=1.5, label=f"min_separation {d_min:.2f} m")
    if f is not None and f.separation:
        ax.axhline(d_min + f.separation_margin_m, color="k", lw=0.8, ls="--",
                   label=f"kept by the plans {d_min + f.separation_margin_m:.2f} m")
    _shade_changes(ax, change_windows(tr))
    ax.set_xlabel("time from the track start (s)")
    ax.set_ylabel("distance between centres (m)")
    ax.set_ylim(0, None)
    ax.set_title(f"Pair distances, {tr.name}")
    ax.legend(fontsize=7, ncol=2, loc="lower left")
    fig.tight_layout()
    return fig


def fig_moving_shape_error(tr: Trial) -> Figure:
    """Every pair's shape error ‖(p_j − p_i) − s_ij(t)‖ (truth) over the track against the moving target
    s(t) of the shape schedule, formation changes shaded (log scale)."""
    fig = Figure(figsize=(9, 4.5))
    ax = fig.subplots()
    _grid(ax)
    for k, ((i, j), (t, e)) in enumerate(sorted(moving_shape_series(tr).items())):
        ax.plot(t, np.maximum(e * 100, 1e-3), color=_colour(k), lw=1.3, label=f"{{{i}, {j}}}")
    _shade_changes(ax, change_windows(tr))
    ax.set_xlabel("time from the track start (s)")
    ax.set_ylabel("shape error against s(t) (cm, log)")
    ax.set_yscale("log")
    ax.set_title(f"Shape error against the moving target s(t), {tr.name}")
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    fig.tight_layout()
    return fig
