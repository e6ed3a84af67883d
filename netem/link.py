"""The netem link model: per-link delivery of robot-to-robot messages (paper Sect. 5.3) — pure and seeded.

The paper emulated degraded communication by letting each robot-to-robot message through with
probability ρ (Sect. 5.3) over a ZigBee radio of 57.6 kbps (Sect. 5.1). This core generalises that
into a small, deterministic network emulator. It reads no clock: every time is integer
nanoseconds on the fleet clock, passed in by the shell.

What happens to a message ``submit(t, src, payload)`` — for every destination ``dst`` in the
sender's neighbourhood, exactly one outcome, checked in this order:

1. **tx outage** of ``src`` active at send time ``t`` → ``dropped_outage``. The radio is off, so the
   message takes no airtime.
2. **radio queue** (only when the sender's radio has a finite bandwidth): the sender's radio is one
   broadcast transmitter with a FIFO queue that holds at most ``queue_limit`` messages, the one on
   the air included. A message that finds it full is tail-dropped → ``dropped_queue`` for every
   destination. Otherwise it leaves the radio at ``t_leave = max(t, radio free) + 8·(len + overhead)/bw``
   (rounded up to the ns), **once** for all destinations.
3. **partition** separating ``src`` and ``dst`` at send time → ``dropped_partition``.
4. **loss**: delivered with probability ``success_prob`` (ρ), independently per destination →
   ``dropped_loss``.
5. delivery time ``t_leave + delay + jitter`` (see :class:`LinkParams` for the jitter laws); with
   ``keep_order`` it is raised to the last delivery time on that link, so a link never reorders.
6. **rx checks at delivery time**: an outage of ``dst`` with ``direction="both"`` or a partition
   separating the pair, active at the delivery time → ``dropped_outage`` / ``dropped_partition``
   (booked when ``pop_due`` passes that time).

Schedules are half-open windows ``[start_s, end_s)``: a message at ``start − 1 ns`` is unaffected,
at ``start`` it is affected, at ``end`` it is unaffected again. Seconds become ns by rounding.

The fate of a message (including its rx checks) is decided when it is submitted, so
:meth:`LinkModel.set_params` applies to messages submitted after the change; messages already in
the radio queue or in flight keep the fate they were given.

Randomness: each directed link (src, dst) owns a ``numpy.random.Generator`` seeded from
``SeedSequence(seed, spawn_key=(src, dst))``, and every (message, destination) pair draws exactly
two uniforms from it (loss, jitter) whatever its fate. A link's stream therefore depends only on
the seed, the pair and how many messages were sent on it — never on other links, outages or order.

Radio parameters of a sender (bandwidth, queue limit, overhead) come from the params of the links
it currently sends on: a broadcast must be decodable by every receiver, so the radio runs at the
*smallest* ``bandwidth_bps`` among them, with the smallest ``queue_limit`` and largest
``overhead_bytes``. With the usual single default they are just the default's.
"""

from __future__ import annotations

import heapq
import math
from bisect import bisect_right
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any

import numpy as np

from formflight.wire.netem_config import LinkParams, NetemConfig, Outage, Partition

__all__ = ["DELAY_HIST_EDGES_MS", "Delivery", "LinkStats", "LinkModel"]

# Histogram bin i counts delays in [edges[i], edges[i+1]) ms; the last bin is [1000, ∞).
DELAY_HIST_EDGES_MS = (0.0, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0, math.inf)

_NS_PER_S = 1_000_000_000
_NS_PER_MS = 1_000_000
_NS_FOREVER = 2**63 - 1
_STD_NORMAL = NormalDist()
_HIST_EDGES_NS = [float(e * _NS_PER_MS) for e in DELAY_HIST_EDGES_MS[1:-1]]  # (bisect: a scalar a delivery)


def _is_real(x: Any) -> bool:
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(x, bool | np.bool_)


def _is_int(x: Any) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool | np.bool_)


def _s_to_ns(x: float) -> int:
    return _NS_FOREVER if math.isinf(x) else int(round(x * _NS_PER_S))


@dataclass(frozen=True)
class Delivery:
    """One message to hand to ``dst`` at ``t_deliver_ns`` (publish on ``rx/<dst>/<key_suffix>/<src>``)."""

    t_deliver_ns: int
    t_sent_ns: int
    src: int
    dst: int
    payload: bytes
    key_suffix: str = "plan"
    seq: int = 0  # model-wide submission number; breaks ties in the delivery order


@dataclass(frozen=True)
class LinkStats:
    """Counters of one directed link. ``sent`` = delivered + all dropped_* + in_flight.

    Delays are t_deliver − t_sent of delivered messages (queueing, airtime, latency, jitter and
    order holding included), kept as exact integer ns sums. ``delay_hist[i]`` counts delays in
    ``[DELAY_HIST_EDGES_MS[i], DELAY_HIST_EDGES_MS[i+1])``.
    """

    sent: int = 0
    delivered: int = 0
    dropped_loss: int = 0
    dropped_outage: int = 0
    dropped_partition: int = 0
    dropped_queue: int = 0
    in_flight: int = 0
    bytes_delivered: int = 0
    delay_sum_ns: int = 0
    delay_sumsq_ns2: int = 0
    delay_hist: tuple[int, ...] = (0,) * (len(DELAY_HIST_EDGES_MS) - 1)

    @property
    def delay_mean_ms(self) -> float:
        return self.delay_sum_ns / self.delivered / _NS_PER_MS if self.delivered else math.nan

    @property
    def delay_std_ms(self) -> float:
        """Population standard deviation of delivered delays (ms)."""
        n = self.delivered
        if not n:
            return math.nan
        var_ns2 = (n * self.delay_sumsq_ns2 - self.delay_sum_ns**2) / (n * n)  # exact ints until here
        return math.sqrt(max(var_ns2, 0.0)) / _NS_PER_MS

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: counters, delay mean/std/sums in ms, histogram with its finite edges."""
        mean, std = self.delay_mean_ms, self.delay_std_ms
        return dict(
            sent=self.sent, delivered=self.delivered, dropped_loss=self.dropped_loss,
            dropped_outage=self.dropped_outage, dropped_partition=self.dropped_partition,
            dropped_queue=self.dropped_queue, in_flight=self.in_flight, bytes_delivered=self.bytes_delivered,
            delay_mean_ms=None if math.isnan(mean) else mean, delay_std_ms=None if math.isnan(std) else std,
            delay_sum_ms=self.delay_sum_ns / _NS_PER_MS, delay_sumsq_ms2=self.delay_sumsq_ns2 / _NS_PER_MS**2,
            # The last bin is open: [edges[-1], ∞).
            delay_hist_edges_ms=list(DELAY_HIST_EDGES_MS[:-1]), delay_hist=list(self.delay_hist),
        )


class _Acc:
    """Mutable counters behind one LinkStats."""

    __slots__ = ("c", "hist")

    def __init__(self) -> None:
        self.c = dict.fromkeys(
            ("sent", "delivered", "dropped_loss", "dropped_outage", "dropped_partition", "dropped_queue",
             "in_flight", "bytes_delivered", "delay_sum_ns", "delay_sumsq_ns2"), 0)
        self.hist = [0] * (len(DELAY_HIST_EDGES_MS) - 1)

    def snapshot(self) -> LinkStats:
        return LinkStats(**self.c, delay_hist=tuple(self.hist))


@dataclass(frozen=True)
class _Radio:
    bandwidth_bps: float | None
    queue_limit: int
    overhead_bytes: int


class _Schedule:
    """Outage and partition windows in ns, for fast membership tests."""

    def __init__(self, outages: tuple[Outage, ...], partitions: tuple[Partition, ...]) -> None:
        self.tx: dict[int, list[tuple[int, int]]] = {}
        self.rx: dict[int, list[tuple[int, int]]] = {}
        for o in outages:
            w = (_s_to_ns(o.start_s), _s_to_ns(o.end_s))
            self.tx.setdefault(o.robot, []).append(w)
            if o.direction == "both":
                self.rx.setdefault(o.robot, []).append(w)
        self.parts = [
            (_s_to_ns(p.start_s), _s_to_ns(p.end_s), {r: k for k, g in enumerate(p.groups) for r in g})
            for p in partitions
        ]

    @staticmethod
    def _in(windows: list[tuple[int, int]] | None, t: int) -> bool:
        return windows is not None and any(a <= t < b for a, b in windows)

    def tx_out(self, robot: int, t: int) -> bool:
        return self._in(self.tx.get(robot), t)

    def rx_out(self, robot: int, t: int) -> bool:
        return self._in(self.rx.get(robot), t)

    def split(self, a: int, b: int, t: int) -> bool:
        # -1 is the implicit group of robots listed nowhere.
        return any(s <= t < e and g.get(a, -1) != g.get(b, -1) for s, e, g in self.parts)


def _least_delay_ns(p: LinkParams) -> int:
    if p.jitter_dist == "normal" and p.jitter_ms > 0.0:
        return 0
    return int(round(p.delay_ms * _NS_PER_MS))  # t_del rounds delay + jitter >= delay: never below this


def _jitter_ms(p: LinkParams, u: float) -> float:
    """Extra latency (ms) from one uniform u ∈ [0, 1), by inverse CDF so every law uses one draw."""
    j = p.jitter_ms
    if j == 0.0:
        return 0.0
    if p.jitter_dist == "uniform":
        return u * j
    if p.jitter_dist == "exponential":
        return -j * math.log1p(-u)
    # Normal truncated to delay + jitter >= 0: map u into [Φ(a), 1) with a = −delay/σ.
    lo = _STD_NORMAL.cdf(-p.delay_ms / j)
    q = lo + u * (1.0 - lo)
    q = min(max(q, 1e-300), 1.0 - 1e-16)
    return max(j * _STD_NORMAL.inv_cdf(q), -p.delay_ms)


_UNSET: Any = object()


class LinkModel:
    """Decides whether and when each message reaches each neighbour (see the module docstring).

    Call :meth:`submit` as messages are sent (per sender with nondecreasing ``t_ns``) and
    :meth:`pop_due` as the fleet clock advances; :meth:`next_due_ns` tells when to wake next.
    """

    def __init__(self, config: NetemConfig, robot_ids: Iterable[int], seed: int) -> None:
        ids = tuple(sorted({int(r) for r in robot_ids}))
        if any(r < 0 for r in ids):
            raise ValueError(f"robot ids must be >= 0, got {ids}")
        if not _is_int(seed) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        self._ids = ids
        self._seed = int(seed)
        self._rngs: dict[tuple[int, int], np.random.Generator] = {}
        self._acc: dict[tuple[int, int], _Acc] = {}
        self._queue: dict[int, deque[int]] = {r: deque() for r in ids}  # leave times of messages in radio
        self._last_submit: dict[int, int] = {}
        self._last_deliver: dict[tuple[int, int], int] = {}
        self._heap: list[tuple[int, int, int, int, Delivery]] = []
        self._drops: list[tuple[int, int, int, str]] = []  # (t, src, dst, counter) booked at t
        self._seq = 0
        self._apply(config)

    # ----------------------------------------------------------------- configuration
    @property
    def config(self) -> NetemConfig:
        return self._config

    @property
    def robot_ids(self) -> tuple[int, ...]:
        return self._ids

    def _apply(self, config: NetemConfig) -> None:
        known = set(self._ids)

        def need(r: int, what: str) -> None:
            if r not in known:
                raise ValueError(f"{what} names robot {r}, not one of {self._ids}")

        for s, t in config.links:
            need(s, f"links[({s}, {t})]")
            need(t, f"links[({s}, {t})]")
        for k, o in enumerate(config.outages):
            need(o.robot, f"outages[{k}]")
        for k, p in enumerate(config.partitions):
            for g in p.groups:
                for r in g:
                    need(r, f"partitions[{k}]")
        if config.neighbours is None:
            dests = {i: tuple(j for j in self._ids if j != i) for i in self._ids}
        else:
            for i, js in config.neighbours.items():
                need(i, "neighbours")
                for j in js:
                    need(j, f"neighbours[{i}]")
            dests = {i: tuple(sorted(set(config.neighbours.get(i, ())) - {i})) for i in self._ids}
        radios = {}
        for i, js in dests.items():
            ps = [config.params(i, j) for j in js] or [config.default]
            bws = [p.bandwidth_bps for p in ps if p.bandwidth_bps is not None]
            radios[i] = _Radio(min(bws) if bws else None, min(p.queue_limit for p in ps),
                               max(p.overhead_bytes for p in ps))
        self._config = config
        self._dests = dests
        self._radios = radios
        self._sched = _Schedule(config.outages, config.partitions)
        # Each sender's links as (dst, its stream, its counters, its parameters), looked up once here rather
        # than per message (the world's vehicle links submit 2N a tick).
        self._out = {i: tuple((j, self._rng(i, j), self._acc_for(i, j), config.params(i, j)) for j in js)
                     for i, js in dests.items()}

    def least_delay_ns(self) -> int:
        """The least latency a message submitted now can have on any of this model's links (ns): a message
        sent at t is never delivered before t + this. The smallest fixed ``delay_ms`` (jitter only adds,
        airtime and order only delay), 0 on a link whose normal jitter may take the delay back (there
        ``delay + jitter >= 0`` is the only bound). The world steps this far ahead of the commands it
        waits for (world/process.py)."""
        return min((_least_delay_ns(p) for outs in self._out.values() for *_, p in outs), default=0)

    def set_params(self, default: LinkParams | None = None, links: Mapping[tuple[int, int], LinkParams] | None = None,
                   outages: Iterable[Outage] | None = None, partitions: Iterable[Partition] | None = None,
                   neighbours: Mapping[int, Iterable[int]] | None = _UNSET) -> None:
        """Change the model at run time; an argument left out (None) is unchanged.

        ``links`` replaces all per-link overrides; ``outages``/``partitions`` replace their
        schedules (pass ``()`` to clear); ``neighbours=None`` means all-to-all. Applies to messages
        submitted after the call; queued and in-flight messages keep their fate.
        """
        c = self._config
        self._apply(NetemConfig(
            default=c.default if default is None else default,
            links=c.links if links is None else dict(links),
            outages=c.outages if outages is None else tuple(outages),
            partitions=c.partitions if partitions is None else tuple(partitions),
            neighbours=c.neighbours if neighbours is _UNSET else neighbours,
        ))

    def neighbours_of(self, src: int) -> tuple[int, ...]:
        """The robots ``src``'s messages currently go to."""
        return self._dests[src]

    # ----------------------------------------------------------------- traffic
    def _rng(self, src: int, dst: int) -> np.random.Generator:
        g = self._rngs.get((src, dst))
        if g is None:
            g = np.random.Generator(np.random.PCG64(np.random.SeedSequence(self._seed, spawn_key=(src, dst))))
            self._rngs[(src, dst)] = g
        return g

    def _acc_for(self, src: int, dst: int) -> _Acc:
        a = self._acc.get((src, dst))
        if a is None:
            a = self._acc[(src, dst)] = _Acc()
        return a

    def submit(self, t_ns: int, src: int, payload: bytes, key_suffix: str = "plan") -> None:
        """Sender ``src`` transmits ``payload`` at fleet time ``t_ns`` to its neighbourhood."""
        t = int(t_ns)
        if src not in self._dests:
            raise ValueError(f"unknown sender {src!r}, robots are {self._ids}")
        if t < self._last_submit.get(src, t):
            raise ValueError(f"submit time went backwards for robot {src}: {t} < {self._last_submit[src]}")
        self._last_submit[src] = t
        out = self._out[src]
        if not out:
            return
        seq = self._seq
        self._seq += 1
        # Two draws per (message, destination) whatever happens, so each link's stream is fixed.
        draws = [g.random(2).tolist() for _, g, _, _ in out]
        for _, _, a, _ in out:
            a.c["sent"] += 1
        sched = self._sched
        if sched.tx and sched.tx_out(src, t):
            for _, _, a, _ in out:
                a.c["dropped_outage"] += 1
            return
        t_leave = self._through_radio(src, t, len(payload))
        if t_leave is None:
            for _, _, a, _ in out:
                a.c["dropped_queue"] += 1
            return
        parts, rx = bool(sched.parts), bool(sched.rx)
        for (j, _, a, p), (u_loss, u_jit) in zip(out, draws, strict=True):
            if parts and sched.split(src, j, t):
                a.c["dropped_partition"] += 1
                continue
            if u_loss >= p.success_prob:  # P(u < ρ) = ρ, and ρ = 1 never drops
                a.c["dropped_loss"] += 1
                continue
            t_del = t_leave + int(round((p.delay_ms + _jitter_ms(p, u_jit)) * _NS_PER_MS))
            if p.keep_order:
                t_del = max(t_del, self._last_deliver.get((src, j), t_del))
            a.c["in_flight"] += 1
            if rx and sched.rx_out(j, t_del):
                heapq.heappush(self._drops, (t_del, src, j, "dropped_outage"))
            elif parts and sched.split(src, j, t_del):
                heapq.heappush(self._drops, (t_del, src, j, "dropped_partition"))
            else:
                self._last_deliver[(src, j)] = t_del
                d = Delivery(t_del, t, src, j, payload, key_suffix, seq)
                heapq.heappush(self._heap, (t_del, src, j, seq, d))

    def _through_radio(self, src: int, t: int, nbytes: int) -> int | None:
        """Time the message leaves ``src``'s radio, or None if the queue is full (tail drop)."""
        r = self._radios[src]
        if r.bandwidth_bps is None:
            return t
        q = self._queue[src]
        while q and q[0] <= t:
            q.popleft()
        if len(q) >= r.queue_limit:
            return None
        airtime = math.ceil(8 * (nbytes + r.overhead_bytes) * _NS_PER_S / r.bandwidth_bps)
        t_leave = max(t, q[-1] if q else t) + airtime
        q.append(t_leave)
        return t_leave

    def pop_due(self, t_ns: int) -> list[Delivery]:
        """All deliveries due at or before ``t_ns``, sorted by (t_deliver_ns, src, dst, seq)."""
        t = int(t_ns)
        while self._drops and self._drops[0][0] <= t:
            _, s, j, counter = heapq.heappop(self._drops)
            c = self._acc[(s, j)].c
            c["in_flight"] -= 1
            c[counter] += 1
        out = []
        while self._heap and self._heap[0][0] <= t:
            d = heapq.heappop(self._heap)[-1]
            a = self._acc[(d.src, d.dst)]
            c = a.c
            c["in_flight"] -= 1
            c["delivered"] += 1
            c["bytes_delivered"] += len(d.payload)
            delay = d.t_deliver_ns - d.t_sent_ns
            c["delay_sum_ns"] += delay
            c["delay_sumsq_ns2"] += delay * delay
            a.hist[bisect_right(_HIST_EDGES_NS, delay)] += 1
            out.append(d)
        return out

    def next_due_ns(self) -> int | None:
        """Delivery time of the earliest pending delivery, or None when nothing is in flight."""
        return self._heap[0][0] if self._heap else None

    def pending(self) -> int:
        """Messages in flight that will be delivered."""
        return len(self._heap)

    # ----------------------------------------------------------------- accounting
    def stats(self) -> dict[tuple[int, int], LinkStats]:
        """Snapshot of every link's counters, keyed (src, dst) in sorted order."""
        return {k: self._acc[k].snapshot() for k in sorted(self._acc)}

    def totals(self) -> LinkStats:
        """All links' counters summed (histogram included)."""
        tot = _Acc()
        for a in self._acc.values():
            for k, v in a.c.items():
                tot.c[k] += v
            tot.hist = [x + y for x, y in zip(tot.hist, a.hist, strict=True)]
        return tot.snapshot()
