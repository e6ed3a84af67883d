"""The ``formflight`` command: argparse lives here, at the edge; every subcommand calls a typed main."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main"]


def _up(argv: Sequence[str]) -> int:
    from formflight.tools.launch import PIN_MODES, STAR_FROM_ROBOTS, TOPOLOGIES, LaunchConfig, launch
    from formflight.wire.scenario import DEFAULT_SCENARIO, ScenarioError

    ap = argparse.ArgumentParser(prog="formflight up", description="run a whole fleet on this machine")
    ap.add_argument("scenario", nargs="?", default=None,
                    help="scenario TOML file or shipped name (formation, single, paper/speed, ...; default: formation)")
    ap.add_argument("--out", default=None, help="run folder (default: runs/<fleet>-<time>)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scenario key with a TOML value, e.g. leader.duration_s=10")
    ap.add_argument("--realtime", action="store_true", help="run on the wall clock (fleet.clock = realtime)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--secure", action="store_true",
                    help="mutual TLS and access control: per-run certificates, a router, every process its client")
    ap.add_argument("--topology", choices=TOPOLOGIES, default="auto",
                    help="peers: a mesh (the world listens); router: a star, one plain router on loopback, every "
                         f"process its client; auto (default): the star from {STAR_FROM_ROBOTS} robots "
                         "(docs/performance.md)")
    ap.add_argument("--router", dest="topology", action="store_const", const="router",
                    help="the same as --topology router")
    ap.add_argument("--log-level", default="INFO")
    ap.add_argument("--json", dest="as_json", action="store_true",
                    help="print summary.json on stdout (instead of the summary lines on stderr)")
    ap.add_argument("--foxglove", action="store_true", help="also write foxglove.mcap beside run.mcap")
    ap.add_argument("--view", action="store_true",
                    help="serve the fleet live to Foxglove (WebSocket); the flight waits for the view")
    ap.add_argument("--view-port", type=int, default=8765, help="port of --view (default 8765; 0: any free port)")
    ap.add_argument("--view-host", default="127.0.0.1", help="address of --view (default 127.0.0.1)")
    ap.add_argument("--pin-cpus", choices=PIN_MODES, default="auto",
                    help="pin each process to one CPU, round robin (auto: a lockstep fleet of more processes than "
                         "CPUs; docs/decisions.md)")
    ap.add_argument("--agent-nice", type=int, choices=range(20), metavar="0-19", default=None,
                    help="the agents' CPU niceness (default: 19 in realtime, so the world keeps the wall clock "
                         "on a loaded host; 0 in lockstep; docs/decisions.md)")
    ap.add_argument("--view-wait", action="store_true",
                    help="with --view: start the flight only once a Foxglove client has subscribed")
    a = ap.parse_args(argv)
    scen_path = a.scenario or DEFAULT_SCENARIO
    overrides = list(a.overrides) + (["fleet.clock=\"realtime\""] if a.realtime else [])
    try:
        from formflight.wire.scenario import load_scenario

        scen = load_scenario(scen_path, overrides)
    except ScenarioError as e:
        print(f"formflight up: scenario refused: {e}", file=sys.stderr)
        return 2
    out = Path(a.out) if a.out else Path("runs") / f"{scen.fleet.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    rc = launch(LaunchConfig(scenario_path=scen_path, out_dir=out, overrides=tuple(overrides),
                             progress=not a.no_progress, log_level=a.log_level, view=a.view or a.view_wait,
                             view_host=a.view_host, view_port=a.view_port, view_wait=a.view_wait,
                             foxglove=a.foxglove, print_summary=not a.as_json, secure=a.secure, topology=a.topology,
                             pin_cpus=a.pin_cpus, agent_nice=a.agent_nice))
    if a.as_json and (out / "summary.json").exists():
        print((out / "summary.json").read_text())
    return rc


def _bench(argv: Sequence[str]) -> int:
    from formflight.tools.bench import main as bench_main

    return bench_main(argv)


def _report(argv: Sequence[str]) -> int:
    """``formflight report`` (tools/report.py), plus ``--json``: what it wrote, as JSON on stdout — the
    markdown page, the figures and the claims table read back from the page."""
    import importlib
    import json

    argv = list(argv)
    as_json = "--json" in argv
    if as_json:
        argv.remove("--json")
    rc = importlib.import_module("formflight.tools.report").cli(argv)
    if not as_json or rc != 0 or any(a in ("-h", "--help") for a in argv):
        return rc
    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("source")
    ap.add_argument("--out")
    ap.add_argument("--markdown")
    a, _ = ap.parse_known_args(argv)
    out = Path(a.out) if a.out else Path(a.source) / "report"
    md = Path(a.markdown) if a.markdown else out / "results.md"
    claims = []
    for line in md.read_text().splitlines() if md.exists() else []:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and len(cells) == 4 and cells[0] not in ("claim", "---"):
            claims.append(dict(zip(("claim", "paper", "ours", "verdict"), cells, strict=True)))
    print(json.dumps({"markdown": str(md), "figures": sorted(str(p) for p in out.glob("*.png")),
                      "claims": claims}, indent=2))
    return rc


def _delegate(module: str, func: str = "cli"):
    def run(argv: Sequence[str]) -> int:
        import importlib

        return getattr(importlib.import_module(f"formflight.{module}"), func)(list(argv))

    return run


_COMMANDS = {
    "up": (_up, "run a whole fleet locally (world, recorder, netem, every agent)"),
    "world": (_delegate("world.process"), "run the world process alone"),
    "agent": (_delegate("agent.process"), "run one robot's agent process alone"),
    "record": (_delegate("tools.record"), "run the MCAP recorder alone"),
    "netem": (_delegate("netem.process"), "run the network emulator alone"),
    "router": (_delegate("tools.router"), "run a Zenoh router, the hub of a fleet on several machines"),
    "change": (_delegate("tools.change"), "publish a run-time change of formation on formation/change"),
    "experiment": (_delegate("tools.experiment"), "run one of the paper's studies (speed, network, failure)"),
    "report": (_report, "draw the paper's figures and results.md from run folders"),
    "replay": (_delegate("tools.replay"), "republish a recorded run on Zenoh with its timing"),
    "inspect": (_delegate("tools.inspect_run"), "channels, counts, rates and time span of a run"),
    "certs": (_delegate("tools.certs"), "make a fleet CA and one certificate per process"),
    "scenario": (_delegate("tools.scenario_gen"), "write a scenario TOML for N robots (grid, line, ring, wedge)"),
    "bench": (_bench, "print speed figures (min snap, SE(3), world step, lockstep RTF)"),
    "validate": (_delegate("tools.validate"), "cross-check the plant against RotorPy (open and closed loop)"),
    "export": (_delegate("tools.export"), "export a run: `export foxglove RUN` writes an MCAP Foxglove opens"),
    "view": (_delegate("tools.view"), "serve a fleet live to Foxglove over its WebSocket protocol"),
    "render": (_delegate("tools.render"), "render a run to a video with MuJoCo's offscreen renderer"),
    "compose": (_delegate("tools.compose"), "write the compose file of a scenario (one service per robot)"),
    "image": (_delegate("tools.image"), "build the fleet's container image with podman from Debian packages"),
    "health": (_delegate("tools.compose", "health_cli"), "exit 0 when a fleet process is up (a healthcheck)"),
}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-V", "--version"):
        from formflight import __version__

        print(f"formflight {__version__}")
        return 0
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: formflight COMMAND [ARGS]\n\ncommands:")
        for name, (_, help_) in _COMMANDS.items():
            print(f"  {name:<10} {help_}")
        return 0 if argv else 2
    cmd = _COMMANDS.get(argv[0])
    if cmd is None:
        print(f"formflight: unknown command {argv[0]!r} (try formflight --help)", file=sys.stderr)
        return 2
    try:
        return cmd[0](argv[1:])
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
