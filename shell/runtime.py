"""What every process shell shares: an inbox fed by Zenoh callbacks, decoding that drops and counts
bad messages, and process logging. Cores never see this module."""

from __future__ import annotations

import argparse
import collections
import logging
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

from formflight.wire.keys import Keys, parse_key
from formflight.wire.messages import MAP_MARKERS, MESSAGE_TYPES, Event, Recorded, WireError, max_payload, precheck

__all__ = [
    "CONFIRM_TIMEOUT_S",
    "MATH_THREADS_ENV",
    "REALTIME_AGENT_NICE",
    "add_process_args",
    "add_transport_args",
    "add_scenario_args",
    "endpoints_from_args",
    "scenario_from_args",
    "Inbox",
    "Received",
    "Rejects",
    "decode",
    "setup_logging",
    "EventSink",
    "run_shell",
    "yield_cpu",
]

# A message stamped further ahead of the receiver's clock than this is refused ("in the future"); the
# shells pass the scenario's guard.stamp_tolerance_ms.
FUTURE_TOLERANCE_NS = 100_000_000
# Most messages an inbox holds; beyond it arrivals are dropped and counted (a flood must not grow a
# process without bound). Lockstep traffic is a few dozen messages per tick.
INBOX_MAX_ITEMS = 20_000
WAKE_KEY = "wake"  # an inbox item that only wakes the main loop
_KIND_CACHE_MAX = 4096


def key_kind(key: str) -> str:
    """The kind of a fleet key without parsing it fully (``formflight/<fleet>/<kind>/...``): the
    cheap lookup :func:`formflight.wire.messages.precheck` needs."""
    parts = key.split("/", 4)
    if len(parts) < 3:
        return ""
    kind = parts[2]
    return "netem/config" if kind == "netem" else kind


class Received(NamedTuple):
    """One message as it arrived (a tuple: built on Zenoh's thread for every message)."""

    key: str
    payload: bytes
    wall_ns: int


class Inbox:
    """Zenoh callbacks only enqueue; the shell's main thread does all the work, in arrival order.

    The callback first runs the contract's cheap test (:func:`formflight.wire.messages.precheck`:
    size limit per key, a MessagePack map) and drops what fails without copying or queueing it; the
    inbox holds at most ``max_items``. Such early drops are counted here and handed to the shell's
    :class:`Rejects` by :meth:`take_early` (the callback runs on Zenoh's thread and never publishes).

    Waking the main thread is most of what a message costs a robot (issue 11: ~15 µs of futex and
    context switch each, against a few µs to queue it). Messages of ``quiet`` kinds are queued without
    waking it: a robot with a vehicle cannot act on a ``clock`` or a plan alone, it reads them with the
    state that follows (the world publishes its clock before the states, a plan comes before its
    sender's done marker). A deque and a lock used as a one-bit signal, not a Condition: the callback
    appends and releases, the main thread acquires with a timeout.
    """

    def __init__(self, max_items: int = INBOX_MAX_ITEMS, quiet: frozenset[str] | set[str] = frozenset()) -> None:
        self._items: collections.deque[Received] = collections.deque()
        self._signal = threading.Lock()
        self._signal.acquire()  # held: nothing new since the main thread last looked
        self.max_items = int(max_items)
        self.quiet = frozenset(quiet)
        self._caps: dict[str, tuple[int, bool]] = {}
        self._early: dict[str, list] = {}  # key -> [count, first reason]
        self._early_lock = threading.Lock()

    def _drop_early(self, key: str, why: str) -> None:
        with self._early_lock:
            e = self._early.get(key)
            if e is None:
                if len(self._early) >= 64:
                    key = "(other keys)"
                    e = self._early.setdefault(key, [0, why])
                else:
                    e = self._early[key] = [0, why]
            e[0] += 1

    def _notify(self) -> None:
        try:
            self._signal.release()
        except RuntimeError:  # already signalled
            pass

    def wake(self) -> None:
        """Let a waiting main thread look again (e.g. a liveliness change): an empty item on key ``wake``."""
        self._items.append(Received(WAKE_KEY, b"", time.time_ns()))
        self._notify()

    def callback(self, sample: Any) -> None:
        # The hot path of a flood: a few hundred ns of Python on top of Zenoh's own callback cost.
        key = str(sample.key_expr)
        cached = self._caps.get(key)
        if cached is None:
            kind = key_kind(key)
            cached = (max_payload(kind), kind in self.quiet)
            if len(self._caps) < _KIND_CACHE_MAX:
                self._caps[key] = cached
        cap, quiet = cached
        zb = sample.payload
        n = len(zb)
        if n > cap:  # refused before the payload is even copied out of Zenoh
            self._drop_early(key, f"payload of {n} B exceeds the {cap} B limit of its key")
            return
        data = zb.to_bytes()
        if not n or data[0] not in MAP_MARKERS:
            self._drop_early(key, "payload is not a MessagePack map" if n else "empty payload")
            return
        if len(self._items) < self.max_items:
            self._items.append(Received(key, data, time.time_ns()))
            if not quiet:
                self._notify()
            return
        self._drop_early(key, f"inbox full ({self.max_items} messages waiting)")

    def take_early(self) -> dict[str, tuple[int, str]]:
        """Drops made in the callback since the last call: ``{key: (count, first reason)}``."""
        if not self._early:  # the usual case, read without the lock (a drop racing it is taken next time)
            return {}
        with self._early_lock:
            out, self._early = self._early, {}
        return {k: (int(v[0]), str(v[1])) for k, v in out.items()}

    @property
    def handler(self) -> Any:
        """The handler to declare subscribers with: the callback runs on Zenoh's receiving thread
        (``indirect=False``), so messages from several subscribers enter the inbox in link order —
        the lockstep protocol relies on a plan arriving before its sender's done marker."""
        import zenoh

        return zenoh.handlers.Callback(self.callback, indirect=False)

    def wait(self, timeout_s: float | None) -> bool:
        """Block until something that wakes is queued, or the timeout passes; True when anything is queued."""
        if not self._items:
            self._signal.acquire(timeout=-1 if timeout_s is None else max(0.0, timeout_s))
        return bool(self._items)

    def get(self, timeout_s: float | None) -> Received | None:
        if not self.wait(timeout_s):
            return None
        try:
            return self._items.popleft()
        except IndexError:
            return None

    def drain(self) -> list[Received]:
        out = []
        pop = self._items.popleft
        try:
            while True:
                out.append(pop())
        except IndexError:
            return out

    def __len__(self) -> int:
        return len(self._items)


# How long a process waits at its end for the recorder to confirm its events (EventSink.confirm_recorded).
CONFIRM_TIMEOUT_S = 5.0
_CONFIRM_RETRY_S = 0.02


class EventSink:
    """Publishes ``event/<source>`` messages and mirrors them to the log; ``emitted`` counts them."""

    def __init__(self, session: Any, keys: Keys, source: str, log: logging.Logger) -> None:
        self._pub = None
        self._session, self._keys = session, keys
        if session is not None:
            import zenoh

            self._pub = session.declare_publisher(keys.event(source), congestion_control=zenoh.CongestionControl.BLOCK)
        self.source, self.log = source, log
        self.emitted = 0
        self.bad_answers = 0  # answers to the shutdown handshake not believed (confirm_recorded)
        self._bad_reasons: set[str] = set()
        self._lock = threading.Lock()  # events come from the main thread and Zenoh's (Rejects)

    def emit(self, t_ns: int, kind: str, **details: Any) -> None:
        text = repr(details)
        self.log.info("event %s %s", kind, text if len(text) <= 300 else text[:300] + " ...")
        if self._pub is not None:
            self._pub.put(Event(t_ns=t_ns, kind=kind, source=self.source, details=details).to_bytes())
            with self._lock:
                self.emitted += 1

    def confirm_recorded(self, timeout_s: float = CONFIRM_TIMEOUT_S) -> str:
        """The shutdown handshake: wait until the recorder has taken in every event this sink put.

        A process's last puts can still be queued in its session when it closes it, and are then lost
        (measured: a router stalled past a process's end loses all of them; docs/decisions.md). So before
        closing, a process asks the recorder's queryable ``recorded/event/<source>`` (a
        :class:`formflight.wire.messages.Recorded`) until its count reaches ``emitted``, for at most
        ``timeout_s``. Returns ``"confirmed"``; ``"no recorder"`` when nobody answers at once (nothing
        records this fleet: nothing to wait for); ``"not counted"`` when the recorder's table of keys
        is full; ``"timed out"`` (logged as a warning: the record may miss this process's last events).
        An answer that is not a ``Recorded`` for this key (an error reply, a malformed or foreign one) is
        not believed: it is counted in ``bad_answers`` and logged with its replier and why, once per reason.
        """
        if self._session is None or not self.emitted:
            return "confirmed"
        import zenoh

        counted = self._keys.event(self.source)
        key = self._keys.recorded(counted)
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        heard = 0
        while (left := deadline - time.monotonic()) > 0:
            replied = False
            # Every queryable on the key, every reply: a liar's answer must not hide the recorder's (the default
            # target asks the best-matching one, the default consolidation keeps one reply per key).
            for reply in self._session.get(key, timeout=left, target=zenoh.QueryTarget.ALL,
                                           consolidation=zenoh.ConsolidationMode.NONE):
                replied = True
                rec, why = _recorded_answer(reply, counted)
                if rec is None:
                    self._bad_answer(key, reply, why)
                    continue
                if rec.received < 0:
                    self.log.info("the recorder does not count %s (its key table is full)", key)
                    return "not counted"
                heard = max(heard, rec.received)
            if heard >= self.emitted:
                self.log.info("the recorder has all %d events (confirmed in %.0f ms)", self.emitted,
                              (time.monotonic() - t0) * 1e3)
                return "confirmed"
            if not replied and time.monotonic() < deadline - _CONFIRM_RETRY_S:
                return "no recorder"  # answered at once with nothing: no queryable anywhere
            time.sleep(_CONFIRM_RETRY_S)
        self.log.warning("the recorder has %d of this process's %d events after %.1f s (%d answers not "
                         "believed): the record may miss the last ones", heard, self.emitted, timeout_s,
                         self.bad_answers)
        return "timed out"

    def _bad_answer(self, key: str, reply: Any, why: str) -> None:
        self.bad_answers += 1
        seen = self._bad_reasons
        if why not in seen and len(seen) < 16:  # once per reason, a bounded set: a liar cannot flood the log
            seen.add(why)
            self.log.warning("an answer on %s from %s dropped: %s", key, reply.replier_id, why)


def _recorded_answer(reply: Any, key: str) -> tuple[Recorded | None, str]:
    """The :class:`Recorded` a reply counting the fleet key ``key`` carries, or None and why it is not believed."""
    ok = reply.ok
    if ok is None:
        err = reply.err
        text = bytes(err.payload.to_bytes()[:80]) if err is not None else b""
        return None, f"an error reply ({text!r})"
    data = ok.payload.to_bytes()
    if (why := precheck(Recorded.KIND, data)) is not None:
        return None, why
    try:
        rec = Recorded.from_bytes(data)
    except WireError as e:
        return None, str(e)
    if rec.key != key:
        return None, f"it counts {rec.key!r}, not {key!r}"
    return rec, ""


class Rejects:
    """Counts dropped messages per key (a bounded table: made-up keys share one entry) and, for
    messages that decoded but were not believed, per reason. Reported as ``message_dropped`` events:
    a key's first drop at once, then at most one event per key per second and at most
    ``burst`` events a second in all (so garbage cannot flood the log or the event channel); each
    event carries the count so far and how many drops went unreported since the last one."""

    def __init__(self, events: EventSink | None, log: logging.Logger, burst: int = 10) -> None:
        from formflight.shell.guard import BoundedCounter

        self.counts: BoundedCounter = BoundedCounter(64)
        self.reasons: BoundedCounter = BoundedCounter(64)
        self._events, self._log = events, log
        self._last: dict[str, float] = {}
        self._burst = float(burst)
        self._tokens = float(burst)
        self._refill = time.monotonic()
        self._lock = threading.Lock()

    def drop(self, t_ns: int, key: str, why: str, n: int = 1, reason: str | None = None) -> None:
        """``n`` messages on ``key`` dropped because ``why`` (``reason``: a short code counted apart)."""
        now = time.monotonic()
        with self._lock:
            count = self.counts.add(key, n)
            if reason is not None:
                self.reasons.add(reason, n)
            self._tokens = min(self._burst, self._tokens + (now - self._refill) * self._burst)
            self._refill = now
            k = key if key in self._last or len(self._last) < 256 else "(other keys)"
            due = now - self._last.get(k, -1e9) >= 1.0 and self._tokens >= 1.0
            if due:
                self._tokens -= 1.0
                self._last[k] = now
            total = sum(self.counts.values())
        if due:
            self._log.warning("dropped message on %s (%d so far): %s", key, count, why)
            if self._events is not None:
                self._events.emit(t_ns, "message_dropped", key=key, reason=why[:300], count=count, total=total,
                                  **({"code": reason} if reason else {}))

    def refuse(self, t_ns: int, key: str, verdict: Any) -> None:
        """A decoded message not believed (a :class:`formflight.shell.lockstep.Verdict`)."""
        self.drop(t_ns, key, verdict.detail or verdict.reason, reason=verdict.reason)

    def absorb(self, t_ns: int, inbox: Inbox) -> None:
        """Count the drops the inbox made in its callback (size, not a map, inbox full)."""
        for key, (n, why) in inbox.take_early().items():
            self.drop(t_ns, key, why, n=n, reason="early")

    @property
    def total(self) -> int:
        return sum(self.counts.values())


# Every fleet process does its linear algebra on one thread (set in its environment before numpy loads:
# the launcher's children, the compose file, the image). OpenBLAS otherwise takes one thread per CPU the
# process may use, and the thread count changes a blocked product's summation order: a lockstep run's
# numbers would then depend on the machine's cores and the launcher's pinning (1e-9 m apart, measured),
# and a robot's small products gain nothing from a second thread. A variable the user set wins.
MATH_THREADS_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def decode(rec: Received, rejects: Rejects, now_ns: int | None = None,
           tolerance_ns: int = FUTURE_TOLERANCE_NS) -> Any | None:
    """Decode a received payload by its key's kind, checking the sender id against the key: first the
    contract's size limit and map test (:func:`~formflight.wire.messages.precheck`), then the message's
    own validation, then (given ``now_ns``, the receiver's fleet time) a stamp at most ``tolerance_ns``
    ahead of it.

    Returns the message, or None after counting the drop (never raises for bad input).
    """
    reason = "malformed"
    try:
        pk = parse_key(rec.key)
        cls = MESSAGE_TYPES.get(pk.kind)
        if cls is None:
            raise WireError(f"no message type for key kind {pk.kind!r}")
        why = precheck(pk.kind, rec.payload)
        if why is not None:
            reason = "early"
            raise WireError(f"{cls.__name__}: {why}")
        msg = cls.from_bytes(rec.payload, expect_id=pk.sender)
        if now_ns is not None and getattr(msg, "t_ns", 0) > now_ns + tolerance_ns:
            reason = "future"
            raise WireError(f"{cls.__name__}.t_ns: stamped {(msg.t_ns - now_ns) * 1e-9:.3f} s ahead of the "
                            f"receiver's fleet time (tolerance {tolerance_ns * 1e-9:g} s)")
        return msg
    except (WireError, ValueError) as e:
        rejects.drop(now_ns or 0, rec.key, str(e), reason=reason)
        return None


def setup_logging(name: str, level: str = "INFO", log_file: str | Path | None = None) -> logging.Logger:
    """One logger per process, to stderr (the launcher captures it into the run folder)."""
    root = logging.getLogger()
    root.handlers.clear()
    fmt = logging.Formatter(f"%(asctime)s {name} %(levelname)s %(message)s", "%H:%M:%S")
    h: logging.Handler = logging.StreamHandler(sys.stderr)
    h.setFormatter(fmt)
    root.addHandler(h)
    if log_file is not None:
        fh = logging.FileHandler(log_file)
        fh.setFormatter(fmt)
        root.addHandler(fh)
    root.setLevel(level)
    for noisy in ("zenoh", "zenoh_transport", "zenoh_link_tcp"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    return logging.getLogger(name)


def monotonic_deadline(timeout_s: float) -> Callable[[], float]:
    """Seconds left until a deadline (never negative)."""
    end = time.monotonic() + timeout_s
    return lambda: max(0.0, end - time.monotonic())


def add_transport_args(ap: argparse.ArgumentParser, modes: tuple[str, ...] = ("peer", "client"),
                       default_mode: str | None = None) -> None:
    """The flags every command that joins a fleet takes, alike: --connect, --listen, --mode,
    --zenoh-config (e.g. the TLS profile ``formflight certs`` writes) and --log-level."""
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    ap.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to listen on (repeatable)")
    ap.add_argument("--mode", default=default_mode, choices=list(modes),
                    help=f"Zenoh mode (default: {default_mode or 'the --zenoh-config file’s, else peer'})")
    ap.add_argument("--zenoh-config", default=None, help="a Zenoh JSON5 config file to start from")
    ap.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING or ERROR")


def add_scenario_args(ap: argparse.ArgumentParser, required: bool = True) -> None:
    """--scenario (a TOML path or a shipped name) and --set KEY=VALUE overrides."""
    ap.add_argument("--scenario", required=required, help="scenario TOML file or shipped name (formation, single)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scenario key with a TOML value (repeatable)")


def add_process_args(ap: argparse.ArgumentParser) -> None:
    """A fleet process's flags: the scenario and the transport."""
    add_scenario_args(ap)
    add_transport_args(ap)


def scenario_from_args(prog: str, a: argparse.Namespace) -> Any:
    """The scenario of ``--scenario`` / ``--set``; a refused one prints one line naming the key and exits 2
    (before anything starts), like every formflight command."""
    from formflight.wire.scenario import ScenarioError, load_scenario

    try:
        return load_scenario(a.scenario, a.overrides)
    except ScenarioError as e:
        print(f"{prog}: scenario refused: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def endpoints_from_args(a: argparse.Namespace) -> Any:
    from formflight.shell.transport import Endpoints

    return Endpoints(connect=tuple(a.connect), listen=tuple(a.listen), mode=a.mode, config_file=a.zenoh_config)


# The GIL switch interval of every process shell (CPython's default is 5 ms). Zenoh runs Python
# callbacks on its own thread; under a flood that thread always has the next sample, and the main
# thread waits up to one interval for the GIL at every blocking call it returns from — at 5 ms a
# lockstep tick needing a dozen such calls crawls (measured: RTF 2 % of clean). At 0.1 ms the main
# thread gets the GIL within a callback or two (docs/security.md, bounded inputs).
GIL_SWITCH_INTERVAL_S = 1e-4


def share_the_gil() -> None:
    """Set :data:`GIL_SWITCH_INTERVAL_S` for this process (see its comment)."""
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)


# In realtime the agents yield the CPU to the world (the physics is the fleet's wall clock), netem, the
# recorder and the router: 8 robots on 2 cores put the world 71-1008 ms behind its clock at niceness 0
# (past guard.clock_tolerance_s every agent refuses it), 1.7-2.1 ms at 19 (docs/performance.md, stop 25).
REALTIME_AGENT_NICE = 19


def yield_cpu(nice: int) -> None:
    """Run this process at niceness ``nice`` (0-19), its session's autogroup too: with the kernel's autogroups
    (most desktops, this project's VM) a process's niceness weighs only against its own session, so a process
    in a session of its own yields to the others only by its autogroup's. Realtime agents on one host with the
    world take :data:`REALTIME_AGENT_NICE` (``formflight up`` and the compose file do it for them;
    docs/decisions.md)."""
    import os

    if not 0 <= nice <= 19:
        raise ValueError(f"nice {nice!r}: an integer from 0 to 19")
    if not nice:
        return
    os.nice(nice)
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(nice))
    except OSError:  # no autogroups here (or no /proc): the process's niceness is the whole story
        pass


def run_shell(name: str, log_level: str, endpoints: Any, make: Callable[[Any, logging.Logger], Any]) -> int:
    """The common life of a process: log, open its one Zenoh session, build the shell with
    ``make(session, log)``, stop it cleanly on SIGINT/SIGTERM (``shell.stop`` is an Event), run it."""
    import signal

    from formflight.shell.transport import open_session

    log = setup_logging(name, log_level)
    share_the_gil()
    with open_session(endpoints) as session:
        shell = make(session, log)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: shell.stop.set())
        return _profiled(name, shell.run)


def _profiled(name: str, run: Callable[[], int]) -> int:
    """``run()``; with ``FORMFLIGHT_PROFILE=DIR`` under cProfile on the main thread's CPU clock
    (``time.thread_time``: waiting costs nothing), the stats written to ``DIR/<name>.prof``
    (docs/performance.md reads them with ``python -m pstats``)."""
    import os

    out = os.environ.get("FORMFLIGHT_PROFILE")
    if not out:
        return run()
    import cProfile

    prof = cProfile.Profile(time.thread_time)
    try:
        return prof.runcall(run)
    finally:
        Path(out).mkdir(parents=True, exist_ok=True)
        prof.dump_stats(str(Path(out) / f"{name}.prof"))
