"""The lockstep protocol as a pure core (DESIGN.md, Time): the one implementation the world, the agents
and netem use, unit-tested without Zenoh (tests/test_lockstep.py).

In lockstep the world owns the fleet clock and advances it only when every live participant has
answered the current tick, so a run does not depend on how busy the machine is. Three questions
decide every tick, and each has one answer here:

* **Who must answer tick t** (:class:`TickBarrier`): every member that is alive, or was never seen
  yet and has not timed out once — and whose latest done marker is older than t. The world's members
  are the agents (a ``cmd/<i>`` or ``ack/agent/<i>`` stamped t answers tick t); netem's are the agents
  too (their ``done/<i>`` for the last radio slot before t_k mean netem holds every plan sent before t_k:
  plans go out only in slots, :func:`slot_before`); a follower's are
  its neighbours (listening directly) or netem (``ack/netem`` for t_k, after netem's deliveries).
* **When a participant counts** (:class:`Liveliness`): it appears with its liveliness token and is
  gone when the token goes (a dead or cut-off process); a member never seen alive is waited for until
  the first barrier timeout, then given up until its token appears — so a process that never starts
  costs one timeout, not one per tick. A participant that comes back is waited for again.
* **Which plans a robot may use at tick t** (:class:`PlanGate`): in lockstep exactly those sent
  before t (a faster neighbour's plan of this very tick waits for the next one); in realtime all of
  them, as they come. Released in (send time, sender, arrival) order.

Participants are named as their liveliness tokens are: ``agent/<i>``, ``netem``, ``world``,
``recorder`` (:func:`agent_name`). Nothing here reads a clock: wall-clock timeouts are the shell's;
the core is told when one passed (:meth:`TickBarrier.timed_out`).

What may be believed (docs/security.md) — every shell asks these cores, none decides by itself:

* **Fleet time** (:class:`FleetClock`): only the world's ``clock`` moves it; monotonic; in lockstep
  one tick per message (a larger step only after a silence long enough to be a cut link, and no
  faster than ``max_rtf``); in realtime pinned to the first epoch and within a tolerance of this
  host's synchronised wall clock; never beyond the run's end.
* **Sequences** (:class:`Sessions`): a sender's messages carry a session (random per process life)
  and a sequence number; the newest is the highest sequence of the current session; a sequence may
  not run ahead of the ticks its stamps cover; another session takes over only after the current one
  has been quiet for a stated time (a restart), never while it speaks.
* **Commands** (:class:`CommandGate`): a command answers a state the world really sent (lockstep: the
  current tick; realtime: a published tick within a window), is the next of its session, at most one
  per tick, and ``off`` only for a vehicle on the ground.
* **States** (:class:`StateGate`): a state is used once, in tick order, never older than the last tick
  acted on and never for a tick the world has not announced.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

__all__ = ["Liveliness", "DoneMarkers", "TickBarrier", "BarrierTimeout", "PlanGate", "agent_name", "Verdict",
           "FleetClock", "Sessions", "CommandGate", "StateGate", "ACCEPT", "fleet_clock", "slot_before"]

T = TypeVar("T")


def slot_before(t_ns: int, slot_ns: int) -> int:
    """The last radio slot strictly before fleet time ``t_ns`` (slots at whole multiples of ``slot_ns``).
    Plans go out only in slots, so the plans a robot may use at t_ns (those sent before it) are all in
    once each neighbour's ``done/<j>`` for this slot is: a neighbour is waited for once a slot."""
    return ((t_ns - 1) // slot_ns) * slot_ns


def agent_name(robot_id: int) -> str:
    """The participant name (and liveliness token) of robot ``robot_id``'s agent: ``agent/<i>``."""
    return f"agent/{int(robot_id)}"


class Liveliness:
    """Which participants are alive, fed by liveliness changes. Thread-safe: Zenoh reports changes
    on its own threads while the shell's main thread asks."""

    def __init__(self) -> None:
        self._alive: set[str] = set()
        self._seen: set[str] = set()
        self._given_up: set[str] = set()
        self._lock = threading.Lock()

    def on_change(self, name: str, alive: bool) -> None:
        with self._lock:
            if alive:
                self._alive.add(name)
                self._seen.add(name)
                self._given_up.discard(name)
            else:
                self._alive.discard(name)

    def is_alive(self, name: str) -> bool:
        with self._lock:
            return name in self._alive

    def alive(self) -> frozenset[str]:
        with self._lock:
            return frozenset(self._alive)

    def expected(self, name: str) -> bool:
        """Whether a barrier waits for ``name``: alive, or never seen and not yet given up."""
        with self._lock:
            return name in self._alive or (name not in self._seen and name not in self._given_up)

    def give_up(self, names: Iterable[str]) -> list[str]:
        """Stop waiting for those of ``names`` never seen alive (until their token appears); returns them."""
        with self._lock:
            never = [n for n in names if n not in self._seen]
            self._given_up.update(never)
            return never


class DoneMarkers:
    """The latest tick each participant has answered (its done marker), in fleet ns; markers only
    move forward."""

    def __init__(self) -> None:
        self._t: dict[str, int] = {}

    def mark(self, name: str, t_ns: int) -> None:
        if t_ns > self._t.get(name, -1):
            self._t[name] = int(t_ns)

    def latest(self, name: str) -> int:
        """The newest tick ``name`` answered, or −1 before its first answer."""
        return self._t.get(name, -1)


@dataclass(frozen=True)
class BarrierTimeout:
    """What a barrier timeout at tick ``t_ns`` left behind: who had not answered, which of them were
    never alive (now given up), and which to report (the first silent tick of a member, then every
    ``report_every``-th), with each member's count of silent ticks."""

    t_ns: int
    waiting: tuple[str, ...]
    never_alive: tuple[str, ...]
    report: dict[str, int] = field(default_factory=dict)


class TickBarrier:
    """Who must answer a tick before a participant may go on (see the module docstring).

    ``members``: the participant names to wait for; ``liveliness``: who is alive; ``markers``: the
    done markers, shared with whatever records them.
    """

    def __init__(self, members: Iterable[str], liveliness: Liveliness, markers: DoneMarkers | None = None,
                 report_every: int = 100) -> None:
        self.members = tuple(members)
        self.liveliness = liveliness
        self.markers = markers if markers is not None else DoneMarkers()
        self.silent_ticks: dict[str, int] = dict.fromkeys(self.members, 0)
        self.timeouts = 0
        self._report_every = int(report_every)
        self._open_t, self._answered = None, 0  # complete(): the tick asked and its members answered so far

    def answer(self, name: str, t_ns: int, horizon_ns: int | None = None) -> bool:
        """``name`` has answered every tick up to ``t_ns``. With ``horizon_ns`` (the latest tick this
        process knows the world announced, plus its tolerance), an answer beyond it is refused
        (False): a marker far ahead would stop the barrier from ever waiting for ``name`` again."""
        if horizon_ns is not None and t_ns > horizon_ns:
            return False
        self.markers.mark(name, t_ns)
        return True

    def waiting(self, t_ns: int) -> list[str]:
        """Members still owing an answer for tick ``t_ns`` (empty: the barrier is open)."""
        lv, mk = self.liveliness, self.markers
        return [n for n in self.members if mk.latest(n) < t_ns and lv.expected(n)]

    def complete(self, t_ns: int) -> bool:
        """Whether nobody owes tick ``t_ns`` an answer. Asked at every wake-up while a tick is open (the
        world: once per command at N robots), so it skips the members already known to have answered this
        tick (an answer only moves forward) and stops at the first still owing one."""
        if t_ns != self._open_t:
            self._open_t, self._answered = t_ns, 0
        members, mk, k = self.members, self.markers, self._answered
        while k < len(members) and mk.latest(members[k]) >= t_ns:
            k += 1
        self._answered = k
        lv = self.liveliness
        return all(mk.latest(n) >= t_ns or not lv.expected(n) for n in members[k:])

    def timed_out(self, t_ns: int) -> BarrierTimeout | None:
        """The wall-clock timeout passed at tick ``t_ns``: book each member still waiting as silent
        for this tick and give up those never seen alive. None when nobody was waiting."""
        waiting = self.waiting(t_ns)
        if not waiting:
            return None
        self.timeouts += 1
        never = self.liveliness.give_up(waiting)
        report = {}
        for n in waiting:
            k = self.silent_ticks.get(n, 0) + 1
            self.silent_ticks[n] = k
            if k == 1 or k % self._report_every == 0:
                report[n] = k
        return BarrierTimeout(int(t_ns), tuple(waiting), tuple(never), report)


@dataclass(order=True)
class _Held(Generic[T]):
    sent_ns: int
    sender: int
    n: int
    item: T = field(compare=False)


class PlanGate(Generic[T]):
    """Plans received but not yet used; :meth:`release` hands out those a robot may use at a tick."""

    def __init__(self, lockstep: bool) -> None:
        self.lockstep = bool(lockstep)
        self._held: list[_Held[T]] = []
        self._n = 0

    def hold(self, item: T, sent_ns: int, sender: int) -> None:
        self._n += 1
        self._held.append(_Held(int(sent_ns), int(sender), self._n, item))

    def release(self, t_ns: int) -> list[T]:
        """In lockstep the plans sent before ``t_ns``, in realtime all; in (send time, sender, arrival)
        order. The rest stay held."""
        if self.lockstep:
            due = sorted(h for h in self._held if h.sent_ns < t_ns)
            self._held = [h for h in self._held if h.sent_ns >= t_ns]
        else:
            due, self._held = sorted(self._held), []
        return [h.item for h in due]

    def release_all(self) -> list[T]:
        """Everything held, in arrival order (realtime: plans that came before the first clock)."""
        due, self._held = sorted(self._held, key=lambda h: h.n), []
        return [h.item for h in due]

    def __len__(self) -> int:
        return len(self._held)


# ---------------------------------------------------------------------------------------- acceptance


@dataclass(frozen=True)
class Verdict:
    """Whether a message is taken. ``reason`` is a short code counted per sender (``stale``,
    ``seq_jump``, ...); ``detail`` the readable sentence naming the field and values. ``answered``
    (commands): the message is its agent's genuine answer to the tick — the barrier counts it even
    when its content is refused (an ``off`` in the air), so a refusal never costs a lockstep timeout."""

    ok: bool
    reason: str = ""
    detail: str = ""
    answered: bool = False

    def __bool__(self) -> bool:
        return self.ok


ACCEPT = Verdict(True, answered=True)


def _refuse(reason: str, detail: str) -> Verdict:
    return Verdict(False, reason, detail)


class FleetClock:
    """This process's fleet time, moved only by the world's ``clock`` messages (see the module docstring).

    ``tick_ns``: the control period; ``end_ns``: the run's last tick (no clock beyond it is real);
    ``lockstep``: the fleet's clock mode; ``max_rtf``: the fastest fleet time may run against wall time;
    ``cut_gap_ns``: in lockstep, the wall-clock silence after which a step of more than one tick is
    believed (a link that was cut and came back); ``tolerance_ns``: realtime, how far the world's stamp
    may be from this host's wall clock minus the epoch.
    """

    def __init__(self, tick_ns: int, end_ns: int, lockstep: bool, max_rtf: float = 50.0,
                 cut_gap_ns: int = 1_000_000_000, tolerance_ns: int = 1_000_000_000) -> None:
        self.tick_ns, self.end_ns, self.lockstep = int(tick_ns), int(end_ns), bool(lockstep)
        self.max_rtf, self.cut_gap_ns, self.tolerance_ns = float(max_rtf), int(cut_gap_ns), int(tolerance_ns)
        self.t_ns = -1  # the latest fleet time believed; -1 before the first clock
        self.tick = -1
        self.epoch_ns: int | None = None
        self._wall_ns = 0  # wall time of the last accepted clock

    @property
    def started(self) -> bool:
        return self.t_ns >= 0

    def offer(self, t_ns: int, tick: int, epoch_ns: int, wall_ns: int) -> Verdict:
        """A ``clock`` message (its fields) received at this host's wall time ``wall_ns``; accepted
        ones move fleet time."""
        if t_ns != tick * self.tick_ns:
            return _refuse("inconsistent", f"Clock.t_ns {t_ns} is not tick {tick} × {self.tick_ns} ns")
        if t_ns > self.end_ns:
            return _refuse("beyond_end", f"Clock.t_ns {t_ns * 1e-9:.3f} s is past the run's end "
                                         f"({self.end_ns * 1e-9:.3f} s)")
        if t_ns <= self.t_ns:
            return _refuse("stale", f"Clock.t_ns {t_ns} is not after the fleet time already believed ({self.t_ns})")
        if self.lockstep:
            if self.started and t_ns - self.t_ns > self.tick_ns:
                gap = wall_ns - self._wall_ns
                limit = self.tick_ns + self.max_rtf * gap
                if gap < self.cut_gap_ns or t_ns - self.t_ns > limit:
                    return _refuse("jump", f"Clock.t_ns jumps {(t_ns - self.t_ns) * 1e-9:.3f} s ahead after "
                                           f"{gap * 1e-9:.3f} s of wall time (lockstep moves one tick per clock)")
        else:
            if self.epoch_ns is not None and epoch_ns != self.epoch_ns:
                return _refuse("epoch", f"Clock.epoch_ns {epoch_ns} differs from the run's epoch {self.epoch_ns}")
            off = (wall_ns - epoch_ns) - t_ns
            if abs(off) > self.tolerance_ns:
                return _refuse("offset", f"Clock.t_ns is {off * -1e-9:+.3f} s off this host's wall clock "
                                         f"(tolerance {self.tolerance_ns * 1e-9:g} s)")
        self.t_ns, self.tick, self._wall_ns = int(t_ns), int(tick), int(wall_ns)
        if self.epoch_ns is None:
            self.epoch_ns = int(epoch_ns)
        return ACCEPT


def fleet_clock(s: Any, tick_ns: int, cut_gap_ns: int | None = None) -> FleetClock:
    """The fleet clock of scenario ``s`` (a ``wire.scenario.Scenario``) as its ``[guard]`` states it: a
    lockstep step beyond one tick believed after half ``fleet.lockstep_timeout_s`` of silence (or
    ``cut_gap_ns``)."""
    g = s.guard
    gap = int(s.fleet.lockstep_timeout_s * 0.5e9) if cut_gap_ns is None else int(cut_gap_ns)
    return FleetClock(tick_ns, s.duration_ns, s.fleet.clock == "lockstep", max_rtf=g.max_rtf, cut_gap_ns=gap,
                      tolerance_ns=int(g.clock_tolerance_s * 1e9))


@dataclass
class _Stream:
    session: int
    seq: int
    t_ns: int  # the stamp of the newest accepted message
    heard_ns: int  # the receiver's fleet time when it was accepted


class Sessions:
    """Per sender: which session is current and its newest sequence (see the module docstring).

    ``tick_ns``: a sender emits at most one message per tick, so its sequence may advance by at most
    the ticks between two stamps (plus one); ``takeover_ns``: how long (receiver fleet time) the current
    session must have been quiet before another session of the same sender is believed;
    ``strict_time``: stamps must strictly increase within a session (commands: one per tick).
    """

    def __init__(self, tick_ns: int, takeover_ns: int, strict_time: bool = False) -> None:
        self.tick_ns, self.takeover_ns, self.strict_time = int(tick_ns), int(takeover_ns), bool(strict_time)
        self._s: dict[int, _Stream] = {}

    def current(self, sender: int) -> tuple[int, int] | None:
        """(session, seq) of the newest accepted message of ``sender``."""
        st = self._s.get(sender)
        return None if st is None else (st.session, st.seq)

    def check(self, sender: int, session: int, seq: int, t_ns: int, now_ns: int) -> Verdict:
        """Whether a message (sender, session, seq, stamp t_ns) would be taken at fleet time ``now_ns``."""
        st = self._s.get(sender)
        if st is None:
            return ACCEPT
        quiet = now_ns - st.heard_ns
        if quiet >= self.takeover_ns:
            return ACCEPT  # the current stream fell silent: whatever comes next starts afresh (a restart)
        if session != st.session:
            return _refuse("session_conflict", f"session {session:#x} of sender {sender} while its session "
                                               f"{st.session:#x} spoke {quiet * 1e-9:.3f} s ago")
        if seq <= st.seq:
            return _refuse("stale_seq", f"seq {seq} of sender {sender} is not after its newest ({st.seq})")
        if t_ns < st.t_ns or (self.strict_time and t_ns == st.t_ns):
            return _refuse("stale_time", f"t_ns {t_ns} of sender {sender} seq {seq} is not after its newest "
                                         f"stamp ({st.t_ns})")
        allowed = (t_ns - st.t_ns) // self.tick_ns + 1
        if seq - st.seq > allowed:
            return _refuse("seq_jump", f"seq {seq} of sender {sender} jumps {seq - st.seq} ahead in "
                                       f"{(t_ns - st.t_ns) * 1e-9:.3f} s (at most {allowed})")
        return ACCEPT

    def commit(self, sender: int, session: int, seq: int, t_ns: int, now_ns: int) -> None:
        self._s[sender] = _Stream(int(session), int(seq), int(t_ns), int(now_ns))

    def offer(self, sender: int, session: int, seq: int, t_ns: int, now_ns: int) -> Verdict:
        v = self.check(sender, session, seq, t_ns, now_ns)
        if v:
            self.commit(sender, session, seq, t_ns, now_ns)
        return v


class CommandGate:
    """Which commands the world applies (DESIGN.md wire contract; docs/security.md).

    ``tick_ns``: the control period; ``lockstep``: a command must answer the current tick exactly;
    otherwise (realtime) a tick the world published no longer than ``window_ns`` ago; ``takeover_ns``:
    how long an agent's session must have been silent before a new session (a restarted agent) is
    taken — the firmware's command timeout, so the vehicle is already in its failsafe.
    """

    def __init__(self, tick_ns: int, lockstep: bool, window_ns: int, takeover_ns: int) -> None:
        self.tick_ns, self.lockstep, self.window_ns = int(tick_ns), bool(lockstep), int(window_ns)
        self.sessions = Sessions(tick_ns, takeover_ns, strict_time=True)

    def offer(self, robot: int, session: int, seq: int, t_ns: int, mode: str, tick_ns_now: int,
              on_ground: bool) -> Verdict:
        """A decoded command of ``robot`` arriving while the world's current (last published) tick is
        ``tick_ns_now``; ``on_ground``: the vehicle is on the ground or just above it (only then may
        ``off`` cut its motors). An ``off`` in the air is refused but still answers the tick."""
        if self.lockstep:
            if t_ns != tick_ns_now:
                return _refuse("not_current_tick", f"Command.t_ns {t_ns} of robot {robot} does not answer the "
                                                   f"current tick {tick_ns_now}")
        else:
            if t_ns % self.tick_ns or t_ns > tick_ns_now:
                return _refuse("unsent_state", f"Command.t_ns {t_ns} of robot {robot} answers no state the world "
                                               f"sent (latest tick {tick_ns_now})")
            if t_ns < tick_ns_now - self.window_ns:
                return _refuse("stale", f"Command.t_ns {t_ns} of robot {robot} is {(tick_ns_now - t_ns) * 1e-9:.3f}"
                                        f" s old (window {self.window_ns * 1e-9:g} s)")
        v = self.sessions.check(robot, session, seq, t_ns, tick_ns_now)
        if not v:
            return v
        self.sessions.commit(robot, session, seq, t_ns, tick_ns_now)
        if mode == "off" and not on_ground:
            return Verdict(False, "off_airborne", f"Command.mode 'off' of robot {robot} while its vehicle is airborne",
                           answered=True)
        return ACCEPT


class StateGate:
    """The states an agent acts on: one per tick, in order (see the module docstring).

    The world publishes ``clock`` for a tick before its states, on the same session, so a state for a
    tick whose clock has not been believed yet is not the world's: refused (``ahead_of_clock``), like a
    state at or before the last tick acted on (``stale``) and a second state for a tick already held
    (``duplicate``). A forged state can then only race the world's own, which follows its clock by
    microseconds.
    """

    def __init__(self, tick_ns: int, lockstep: bool) -> None:
        self.tick_ns, self.lockstep = int(tick_ns), bool(lockstep)
        self.acted_ns = -1
        self._held: dict[int, T] = {}

    def offer(self, t_ns: int, item: T, clock_ns: int) -> Verdict:
        """A state for tick ``t_ns`` arriving when the latest believed clock is ``clock_ns`` (−1: none)."""
        if t_ns <= self.acted_ns:
            return _refuse("stale", f"State.t_ns {t_ns} is not after the last tick acted on ({self.acted_ns})")
        if t_ns > clock_ns:
            return _refuse("ahead_of_clock", f"State.t_ns {t_ns} is for a tick the world's clock has not announced "
                                             f"(latest {clock_ns})")
        if self.lockstep and t_ns % self.tick_ns:
            return _refuse("off_grid", f"State.t_ns {t_ns} is not a tick of {self.tick_ns} ns")
        if t_ns in self._held:
            return _refuse("duplicate", f"State.t_ns {t_ns}: a state for this tick is already held")
        self._held[int(t_ns)] = item
        return ACCEPT

    def ready(self, clock_ns: int) -> list[int]:
        """Held ticks the world has announced (t ≤ ``clock_ns``), oldest first."""
        return sorted(t for t in self._held if t <= clock_ns)

    def take(self, t_ns: int) -> T:
        """Act on tick ``t_ns``: returns its state; everything at or before it is dropped (stale)."""
        item = self._held.pop(t_ns)
        self.acted_ns = max(self.acted_ns, int(t_ns))
        for t in [t for t in self._held if t <= t_ns]:
            del self._held[t]
        return item

    def discard_before(self, t_ns: int) -> int:
        """Drop held states older than ``t_ns`` (realtime: act on the newest only); returns how many."""
        old = [t for t in self._held if t < t_ns]
        for t in old:
            del self._held[t]
        return len(old)

    def __len__(self) -> int:
        return len(self._held)
