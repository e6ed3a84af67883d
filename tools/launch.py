"""``formflight up``: run a whole fleet on this machine, one OS process per role, like
``docker compose up`` (DESIGN.md, launcher).

The world listens on an explicit loopback endpoint; recorder, agents (and netem) connect to it. The
world waits for every process's liveliness token before the first tick, so nothing is missed. With
``secure`` (``formflight up --secure``) the run gets its own fleet CA and certificates
(``<out>/certs``), a ``formflight router`` on ``tls/127.0.0.1:<port>`` with the access control, and
every process is a mutual-TLS client of it: a process on this machine without the run's certificates
cannot join, and a member can publish only its own keys (docs/security.md). With ``router``
(``formflight up --topology router``; by default from :data:`STAR_FROM_ROBOTS` robots) the same star
without TLS: a plain ``formflight router`` on ``tcp/127.0.0.1:<port>``, every process its client — at 64
robots it costs each process less than the peer mesh (docs/performance.md). summary.json says which
(``topology``).

Every process ends with the shutdown handshake (``EventSink.confirm_recorded``): it closes its session
only once the recorder has its last events, so a busy hub cannot lose them. The launcher stops the
agents, netem and the view first, then the recorder, then the router.

When it stops (docs/security.md, failsafe and continue):

* the world ends (its last tick) or dies: the fleet stops — without physics and the clock there is
  no fleet; a death is said so, with the world's last log lines;
* Ctrl-C or SIGTERM: everything is stopped cleanly, the same way;
* another process dies (non-zero exit): in lockstep the fleet stops (a clean stop: the run would no
  longer be the deterministic one asked for); in realtime it flies on — a dead agent's vehicle is
  landed by its firmware failsafe, the others go on — and the death is reported and listed.

Children's output goes through the launcher (a pipe per child) into ``logs/<process>.log`` and a
tail kept in memory, so a child's last words survive a full disk and are shown on the launcher's
own terminal. Then it writes the run folder: ``run.mcap``, ``summary.json`` (written atomically;
``complete`` false with the ``reason`` when the run was cut short), ``scenario.json``,
``scenario.toml``, ``logs/``.

With ``view`` it also runs ``formflight view`` (the fleet live over the Foxglove WebSocket protocol;
its URL lands in ``view``, a readiness file like ``endpoint``) and the world waits for it; with
``foxglove`` it writes ``foxglove.mcap`` (``formflight export foxglove``) after the summary.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import errno
import functools
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from formflight.agent.tick_share import STARVED_SHARE, TICKS_MISSED, TICKS_REGAINED
from formflight.shell.lockstep import fleet_clock
from formflight.shell.runtime import MATH_THREADS_ENV, REALTIME_AGENT_NICE, yield_cpu
from formflight.shell.transport import Endpoints, free_tcp_port, loopback_endpoint, open_session, watch_alive
from formflight.wire.keys import Keys
from formflight.wire.messages import Clock, Event
from formflight.wire.scenario import Scenario, load_scenario, scenario_path
from formflight.world.vehicle_links import lockstep_overlap

__all__ = ["CpuPlacer", "LaunchConfig", "PIN_MODES", "REALTIME_AGENT_NICE", "REALTIME_LOAD_LIMIT", "STAR_FROM_ROBOTS",
           "TOPOLOGIES", "agent_nice", "expected_cores", "expected_load", "launch", "pinned_cpus", "topology_of",
           "write_json_atomic"]

PIN_MODES = ("auto", "on", "off")
TOPOLOGIES = ("auto", "peers", "router")
# "auto" flies a fleet this large or larger as a star through one router: at 64 robots it cost every process
# less than the mesh (RTF +30 %: five star runs against three), at 16 and 32 the two were level
# (docs/performance.md, stop 22).
STAR_FROM_ROBOTS = 32
# A follower's CPU in flight, core-s per fleet s (the lab plant, 3 neighbours: 0.128-0.161 at 4-64 robots in
# lockstep, 0.107-0.120 at 8 in realtime; docs/performance.md): the unit of expected_load.
AGENT_CORE_S_PER_FLEET_S = 0.13
# Above this share of the host's CPUs a realtime fleet is near the host's limit: 6 robots (1.4 of 2 cores
# expected) acted on 79-90 % of the ticks in one hour and on 44-57 % in a slower one (and collided); 4 robots
# (1.1) on 98-100 % (docs/performance.md, stop 26). The launcher warns before the flight.
REALTIME_LOAD_LIMIT = 0.6

_TAIL_LINES = 40


@dataclass(frozen=True)
class LaunchConfig:
    scenario_path: Path
    out_dir: Path
    overrides: tuple[str, ...] = ()
    progress: bool = True
    log_level: str = "INFO"
    startup_timeout_s: float = 60.0
    extra_env: dict[str, str] = field(default_factory=dict)
    view: bool = False  # also run `formflight view` (Foxglove WebSocket) and make the world wait for it
    view_host: str = "127.0.0.1"
    view_port: int = 8765
    view_wait: bool = False  # the flight starts once a Foxglove client has subscribed
    foxglove: bool = False  # write foxglove.mcap (formflight export foxglove) beside run.mcap
    print_summary: bool = True  # the human lines on stderr
    secure: bool = False
    # TOPOLOGIES: "peers" — the world listens, every other process its peer (a mesh); "router" — a star, one
    # plain-TCP router on loopback, every process its client; "auto" — the star from STAR_FROM_ROBOTS robots
    # (docs/decisions.md). --secure is always a star.
    topology: str = "auto"
    pin_cpus: str = "auto"  # PIN_MODES: each local process on one CPU, round robin (docs/decisions.md)
    agent_nice: int | None = None  # the agents' niceness, 0-19; None: REALTIME_AGENT_NICE in realtime, 0 in lockstep


@dataclass
class _Proc:
    name: str
    popen: subprocess.Popen
    log_path: Path
    expected_exit: bool = False
    tail: collections.deque = field(default_factory=lambda: collections.deque(maxlen=_TAIL_LINES))
    log_error: str | None = None
    reader: threading.Thread | None = None
    spawned_at: float = field(default_factory=time.monotonic)
    ready_at: float | None = None  # when its liveliness token appeared (the launcher watches them)
    rss_peak_kb: int | None = None  # VmHWM, sampled from /proc while it runs
    cpus: list[int] | None = None  # the CPUs it may run on, as the kernel has them (one when pinned)
    nice: int | None = None  # its niceness as the kernel has it
    autogroup_nice: int | None = None  # its session's autogroup's, where the kernel has autogroups
    cpu_s: float | None = None  # its CPU (every thread) from spawn to the flight's end, sampled from /proc each second

    @property
    def token(self) -> str | None:
        """Its liveliness name (agent<i> declares agent/<i>; the router declares none)."""
        if self.name.startswith("agent"):
            return f"agent/{self.name[5:]}"
        return None if self.name == "router" else self.name


def _tail(p: _Proc, n: int = 20) -> str:
    """The last lines the process wrote, from memory (they survive a full disk)."""
    if p.reader is not None:
        p.reader.join(timeout=2.0)
    lines = [b.decode(errors="replace").rstrip("\n") for b in list(p.tail)[-n:]]
    return "\n".join(lines) if lines else "(no output)"


def _readable(e: BaseException) -> str:
    if isinstance(e, OSError) and e.errno == errno.ENOSPC:
        return f"disk full ({e.strerror})"
    if isinstance(e, OSError) and e.strerror:
        return e.strerror
    return f"{type(e).__name__}: {e}"


def _pump(p: _Proc, stream: IO[bytes], fh: IO[bytes] | None) -> None:
    """Child output → its log file and the in-memory tail; a log that cannot be written (disk full)
    is given up, the tail is kept."""
    for line in iter(stream.readline, b""):
        p.tail.append(line)
        if fh is not None:
            try:
                fh.write(line)
                fh.flush()
            except OSError as e:
                p.log_error = _readable(e)
                fh = None
    stream.close()
    if fh is not None:
        try:
            fh.close()
        except OSError as e:
            p.log_error = _readable(e)


def _wait_port(port: int, timeout_s: float, proc: _Proc) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.popen.poll() is not None:
            raise RuntimeError(f"{proc.name} exited before it listened:\n{_tail(proc)}")
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.02)
    raise TimeoutError(f"{proc.name} did not listen on port {port} within {timeout_s} s")


class _Progress:
    def __init__(self, total_s: float, enabled: bool) -> None:
        self.total_s, self.enabled = total_s, enabled and sys.stderr.isatty()
        self.t_s = 0.0
        self._last = 0.0

    def update(self, t_s: float, waiting: Sequence[str] = (), total: int = 0) -> None:
        """The fleet time so far; before the first tick, the processes not yet ready (``waiting`` of ``total``)."""
        self.t_s = t_s
        now = time.monotonic()
        if not self.enabled or now - self._last < 0.1:
            return
        self._last = now
        if waiting:
            sys.stderr.write(f"\r\x1b[Kstarting: {total - len(waiting)}/{total} ready; waiting for "
                             f"{_names(waiting)}")
        else:
            frac = min(1.0, t_s / self.total_s)
            bar = "#" * int(frac * 30)
            sys.stderr.write(f"\r\x1b[K[{bar:<30}] {t_s:6.2f} / {self.total_s:.2f} s fleet time")
        sys.stderr.flush()

    def say(self, line: str) -> None:
        """A line of its own above the bar (which the next update draws again)."""
        sys.stderr.write(("\r\x1b[K" if self.enabled else "") + line + "\n")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def _names(names: Sequence[str], width: int = 60) -> str:
    """``agent3, agent17, netem`` — cut to about ``width`` characters with ``(+n more)``."""
    out: list[str] = []
    for k, n in enumerate(names):
        if out and len(", ".join([*out, n])) > width:
            return ", ".join(out) + f" (+{len(names) - k} more)"
        out.append(n)
    return ", ".join(out)


def _rss_peak_kb(pid: int) -> int | None:
    """The peak resident set (VmHWM, kB) of a live process, None once it is gone (Linux /proc)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def _cpu_s(pid: int) -> float | None:
    """CPU time (user + system, s, every thread) of a live process so far, None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # after "pid (comm)": state is fields[0]
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _sample_procs(procs: Sequence[_Proc]) -> None:
    """Each live process's peak RSS and CPU so far (the router reports neither itself)."""
    for p in procs:
        if p.popen.poll() is None:
            kb = _rss_peak_kb(p.popen.pid)
            if kb is not None:
                p.rss_peak_kb = max(kb, p.rss_peak_kb or 0)
            cpu = _cpu_s(p.popen.pid)
            if cpu is not None:
                p.cpu_s = cpu


def _process_figures(procs: Sequence[_Proc], t_launch: float, t_first_tick: float | None) -> dict[str, Any]:
    """``summary.json``'s start-up and memory figures: per process its start-up time (spawn → its liveliness
    token), peak RSS and CPU from spawn to the flight's end (``cpu_s``, start-up included); the fleet's
    start-up (launch → first tick) and the agents' RSS (median, max)."""
    per = {p.name: {"startup_s": None if p.ready_at is None else round(p.ready_at - p.spawned_at, 3),
                    "rss_peak_mb": None if p.rss_peak_kb is None else round(p.rss_peak_kb / 1024, 1),
                    "cpu_s": None if p.cpu_s is None else round(p.cpu_s, 3),
                    "cpus": p.cpus, "nice": p.nice,
                    "autogroup_nice": p.autogroup_nice} for p in procs}
    agents = sorted(p.rss_peak_kb / 1024 for p in procs if p.name.startswith("agent") and p.rss_peak_kb)
    up = [p.ready_at - p.spawned_at for p in procs if p.name.startswith("agent") and p.ready_at is not None]
    out: dict[str, Any] = {"processes": per,
                           "startup_s": None if t_first_tick is None else round(t_first_tick - t_launch, 3)}
    if agents:
        out["rss_per_agent_mb"] = {"median": round(agents[len(agents) // 2], 1), "max": round(agents[-1], 1)}
    if up:
        out["agent_startup_s"] = {"median": round(sorted(up)[len(up) // 2], 3), "max": round(max(up), 3)}
    return out


def _die_with_parent() -> None:
    """Child side of fork: get SIGTERM if the launcher dies (even by SIGKILL), so no orphan flies on."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def pinned_cpus(mode: str, n_procs: int, lockstep: bool) -> list[int] | None:
    """The CPUs the launcher's processes are pinned to, one each in the order they start (round robin), or
    None (not pinned). ``auto`` pins a lockstep fleet of more processes than this launcher may use CPUs:
    there every tick wakes all of them at once, and a process the scheduler moves between CPUs pays for it
    in cold caches and cross-CPU wake-ups (docs/performance.md, stop 20). Realtime is left to the scheduler
    (a pinned process cannot dodge a busy CPU before its deadline)."""
    if mode not in PIN_MODES:
        raise ValueError(f"pin_cpus {mode!r}: one of {', '.join(PIN_MODES)}")
    cpus = sorted(os.sched_getaffinity(0))
    if mode == "off" or len(cpus) < 2 or (mode == "auto" and not (lockstep and n_procs > len(cpus))):
        return None
    return cpus


def expected_load(name: str, robots: int) -> float:
    """The CPU of the launcher's process ``name`` (``world``, ``agent12``, ...) in a lockstep flight of
    ``robots``, in agents (an agent is 1): fitted to the 4- and 16-robot runs of stop 23 and the 64-robot
    runs of stop 22 (docs/performance.md) — the world 3 + 0.12 N, the recorder 0.8 + 0.045 N, a router
    0.065 N, netem 0.5 + 0.075 N, the view 1."""
    n = float(robots)
    return {"world": 3.0 + 0.12 * n, "recorder": 0.8 + 0.045 * n, "router": 0.065 * n,
            "netem": 0.5 + 0.075 * n}.get(name.rstrip("0123456789"), 1.0)


def expected_cores(names: Sequence[str], robots: int) -> float:
    """The CPU (cores) the launcher's processes ``names`` want at real time: :func:`expected_load` in agents
    times :data:`AGENT_CORE_S_PER_FLEET_S` — 1.1 for 4 robots, 1.4 for 6, 2.9 for 16. Above
    :data:`REALTIME_LOAD_LIMIT` of the host's CPUs a realtime fleet's agents may starve, above all of them they
    do (16 on 2 cores acted on 20-28 % of the ticks; docs/performance.md, stops 25 and 26)."""
    return AGENT_CORE_S_PER_FLEET_S * sum(expected_load(n, robots) for n in names)


def _realtime_load_warning(robots: int, expected_cores: float, cpus: int) -> str | None:
    """What the launcher says before a realtime flight that wants more than :data:`REALTIME_LOAD_LIMIT` of the
    host's CPUs (None below)."""
    if expected_cores <= REALTIME_LOAD_LIMIT * cpus:
        return None
    miss = ("will miss ticks" if expected_cores > cpus
            else f"may miss ticks in a slower hour (over {REALTIME_LOAD_LIMIT:.0%} of the host)")
    return (f"{robots} robots in realtime want about {expected_cores:.1f} cores and this host gives {cpus}: the "
            f"agents {miss} and the formation may not hold (lockstep flies the same fleet at whatever speed the "
            "host can)")


class CpuPlacer:
    """Which CPU each pinned process gets, in the order they start. Round robin — unless the world overlaps
    its physics with the agents' tick (``world.vehicle_links.lockstep_overlap``): then it works while they
    do, and its CPU must carry fewer of them, so each process goes to the CPU with the least expected load
    so far (:func:`expected_load`; docs/decisions.md)."""

    def __init__(self, cpus: Sequence[int], robots: int, by_load: bool) -> None:
        self.cpus, self.robots, self.by_load = list(cpus), int(robots), bool(by_load)
        self.load = dict.fromkeys(self.cpus, 0.0)
        self._k = 0

    def place(self, name: str) -> int:
        if not self.by_load:
            cpu = self.cpus[self._k % len(self.cpus)]
            self._k += 1
            return cpu
        cpu = min(self.cpus, key=lambda c: (self.load[c], c))
        self.load[cpu] += expected_load(name, self.robots)
        return cpu


def agent_nice(cfg_nice: int | None, lockstep: bool) -> int:
    """The agents' niceness: ``cfg_nice`` (0-19) or, by default, :data:`REALTIME_AGENT_NICE` in realtime and
    0 in lockstep (there the world waits for every agent: none may be starved)."""
    if cfg_nice is None:
        return 0 if lockstep else REALTIME_AGENT_NICE
    if not 0 <= int(cfg_nice) <= 19:
        raise ValueError(f"agent_nice {cfg_nice!r}: an integer from 0 to 19")
    return int(cfg_nice)


def _child_setup(cpu: int | None, nice: int = 0) -> None:
    """Child side of fork, before exec: dies with the launcher; runs on ``cpu`` alone when pinned (its
    threads, Zenoh's among them, inherit it); at niceness ``nice`` (:func:`shell.runtime.yield_cpu`: its session's
    autogroup too, since each child starts a session of its own)."""
    _die_with_parent()
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    yield_cpu(nice)


def _niceness(pid: int) -> tuple[int | None, int | None]:
    """(the process's niceness, its autogroup's), None where the kernel cannot tell."""
    try:
        nice: int | None = os.getpriority(os.PRIO_PROCESS, pid)
    except OSError:
        nice = None
    try:  # "/autogroup-12 nice 19"
        with open(f"/proc/{pid}/autogroup") as f:
            return nice, int(f.read().split()[-1])
    except (OSError, ValueError, IndexError):
        return nice, None


def _spawn(name: str, args: list[str], logs: Path, env: dict[str, str], cpu: int | None = None,
           nice: int = 0) -> _Proc:
    log_path = logs / f"{name.replace('/', '')}.log"
    try:
        fh: IO[bytes] | None = open(log_path, "wb")  # noqa: SIM115 - the pump thread owns it
    except OSError:
        fh = None
    p = subprocess.Popen([sys.executable, "-m", f"formflight.{args[0]}", *args[1:]], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, start_new_session=True,
                         preexec_fn=functools.partial(_child_setup, cpu, nice))
    proc = _Proc(name, p, log_path)
    try:  # Popen returns once the child has exec'd: its affinity and niceness are set
        proc.cpus = sorted(os.sched_getaffinity(p.pid))
    except OSError:  # already gone
        pass
    proc.nice, proc.autogroup_nice = _niceness(p.pid)
    if fh is None:
        proc.log_error = f"cannot open {log_path}"
    proc.reader = threading.Thread(target=_pump, args=(proc, p.stdout, fh), name=f"log-{name}", daemon=True)
    proc.reader.start()
    return proc


def _terminate(procs: Sequence[_Proc], timeout_s: float = 10.0) -> None:
    for p in procs:
        if p.popen.poll() is None:
            p.popen.send_signal(signal.SIGTERM)
    end = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.popen.wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.popen.kill()
            p.popen.wait()


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` atomically: a temporary file beside it, fsync, rename — so a
    reader sees the old file or the whole new one, never a torn or empty one (a full disk leaves no
    ``summary.json`` rather than a 0-byte one). Raises OSError; the temporary file is removed."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "w") as f:
            f.write(json.dumps(obj, indent=2, default=float))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class _Secure:
    """Per-run certificates and the router of ``formflight up --secure``."""

    def __init__(self, out: Path, scen: Scenario, port: int, view: bool = False) -> None:
        from formflight.tools.certs import CertsConfig, make_fleet_certs

        self.dir = out / "certs"
        self.endpoint = f"tls/localhost:{port}"
        make_fleet_certs(CertsConfig(out_dir=self.dir, agents=max(scen.robot_ids), fleet=scen.fleet.name,
                                     router_endpoint=self.endpoint, router_listen=f"tls/127.0.0.1:{port}",
                                     observers=("launcher", "view") if view else ("launcher",)))

    def config(self, name: str) -> str:
        return str(self.dir / "zenoh" / f"{name}.json5")

    def args(self, name: str) -> list[str]:
        return ["--mode", "client", "--zenoh-config", self.config(name)]


def topology_of(cfg: LaunchConfig, robots: int) -> str:
    """How the launcher connects a fleet of ``robots``: ``"secure router"`` (--secure), ``"router"`` or
    ``"peers"`` (``cfg.topology``, ``"auto"`` resolved by :data:`STAR_FROM_ROBOTS`)."""
    if cfg.topology not in TOPOLOGIES:
        raise ValueError(f"topology: must be one of {TOPOLOGIES}, got {cfg.topology!r}")
    if cfg.secure:
        return "secure router"
    if cfg.topology == "auto":
        return "router" if robots >= STAR_FROM_ROBOTS else "peers"
    return cfg.topology


def launch(cfg: LaunchConfig) -> int:
    """Run the scenario; returns the exit status (0 when the run completed)."""
    scen: Scenario = load_scenario(cfg.scenario_path, cfg.overrides)  # refused here, before any process
    cfg = dataclasses.replace(cfg, scenario_path=scenario_path(cfg.scenario_path).resolve())
    out = cfg.out_dir
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    (out / "scenario.json").write_text(json.dumps(scen.to_dict(), indent=2, default=str))
    shutil.copy(cfg.scenario_path, out / "scenario.toml")
    port = free_tcp_port()
    lockstep = scen.fleet.clock == "lockstep"
    common = ["--scenario", str(cfg.scenario_path), "--log-level", cfg.log_level]
    for o in cfg.overrides:
        common += ["--set", o]
    env = {**MATH_THREADS_ENV, **os.environ, **cfg.extra_env, "PYTHONUNBUFFERED": "1"}
    procs: list[_Proc] = []
    keys = Keys(scen.fleet.name)
    progress = _Progress(scen.duration_s, cfg.progress and scen.fleet.progress)
    crash_at = {f.robot: f.t_s for f in scen.failure if f.kind == "crash"}
    status = 0
    reasons: list[str] = []
    deaths: list[dict[str, Any]] = []
    signalled: list[str] = []
    world_rc: int | None = None

    def on_signal(signum, _frame):
        signalled.append(signal.Signals(signum).name)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    # The launcher reads the clock a ring at a time, so steps of several ticks are expected (cut_gap 0),
    # but never faster than max_rtf nor past the run's end.
    clock = fleet_clock(scen, scen.tick_ns, cut_gap_ns=0)
    clock_lock = threading.Lock()
    t_launch = time.monotonic()
    t_first_tick: float | None = None
    stack = contextlib.ExitStack()
    # World and recorder, the router (a star: secure or router), netem, the view, the agents: the
    # processes this launcher starts.
    topology = topology_of(cfg, len(scen.robot))
    star = topology != "peers"
    names = [*(["router"] if star else []), "world", "recorder", *(["netem"] if scen.netem is not None else []),
             *(["view"] if cfg.view else []), *(f"agent{r.id}" for r in scen.robot)]
    cpus = pinned_cpus(cfg.pin_cpus, len(names), lockstep)
    placer = None if cpus is None else CpuPlacer(cpus, len(scen.robot), lockstep_overlap(scen).on)
    nice = agent_nice(cfg.agent_nice, lockstep)
    realtime_load = None if lockstep else {"expected_cores": round(expected_cores(names, len(scen.robot)), 2),
                                           "cpus": len(os.sched_getaffinity(0))}
    warning = realtime_load and _realtime_load_warning(len(scen.robot), **realtime_load)
    if warning:
        print(f"formflight: {warning}", file=sys.stderr)

    def spawn(name: str, args: list[str]) -> _Proc:
        return _spawn(name, args, logs, env, None if placer is None else placer.place(name),
                      nice if name.startswith("agent") else 0)
    try:
        secure = _Secure(out, scen, port, view=cfg.view) if cfg.secure else None
        if star:  # the hub first: every other process is its client
            where = ["--zenoh-config", secure.config("router")] if secure else ["--listen", loopback_endpoint(port)]
            router = spawn("router", ["tools.router", *where, "--log-level", cfg.log_level])
            procs.append(router)
            _wait_port(port, cfg.startup_timeout_s, router)
        if secure is not None:
            hub = secure.endpoint

            def conn(name: str) -> list[str]:
                return secure.args(name)
            world_args = secure.args("world")
            watch_ep = Endpoints(mode="client", config_file=secure.config("launcher"))
        elif star:
            hub = loopback_endpoint(port)

            def conn(name: str) -> list[str]:
                return ["--mode", "client", "--connect", hub]
            world_args = conn("world")
            watch_ep = Endpoints(mode="client", connect=(hub,))
        else:
            hub = loopback_endpoint(port)

            def conn(name: str) -> list[str]:
                return ["--connect", hub]
            world_args = ["--listen", hub]
            watch_ep = Endpoints(connect=(hub,))
        require = ["--require", "recorder"] + (["--require", "netem"] if scen.netem is not None else [])
        require += ["--require", "view"] if cfg.view else []
        world = spawn("world", ["world.process", *common, *world_args, *require])
        procs.append(world)
        if not star:
            _wait_port(port, cfg.startup_timeout_s, world)
        (out / "endpoint").write_text(hub + "\n")  # readiness signal: where to connect to watch the run
        # The launcher's own session, before the others start: it sees each process's liveliness token
        # appear (its start-up time) and the clock. Every other process starts at once, in parallel; the
        # world waits for all their tokens before the first tick (docs/performance.md, start-up).
        session = stack.enter_context(open_session(watch_ep))
        seen: dict[str, float] = {}  # liveliness name -> when its token first appeared

        def on_alive(name: str, alive: bool) -> None:
            if alive:
                seen.setdefault(name, time.monotonic())

        stack.callback(watch_alive(session, scen.fleet.name, on_alive).undeclare)
        procs.append(spawn("recorder", ["tools.record", "--fleet", scen.fleet.name, "--out", str(out / "run.mcap"),
                                        *conn("recorder")]))
        if scen.netem is not None:
            procs.append(spawn("netem", ["netem.process", *common, *conn("netem")]))
        if cfg.view:
            procs.append(spawn("view", ["tools.view", *common, *conn("view"), "--host", cfg.view_host, "--port",
                                        str(cfg.view_port), "--url-file", str(out / "view"),
                                        *(["--wait-client"] if cfg.view_wait else [])]))
        agents = {}
        for r in scen.robot:
            agents[r.id] = spawn(f"agent{r.id}", ["agent.process", *common, "--id", str(r.id),
                                                  *conn(f"agent-{r.id}")])
            procs.append(agents[r.id])

        def fleet_s() -> float:
            # The clock samples wait in a Rust ring (no Python per sample: a flood on ``clock`` costs the
            # launcher nothing); the latest few are read here, with the same belief as every process.
            while (sample := sub.try_recv()) is not None:
                try:
                    c = Clock.from_bytes(bytes(sample.payload.to_bytes()))
                except ValueError:
                    continue
                with clock_lock:
                    clock.offer(c.t_ns, c.tick, c.epoch_ns, time.time_ns())
            with clock_lock:
                return max(clock.t_ns, 0) * 1e-9

        import zenoh

        sub = session.declare_subscriber(keys.clock, zenoh.handlers.RingChannel(16))
        # Realtime: an agent the host does not carry says so as it happens (agent.tick_share); said here too.
        starved = None if lockstep else session.declare_subscriber(keys.event("agent/*"),
                                                                    zenoh.handlers.RingChannel(64))
        reported: set[str] = set()
        starting = [p for p in procs if p.token is not None]
        last_rss = 0.0
        while True:
            if signalled:
                status = 130 if signalled[0] == "SIGINT" else 143
                reasons.append(f"interrupted by {signalled[0]}")
                break
            t_fleet = fleet_s()
            if t_first_tick is None and clock.t_ns >= 0 and clock.started:
                t_first_tick = time.monotonic()
            waiting = [p.name for p in starting if p.token not in seen] if t_first_tick is None else []
            progress.update(t_fleet, waiting, len(starting))
            if starved is not None:
                for line in _starvation_lines(starved, scen.tick_ns * 1e-9):
                    progress.say(line)
            if time.monotonic() - last_rss >= 1.0:
                last_rss = time.monotonic()
                _sample_procs(procs)
            for rid, t_s in list(crash_at.items()):
                if fleet_s() >= t_s:
                    agents[rid].expected_exit = True
                    agents[rid].popen.kill()
                    del crash_at[rid]
            if world.popen.poll() is not None:
                world_rc = world.popen.returncode
                if world_rc != 0:
                    status = 1
                    reasons.append(f"the world exited with status {world_rc}")
                    _report_death(world, "without physics and the fleet clock the fleet stops")
                break
            # An agent exits 0 once it has answered the last tick, possibly just before the world
            # does; only a non-zero exit (a crash, a refused start) is a death.
            dead = [p for p in procs if p is not world and not p.expected_exit and p.name not in reported
                    and p.popen.poll() not in (None, 0)]
            for p in dead:
                reported.add(p.name)
                deaths.append({"process": p.name, "status": p.popen.returncode, "fleet_time_s": fleet_s()})
                if lockstep or p.name == "router":
                    _report_death(p, "the fleet stops")
                else:
                    _report_death(p, _carry_on(p.name))
            if dead and (lockstep or any(p.name == "router" for p in dead)):
                status = 1
                reasons.append(", ".join(f"{p.name} exited with status {p.popen.returncode}" for p in dead))
                break
            time.sleep(0.05)
        progress.update(fleet_s())
        progress.close()
        sub.undeclare()
        if starved is not None:
            starved.undeclare()
        _sample_procs(procs)
        for p in procs:
            p.ready_at = seen.get(p.token or "")
        # Agents first (they emit their final events), the recorder last so it records them.
        _terminate([p for p in procs if p.name not in ("recorder", "router")])
        _terminate([p for p in procs if p.name == "recorder"], timeout_s=20.0)
        _terminate([p for p in procs if p.name == "router"])
    finally:
        stack.close()
        for s, h in old.items():
            signal.signal(s, h)
        _terminate(procs, timeout_s=5.0)
    for p in procs:
        if p.reader is not None:
            p.reader.join(timeout=2.0)
    recorder = next((p for p in procs if p.name == "recorder"), None)
    if recorder is not None and recorder.popen.returncode not in (0, None) and recorder.name not in {
            d["process"] for d in deaths}:
        deaths.append({"process": "recorder", "status": recorder.popen.returncode, "fleet_time_s": None})
        _report_death(recorder, "the record is incomplete")
    if any(d["process"] == "recorder" for d in deaths):
        reasons.append("the recorder died: the record is incomplete")
    bad_logs = {p.name: p.log_error for p in procs if p.log_error}
    if bad_logs:
        print(f"formflight: logs not written in {logs}: " + "; ".join(f"{k}: {v}" for k, v in bad_logs.items())
              + " (their last lines are shown above when a process died)", file=sys.stderr)
    status = _finish_summary(out, scen, status, reasons, deaths, bad_logs, cfg.print_summary,
                             {**_process_figures(procs, t_launch, t_first_tick), "cpu_pinning": cpus,
                              "cpu_placement": placer and ("by load" if placer.by_load else "round robin"),
                              "topology": topology, "realtime_load": realtime_load})
    if cfg.foxglove and status == 0 and (out / "run.mcap").exists():
        from formflight.tools.export import export_foxglove

        try:
            res = export_foxglove(out)
            print(f"foxglove: {res.path} ({sum(res.counts.values())} messages, {res.seconds:.1f} s)",
                  file=sys.stderr)
        except Exception as e:
            print(f"formflight: no foxglove export: {type(e).__name__}: {e}", file=sys.stderr)
            status = status or 1
    print(f"run folder: {out}", file=sys.stderr)
    return status


def _carry_on(name: str) -> str:
    if name.startswith("agent"):
        return "realtime: the fleet flies on; its vehicle's firmware failsafe lands it"
    if name == "netem":
        return "realtime: the fleet flies on; no plan crosses between robots any more"
    if name == "recorder":
        return "realtime: the fleet flies on; nothing more is recorded"
    return "realtime: the fleet flies on"


def _finish_summary(out: Path, scen: Scenario, status: int, reasons: list[str], deaths: list[dict[str, Any]],
                    bad_logs: dict[str, str], print_lines: bool = True, extra: dict[str, Any] | None = None) -> int:
    """Compute summary.json from the MCAP and write it atomically, saying whether the run is complete."""
    summ: dict[str, Any] = {}
    if (out / "run.mcap").exists():
        from formflight.tools.rundata import load_run
        from formflight.tools.summary import summarise

        try:
            summ = summarise(load_run(out), scen)
        except Exception as e:  # a broken run still leaves its folder; say why there is no figure
            summ = {"error": f"{type(e).__name__}: {e}"}
            reasons.append(f"the record could not be read ({type(e).__name__})")
    else:
        reasons.append("no run.mcap")
    if status == 0 and "real_time_factor" not in summ:
        reasons.append("the world's run_end is not in the record")
    summ.update(extra or {})
    summ.update({"complete": not reasons, "reason": "; ".join(reasons) if reasons else None,
                 "process_deaths": deaths, "exit_status": status})
    if bad_logs:
        summ["logs_not_written"] = bad_logs
    try:
        write_json_atomic(out / "summary.json", summ)
    except OSError as e:
        print(f"formflight: summary.json not written in {out}: {_readable(e)}", file=sys.stderr)
        return status or 1
    if "error" in summ:
        print(f"formflight: no figures: {summ['error']}", file=sys.stderr)
        status = status or 1
    if print_lines:
        _print_summary(summ)
    if reasons:
        print(f"formflight: run incomplete: {summ['reason']}", file=sys.stderr)
    return status


def _starvation_lines(sub: Any, tick_s: float) -> list[str]:
    """The ``ticks_missed`` / ``ticks_regained`` events that came in, one line each; an event the run's reader
    would not believe (``tools.rundata.trusted_event``: its source not its key's — anyone may publish there without
    the access control) or that does not decode is not said."""
    from formflight.tools.rundata import trusted_event

    out = []
    while (sample := sub.try_recv()) is not None:
        key = str(sample.key_expr)
        try:
            e = Event.from_bytes(bytes(sample.payload.to_bytes()))
        except ValueError:
            continue
        d, t_s, source = e.details, e.t_ns * 1e-9, e.source
        if e.kind not in (TICKS_MISSED, TICKS_REGAINED) or not trusted_event(key, {"source": source, "kind": e.kind}):
            continue
        try:
            window_s = float(d["window_ticks"]) * tick_s
            if e.kind == TICKS_MISSED:
                out.append(f"formflight: {source} acted on {float(d['share']):.0%} of the ticks of the "
                           f"{window_s:.0f} s to {t_s:.1f} s fleet time: this host is not carrying it in realtime")
            else:
                out.append(f"formflight: {source} back on the ticks at {t_s:.1f} s fleet time after "
                           f"{int(d['windows']) * window_s:.0f} s short of them (worst {float(d['worst_share']):.0%})")
        except (KeyError, TypeError, ValueError):
            continue
    return out


def _report_death(p: _Proc, consequence: str) -> None:
    print(f"\nformflight: process {p.name} exited with status {p.popen.returncode}; last log lines:\n{_tail(p)}\n"
          f"formflight: {p.name} is gone: {consequence}", file=sys.stderr)


def _print_summary(summ: dict) -> None:
    for rid, r in summ.get("robots", {}).items():
        te = r.get("tracking_error_m", {})
        if te:
            print(f"robot {rid}: tracking error median {te['median'] * 100:.2f} cm, p95 {te['p95'] * 100:.2f} cm, "
                  f"max {te['max'] * 100:.2f} cm", file=sys.stderr)
    for pair, e in summ.get("shape_error", {}).items():
        pe = e.get("position_m", {})
        if pe:
            print(f"pair {pair}: shape error RMS {pe['rms'] * 100:.2f} cm, max {pe['max'] * 100:.2f} cm",
                  file=sys.stderr)
    if "real_time_factor" in summ:
        print(f"real-time factor {summ['real_time_factor']:.2f} ({summ.get('wall_time_s', 0):.1f} s wall)",
              file=sys.stderr)
    world = summ.get("world") or {}
    if "lag_max_ms" in world:  # realtime: how well the world kept its wall clock (world.process.Lateness)
        print(f"world behind the wall clock: at most {world['lag_max_ms']:.1f} ms, {world['late_ticks']} ticks "
              "begun more than a tick late", file=sys.stderr)
        shares = [r["ticks_share"] for r in summ.get("robots", {}).values() if "ticks_share" in r]
        if shares:  # a starved realtime agent acts on the newest state only: it skips ticks
            print(f"agents acted on {min(shares):.0%}-{max(shares):.0%} of the run's ticks"
                  + (": the host could not carry them in realtime" if min(shares) < STARVED_SHARE else ""),
                  file=sys.stderr)
