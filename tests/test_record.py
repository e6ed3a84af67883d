"""Zenoh session helper, recorder process and MCAP reading: real processes, real sessions."""

from __future__ import annotations

import json
import logging
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from formflight.shell.runtime import EventSink
from formflight.shell.transport import (
    Endpoints,
    declare_alive,
    free_tcp_port,
    loopback_endpoint,
    open_session,
    wait_alive,
    watch_alive,
    zenoh_config,
)
from formflight.tools.mcaplog import channel_counts, iter_messages, load_msgpack, time_span, topic_matches
from formflight.tools.mcapwrite import RecordingWriter
from formflight.tools.record import RecorderConfig, _flush_chunk, _t_ns_of, main
from formflight.wire.keys import Keys
from formflight.wire.messages import Recorded

REPO = Path(__file__).resolve().parents[1]
_MCAP_MAGIC = b"\x89MCAP0\r\n"


@pytest.fixture
def procs():
    """Child processes started by a test; every one is killed on the way out, pass or fail."""
    started: list[subprocess.Popen] = []
    try:
        yield started
    finally:
        for p in started:
            if p.poll() is None:
                p.kill()
        for p in started:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass


def _start_recorder(procs, fleet: str, out: Path, port: int, client: bool = False,
                    connect: bool = False) -> subprocess.Popen:
    """The recorder process listening on ``port`` as a peer, or (``client``) a client of a router there, or
    (``connect``) a peer connecting to one there."""
    where = ["--mode", "client", "--connect"] if client else ["--connect"] if connect else ["--listen"]
    cmd = [sys.executable, "-m", "formflight.tools.record", "--fleet", fleet, "--out", str(out),
           *where, loopback_endpoint(port)]
    p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    procs.append(p)
    return p


def _poll(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


# ---------------------------------------------------------------- transport


def test_zenoh_config_sets_mode_endpoints_and_scouting(tmp_path):
    ep = Endpoints(connect=("tcp/127.0.0.1:7999",), mode="peer")
    c = zenoh_config(ep)
    assert json.loads(c.get_json("mode")) == "peer"
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    # Peer on loopback only: listens on loopback so gossip advertises reachable locators.
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("scouting/gossip/enabled")) is True

    cfg = tmp_path / "z.json5"
    cfg.write_text('{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:7001"] }, '
                   'scouting: { multicast: { enabled: true } } }')
    c = zenoh_config(Endpoints(mode="client", connect=("tcp/10.0.0.1:7447",), config_file=str(cfg)))
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]  # from the file
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is True  # the file wins
    with pytest.raises(ValueError):
        Endpoints(mode="bogus")
    assert loopback_endpoint(1234) == "tcp/127.0.0.1:1234"
    assert 0 < free_tcp_port() < 65536


def _exchange_once(hub_ep: str, fleet: str) -> None:
    with (
        open_session(Endpoints(listen=(hub_ep,))) as hub,
        open_session(Endpoints(connect=(hub_ep,))) as a,
        open_session(Endpoints(connect=(hub_ep,))) as b,
    ):
        got: dict[str, list[bytes]] = {"a": [], "b": []}
        cond = threading.Condition()

        def _sink(name):
            def _cb(sample):
                with cond:
                    got[name].append(sample.payload.to_bytes())
                    cond.notify_all()
            return _cb

        sub_a = a.declare_subscriber(f"formflight/{fleet}/to/a", _sink("a"))
        sub_b = b.declare_subscriber(f"formflight/{fleet}/to/b", _sink("b"))
        tok_a = declare_alive(a, fleet, "a")
        tok_b = declare_alive(b, fleet, "b")
        # (whether a session's own token shows in its liveliness history varies: not asserted)
        assert "b" in wait_alive(a, fleet, ["b"], 10)
        assert "a" in wait_alive(b, fleet, ["a"], 10)
        # Published right after readiness: nothing may be lost to subscription propagation.
        for i in range(5):
            a.put(f"formflight/{fleet}/to/b", b"a->b %d" % i)
            b.put(f"formflight/{fleet}/to/a", b"b->a %d" % i)
        with cond:
            assert cond.wait_for(lambda: len(got["a"]) == 5 and len(got["b"]) == 5, timeout=5), got
        assert got["b"] == [b"a->b %d" % i for i in range(5)]
        assert got["a"] == [b"b->a %d" % i for i in range(5)]
        # a and b talk directly (they learnt each other by gossip), and both know the hub.
        assert b.info.zid() in a.info.peers_zid()
        assert hub.info.zid() in a.info.peers_zid() and hub.info.zid() in b.info.peers_zid()
        for e in (sub_a, sub_b, tok_a, tok_b):
            e.undeclare()


@pytest.mark.timeout(60)
def test_two_peers_through_a_listening_peer_exchange_messages():
    hub_ep = loopback_endpoint(free_tcp_port())
    for trial in range(3):
        _exchange_once(hub_ep, f"t-hub{trial}")


@pytest.mark.timeout(60)
def test_wait_alive_times_out_naming_the_missing():
    ep = loopback_endpoint(free_tcp_port())
    with open_session(Endpoints(listen=(ep,))) as s, open_session(Endpoints(connect=(ep,))) as other:
        tok = declare_alive(other, "t-miss", "agent/1")
        assert "agent/1" in wait_alive(s, "t-miss", ["agent/1"], 10)
        t0 = time.monotonic()
        with pytest.raises(TimeoutError, match=r"agent/2, world"):
            wait_alive(s, "t-miss", ["agent/1", "agent/2", "world"], 0.3)
        assert 0.3 <= time.monotonic() - t0 < 2.0
        tok.undeclare()


_CHILD = r"""
import sys, time
from formflight.shell.transport import Endpoints, declare_alive, open_session
with open_session(Endpoints(connect=(sys.argv[1],))) as s:
    token = declare_alive(s, "t-kill", "agent/7")
    time.sleep(120)
"""


@pytest.mark.timeout(60)
def test_token_disappears_when_owner_is_sigkilled(procs):
    ep = loopback_endpoint(free_tcp_port())
    with open_session(Endpoints(listen=(ep,))) as s:
        events: list[tuple[str, bool, float]] = []
        cond = threading.Condition()

        def _on_change(name, alive):
            with cond:
                events.append((name, alive, time.monotonic()))
                cond.notify_all()

        watcher = watch_alive(s, "t-kill", _on_change)
        p = subprocess.Popen([sys.executable, "-c", _CHILD, ep], cwd=REPO)
        procs.append(p)
        wait_alive(s, "t-kill", ["agent/7"], 20)
        t_kill = time.monotonic()
        p.send_signal(signal.SIGKILL)
        with cond:
            assert cond.wait_for(lambda: ("agent/7", False) in [(n, a) for n, a, _ in events], timeout=15)
        t_gone = next(t for n, a, t in events if n == "agent/7" and not a)
        watcher.undeclare()
    lag = t_gone - t_kill
    print(f"liveliness token gone {lag * 1e3:.1f} ms after SIGKILL")
    assert ("agent/7", True) in [(n, a) for n, a, _ in events]
    assert lag < 2.0  # the TCP link drops at once on loopback; far below the 10 s lease


# ---------------------------------------------------------------- recorder


@pytest.mark.timeout(60)
def test_recorder_process_sigterm_writes_exact_file(tmp_path, procs):
    fleet, port = "t-rec", free_tcp_port()
    out = tmp_path / "run.mcap"
    rec = _start_recorder(procs, fleet, out, port)
    n = 40
    sent: dict[str, list[tuple[int, bytes]]] = {}
    with open_session(Endpoints(connect=(loopback_endpoint(port),))) as s:
        wait_alive(s, fleet, ["recorder"], 20)
        keys = [f"formflight/{fleet}/truth/1", f"formflight/{fleet}/clock"]
        t_ns = 1_000_000_000
        for i in range(n):
            for k, key in enumerate(keys):
                t_ns += 1_000_000 + k
                payload = msgpack.packb({"t_ns": t_ns, "id": 1, "i": i, "p": [0.1 * i, 0.0, 1.0]})
                s.put(key, payload)
                sent.setdefault(key, []).append((t_ns, payload))
        garbage_key = f"formflight/{fleet}/event/test"
        garbage = b"\xc1\xc1 not msgpack \x00\xff"
        s.put(garbage_key, garbage)
        # Delivery observed, not slept on: the recorder flushes every 0.5 s.
        _poll(lambda: sum(channel_counts(out).values()) == 2 * n + 1, 15, "all messages in the file")
    rec.send_signal(signal.SIGTERM)
    assert rec.wait(timeout=15) == 0, rec.stderr.read().decode()

    end_key = f"formflight/{fleet}/event/recorder"
    assert channel_counts(out) == {keys[0]: n, keys[1]: n, garbage_key: 1, end_key: 1}
    (_k, _t, end), = load_msgpack(out, end_key)
    assert end["kind"] == "recorder_end" and end["details"]["written"] == 2 * n + 1
    assert end["details"]["dropped"] == {} and end["details"]["dropped_total"] == 0
    for key in keys:
        got = [(t, data) for _topic, t, data in iter_messages(out, topics=[key])]
        assert got == sent[key]
    # Undecodable: stamped with the last t_ns the recorder saw.
    assert list(iter_messages(out, topic_glob="formflight/*/event/test")) == [(garbage_key, t_ns, garbage)]
    assert time_span(out) == (sent[keys[0]][0][0], t_ns)
    loaded = load_msgpack(out, f"formflight/{fleet}/**")
    assert len(loaded) == 2 * n + 1 and loaded.skipped == 1
    assert [t for _k, t, _d in loaded if _k != end_key] == sorted(t for v in sent.values() for t, _ in v)

    with open(out, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == ""
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 2 * n + 2
        assert {c.topic for c in summary.channels.values()} == {*keys, garbage_key, end_key}
        assert all(c.schema_id == 0 and c.message_encoding == "msgpack" for c in summary.channels.values())
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        seqs: dict[str, list[int]] = {}
        wall = time.time_ns()
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            seqs.setdefault(channel.topic, []).append(message.sequence)
            assert wall - 60e9 < message.publish_time <= wall  # wall-clock receive time
    assert seqs == {keys[0]: list(range(n)), keys[1]: list(range(n)), garbage_key: [0], end_key: [0]}


@pytest.mark.timeout(60)
def test_recorder_sigkill_leaves_recent_readable_prefix(tmp_path, procs):
    fleet, port = "t-kill9", free_tcp_port()
    out = tmp_path / "run.mcap"
    rec = _start_recorder(procs, fleet, out, port)
    flush_interval_s = RecorderConfig(fleet, out, Endpoints()).flush_interval_s
    sent: dict[str, list[bytes]] = {}
    with open_session(Endpoints(connect=(loopback_endpoint(port),))) as s:
        wait_alive(s, fleet, ["recorder"], 20)
        keys = [f"formflight/{fleet}/state/1", f"formflight/{fleet}/cmd/1"]
        start = time.monotonic()
        i = 0
        while time.monotonic() - start < 2.2:
            for key in keys:
                payload = msgpack.packb({"t_ns": time.time_ns(), "id": 1, "seq": i})
                s.put(key, payload)
                sent.setdefault(key, []).append(payload)
            i += 1
            time.sleep(0.005)
        kill_ns = time.time_ns()
        rec.send_signal(signal.SIGKILL)
        rec.wait(timeout=10)
    assert rec.returncode == -signal.SIGKILL

    assert out.read_bytes()[-8:] != _MCAP_MAGIC  # no footer: the file really is unfinished
    got = list(iter_messages(out))
    assert got, "nothing readable"
    last_t = max(t for _k, t, _d in got)
    lag_s = (kill_ns - last_t) * 1e-9
    print(f"SIGKILL: {len(got)} readable of {sum(map(len, sent.values()))} sent; newest {lag_s:.3f} s old")
    assert 0 <= lag_s <= 1.0 + flush_interval_s
    for key in keys:
        mine = [d for k, _t, d in got if k == key]
        assert mine == sent[key][: len(mine)]  # a contiguous, byte-identical prefix
    assert channel_counts(out) == {k: sum(1 for kk, _t, _d in got if kk == k) for k in keys}
    lo, hi = time_span(out)
    assert hi == last_t and lo == min(t for _k, t, _d in got)


@pytest.mark.timeout(60)
def test_recorder_main_in_process_stops_on_event(tmp_path):
    fleet, ep = "t-inproc", loopback_endpoint(free_tcp_port())
    out = tmp_path / "sub" / "run.mcap"
    stop = threading.Event()
    result: list[int] = []
    cfg = RecorderConfig(fleet=fleet, out_path=out, endpoints=Endpoints(listen=(ep,)), flush_interval_s=0.1)
    th = threading.Thread(target=lambda: result.append(main(cfg, stop)))
    th.start()
    try:
        with open_session(Endpoints(connect=(ep,))) as s:
            wait_alive(s, fleet, ["recorder"], 20)
            s.put(f"formflight/{fleet}/status/2", msgpack.packb({"id": 2}))  # no t_ns: stamped 0
            s.put(f"formflight/{fleet}/status/2", msgpack.packb({"id": 2, "t_ns": 5}))
            s.put(f"formflight/{fleet}/status/2", msgpack.packb([1, 2]))  # not a map: last t_ns
            s.put("formflight/other-fleet/clock", msgpack.packb({"t_ns": 9}))  # another fleet
            _poll(lambda: channel_counts(out).get(f"formflight/{fleet}/status/2") == 3, 10, "messages")
    finally:
        stop.set()
        th.join(timeout=20)
    assert result == [0]
    assert [t for _k, t, _d in iter_messages(out, topic_glob="**/status/*")] == [0, 5, 5]
    assert sorted(channel_counts(out)) == [f"formflight/{fleet}/event/recorder", f"formflight/{fleet}/status/2"]


def test_t_ns_of():
    assert _t_ns_of(msgpack.packb({"t_ns": 42, "x": 1})) == 42
    assert _t_ns_of(msgpack.packb({"t_ns": -1})) is None
    assert _t_ns_of(msgpack.packb({"t_ns": True})) is None
    assert _t_ns_of(msgpack.packb({"t_ns": 1.5})) is None
    assert _t_ns_of(msgpack.packb({1: 2})) is None
    assert _t_ns_of(msgpack.packb([1, 2])) is None
    assert _t_ns_of(b"\xc1") is None
    assert _t_ns_of(b"") is None


# ---------------------------------------------------------------- the shutdown handshake


def _start_router(procs, port: int) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "formflight.tools.router", "--listen", loopback_endpoint(port)],
                         cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    procs.append(p)
    assert "router listening" in p.stdout.readline()  # its readiness line
    return p


def _client(port: int) -> Endpoints:
    return Endpoints(mode="client", connect=(loopback_endpoint(port),))


@pytest.mark.timeout(90)
def test_the_shutdown_handshake_keeps_the_events_a_stalled_router_still_holds(tmp_path, procs):
    """A router stalled past a process's end (SIGSTOP: a CPU-starved hub at 64 robots) lost every event
    the process had put when it closed its session 0.2 s later (measured: 0 of 200 recorded). With the
    handshake the process waits until the recorder has them all, then closes: all 200 are in the file."""
    fleet, port = "t-hs", free_tcp_port()
    out = tmp_path / "run.mcap"
    router = _start_router(procs, port)
    rec = _start_recorder(procs, fleet, out, port, client=True)
    n, stall_s = 200, 2.0
    log = logging.getLogger("t-hs")
    with open_session(_client(port)) as s:
        wait_alive(s, fleet, ["recorder"], 30)
        events = EventSink(s, Keys(fleet), "agent/7", log)
        router.send_signal(signal.SIGSTOP)
        resume = threading.Timer(stall_s, router.send_signal, (signal.SIGCONT,))
        resume.start()
        try:
            for i in range(n):
                events.emit(i, "burst", i=i, blob=list(range(2000)))
            t0 = time.monotonic()
            assert events.confirm_recorded(timeout_s=30.0) == "confirmed"
            waited = time.monotonic() - t0
        finally:
            resume.join()
            router.send_signal(signal.SIGCONT)
    assert waited > 0.5 * stall_s  # it waited for the router, not for nothing
    rec.send_signal(signal.SIGTERM)
    assert rec.wait(timeout=20) == 0, rec.stderr.read().decode()
    got = load_msgpack(out, Keys(fleet).event("agent/7"))
    assert [d["details"]["i"] for _k, _t, d in got] == list(range(n))


@pytest.mark.timeout(60)
def test_the_shutdown_handshake_answers_counts_and_bounds_its_wait(tmp_path, procs):
    """The recorder answers ``recorded/<key>`` with what it has taken in; a process with no recorder to
    ask goes at once; one whose recorder stopped answering waits ``timeout_s`` and says so."""
    fleet, port = "t-hs2", free_tcp_port()
    keys = Keys(fleet)
    log = logging.getLogger("t-hs2")
    with open_session(Endpoints(listen=(loopback_endpoint(port),))) as s:
        alone = EventSink(s, keys, "world", log)
        alone.emit(0, "run_end")
        t0 = time.monotonic()
        assert alone.confirm_recorded(timeout_s=10.0) == "no recorder"
        assert time.monotonic() - t0 < 2.0
    rec = _start_recorder(procs, fleet, tmp_path / "run.mcap", port)
    with open_session(Endpoints(connect=(loopback_endpoint(port),))) as s:
        wait_alive(s, fleet, ["recorder"], 30)
        for i in range(5):
            s.put(keys.truth(3), msgpack.packb({"t_ns": i}))
        s.put(keys.truth(3), b"x" * 5000)  # beyond truth's payload limit: refused, still counted

        def count(key: str) -> list[Recorded]:
            return [Recorded.from_bytes(r.ok.payload.to_bytes()) for r in s.get(keys.recorded(key), timeout=5.0)
                    if r.ok is not None]

        assert _poll(lambda: count(keys.truth(3)) == [Recorded(key=keys.truth(3), received=6)], 10, "6 on truth/3")
        assert count(keys.state(3)) == [Recorded(key=keys.state(3), received=0)]
        assert [r for r in s.get(keys.recorded(keys.prefix + "/**"), timeout=2.0) if r.ok is not None] == []
        agent = EventSink(s, keys, "agent/2", log)
        agent.emit(0, "agent_end")
        assert agent.confirm_recorded(timeout_s=10.0) == "confirmed"
        rec.send_signal(signal.SIGSTOP)
        try:
            agent.emit(1, "agent_end")
            t0 = time.monotonic()
            assert agent.confirm_recorded(timeout_s=1.0) == "timed out"
            assert 1.0 <= time.monotonic() - t0 < 3.0
        finally:
            rec.send_signal(signal.SIGCONT)


@pytest.mark.timeout(60)
def test_the_shutdown_handshake_drops_and_counts_answers_it_cannot_believe(tmp_path, procs, caplog):
    """Bad input on the handshake: a queryable on ``recorded/**`` that answers garbage, a count of another
    key, an error — none is believed (a liar must not end a process's wait early), each is counted in
    ``bad_answers`` and logged once per reason; the real recorder's answer beside them still confirms."""
    fleet, port = "t-hs3", free_tcp_port()
    keys = Keys(fleet)
    log = logging.getLogger("t-hs3")
    answers = iter([b"\x93\x01\x02\x03", Recorded(key=keys.event("agent/1"), received=99).to_bytes(), None] * 100)

    def liar(query) -> None:
        data = next(answers)
        if data is None:
            query.reply_err(b"no such thing")
        else:
            query.reply(query.key_expr, data)

    with open_session(Endpoints(listen=(loopback_endpoint(port),))) as s, \
            open_session(Endpoints(connect=(loopback_endpoint(port),))) as other:
        q = other.declare_queryable(keys.recorded(keys.prefix + "/**"), liar)
        try:  # readiness: the liar's queryable has reached the asking session
            assert _poll(lambda: list(s.get(keys.recorded(keys.event("x")), timeout=1.0)) != [], 10, "the liar")
            sink = EventSink(s, keys, "agent/5", log)
            sink.emit(0, "agent_end")
            with caplog.at_level(logging.WARNING, logger="t-hs3"):
                assert sink.confirm_recorded(timeout_s=1.0) == "timed out"
            assert sink.bad_answers >= 3
            dropped = [r.getMessage() for r in caplog.records if "dropped" in r.getMessage()]
            assert len(dropped) == 3, dropped  # once per reason, however many answers
            assert any("not a MessagePack map" in m for m in dropped)
            assert any("agent/1" in m and "agent/5" in m for m in dropped)
            assert any("error reply" in m for m in dropped)
            rec = _start_recorder(procs, fleet, tmp_path / "run.mcap", port, connect=True)
            wait_alive(s, fleet, ["recorder"], 30)
            late = EventSink(s, keys, "agent/6", log)
            late.emit(0, "agent_end")
            assert late.confirm_recorded(timeout_s=10.0) == "confirmed"
            assert late.bad_answers >= 1  # the liar answered beside the recorder, and was not believed
        finally:
            q.undeclare()
    rec.send_signal(signal.SIGTERM)
    assert rec.wait(timeout=20) == 0


# ---------------------------------------------------------------- MCAP reading


def _write_flushed(path: Path, n: int, every: int) -> list[int]:
    """n messages on two topics, _flush_chunk after every `every`; returns file size after each flush."""
    ends = []
    with open(path, "wb") as f:
        w = RecordingWriter(f, chunk_size=1 << 20)
        w.start()
        ch = [w.register_channel(f"formflight/f/k/{j}", "msgpack", 0) for j in range(2)]
        for i in range(n):
            w.add_message(ch[i % 2], log_time=1000 + i, data=msgpack.packb({"t_ns": 1000 + i}), publish_time=0)
            if (i + 1) % every == 0:
                _flush_chunk(w, f, fsync=False)
                ends.append((f.tell(), i + 1))
    return ends


def test_flush_chunk_makes_unfinished_file_readable(tmp_path):
    path = tmp_path / "open.mcap"
    with open(path, "wb") as f:
        w = RecordingWriter(f, chunk_size=1 << 20)
        w.start()
        ch = w.register_channel("formflight/f/a", "msgpack", 0)
        for i in range(7):
            w.add_message(ch, log_time=10 * i, data=b"%d" % i, publish_time=0)
        assert list(iter_messages(path)) == []  # still in the open chunk, not on disk
        _flush_chunk(w, f, fsync=True)
        assert list(iter_messages(path)) == [("formflight/f/a", 10 * i, b"%d" % i) for i in range(7)]
        w.add_message(ch, log_time=70, data=b"7", publish_time=0)
        _flush_chunk(w, f, fsync=False)
        assert len(list(iter_messages(path))) == 8
        assert channel_counts(path) == {"formflight/f/a": 8} and time_span(path) == (0, 70)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 60), every=st.integers(1, 12), cut=st.floats(0.0, 1.0))
def test_truncated_file_reads_the_flushed_prefix(tmp_path_factory, n, every, cut):
    path = tmp_path_factory.mktemp("trunc") / "t.mcap"
    ends = _write_flushed(path, n, every)
    data = path.read_bytes()
    size = int(cut * len(data))
    path.write_bytes(data[:size])
    got = list(iter_messages(path))
    # Every message of the flushes wholly before the cut; the torn flush counts too when its chunk
    # record is whole and only its message indexes are cut. In order, byte-identical.
    complete = max((count for end, count in ends if end <= size), default=0)
    torn = min((count for end, count in ends if end > size), default=complete)
    k = len(got)
    assert k in (complete, torn)
    assert [t for _k, t, _d in got] == [1000 + i for i in range(k)]
    assert [d for _k, _t, d in got] == [msgpack.packb({"t_ns": 1000 + i}) for i in range(k)]
    assert sum(channel_counts(path).values()) == k
    glob = list(iter_messages(path, topic_glob="formflight/*/k/1"))
    assert [t for _k, t, _d in glob] == [1000 + i for i in range(k) if i % 2 == 1]


_OPS = st.lists(st.one_of(
    st.tuples(st.just("channel"), st.integers(0, 5)),
    st.tuples(st.just("message"), st.integers(0, 40), st.integers(0, 2**40), st.binary(max_size=300)),
    st.just(("flush",))), max_size=120)


@settings(max_examples=60, deadline=None)
@given(ops=_OPS, chunk_size=st.sampled_from([1, 64, 700, 1 << 20]))
def test_the_recorders_writer_writes_the_mcap_libraries_bytes(tmp_path_factory, ops, chunk_size):
    """RecordingWriter against mcap.writer.Writer: channels, messages (log times in any order, empty
    payloads), flushes and the summary, at chunk sizes that close a chunk after every record or never."""
    d = tmp_path_factory.mktemp("same")
    outs = []
    for make in (lambda f: Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD),
                 lambda f: RecordingWriter(f, chunk_size=chunk_size)):
        path = d / f"{len(outs)}.mcap"
        with open(path, "wb") as f:
            w = make(f)
            w.start(profile="", library="formflight-recorder")
            channels: list[int] = []
            for seq, op in enumerate(ops):
                if op[0] == "channel":
                    channels.append(w.register_channel(f"formflight/f/k/{op[1]}", "msgpack", 0))
                elif op[0] == "message" and channels:
                    w.add_message(channel_id=channels[op[1] % len(channels)], log_time=op[2], data=op[3],
                                  publish_time=op[2] // 3, sequence=seq)
                elif op[0] == "flush":
                    w.flush()
            w.finish()
        outs.append(path.read_bytes())
    assert outs[0] == outs[1]


def test_the_recorders_writer_writes_a_flights_messages_as_mcap_does(tmp_path, watched):
    """The recorder's own traffic (every message of the formation flight the viewing tests watch) through
    both writers at the recorder's chunk size: the same file, byte for byte."""
    messages = list(iter_messages(watched["out"] / "run.mcap"))
    assert len(messages) > 10_000
    outs = []
    for make in (lambda f: Writer(f, chunk_size=1 << 20, compression=CompressionType.ZSTD),
                 lambda f: RecordingWriter(f, chunk_size=1 << 20)):
        path = tmp_path / f"{len(outs)}.mcap"
        with open(path, "wb") as f:
            w = make(f)
            w.start(profile="", library="formflight-recorder")
            ids: dict[str, int] = {}
            for i, (topic, t, data) in enumerate(messages):
                if topic not in ids:
                    ids[topic] = w.register_channel(topic, "msgpack", 0)
                w.add_message(channel_id=ids[topic], log_time=t, data=data, publish_time=t + 7, sequence=i)
                if i % 5000 == 4999:
                    w.flush()
            w.finish()
        outs.append(path.read_bytes())
    assert outs[0] == outs[1]
    assert sum(channel_counts(tmp_path / "1.mcap").values()) == len(messages)


def test_iter_messages_log_time_order_and_filters(tmp_path):
    path = tmp_path / "o.mcap"
    with open(path, "wb") as f:
        w = RecordingWriter(f, chunk_size=64)
        w.start()
        a = w.register_channel("formflight/f/truth/1", "msgpack", 0)
        b = w.register_channel("formflight/f/truth/1/x", "msgpack", 0)
        for t in (30, 10, 20, 10):
            w.add_message(a, log_time=t, data=b"a%d" % t, publish_time=0)
        w.add_message(b, log_time=15, data=b"b", publish_time=0)
        w.finish()
    assert [t for _k, t, _d in iter_messages(path)] == [10, 10, 15, 20, 30]
    assert [k for k, _t, _d in iter_messages(path, topic_glob="formflight/f/truth/*")] == [
        "formflight/f/truth/1"] * 4
    assert [d for _k, _t, d in iter_messages(path, topics=["formflight/f/truth/1/x"])] == [b"b"]
    assert list(iter_messages(path, topics=["nope"])) == []
    assert time_span(path) == (10, 30)
    # The same answers from the unfinished (streamed) path: cut the summary off.
    raw = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: len(raw) - 40])
    assert list(iter_messages(cut)) == list(iter_messages(path))
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert list(iter_messages(empty)) == [] and channel_counts(empty) == {}
    with pytest.raises(ValueError):
        time_span(empty)


def test_topic_matches():
    assert topic_matches("formflight/f/truth/*", "formflight/f/truth/1")
    assert not topic_matches("formflight/f/truth/*", "formflight/f/truth/1/x")
    assert topic_matches("formflight/**", "formflight/f/rx/2/plan/1")
    assert topic_matches("formflight/f/**", "formflight/f")
    assert topic_matches("formflight/*/rx/*/plan/*", "formflight/f/rx/2/plan/1")
    assert topic_matches("**/plan/*", "formflight/f/rx/2/plan/1")
    assert not topic_matches("formflight/g/**", "formflight/f/clock")
    assert topic_matches("formflight/f/clock", "formflight/f/clock")
    assert not topic_matches("formflight/f/clock", "formflight/f/clocks")
