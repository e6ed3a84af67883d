"""The recorder process: every message on ``formflight/<fleet>/**`` into one MCAP file.

One channel per key expression (topic = the key, message encoding ``msgpack``, no schema).
Each message is written with ``log_time`` = its ``t_ns`` field (the fleet clock; the last one
seen when the payload has none or does not decode), ``publish_time`` = the wall-clock receive
time, ``sequence`` = a per-channel counter, and the payload bytes exactly as received: the
recorder never judges a message.

The Zenoh callback only enqueues; one writer thread writes. At least every ``flush_interval_s``
the open chunk is closed and the file flushed, so a recorder killed with SIGKILL leaves a
readable prefix (read it with ``tools.mcaplog``, which tolerates the missing summary).

Bounded whatever arrives (docs/security.md): a payload larger than the contract's limit for its key
(``wire.messages.max_payload``) is not recorded, and the queue between the callback and the writer
holds at most ``queue_max_bytes`` / ``queue_max_items``; beyond that messages are dropped, never
waited for (the fleet is never blocked by its recorder). Every drop is counted per reason and key and
reported in the recorder's last event, ``recorder_end`` on ``event/recorder`` (recorded in the file
itself). A writer that fails (disk full, ...) publishes ``recorder_failed`` with the reason, prints
it, and the process exits 1.

The shutdown handshake (docs/wire.md): the recorder counts the samples it takes in per key and answers a
query on ``recorded/<key>`` with that count (``wire.messages.Recorded``), from Zenoh's thread; every
fleet process asks it before closing its session, so its last events are in the file before it goes.
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import msgpack

from formflight.shell.guard import BoundedCounter
from formflight.shell.runtime import (
    CONFIRM_TIMEOUT_S,
    EventSink,
    add_scenario_args,
    add_transport_args,
    endpoints_from_args,
    key_kind,
    scenario_from_args,
    setup_logging,
    share_the_gil,
)
from formflight.shell.transport import Endpoints, declare_alive, open_session
from formflight.tools.mcapwrite import RecordingWriter
from formflight.wire.keys import Keys
from formflight.wire.messages import MAP_MARKERS, Recorded, max_payload

__all__ = ["RecorderConfig", "cli", "main"]

_MESSAGE_ENCODING = "msgpack"
_U64_MAX = 2**64 - 1
_POLL_S = 0.02  # the writer's longest sleep when the queue was nearly empty
_BATCH_ENOUGH = 256  # a take this large means the writer is behind: take again at once
_KEYS_COUNTED = 4096  # keys whose payload limit and arrivals are kept (a flood of made-up keys is not)


@dataclass(frozen=True)
class RecorderConfig:
    """What to record and where.

    ``flush_interval_s``: longest wall time between chunk flushes (bounds what a crash loses).
    ``chunk_size``: uncompressed bytes after which a chunk is closed anyway.
    ``fsync``: also ``os.fsync`` at each flush (survives a host crash, not only a process kill).
    """

    fleet: str
    out_path: Path
    endpoints: Endpoints
    flush_interval_s: float = 0.5
    chunk_size: int = 1024 * 1024
    fsync: bool = False
    queue_max_bytes: int = 64 * 1024 * 1024
    queue_max_items: int = 200_000


class _BoundedQueue:
    """The callback → writer queue, bounded in bytes and items; what does not fit is counted, never
    waited for. ``dropped[reason]`` counts per key (``oversize``: beyond the key's payload limit;
    ``queue_full``: the writer is behind). The writer takes everything queued at once (``take_all``)
    and polls: a wake-up per message cost more than writing it."""

    def __init__(self, max_bytes: int, max_items: int) -> None:
        self.max_bytes, self.max_items = int(max_bytes), int(max_items)
        self._items: list[tuple[str, bytes, int]] = []
        self._bytes = 0
        self.peak_bytes = 0
        self.peak_items = 0
        self.dropped: dict[str, BoundedCounter] = {"oversize": BoundedCounter(64), "queue_full": BoundedCounter(64)}
        self._lock = threading.Lock()

    def drop(self, reason: str, key: str) -> None:
        with self._lock:
            self.dropped[reason].add(key)

    def put(self, key: str, payload: bytes, recv_ns: int) -> bool:
        with self._lock:
            n = len(self._items)
            size = self._bytes + len(payload)
            if n >= self.max_items or size > self.max_bytes:
                self.dropped["queue_full"].add(key)
                return False
            self._items.append((key, payload, recv_ns))
            self._bytes = size
            if size > self.peak_bytes:
                self.peak_bytes = size
            if n >= self.peak_items:
                self.peak_items = n + 1
            return True

    def take_all(self) -> list[tuple[str, bytes, int]]:
        """Everything queued, oldest first; the queue is empty after."""
        with self._lock:
            items, self._items, self._bytes = self._items, [], 0
            return items

    def report(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {r: dict(c) for r, c in self.dropped.items() if c}

    @property
    def total_dropped(self) -> int:
        with self._lock:
            return sum(sum(c.values()) for c in self.dropped.values())


def _t_ns_of(payload: bytes) -> int | None:
    """The ``t_ns`` field of a msgpack map payload, or None when absent, invalid or undecodable."""
    if not payload or payload[0] not in MAP_MARKERS:  # garbage costs no decode
        return None
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:
        return None
    if not isinstance(obj, dict):
        return None
    t = obj.get("t_ns")
    # bool is an int subclass; MCAP times are uint64.
    if isinstance(t, int) and not isinstance(t, bool) and 0 <= t <= _U64_MAX:
        return t
    return None


def _flush_chunk(writer: RecordingWriter, stream: IO[bytes], fsync: bool) -> None:
    """Close the open chunk (with its message indexes), push it to the OS, and to the disk with ``fsync``."""
    writer.flush()
    if fsync:
        os.fsync(stream.fileno())


class _McapSink:
    """Writer-thread state: the MCAP writer, channel ids per key and their sequence counters."""

    def __init__(self, stream: IO[bytes], chunk_size: int) -> None:
        self.stream = stream
        self.writer = RecordingWriter(stream, chunk_size=chunk_size)
        self.writer.start(profile="", library="formflight-recorder")
        self.channels: dict[str, int] = {}
        self.sequence: dict[int, int] = {}
        self.last_t_ns = 0
        self.count = 0

    def write(self, key: str, payload: bytes, recv_ns: int) -> None:
        channel = self.channels.get(key)
        if channel is None:
            channel = self.writer.register_channel(topic=key, message_encoding=_MESSAGE_ENCODING, schema_id=0)
            self.channels[key] = channel
            self.sequence[channel] = 0
        t_ns = _t_ns_of(payload)
        if t_ns is None:
            t_ns = self.last_t_ns
        else:
            self.last_t_ns = t_ns
        seq = self.sequence[channel]
        self.sequence[channel] = seq + 1
        self.writer.add_message(
            channel_id=channel, log_time=t_ns, data=payload, publish_time=recv_ns, sequence=seq & 0xFFFFFFFF
        )
        self.count += 1


def _writer_loop(
    sink: _McapSink,
    q: _BoundedQueue,
    stop: threading.Event,
    flush_interval_s: float,
    fsync: bool,
    errors: list[BaseException],
) -> None:
    try:
        _write_until_stopped(sink, q, stop, flush_interval_s, fsync)
    except BaseException as exc:  # noqa: B036 - reported by main(), which then exits non-zero
        errors.append(exc)


def _write_until_stopped(
    sink: _McapSink, q: _BoundedQueue, stop: threading.Event, flush_interval_s: float, fsync: bool
) -> None:
    next_flush = time.monotonic() + flush_interval_s
    while True:
        stopping = stop.is_set()  # read before the last take: whatever was queued before it is written
        batch = q.take_all()
        for item in batch:
            sink.write(*item)
        if time.monotonic() >= next_flush:
            _flush_chunk(sink.writer, sink.stream, fsync)
            next_flush = time.monotonic() + flush_interval_s
        if stopping:
            return
        if len(batch) < _BATCH_ENOUGH:
            stop.wait(min(_POLL_S, max(0.0, next_flush - time.monotonic())))


def main(config: RecorderConfig, stop: threading.Event | None = None) -> int:
    """Record ``formflight/<fleet>/**`` into ``config.out_path`` until ``stop`` is set.

    Declares ``alive/recorder`` once the subscriber exists. Returns 0 after finishing the MCAP,
    1 when the writer thread failed (the file then keeps only its flushed prefix).
    """
    stop = stop if stop is not None else threading.Event()
    out_path = Path(config.out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    q = _BoundedQueue(config.queue_max_bytes, config.queue_max_items)
    writer_stop = threading.Event()
    errors: list[BaseException] = []
    keys = Keys(config.fleet)
    # Per key: [its payload limit, samples taken in] — the counts answer the shutdown handshake.
    kinds: dict[str, list[int]] = {}
    log = logging.getLogger("recorder")

    def _on_sample(sample) -> None:
        # Zenoh thread: check the size before copying, then enqueue only (never block).
        key = str(sample.key_expr)
        entry = kinds.get(key)
        if entry is None:
            entry = [max_payload(key_kind(key)), 0]
            if len(kinds) < _KEYS_COUNTED:
                kinds[key] = entry
        entry[1] += 1
        zb = sample.payload
        if len(zb) > entry[0]:
            q.drop("oversize", key)
            return
        q.put(key, zb.to_bytes(), time.time_ns())

    asked_prefix = keys.recorded(keys.prefix + "/")

    def _on_query(query) -> None:
        # ``recorded/<key>``: how many samples on <key> have arrived (Recorded). A wildcard asks nothing.
        asked = str(query.key_expr)
        if "*" in asked or "$" in asked or not asked.startswith(asked_prefix):
            return
        key = keys.prefix + "/" + asked[len(asked_prefix):]
        entry = kinds.get(key)
        received = entry[1] if entry is not None else (0 if len(kinds) < _KEYS_COUNTED else -1)
        query.reply(query.key_expr, Recorded(key=key, received=received).to_bytes())

    try:
        stream = open(out_path, "wb")  # noqa: SIM115 - closed below, after the writer thread
    except OSError as e:
        print(f"recorder: cannot open {out_path}: {_readable(e)}", file=sys.stderr)
        return 1
    try:
        sink = _McapSink(stream, config.chunk_size)
        thread = threading.Thread(
            target=_writer_loop,
            args=(sink, q, writer_stop, config.flush_interval_s, config.fsync, errors),
            name="mcap-writer",
            daemon=True,
        )
        thread.start()
        try:
            with open_session(config.endpoints) as session:
                events = EventSink(session, keys, "recorder", log)
                sub = session.declare_subscriber(keys.all, _on_sample)
                answers = session.declare_queryable(keys.recorded(keys.prefix + "/**"), _on_query)
                token = declare_alive(session, config.fleet, "recorder")
                t_start, cpu_start = time.monotonic(), time.process_time()
                try:
                    # A writer that died (disk full, ...) ends the run rather than queueing forever.
                    while not stop.wait(0.1) and thread.is_alive():
                        pass
                    if errors:
                        events.emit(sink.last_t_ns, "recorder_failed", reason=_readable(errors[0]),
                                    path=str(out_path), written=sink.count)
                    else:
                        # The last word, recorded in the file itself: what was written and what was not.
                        events.emit(sink.last_t_ns, "recorder_end", written=sink.count, dropped=q.report(),
                                    dropped_total=q.total_dropped, queue_peak_bytes=q.peak_bytes,
                                    queue_max_bytes=q.max_bytes, queue_peak_items=q.peak_items,
                                    queue_max_items=q.max_items, wall_s=time.monotonic() - t_start,
                                    messages_per_s=sink.count / max(1e-9, time.monotonic() - t_start),
                                    cpu_s=time.process_time() - cpu_start)  # recording (start-up apart), every thread
                        # Its own last word comes back through its subscriber: wait for it (bounded).
                        own = kinds.get(keys.event("recorder"), [0, 0])
                        deadline = time.monotonic() + CONFIRM_TIMEOUT_S
                        while own[1] < events.emitted and time.monotonic() < deadline:
                            time.sleep(0.01)
                            own = kinds.get(keys.event("recorder"), own)
                finally:
                    token.undeclare()
                    answers.undeclare()
                    sub.undeclare()
        finally:
            writer_stop.set()
            thread.join()
            if not errors:
                try:
                    sink.writer.finish()
                    stream.flush()
                    if config.fsync:
                        os.fsync(stream.fileno())
                except OSError as e:
                    errors.append(e)
    finally:
        try:
            stream.close()
        except OSError as e:  # the buffered tail did not fit on the disk
            errors.append(e)
    if errors:
        print(f"recorder: cannot write {out_path}: {_readable(errors[0])}; the file keeps its flushed prefix",
              file=sys.stderr)
        return 1
    dropped = q.total_dropped
    print(f"recorder: {sink.count} messages on {len(sink.channels)} channels -> {out_path}"
          + (f"; {dropped} dropped (see recorder_end)" if dropped else ""), file=sys.stderr)
    return 0


def _readable(e: BaseException) -> str:
    """An error as a user reads it: a full disk named as such."""
    if isinstance(e, OSError) and e.errno == errno.ENOSPC:
        return f"disk full ({e.strerror}, errno {e.errno})"
    if isinstance(e, OSError) and e.strerror:
        return f"{e.strerror} (errno {e.errno})"
    return f"{type(e).__name__}: {e}"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="formflight record", description="Record a fleet's messages to MCAP.")
    p.add_argument("--fleet", help="fleet name (keys formflight/<fleet>/**); or give --scenario")
    add_scenario_args(p, required=False)
    p.add_argument("--out", required=True, type=Path, help="output .mcap path")
    add_transport_args(p)
    return p


def cli(argv: list[str] | None = None) -> int:
    """``formflight record``: run the recorder until SIGINT/SIGTERM, then finish the file; exit 0."""
    ap = _parser()
    args = ap.parse_args(argv)
    if (args.fleet is None) == (args.scenario is None):
        ap.error("give exactly one of --fleet or --scenario")
    if args.scenario is not None:
        args.fleet = scenario_from_args("formflight record", args).fleet.name
    setup_logging("recorder", args.log_level)
    share_the_gil()
    config = RecorderConfig(fleet=args.fleet, out_path=args.out, endpoints=endpoints_from_args(args))
    stop = threading.Event()

    def _on_signal(signum, frame) -> None:
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _on_signal)
        signal.signal(signal.SIGTERM, _on_signal)
    return main(config, stop)


if __name__ == "__main__":
    raise SystemExit(cli())
