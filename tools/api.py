"""The Python entry points behind ``formflight.fly`` and ``formflight.load_run`` (the same as
``formflight up`` and reading a run folder, for notebooks and scripts; docs/python.md).

A :class:`Run` is one run folder read back: the summary, the resolved scenario, per robot its
truth, state (the mocap estimate the agent saw), plan in force and commands as numpy arrays, the
events, and figures as matplotlib ``Figure`` objects. Nothing here picks a matplotlib backend or
touches the root logger: figures are built with ``matplotlib.figure.Figure`` (display them in a
notebook, or ``fig.savefig(...)``), and the fleet's processes log into the run folder.
"""

from __future__ import annotations

import json
import tempfile
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from formflight.tools.launch import LaunchConfig, launch
from formflight.tools.mcaplog import load_msgpack
from formflight.wire.scenario import Scenario, load_scenario, parse_scenario, scenario_path

__all__ = ["Run", "Samples", "fly", "load_run", "overrides_from_mapping"]

_NS = 1_000_000_000


def overrides_from_mapping(values: Mapping[str, Any] | None) -> list[str]:
    """``{"leader.duration_s": 10, "fleet.clock": "realtime"}`` → ``--set`` texts (values as TOML literals;
    JSON's numbers, strings, booleans and arrays are valid TOML)."""
    out = []
    for k, v in (values or {}).items():
        if v is None:
            raise ValueError(f"set[{k!r}]: None has no TOML value")
        out.append(f"{k}={json.dumps(v)}")
    return out


@dataclass(frozen=True)
class Samples:
    """One robot's samples of one kind, in time order: ``t_ns`` (n,) int64 fleet time, ``t_s`` in
    seconds, and one array per field (``p`` (n, 3) m, ``q`` (n, 4) ``[w, x, y, z]``, ...), also as
    attributes: ``run.truth[2].p``."""

    t_ns: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)

    def __getattr__(self, name: str) -> np.ndarray:
        try:
            return self.__dict__["fields"][name]
        except KeyError:
            raise AttributeError(name) from None

    @property
    def t_s(self) -> np.ndarray:
        return self.t_ns * 1e-9

    def __len__(self) -> int:
        return int(self.t_ns.size)

    def __repr__(self) -> str:
        shapes = ", ".join(f"{k}{tuple(v.shape)}" for k, v in self.fields.items())
        return f"Samples(n={len(self)}, {shapes})"


def _samples(rows: list[dict[str, Any]], names: tuple[str, ...]) -> Samples:
    """Rows of message maps as arrays; a field some messages lack (a command in ``off`` mode has no
    ``thrust``) is NaN there."""
    rows = sorted(rows, key=lambda d: d["t_ns"])
    out = {}
    for n in names:
        vals = [d.get(n) for d in rows]
        first = next((v for v in vals if v is not None), None)
        if first is None:
            continue
        if isinstance(first, str):
            out[n] = np.array(["" if v is None else v for v in vals])
            continue
        blank = np.full(np.shape(first), np.nan)
        out[n] = np.asarray([blank if v is None else v for v in vals], dtype=float)
    return Samples(np.array([d["t_ns"] for d in rows], dtype=np.int64), out)


class Run:
    """A run folder read back (``formflight.load_run``). Arrays are per robot id:

    - ``truth[i]``: ``p``, ``v``, ``q``, ``w``, ``f`` (rotor thrusts, N) — what the physics did;
    - ``state[i]``: ``p``, ``v``, ``q``, ``w`` — the mocap estimate robot i saw;
    - ``plan[i]``: ``p`` (n, 3) and ``yaw`` of robot i's plan in force at each of its truth samples
      (``plans[i]``: every plan it sent, ``(t_ns, PiecewisePolynomial)``);
    - ``command[i]``: ``thrust``, ``q_d``, ``w_d`` (attitude mode) or ``f`` (rotor mode), and ``mode``;
    - ``status[i]``: the status maps (flight phase, weights, plan ages, solve times), ``events``: every event.

    ``summary`` is summary.json (computed when the folder has none), ``scenario`` the resolved scenario.
    """

    def __init__(self, path: str | Path) -> None:
        p = Path(path)
        self.path = p.parent if p.suffix == ".mcap" else p
        self.mcap = self.path / "run.mcap"
        if not self.mcap.exists():
            raise FileNotFoundError(f"{self.path}: no run.mcap")

    def __repr__(self) -> str:
        return f"Run({str(self.path)!r}, robots={self.robot_ids})"

    # -- what was recorded -------------------------------------------------------------------------

    @cached_property
    def data(self) -> Any:
        """The shared reader's view (tools.rundata.RunData) the summary and the report use."""
        from formflight.tools.rundata import load_run as load_run_data

        return load_run_data(self.path)

    @cached_property
    def _by_kind(self) -> dict[str, dict[int, list[dict[str, Any]]]]:
        out: dict[str, dict[int, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
        for kind in ("truth", "state", "cmd"):
            for topic, _t, d in load_msgpack(self.mcap, f"*/*/{kind}/*"):
                out[kind][int(topic.rsplit("/", 1)[1])].append(d)
        return out

    @cached_property
    def scenario(self) -> Scenario:
        start = next((e for e in self.events if e.get("kind") == "run_start" and "scenario" in e.get("details", {})),
                     None)
        if start is not None:
            return parse_scenario(start["details"]["scenario"], source=str(self.mcap))
        return parse_scenario(json.loads((self.path / "scenario.json").read_text()), source=str(self.path))

    @cached_property
    def summary(self) -> dict[str, Any]:
        f = self.path / "summary.json"
        if f.exists():
            return json.loads(f.read_text())
        from formflight.tools.summary import summarise

        return summarise(self.data, self.scenario)

    @property
    def robot_ids(self) -> list[int]:
        return [r.id for r in self.scenario.robot]

    @property
    def events(self) -> list[dict[str, Any]]:
        return self.data.events

    @property
    def status(self) -> dict[int, list[dict[str, Any]]]:
        return dict(self.data.status)

    @property
    def plans(self) -> dict[int, list[tuple[int, Any]]]:
        return dict(self.data.plans)

    @cached_property
    def truth(self) -> dict[int, Samples]:
        return {i: _samples(r, ("p", "v", "q", "w", "f")) for i, r in sorted(self._by_kind["truth"].items())}

    @cached_property
    def state(self) -> dict[int, Samples]:
        return {i: _samples(r, ("p", "v", "q", "w")) for i, r in sorted(self._by_kind["state"].items())}

    @cached_property
    def command(self) -> dict[int, Samples]:
        return {i: _samples(r, ("mode", "thrust", "q_d", "w_d", "f")) for i, r in sorted(self._by_kind["cmd"].items())}

    @cached_property
    def plan(self) -> dict[int, Samples]:
        out = {}
        for i, tr in self.truth.items():
            x = self.data.plan_in_force(i, tr.t_ns)
            out[i] = Samples(tr.t_ns, {"p": x[:, :3], "yaw": x[:, 3]})
        return out

    def tracking_error(self, i: int) -> Samples:
        """Robot i's ‖p_truth − p_plan‖ (m) at each truth sample (NaN before its first plan)."""
        e = np.linalg.norm(self.truth[i].p - self.plan[i].p, axis=1)
        return Samples(self.truth[i].t_ns, {"error_m": e})

    # -- figures (matplotlib Figure objects; no backend is chosen here) ---------------------------

    def _figure(self, **kw: Any) -> Any:
        from matplotlib.figure import Figure

        return Figure(**{"figsize": (7, 4), "layout": "constrained", **kw})

    def tracking_error_figure(self) -> Any:
        """Each robot's tracking error against its plan in force over fleet time (cm)."""
        fig = self._figure()
        ax = fig.add_subplot()
        for i in self.truth:
            e = self.tracking_error(i)
            ax.plot(e.t_s, e.error_m * 100, lw=0.8, label=f"robot {i}")
        for x in (self.scenario.leader.start_s, self.scenario.track_end_s):
            ax.axvline(x, color="0.6", lw=0.8, ls="--")
        ax.set(xlabel="fleet time (s)", ylabel="tracking error (cm)", title="tracking error vs the plan in force")
        ax.legend(loc="best", fontsize="small")
        return fig

    def shape_error_figure(self) -> Any:
        """Every pair's shape error ‖(p_j − p_i) − s_ij‖ from truth over fleet time (cm), against the moving
        target s_ij(t) when the formation changes shape."""
        from formflight.tools.metrics import formation_target, pair_shape_error

        fig = self._figure()
        ax = fig.add_subplot()
        ids = [r.id for r in self.scenario.vehicle_robots if r.id in self.truth]
        if self.scenario.formation is not None:
            target = formation_target(self.scenario, self.data)
            for a, i in enumerate(ids):
                for j in ids[a + 1:]:
                    t, e, _ey = pair_shape_error(self.data, target, i, j, 0, 2**62)
                    ax.plot(t * 1e-9, e * 100, lw=0.8, label=f"{i}-{j}")
        ax.set(xlabel="fleet time (s)", ylabel="shape error (cm)", title="pair shape error")
        ax.legend(loc="best", fontsize="small", ncols=2)
        return fig

    # -- the paper's figures, drawn by the report's own functions (tools/figures.py, tools/analysis.py) --

    @cached_property
    def trial(self) -> Any:
        """This run as the report's ``tools.analysis.Trial`` (what tools/figures.py draws from)."""
        from formflight.tools import analysis

        return analysis.Trial(self.path.name, "single", self.path, self.scenario, self.data)

    def fig5a_paths(self) -> Any:
        """Fig. 5a: the paths flown against the plans, from above (tools.figures.fig5a_paths)."""
        from formflight.tools import figures

        return figures.fig5a_paths(self.trial)

    def fig5b_leader_error_icdf(self) -> Any:
        """Fig. 5b: the leader's tracking error distribution against the paper's median."""
        from formflight.tools import figures

        return figures.fig5b_leader_error_icdf([self.trial], self.trial)

    def fig6_error_vs_speed_accel(self) -> Any:
        """Fig. 6: tracking error against planned speed and acceleration."""
        from formflight.tools import analysis, figures

        return figures.fig6_error_vs_speed_accel(analysis.motion_samples(self.trial),
                                                 f"Fig. 6: error vs planned speed and acceleration, {self.path.name}")

    def fig7_shape_error_vs_rho(self) -> Any:
        """Fig. 7: the formation's shape error from the track start, with its exponential fit."""
        from formflight.tools import figures

        return figures.fig7_shape_error_vs_rho([self.trial])

    def fig8_failure_pairs(self, baseline: Run | None = None) -> Any:
        """Fig. 8: the pairs around the robot that failed (this run needs a ``[[failure]]``); ``baseline``
        the same scenario flown without it."""
        from formflight.tools import figures

        if not self.scenario.failure:
            raise ValueError(f"{self.path}: the scenario has no [[failure]]: there is no Fig. 8 of it")
        return figures.fig8_failure_pairs(self.trial, baseline.trial if baseline is not None else None,
                                          self.scenario.failure[0].robot)

    # -- other views of the same run --------------------------------------------------------------

    def export_foxglove(self, out: str | Path | None = None) -> Path:
        """Write ``foxglove.mcap`` (``formflight export foxglove``); returns its path."""
        from formflight.tools.export import export_foxglove

        return export_foxglove(self.path, out).path

    def render(self, out: str | Path | None = None, **cfg: Any) -> Path:
        """Render the flight to an MP4 (``formflight render``; ``cfg``: RenderConfig fields)."""
        from formflight.tools.render import RenderConfig, render_video

        return render_video(self.path, out or self.path / "flight.mp4", RenderConfig(**cfg)).path

    def keyframes(self, out: str | Path | None = None, n: int = 6) -> Path:
        """A PNG strip of ``n`` rendered frames across the track."""
        from formflight.tools.render import keyframe_strip

        return keyframe_strip(self.path, out or self.path / "keyframes.png", n=n)


def fly(scenario: str | Path | None = None, set: Mapping[str, Any] | None = None,  # noqa: A002 - the CLI's name
        out: str | Path | None = None, progress: bool = False, log_level: str = "WARNING",
        foxglove: bool = False) -> Run:
    """Fly a scenario through the real processes (world, recorder, netem, agents) and read the run back.

    ``scenario``: a TOML path or a shipped name (default ``formation``); ``set``: overrides by key;
    ``out``: the run folder (default: a new temporary folder); ``foxglove``: also write foxglove.mcap.
    Raises ScenarioError before anything starts when the scenario is refused, RuntimeError naming the
    run folder when the run fails.
    """
    overrides = tuple(overrides_from_mapping(set))
    path = scenario_path(scenario)
    scen = load_scenario(path, overrides)
    run_dir = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix=f"formflight-{scen.fleet.name}-"))
    rc = launch(LaunchConfig(scenario_path=path, out_dir=run_dir, overrides=overrides, progress=progress,
                             log_level=log_level, foxglove=foxglove, print_summary=False))
    if rc != 0:
        raise RuntimeError(f"run failed (status {rc}); its folder, with every process's log: {run_dir}")
    return load_run(run_dir)


def load_run(path: str | Path) -> Run:
    """A run folder (or its ``run.mcap``) read back as a :class:`Run`."""
    return Run(path)
