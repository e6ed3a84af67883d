"""``formflight compose SCENARIO``: the compose file of a fleet, written from its scenario (one service
per robot), so the fleet is never written down twice; and ``formflight health``, the containers'
healthcheck.

Services: ``router`` (the hub), ``world``, ``recorder`` (the run into ``/runs``), ``netem`` when the
scenario has ``[netem]``, and ``agent-<id>`` for every robot. Every process is a Zenoh client of the
router. Start order does not matter: the clients retry their connect (``connect.timeout_ms``,
``connect.retry`` in ``deploy/zenoh/client.json5``) and the world starts the clock only when every
agent and the recorder are alive; on top of that the router and the world have healthchecks and
the others ``depends_on: condition: service_healthy`` (for engines that honour it).

``network="host"``: every container on the host's network, the router on ``127.0.0.1:<port>`` (one
host, or a test); ``"bridge"`` (default): the compose network, the router reached as
``router:7447`` and published on the host.

Secure by default (docs/security.md): mutual TLS with the access control, each service its own
certificate and ``zenoh/<name>.json5`` over ``tls/``. The certificates come from ``certs`` — a folder
made by ``formflight certs`` (mounted read-only at the same path) — or, without it, from a one-shot
``certs`` service that makes the fleet CA in the ``certs`` volume once (``--if-missing``) and every
other service waits for. ``insecure=True`` writes the plain-TCP fleet (the router with ``--insecure``),
for a trusted network only.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from formflight.shell.runtime import MATH_THREADS_ENV, REALTIME_AGENT_NICE
from formflight.wire.scenario import Scenario, ScenarioError, load_scenario, scenario_path, shipped_scenarios

__all__ = ["ComposeConfig", "compose", "compose_yaml", "cli", "health_cli", "IMAGE_ZENOH_DIR"]

IMAGE_ZENOH_DIR = "/app/deploy/zenoh"  # where the image keeps deploy/zenoh (deploy/Containerfile)


@dataclass(frozen=True)
class ComposeConfig:
    scenario: str  # a shipped name (formation, paper/speed, ...) or a TOML path (mounted into the containers)
    overrides: tuple[str, ...] = ()
    image: str = "formflight:latest"
    network: str = "bridge"  # bridge | host
    router_port: int = 7447
    runs: str = "runs"  # a named volume, or a host folder (an absolute path) for the run
    certs: Path | None = None  # certificates from a `formflight certs` folder; None: the certs service makes them
    insecure: bool = False  # plain TCP, no access control (a trusted network only)
    zenoh_dir: str = IMAGE_ZENOH_DIR
    extra: dict[str, Any] = field(default_factory=dict)


def _scenario_ref(cfg: ComposeConfig) -> tuple[str, list[str]]:
    """What the containers pass as --scenario, and the volume that brings a scenario file in."""
    if str(cfg.scenario) in shipped_scenarios():
        return str(cfg.scenario), []
    p = scenario_path(cfg.scenario).resolve()
    return f"/scenario/{p.name}", [f"{p}:/scenario/{p.name}:ro"]


def compose(cfg: ComposeConfig) -> dict[str, Any]:
    """The compose file as a dict (see the module doc). Raises ScenarioError for a refused scenario."""
    scen: Scenario = load_scenario(scenario_path(cfg.scenario), cfg.overrides)
    fleet = scen.fleet.name
    scen_arg, scen_vol = _scenario_ref(cfg)
    host = cfg.network == "host"
    secure = not cfg.insecure
    proto = "tls" if secure else "tcp"
    hub = f"{proto}/{'127.0.0.1' if host else 'router'}:{cfg.router_port}"
    sets = [x for o in cfg.overrides for x in ("--set", o)]
    made = secure and cfg.certs is None  # the certs service makes them in the `certs` volume
    certs = "/certs" if made else (str(Path(cfg.certs).resolve()) if secure else None)
    cert_vol = "certs:/certs:ro" if made else (f"{certs}:{certs}:ro" if certs else None)

    def zcfg(name: str) -> str:
        if certs:
            return f"{certs}/zenoh/{name}.json5"
        return f"{cfg.zenoh_dir}/{'router' if name == 'router' else 'client'}.json5"

    def base(name: str, command: list[str], depends: dict[str, str] | None, volumes: list[str]) -> dict[str, Any]:
        svc: dict[str, Any] = {"image": cfg.image, "command": command, "restart": "no",
                               "environment": {"PYTHONUNBUFFERED": "1", **MATH_THREADS_ENV}}
        if host:
            svc["network_mode"] = "host"
        deps = ({"certs": "service_completed_successfully"} if made else {}) | (depends or {})
        if deps:
            svc["depends_on"] = {k: {"condition": v} for k, v in deps.items()}
        vols = list(volumes) + ([cert_vol] if cert_vol else [])
        if vols:
            svc["volumes"] = vols
        return svc

    def client(sub: str, name: str) -> list[str]:
        return ["formflight", sub, "--connect", hub, "--mode", "client", "--zenoh-config", zcfg(name)]

    health = {"interval": "2s", "timeout": "15s", "retries": 30, "start_period": "2s"}
    services: dict[str, Any] = {}
    if made:
        router_ep = f"tls/{'127.0.0.1' if host else 'router'}:{cfg.router_port}"
        services["certs"] = {"image": cfg.image, "restart": "no", "environment": {"PYTHONUNBUFFERED": "1"},
                             "command": ["formflight", "certs", certs, "--if-missing", "--agents",
                                         str(max(scen.robot_ids)), "--fleet", fleet, "--san", "router",
                                         "--router", router_ep, "--router-listen", f"tls/0.0.0.0:{cfg.router_port}"],
                             "volumes": ["certs:/certs"], **({"network_mode": "host"} if host else {})}
    if secure:
        router_cmd = ["formflight", "router", "--certs", certs]
    else:
        router_cmd = ["formflight", "router", "--insecure", "--listen", f"tcp/0.0.0.0:{cfg.router_port}",
                      "--zenoh-config", zcfg("router")]
    services["router"] = base("router", router_cmd, None, [])
    services["router"]["healthcheck"] = {"test": ["CMD", "formflight", "health", "--tcp",
                                                  f"127.0.0.1:{cfg.router_port}"], **health}
    if not host:
        services["router"]["ports"] = [f"{cfg.router_port}:{cfg.router_port}"]
    require = ["--require", "recorder"] + (["--require", "netem"] if scen.netem is not None else [])
    services["world"] = base("world", [*client("world", "world"), "--scenario", scen_arg, *sets, *require],
                             {"router": "service_healthy"}, scen_vol)
    services["world"]["healthcheck"] = {"test": ["CMD", *client("health", "world"), "--fleet", fleet,
                                                 "--alive", "world"], **health}
    runs_target = "/runs"
    services["recorder"] = base("recorder", [*client("record", "recorder"), "--fleet", fleet, "--out",
                                             f"{runs_target}/run.mcap"],
                                {"router": "service_healthy"}, [f"{cfg.runs}:{runs_target}"])
    if scen.netem is not None:
        services["netem"] = base("netem", [*client("netem", "netem"), "--scenario", scen_arg, *sets],
                                 {"router": "service_healthy"}, scen_vol)
    # A compose fleet shares one host's CPUs: in realtime its agents yield them to the world, the fleet's clock,
    # as `formflight up` runs them (docs/decisions.md); in lockstep the world waits for every agent.
    nice = ["--nice", str(REALTIME_AGENT_NICE)] if scen.fleet.clock == "realtime" else []
    for r in scen.robot:
        services[f"agent-{r.id}"] = base(
            f"agent-{r.id}", [*client("agent", f"agent-{r.id}"), "--scenario", scen_arg, *sets, "--id", str(r.id),
                              *nice], {"world": "service_healthy"}, scen_vol)
    out: dict[str, Any] = {"name": f"formflight-{fleet}", "services": services}
    volumes = ({cfg.runs: {}} if not cfg.runs.startswith(("/", ".")) else {}) | ({"certs": {}} if made else {})
    if volumes:
        out["volumes"] = volumes
    out.update(cfg.extra)
    return out


def _yaml(x: Any, indent: int = 0) -> list[str]:
    """A small YAML writer for the compose dict (strings JSON-quoted, which YAML reads as they are)."""
    pad = "  " * indent
    lines: list[str] = []
    if isinstance(x, dict):
        for k, v in x.items():
            if isinstance(v, dict) and v:
                lines.append(f"{pad}{k}:")
                lines += _yaml(v, indent + 1)
            elif isinstance(v, list) and v and all(not isinstance(e, dict | list) for e in v):
                lines.append(f"{pad}{k}: [{', '.join(_scalar(e) for e in v)}]")
            elif isinstance(v, list) and v:
                lines.append(f"{pad}{k}:")
                lines += _yaml(v, indent + 1)
            else:
                lines.append(f"{pad}{k}: {_scalar(v)}")
    elif isinstance(x, list):
        for e in x:
            lines.append(f"{pad}- {_scalar(e)}")
    return lines


def _scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return str(v)
    if isinstance(v, dict) and not v:
        return "{}"
    if isinstance(v, list) and not v:
        return "[]"
    return json.dumps(str(v))


def compose_yaml(cfg: ComposeConfig) -> str:
    scen = cfg.scenario
    head = [f"# The {scen!r} fleet, one container per process, written by `formflight compose {scen}` from the",
            "# scenario: do not edit by hand, run the command again (docs/deploy.md, Containers).",
            "#   podman build -f deploy/Containerfile -t formflight .   (or docker build; tests/test_image.py builds",
            "#   it from Debian packages with no registry)",
            "#   docker compose -f FILE up -d && docker compose -f FILE wait world && docker compose -f FILE down",
            "# The run lands in /runs (the `runs` volume or the folder given with --runs)."]
    return "\n".join(head + _yaml(compose(cfg))) + "\n"


def cli(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formflight compose",
                                 description="write the compose file of a scenario's fleet (one service per robot)")
    ap.add_argument("scenario", nargs="?", default="formation", help="shipped name or TOML file (default formation)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default=None, help="compose file to write (default: stdout)")
    ap.add_argument("--image", default="formflight:latest")
    ap.add_argument("--network", choices=("bridge", "host"), default="bridge",
                    help="bridge: the compose network, router:PORT (default); host: every container on the "
                         "host's network, the router on 127.0.0.1:PORT")
    ap.add_argument("--router-port", type=int, default=7447)
    ap.add_argument("--runs", default="runs", help="named volume or absolute host folder for the run (default runs)")
    ap.add_argument("--certs", type=Path, default=None,
                    help="take the certificates from this `formflight certs` folder (default: a certs service "
                         "makes them in the `certs` volume)")
    ap.add_argument("--insecure", action="store_true",
                    help="plain TCP with no access control (a trusted network only; default: mutual TLS)")
    a = ap.parse_args(argv)
    if a.insecure and a.certs is not None:
        ap.error("--insecure and --certs exclude each other")
    try:
        text = compose_yaml(ComposeConfig(a.scenario, tuple(a.overrides), a.image, a.network, a.router_port, a.runs,
                                          a.certs, a.insecure))
    except ScenarioError as e:
        print(f"formflight compose: scenario refused: {e}", file=sys.stderr)
        return 2
    if a.out:
        Path(a.out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


def health_cli(argv: Sequence[str] | None = None) -> int:
    """``formflight health``: exit 0 when the thing asked about is up, 1 otherwise (a healthcheck).

    ``--tcp HOST:PORT``: something accepts TCP connections there (the router; any profile).
    ``--fleet F --alive NAME``: the liveliness token ``formflight/F/alive/NAME`` is up (the world), seen
    through a Zenoh session made from the usual --connect/--mode/--zenoh-config flags.
    """
    from formflight.shell.runtime import add_transport_args

    ap = argparse.ArgumentParser(prog="formflight health", description="exit 0 when a fleet process is up")
    ap.add_argument("--tcp", default=None, metavar="HOST:PORT", help="check that HOST:PORT accepts connections")
    ap.add_argument("--fleet", default=None)
    ap.add_argument("--alive", action="append", default=[], metavar="NAME", help="liveliness token(s) to look for")
    ap.add_argument("--timeout-s", type=float, default=5.0)
    add_transport_args(ap)
    a = ap.parse_args(argv)
    if a.tcp is None and not a.alive:
        ap.error("give --tcp HOST:PORT and/or --fleet F --alive NAME")
    if a.tcp is not None:
        h, _, port = a.tcp.rpartition(":")
        try:
            with socket.create_connection((h.strip("[]"), int(port)), timeout=a.timeout_s):
                pass
        except OSError as e:
            print(f"formflight health: {a.tcp}: {e}", file=sys.stderr)
            return 1
    if a.alive:
        if not a.fleet:
            ap.error("--alive needs --fleet")
        return _alive(a)
    return 0


def _alive(a: argparse.Namespace) -> int:
    import zenoh

    from formflight.shell.runtime import endpoints_from_args
    from formflight.shell.transport import wait_alive, zenoh_config

    conf = zenoh_config(endpoints_from_args(a))
    # Try the connect for the healthcheck's own timeout only (the file's may say 60 s).
    conf.insert_json5("connect/timeout_ms", str(int(a.timeout_s * 1000)))
    t0 = time.monotonic()
    try:
        session = zenoh.open(conf)
    except Exception as e:
        print(f"formflight health: cannot connect: {e}", file=sys.stderr)
        return 1
    try:
        wait_alive(session, a.fleet, a.alive, max(0.5, a.timeout_s - (time.monotonic() - t0)))
        return 0
    except TimeoutError as e:
        print(f"formflight health: {e}", file=sys.stderr)
        return 1
    finally:
        session.close()


if __name__ == "__main__":
    raise SystemExit(cli())
