"""``formflight certs DIR``: a fleet CA, one certificate per process, and ready Zenoh configs for the
secure fleet profile (mutual TLS + access control at the router; docs/deploy.md).

Made with the ``openssl`` command-line tool (OpenSSL ≥ 1.1.1; present on every Linux host and in
the container image), so the package needs no extra Python dependency. Layout of DIR::

    ca.pem  ca.key                     the fleet CA (keep ca.key offline once the fleet is made)
    <name>.pem  <name>.key             one per process: router, world, recorder, netem, operator, agent-1..N
    zenoh/<name>.json5                 that process's Zenoh config: TLS with mutual authentication;
                                       the router's also holds the access control (robot i may
                                       publish only its own keys; a run-time change of formation,
                                       ``formation/change``, only the leader and the operator)

Every certificate's common name is the process name — the router's access control matches
subjects by ``cert_common_names``. Every certificate carries the SANs ``<name>``, ``localhost``,
``127.0.0.1`` and each ``--san`` given (the router's host names / addresses as the other machines
reach it: a client verifies the router's name against the endpoint it connects to).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formflight.wire.keys import Keys

__all__ = ["CertsConfig", "CertsError", "acl_config", "cli", "main", "make_fleet_certs", "process_names",
           "tls_section", "write_zenoh_config"]

_NON_AGENTS = ("router", "world", "recorder", "netem", "operator")


class CertsError(RuntimeError):
    """The certificates could not be made (no openssl, a failing openssl call, a bad argument)."""


@dataclass(frozen=True)
class CertsConfig:
    """``agents``: number of robots (agent-1..N); ``san``: extra DNS names / IPs on every certificate;
    ``fleet``: the fleet name the access control is written for; ``router_endpoint``: what the
    generated client configs connect to; ``days``: leaf validity; ``leader``: the leader's robot id (its
    agent may publish ``formation/change``)."""

    out_dir: Path
    agents: int = 4
    fleet: str = "formation"
    san: tuple[str, ...] = ()
    router_endpoint: str = "tls/localhost:7447"
    router_listen: str = "tls/0.0.0.0:7447"
    days: int = 825
    lease_ms: int = 2000
    force: bool = False
    observers: tuple[str, ...] = ()  # read-only members (e.g. "launcher": progress and crash injection)
    leader: int = 1

    def __post_init__(self) -> None:
        for name in self.observers:
            if not name.isidentifier() or name in _NON_AGENTS or name.startswith("agent"):
                raise CertsError(f"observers: {name!r} is not a free process name")
        if self.agents < 1:
            raise CertsError(f"agents: must be >= 1, got {self.agents}")
        for name in self.san:
            if not name or any(c in name for c in ", /\n"):
                raise CertsError(f"san: {name!r} is not a host name or IP address")


def process_names(agents: int) -> list[str]:
    """``router, world, recorder, netem, operator, agent-1 .. agent-N``: the common names of a fleet."""
    return [*_NON_AGENTS, *(f"agent-{i}" for i in range(1, agents + 1))]


def _openssl(*args: str, cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise CertsError("the openssl command is not installed (apt-get install openssl)")
    r = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise CertsError(f"openssl {args[0]} failed: {r.stderr.strip()[-500:]}")


def _san_entry(name: str) -> str:
    try:
        ipaddress.ip_address(name)
        return f"IP:{name}"
    except ValueError:
        return f"DNS:{name}"


def _make_ca(d: Path, fleet: str) -> None:
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", "ca.key", cwd=d)
    ext = d / "ca.ext"
    ext.write_text("[v3]\nbasicConstraints=critical,CA:TRUE,pathlen:0\nkeyUsage=critical,keyCertSign,cRLSign\n"
                   "subjectKeyIdentifier=hash\n")
    # Self-signed from a CSR with an extension file: works on OpenSSL 1.1.1 and 3.x alike.
    _openssl("req", "-new", "-key", "ca.key", "-out", "ca.csr",
             "-subj", f"/O=formflight/CN=formflight fleet CA {fleet}", cwd=d)
    _openssl("x509", "-req", "-in", "ca.csr", "-signkey", "ca.key", "-out", "ca.pem", "-days", "3650",
             "-sha256", "-extfile", "ca.ext", "-extensions", "v3", cwd=d)
    for f in ("ca.csr", "ca.ext"):
        (d / f).unlink()


def _make_leaf(d: Path, name: str, sans: Sequence[str], days: int) -> None:
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", f"{name}.key", cwd=d)
    _openssl("req", "-new", "-key", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/O=formflight/CN={name}", cwd=d)
    ext = d / f"{name}.ext"
    alt = ",".join(dict.fromkeys(_san_entry(s) for s in (name, "localhost", "127.0.0.1", *sans)))
    # Both server and client auth: a process listens (peer mode) and connects.
    ext.write_text("[v3]\nbasicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\n"
                   f"extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName={alt}\n")
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", f"{name}.pem", "-days", str(days), "-sha256", "-extfile", ext.name, "-extensions", "v3", cwd=d)
    for f in (f"{name}.csr", ext.name):
        (d / f).unlink()
    os.chmod(d / f"{name}.key", 0o600)


def tls_section(cert_dir: Path, name: str) -> dict[str, Any]:
    """The ``transport/link/tls`` section of process ``name``: mutual TLS with the fleet CA."""
    d = Path(cert_dir).resolve()
    for f in ("ca.pem", f"{name}.key", f"{name}.pem"):
        if not (d / f).exists():  # zenoh would only say "Unable to connect"
            raise CertsError(f"{d / f} does not exist: no certificate for process {name!r} in {d} "
                             "(formflight certs DIR --agents N makes agent-1..N)")
    key, pem = str(d / f"{name}.key"), str(d / f"{name}.pem")
    return {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True, "verify_name_on_connect": True,
            "listen_private_key": key, "listen_certificate": pem,
            "connect_private_key": key, "connect_certificate": pem}


def _own_keys(name: str, leader: int = 1) -> tuple[list[str], list[str]]:
    """(put keys, liveliness token keys) that process ``name`` may declare, relative to the fleet prefix."""
    if name.startswith("agent-"):
        i = name[6:]
        change = ["formation/change"] if i == str(leader) else []
        return ([f"plan/{i}", f"done/{i}", f"cmd/{i}", f"status/{i}", f"event/agent/{i}", f"ack/agent/{i}", *change],
                [f"alive/agent/{i}"])
    if name == "operator":
        return (["formation/change"], [])
    if name == "world":
        return (["clock", "state/*", "truth/*", "event/world"], ["alive/world"])
    if name == "netem":
        return (["rx/**", "ack/netem", "event/netem"], ["alive/netem"])
    if name == "recorder":
        return (["event/recorder"], ["alive/recorder"])
    if name == "view":  # the live Foxglove view: reads everything, announces only that it is up
        return ([], ["alive/view"])
    return ([], [])


def acl_config(fleet: str, agents: int, observers: Sequence[str] = (), leader: int = 1) -> dict[str, Any]:
    """Zenoh ``access_control`` for the router of a fleet (default deny).

    Every fleet member may subscribe to and receive anything under ``formflight/<fleet>/**``; each
    may *publish* (put/delete at the router's ingress) and declare liveliness tokens only on its own
    keys: robot i on ``plan/i``, ``done/i``, ``cmd/i``, ``status/i``, ``event/agent/i``, ``ack/agent/i`` and
    ``alive/agent/i``; ``formation/change`` only the leader's agent and the operator. A put that no rule
    allows is dropped by the router, unseen by everyone else. Only the recorder may declare a queryable,
    on ``recorded/**`` (the shutdown handshake). ``observers`` (e.g. the launcher) may only read.
    """
    prefix = Keys(fleet).prefix
    names = process_names(agents) + list(observers)
    rules: list[dict[str, Any]] = [
        {"id": "fleet-read", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query", "reply"],
         "key_exprs": [f"{prefix}/**"]},
        {"id": "fleet-deliver", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "liveliness_token", "declare_queryable"], "key_exprs": [f"{prefix}/**"]},
        # Only the recorder answers the shutdown handshake (recorded/<key>: what it has taken in).
        {"id": "recorder-answer", "permission": "allow", "flows": ["ingress"], "messages": ["declare_queryable"],
         "key_exprs": [f"{prefix}/recorded/**"]},
    ]
    policies: list[dict[str, Any]] = [{"rules": ["fleet-read", "fleet-deliver"], "subjects": names}]
    subjects = [{"id": n, "cert_common_names": [n]} for n in names]
    for n in names:
        puts, tokens = _own_keys(n, leader)
        own: list[str] = []
        if puts:
            rules.append({"id": f"{n}-put", "permission": "allow", "flows": ["ingress"], "messages": ["put", "delete"],
                          "key_exprs": [f"{prefix}/{k}" for k in puts]})
            own.append(f"{n}-put")
        if tokens:
            rules.append({"id": f"{n}-alive", "permission": "allow", "flows": ["ingress"],
                          "messages": ["liveliness_token"], "key_exprs": [f"{prefix}/{k}" for k in tokens]})
            own.append(f"{n}-alive")
        if n == "recorder":
            own.append("recorder-answer")
        if own:
            policies.append({"rules": own, "subjects": [n]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def write_zenoh_config(cert_dir: Path, name: str, *, mode: str = "client", listen: Sequence[str] = (),
                       connect: Sequence[str] = (), acl: dict[str, Any] | None = None,
                       lease_ms: int | None = None, path: Path | None = None) -> Path:
    """Write a mutual-TLS Zenoh config (JSON, which is JSON5) for process ``name``; return its path.

    Default ``path``: ``<cert_dir>/zenoh/<name>.json5``.
    """
    cfg: dict[str, Any] = {"mode": mode, "transport": {"link": {"tls": tls_section(cert_dir, name)}},
                           "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": mode != "client"}}}
    if listen:
        cfg["listen"] = {"endpoints": list(listen)}
    if connect:
        cfg["connect"] = {"endpoints": list(connect)}
        if mode == "client":  # start order does not matter: keep trying the router (deploy/zenoh/client.json5)
            cfg["connect"].update(timeout_ms=60000, exit_on_failure=True,
                                  retry={"period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2})
    if lease_ms is not None:
        cfg["transport"]["link"]["tx"] = {"lease": int(lease_ms), "keep_alive": 4}
    if acl is not None:
        cfg["access_control"] = acl
    path = Path(path) if path is not None else Path(cert_dir) / "zenoh" / f"{name}.json5"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(cfg, indent=2) + "\n")
    return path


def make_fleet_certs(cfg: CertsConfig) -> list[Path]:
    """Make the CA, one certificate per process and each process's Zenoh config; return the configs.

    Refuses a DIR that already holds a ``ca.key`` unless ``force`` (a new CA invalidates the fleet).
    """
    d = Path(cfg.out_dir)
    d.mkdir(parents=True, exist_ok=True)
    if (d / "ca.key").exists() and not cfg.force:
        raise CertsError(f"{d}/ca.key exists: this folder already holds a fleet CA (use --force to replace it)")
    with tempfile.TemporaryDirectory(dir=d) as tmp:
        t = Path(tmp)
        _make_ca(t, cfg.fleet)
        names = process_names(cfg.agents) + list(cfg.observers)
        for n in names:
            _make_leaf(t, n, cfg.san, cfg.days)
        os.chmod(t / "ca.key", 0o600)
        (t / "ca.srl").unlink(missing_ok=True)
        for f in t.iterdir():
            os.replace(f, d / f.name)
    out = [write_zenoh_config(d, "router", mode="router", listen=(cfg.router_listen,),
                              acl=acl_config(cfg.fleet, cfg.agents, cfg.observers, cfg.leader),
                              lease_ms=cfg.lease_ms)]
    for n in names[1:]:
        out.append(write_zenoh_config(d, n, mode="client", connect=(cfg.router_endpoint,), lease_ms=cfg.lease_ms))
    return out


def main(cfg: CertsConfig) -> int:
    try:
        configs = make_fleet_certs(cfg)
    except CertsError as e:
        print(f"formflight certs: {e}", file=sys.stderr)
        return 1
    print(f"fleet CA and {len(configs)} certificates in {cfg.out_dir}; Zenoh configs in {cfg.out_dir}/zenoh/")
    print("copy ca.pem, <name>.pem, <name>.key and zenoh/<name>.json5 to each machine; keep ca.key offline")
    return 0


def cli(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formflight certs",
                                 description="make a fleet CA, one certificate per process, and their Zenoh configs")
    ap.add_argument("dir", help="output folder")
    ap.add_argument("--agents", type=int, default=4, help="number of robots: agent-1..N (default 4)")
    ap.add_argument("--fleet", default="formation", help="fleet name the router's access control is written for")
    ap.add_argument("--san", action="append", default=[], metavar="HOST",
                    help="extra DNS name or IP on every certificate: the router's host as others reach it (repeat)")
    ap.add_argument("--router", default="tls/localhost:7447", metavar="ENDPOINT",
                    help="the router endpoint written into the client configs")
    ap.add_argument("--router-listen", default="tls/0.0.0.0:7447", metavar="ENDPOINT")
    ap.add_argument("--lease-ms", type=int, default=2000, help="Zenoh link lease (how fast a cut link is noticed)")
    ap.add_argument("--days", type=int, default=825)
    ap.add_argument("--leader", type=int, default=1, help="robot id of the leader (may publish formation/change)")
    ap.add_argument("--force", action="store_true", help="replace an existing fleet CA in DIR")
    ap.add_argument("--if-missing", action="store_true",
                    help="do nothing (exit 0) when DIR already holds a fleet CA (the compose fleet's certs service)")
    a = ap.parse_args(argv)
    if a.if_missing and (Path(a.dir) / "ca.key").exists():
        print(f"fleet CA already in {a.dir}: kept")
        return 0
    try:
        cfg = CertsConfig(out_dir=Path(a.dir), agents=a.agents, fleet=a.fleet, san=tuple(a.san),
                          router_endpoint=a.router, router_listen=a.router_listen, days=a.days,
                          lease_ms=a.lease_ms, force=a.force, leader=a.leader)
    except CertsError as e:
        ap.error(str(e))
    return main(cfg)


if __name__ == "__main__":
    raise SystemExit(cli())
