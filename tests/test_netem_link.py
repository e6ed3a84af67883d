"""Tests of the netem link model core (netem/link.py)."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.netem.link import DELAY_HIST_EDGES_MS, LinkModel
from formflight.wire.netem_config import PRESETS, LinkParams, NetemConfig, Outage, Partition, config_from_mapping

MS = 1_000_000
S = 1_000_000_000
Z_999 = 3.2905  # two-sided 99.9 % normal quantile


def _run(model: LinkModel, sends, t_end: int | None = None):
    """Submit (t, src, payload) in order, popping due deliveries as time passes; return all deliveries."""
    out = []
    for t, src, payload in sends:
        out += model.pop_due(t)
        model.submit(t, src, payload)
    out += model.pop_due(t_end if t_end is not None else 2**62)
    return out


def _key(d):
    return (d.t_deliver_ns, d.src, d.dst, d.seq)


# ----------------------------------------------------------------------------------------- loss
@pytest.mark.parametrize("rho", [0.4, 0.8])
def test_delivered_fraction_in_binomial_interval(rho):
    n = 10_000
    model = LinkModel(NetemConfig(default=LinkParams(success_prob=rho)), [0, 1], seed=7)
    out = _run(model, [(k * MS, 0, b"x") for k in range(n)])
    k = len(out)
    half = Z_999 * math.sqrt(n * rho * (1 - rho))
    assert abs(k - n * rho) <= half, (k, n * rho, half)
    st01 = model.stats()[(0, 1)]
    assert st01.sent == n and st01.delivered == k and st01.dropped_loss == n - k
    # the reverse link carried nothing
    assert model.stats()[(1, 0)].sent == 0


def test_rho_extremes_are_exact():
    for rho, expect in ((1.0, 500), (0.0, 0)):
        model = LinkModel(NetemConfig(default=LinkParams(success_prob=rho)), [0, 1, 2], seed=1)
        out = _run(model, [(k * MS, 0, b"ab") for k in range(500)])
        assert sum(d.dst == 1 for d in out) == expect and sum(d.dst == 2 for d in out) == expect


def test_loss_is_independent_per_destination():
    n = 4000
    model = LinkModel(NetemConfig(default=LinkParams(success_prob=0.5)), [0, 1, 2], seed=3)
    out = _run(model, [(k * MS, 0, b"x") for k in range(n)])
    got1 = {d.seq for d in out if d.dst == 1}
    got2 = {d.seq for d in out if d.dst == 2}
    both = len(got1 & got2)
    # independent: P(both) = 0.25; fully correlated loss would give 0.5
    assert abs(both - 0.25 * n) <= Z_999 * math.sqrt(n * 0.25 * 0.75)


# ----------------------------------------------------------------------------------------- delay
def _delays_ms(params: LinkParams, n: int = 20_000, seed: int = 11) -> np.ndarray:
    model = LinkModel(NetemConfig(default=params), [0, 1], seed=seed)
    out = _run(model, [(k * S, 0, b"p") for k in range(n)])  # 1 s apart: no holding for order
    d = np.array([(x.t_deliver_ns - x.t_sent_ns) / MS for x in out])
    s = model.stats()[(0, 1)]
    assert s.delivered == n
    assert s.delay_mean_ms == pytest.approx(d.mean(), rel=1e-9)
    assert s.delay_std_ms == pytest.approx(d.std(), rel=1e-6)
    return d


@pytest.mark.parametrize(
    "params, mean, std",
    [
        (LinkParams(delay_ms=10.0, jitter_ms=8.0, jitter_dist="uniform"), 14.0, 8.0 / math.sqrt(12)),
        (LinkParams(delay_ms=5.0, jitter_ms=3.0, jitter_dist="exponential"), 8.0, 3.0),
        (LinkParams(delay_ms=40.0, jitter_ms=4.0, jitter_dist="normal"), 40.0, 4.0),
        # truncated at 0 with delay 0: half-normal
        (LinkParams(delay_ms=0.0, jitter_ms=4.0, jitter_dist="normal"),
         4.0 * math.sqrt(2 / math.pi), 4.0 * math.sqrt(1 - 2 / math.pi)),
        (LinkParams(delay_ms=7.0), 7.0, 0.0),
    ],
)
def test_delay_moments_match_distribution(params, mean, std):
    n = 20_000
    d = _delays_ms(params, n)
    assert d.min() >= params.delay_ms - 1e-6 or params.jitter_dist == "normal"
    assert d.min() >= 0.0
    assert abs(d.mean() - mean) <= 4.5 * std / math.sqrt(n) + 1e-6
    assert d.std() == pytest.approx(std, rel=0.03, abs=1e-6)


def test_normal_truncation_mean_shift():
    # delay 2, σ 4: mean of the normal truncated to ≥ −2 is 2 + σ φ(α)/(1 − Φ(α)), α = −0.5
    d = _delays_ms(LinkParams(delay_ms=2.0, jitter_ms=4.0, jitter_dist="normal"))
    a = -0.5
    phi = math.exp(-a * a / 2) / math.sqrt(2 * math.pi)
    big_phi = 0.5 * (1 + math.erf(a / math.sqrt(2)))
    expect = 2.0 + 4.0 * phi / (1 - big_phi)
    assert d.min() >= 0.0
    assert abs(d.mean() - expect) < 0.06


def test_histogram_and_json():
    model = LinkModel(NetemConfig(default=LinkParams(delay_ms=3.0)), [0, 1], seed=0)
    _run(model, [(k * MS, 0, b"abc") for k in range(10)])
    s = model.stats()[(0, 1)]
    i = DELAY_HIST_EDGES_MS.index(2.0)  # bin [2, 5)
    assert s.delay_hist[i] == 10 and sum(s.delay_hist) == 10
    d = json.loads(json.dumps(s.to_dict(), allow_nan=False))
    assert d["delivered"] == 10 and d["bytes_delivered"] == 30
    assert d["delay_mean_ms"] == pytest.approx(3.0) and d["delay_std_ms"] == pytest.approx(0.0)
    assert len(d["delay_hist"]) == len(d["delay_hist_edges_ms"]) == len(DELAY_HIST_EDGES_MS) - 1
    empty = json.loads(json.dumps(model.stats()[(1, 0)].to_dict(), allow_nan=False))
    assert empty["delay_mean_ms"] is None
    assert model.totals().delivered == 10


# ----------------------------------------------------------------------------------------- bandwidth
def test_bandwidth_cap_and_queue_tail_drops():
    bw, nbytes = 57_600.0, 400
    airtime_ns = math.ceil(8 * nbytes * S / bw)  # 55.56 ms
    cfg = NetemConfig(default=LinkParams(bandwidth_bps=bw, queue_limit=4))
    model = LinkModel(cfg, [0, 1, 2], seed=0)
    window_ns = 10 * S
    sends = [(k * 10 * MS, 0, bytes(nbytes)) for k in range(window_ns // (10 * MS))]  # 320 kbit/s offered
    out = [d for d in _run(model, sends, t_end=window_ns) if d.t_deliver_ns <= window_ns]
    for dst in (1, 2):
        got = [d for d in out if d.dst == dst]
        total = sum(len(d.payload) for d in got)
        assert total <= bw * (window_ns / S) / 8 + nbytes
        assert total >= 0.95 * bw * (window_ns / S) / 8  # the radio stays busy
        gaps = np.diff([d.t_deliver_ns for d in got])
        assert gaps.min() >= airtime_ns  # one message on the air at a time
    st1, st2 = model.stats()[(0, 1)], model.stats()[(0, 2)]
    assert st1.dropped_queue > 0 and st1.dropped_queue == st2.dropped_queue  # counted per destination
    assert st1.sent == len(sends)
    assert st1.sent == st1.delivered + st1.dropped_queue + st1.in_flight


def test_queue_limit_exact_and_broadcast_airtime_once():
    bw, nbytes, over = 8_000.0, 100, 25  # (100+25) B at 1 kB/s = 125 ms
    cfg = NetemConfig(default=LinkParams(bandwidth_bps=bw, queue_limit=3, overhead_bytes=over, delay_ms=1.0))
    model = LinkModel(cfg, [0, 1, 2, 3], seed=0)
    for _ in range(5):
        model.submit(0, 0, bytes(nbytes))
    out = model.pop_due(10 * S)
    for dst in (1, 2, 3):
        times = [d.t_deliver_ns for d in out if d.dst == dst]
        # airtime is spent once for all three destinations
        assert times == [125 * MS + 1 * MS, 250 * MS + 1 * MS, 375 * MS + 1 * MS]
        assert model.stats()[(0, dst)].dropped_queue == 2
    # once the radio has drained, it accepts again
    model.submit(375 * MS, 0, bytes(nbytes))
    assert model.next_due_ns() == 500 * MS + 1 * MS


def test_underloaded_radio_adds_only_airtime():
    cfg = NetemConfig(default=LinkParams(bandwidth_bps=80_000.0, delay_ms=2.0))
    model = LinkModel(cfg, [0, 1], seed=0)
    out = _run(model, [(k * 100 * MS, 0, bytes(100)) for k in range(50)])  # 10 ms airtime each
    assert [d.t_deliver_ns - d.t_sent_ns for d in out] == [12 * MS] * 50
    assert model.stats()[(0, 1)].dropped_queue == 0


# ----------------------------------------------------------------------------------------- outages
@pytest.mark.parametrize("direction", ["tx", "both"])
def test_outage_tx_boundaries_exact(direction):
    cfg = NetemConfig(outages=(Outage(robot=1, start_s=1.0, end_s=2.0, direction=direction),))
    model = LinkModel(cfg, [0, 1], seed=0)
    times = [S - 1, S, 2 * S - 1, 2 * S]
    out = _run(model, [(t, 1, b"m") for t in times])
    # window [start, end): start inclusive, end exclusive
    assert [d.t_sent_ns for d in out] == [S - 1, 2 * S]
    assert model.stats()[(1, 0)].dropped_outage == 2


def test_outage_both_blocks_reception_at_delivery_time():
    out_both = (Outage(robot=1, start_s=1.0, end_s=2.0, direction="both"),)
    out_tx = (Outage(robot=1, start_s=1.0, end_s=2.0, direction="tx"),)
    sends = [(S - 1, 0, b"a"), (S, 0, b"b"), (2 * S - 1, 0, b"c"), (2 * S, 0, b"d")]
    m = LinkModel(NetemConfig(outages=out_both), [0, 1], seed=0)
    assert [d.payload for d in _run(m, sends)] == [b"a", b"d"]
    assert m.stats()[(0, 1)].dropped_outage == 2
    m = LinkModel(NetemConfig(outages=out_tx), [0, 1], seed=0)
    assert [d.payload for d in _run(m, sends)] == [b"a", b"b", b"c", b"d"]  # tx outage of 1 does not stop 0
    # with a delay, a message sent before the window but arriving inside it is dropped at rx
    m = LinkModel(NetemConfig(default=LinkParams(delay_ms=5.0), outages=out_both), [0, 1], seed=0)
    out = _run(m, [(S - 5 * MS - 1, 0, b"early"), (S - 5 * MS, 0, b"late")], t_end=10 * S)
    assert [d.payload for d in out] == [b"early"]
    s = m.stats()[(0, 1)]
    assert s.dropped_outage == 1 and s.in_flight == 0


def test_rx_drop_booked_when_time_passes():
    cfg = NetemConfig(default=LinkParams(delay_ms=10.0), outages=(Outage(1, 1.0, math.inf, "both"),))
    m = LinkModel(cfg, [0, 1], seed=0)
    m.submit(S - MS, 0, b"x")
    assert m.next_due_ns() is None  # nothing will be delivered
    assert m.stats()[(0, 1)].in_flight == 1
    m.pop_due(S + 9 * MS - 1)
    assert m.stats()[(0, 1)].dropped_outage == 0
    m.pop_due(S + 9 * MS)
    assert m.stats()[(0, 1)].dropped_outage == 1 and m.stats()[(0, 1)].in_flight == 0


# ----------------------------------------------------------------------------------------- partitions
def test_partition_groups_and_window():
    cfg = NetemConfig(partitions=(Partition(groups=((0, 1), (2, 3)), start_s=1.0, end_s=2.0),))
    m = LinkModel(cfg, [0, 1, 2, 3], seed=0)
    out = _run(m, [(S - 1, 0, b"before"), (S, 0, b"during"), (2 * S, 0, b"after")])
    got = {(d.payload, d.dst) for d in out}
    assert got == {(b"before", 1), (b"before", 2), (b"before", 3), (b"during", 1),
                   (b"after", 1), (b"after", 2), (b"after", 3)}
    assert m.stats()[(0, 2)].dropped_partition == 1 and m.stats()[(0, 3)].dropped_partition == 1


def test_partition_implicit_rest_group_and_rx_side():
    cfg = NetemConfig(default=LinkParams(delay_ms=20.0),
                      partitions=(Partition(groups=((2,),), start_s=1.0, end_s=2.0),))
    m = LinkModel(cfg, [0, 1, 2], seed=0)
    out = _run(m, [(S - 10 * MS, 0, b"crosses"), (S + 500 * MS, 1, b"mid")])
    got = {(d.payload, d.src, d.dst) for d in out}
    # 0 <-> 1 unaffected; 2 is cut off, even for a message sent before the window but arriving in it
    assert got == {(b"crosses", 0, 1), (b"mid", 1, 0)}
    assert m.stats()[(0, 2)].dropped_partition == 1 and m.stats()[(1, 2)].dropped_partition == 1


# ----------------------------------------------------------------------------------------- order
@pytest.mark.parametrize("keep_order", [True, False])
def test_keep_order_versus_reordering(keep_order):
    p = LinkParams(delay_ms=5.0, jitter_ms=50.0, keep_order=keep_order)  # jitter ≫ 1 ms send interval
    m = LinkModel(NetemConfig(default=p), [0, 1], seed=5)
    out = _run(m, [(k * MS, 0, k.to_bytes(2, "big")) for k in range(500)])
    assert len(out) == 500
    assert [_key(d) for d in out] == sorted(_key(d) for d in out)  # the total order
    sent_order = [int.from_bytes(d.payload, "big") for d in out]
    inversions = sum(a > b for a, b in zip(sent_order, sent_order[1:], strict=False))
    if keep_order:
        assert sent_order == list(range(500))
    else:
        assert inversions > 50


def test_keep_order_holds_no_longer_than_needed():
    p = LinkParams(delay_ms=1.0, jitter_ms=30.0)
    m = LinkModel(NetemConfig(default=p), [0, 1], seed=2)
    out = _run(m, [(k * MS, 0, b"") for k in range(300)])
    t = [d.t_deliver_ns for d in out]
    assert all(b >= a for a, b in zip(t, t[1:], strict=False))
    # each is delivered at its own time or at its predecessor's (never later than that)
    m2 = LinkModel(NetemConfig(default=LinkParams(delay_ms=1.0, jitter_ms=30.0, keep_order=False)), [0, 1], seed=2)
    own = {d.seq: d.t_deliver_ns for d in _run(m2, [(k * MS, 0, b"") for k in range(300)])}
    prev = 0
    for d in out:
        assert d.t_deliver_ns == max(own[d.seq], prev)
        prev = d.t_deliver_ns


# ----------------------------------------------------------------------------------------- runtime changes
def test_set_params_applies_to_later_messages_only():
    m = LinkModel(NetemConfig(default=LinkParams(delay_ms=100.0)), [0, 1], seed=0)
    m.submit(0, 0, b"old")
    m.set_params(default=LinkParams(delay_ms=1.0))
    m.submit(10 * MS, 0, b"new")
    out = m.pop_due(S)
    # the new delay applies to the new message, but keep_order holds it behind the old one
    assert [(d.payload, d.t_deliver_ns) for d in out] == [(b"old", 100 * MS), (b"new", 100 * MS)]
    m.set_params(default=LinkParams(delay_ms=1.0, keep_order=False))
    m.submit(S, 0, b"free")
    assert m.next_due_ns() == S + 1 * MS
    m.pop_due(S + 1 * MS)
    m.set_params(default=LinkParams(success_prob=0.0))
    m.submit(2 * S, 0, b"lost")
    m.set_params(links={(0, 1): LinkParams()}, outages=(Outage(0, 3.0, 4.0),))
    m.submit(2 * S + 1, 0, b"link-override")
    m.submit(3 * S, 0, b"out")
    m.set_params(outages=())
    m.submit(3 * S + 1, 0, b"back")
    out = m.pop_due(10 * S)
    assert [d.payload for d in out] == [b"link-override", b"back"]
    s = m.stats()[(0, 1)]
    assert (s.dropped_loss, s.dropped_outage, s.delivered) == (1, 1, 5)


def test_set_params_neighbours():
    m = LinkModel(NetemConfig(neighbours={0: (1,)}), [0, 1, 2], seed=0)
    assert m.neighbours_of(0) == (1,) and m.neighbours_of(2) == ()
    m.submit(0, 0, b"a")
    m.set_params(neighbours=None)
    m.submit(1, 0, b"b")
    assert {(d.payload, d.dst) for d in m.pop_due(S)} == {(b"a", 1), (b"b", 1), (b"b", 2)}


# ----------------------------------------------------------------------------------------- determinism
def _lossy_cfg(**kw):
    return NetemConfig(default=LinkParams(success_prob=0.6, delay_ms=3.0, jitter_ms=20.0,
                                          keep_order=False, **kw))


def test_same_seed_same_deliveries_other_seed_differs():
    sends = [(k * 7 * MS, k % 3, bytes([k % 256])) for k in range(600)]
    a = _run(LinkModel(_lossy_cfg(), [0, 1, 2], seed=42), sends)
    b = _run(LinkModel(_lossy_cfg(), [0, 1, 2], seed=42), sends)
    c = _run(LinkModel(_lossy_cfg(), [0, 1, 2], seed=43), sends)
    assert a == b
    assert [_key(d) for d in a] != [_key(d) for d in c]


def test_link_stream_unchanged_when_other_links_added():
    sends01 = [(k * 5 * MS, 0, b"p") for k in range(400)]
    a = [d for d in _run(LinkModel(_lossy_cfg(), [0, 1], seed=9), sends01)]
    # more robots (new links 0->2, 0->3, 2->*, ...), traffic interleaved, an outage on another robot
    sends_more = sorted(sends01 + [(k * 5 * MS + 1, 2, b"q") for k in range(400)])
    cfg = NetemConfig(default=_lossy_cfg().default, outages=(Outage(3, 0.2, 0.9, "both"),))
    b = [d for d in _run(LinkModel(cfg, [0, 1, 2, 3], seed=9), sends_more) if (d.src, d.dst) == (0, 1)]
    assert [(d.t_sent_ns, d.t_deliver_ns) for d in a] == [(d.t_sent_ns, d.t_deliver_ns) for d in b]
    assert 0.4 * 400 < len(a) < 0.8 * 400


# ----------------------------------------------------------------------------------------- properties
@settings(max_examples=30, deadline=None)
@given(
    rho=st.floats(0.0, 1.0),
    delay=st.floats(0.0, 50.0),
    jitter=st.floats(0.0, 50.0),
    dist=st.sampled_from(["uniform", "normal", "exponential"]),
    bw=st.one_of(st.none(), st.floats(1e3, 1e6)),
    qlim=st.integers(1, 8),
    keep=st.booleans(),
    gaps=st.lists(st.integers(0, 20 * MS), min_size=1, max_size=60),
    seed=st.integers(0, 2**32),
)
def test_accounting_and_order_invariants(rho, delay, jitter, dist, bw, qlim, keep, gaps, seed):
    p = LinkParams(rho, delay, jitter, dist, bw, qlim, keep)
    cfg = NetemConfig(default=p, outages=(Outage(1, 0.1, 0.3, "both"),),
                      partitions=(Partition(((0,), (2,)), 0.2, 0.4),))
    m = LinkModel(cfg, [0, 1, 2], seed=seed)
    t, sends = 0, []
    for k, g in enumerate(gaps):
        t += g
        sends.append((t, k % 3, bytes(k % 50)))
    out = []
    for t, src, payload in sends:
        due = m.next_due_ns()
        got = m.pop_due(t)
        assert (not got) or got[0].t_deliver_ns == due
        out += got
        m.submit(t, src, payload)
    out += m.pop_due(2**62)
    assert m.next_due_ns() is None and m.pending() == 0
    assert all(d.t_deliver_ns >= d.t_sent_ns for d in out)
    least = m.least_delay_ns()  # the bound the world steps ahead by (world/process.py)
    assert least == (0 if dist == "normal" and jitter > 0 else round(delay * MS))
    assert all(d.t_deliver_ns - d.t_sent_ns >= least for d in out)
    for s in m.stats().values():
        assert s.in_flight == 0
        assert s.sent == s.delivered + s.dropped_loss + s.dropped_outage + s.dropped_partition + s.dropped_queue
        assert sum(s.delay_hist) == s.delivered
    if keep:
        for link in {(d.src, d.dst) for d in out}:
            seqs = [d.seq for d in out if (d.src, d.dst) == link]
            assert seqs == sorted(seqs)


def test_least_delay_is_the_smallest_over_the_links():
    """The least delay is that of the fastest link; a normal jitter's link has none (it may take the delay
    back); the lab's command radio (7.8 ms + U[0, 5] ms) 7.8 ms, which no delivery beats."""
    slow, fast = LinkParams(delay_ms=12.0, jitter_ms=3.0), LinkParams(delay_ms=4.25, jitter_ms=9.0,
                                                                      jitter_dist="exponential")
    m = LinkModel(NetemConfig(default=slow, links={(1, 2): fast}), [1, 2, 3], seed=1)
    assert m.least_delay_ns() == 4_250_000
    m.set_params(links={(1, 2): LinkParams(delay_ms=30.0, jitter_ms=1.0, jitter_dist="normal")})
    assert m.least_delay_ns() == 0
    lab = LinkParams(success_prob=1.0, delay_ms=7.8, jitter_ms=5.0)
    m = LinkModel(NetemConfig(default=lab), [0, 1], seed=3)
    out = _run(m, [(k * 10 * MS, k % 2, b"c") for k in range(2000)])
    assert m.least_delay_ns() == 7_800_000
    assert min(d.t_deliver_ns - d.t_sent_ns for d in out) >= 7_800_000
    assert min(d.t_deliver_ns - d.t_sent_ns for d in out) < 7_810_000  # the bound is met, not loose


def test_submit_refuses_time_going_backwards_and_unknown_sender():
    m = LinkModel(NetemConfig(), [0, 1], seed=0)
    m.submit(10, 0, b"")
    with pytest.raises(ValueError, match="backwards"):
        m.submit(9, 0, b"")
    m.submit(5, 1, b"")  # other senders have their own clocks of submission
    with pytest.raises(ValueError, match="unknown sender"):
        m.submit(20, 7, b"")
    with pytest.raises(ValueError, match="outages\\[0\\] names robot 5"):
        LinkModel(NetemConfig(outages=(Outage(5, 0.0, 1.0),)), [0, 1], seed=0)


# ----------------------------------------------------------------------------------------- config
def test_config_from_mapping_full_and_round_trip():
    d = {
        "preset": "zigbee", "success_prob": 0.8, "jitter_dist": "exponential",
        "outage": [{"robot": 2, "start_s": 10, "end_s": 20.5, "direction": "both"},
                   {"robot": 1, "start_s": 3.0, "end_s": math.inf}],
        "partition": [{"groups": [[0, 1], [2]], "start_s": 1.0, "end_s": 2.0}],
        "link": [{"src": 0, "dst": 1, "delay_ms": 50, "bandwidth_bps": math.inf},
                 {"src": 1, "dst": 0, "preset": "ideal"}],
        "neighbours": {"0": [1, 2], "1": [0], "2": [0]},
    }
    cfg = config_from_mapping(d, robot_ids=[0, 1, 2])
    assert cfg.default == LinkParams(success_prob=0.8, delay_ms=PRESETS["zigbee"]["delay_ms"],
                                     jitter_ms=PRESETS["zigbee"]["jitter_ms"], jitter_dist="exponential",
                                     bandwidth_bps=57_600.0, queue_limit=16)
    assert cfg.links[(0, 1)].delay_ms == 50.0 and cfg.links[(0, 1)].bandwidth_bps is None
    assert cfg.links[(0, 1)].success_prob == 0.8  # inherits the table's keys
    assert cfg.links[(1, 0)].bandwidth_bps is None and cfg.links[(1, 0)].jitter_ms == 0.0
    assert cfg.outages == (Outage(2, 10.0, 20.5, "both"), Outage(1, 3.0, math.inf, "tx"))
    assert cfg.partitions == (Partition(((0, 1), (2,)), 1.0, 2.0),)
    assert cfg.neighbours == {0: (1, 2), 1: (0,), 2: (0,)}
    j = json.loads(json.dumps(cfg.to_dict(), allow_nan=False))
    assert config_from_mapping(j) == cfg
    assert config_from_mapping({}) == NetemConfig()


@pytest.mark.parametrize(
    "d, msg",
    [
        ({"outage": [{"robot": 1, "start_s": 5.0, "end_s": 5.0}]}, "netem.outage[0].end_s: must be > start_s"),
        ({"outage": [{"robot": 1, "start_s": 1.0}]}, "netem.outage[0].end_s: required key is missing"),
        ({"outage": [{}, {"robot": 1, "start_s": 1, "end_s": 2, "when": 3}]},
         "netem.outage[0].robot: required key is missing"),
        ({"outage": [{"robot": 1, "start_s": 1, "end_s": 2, "direction": "rx"}]},
         "netem.outage[0].direction: must be one of"),
        ({"outage": [{"robot": 9, "start_s": 1, "end_s": 2}]}, "netem.outage[0].robot: names robot 9"),
        ({"succes_prob": 0.5}, "netem.succes_prob: unknown key"),
        ({"success_prob": 1.5}, "netem.success_prob: must be in [0, 1]"),
        ({"delay_ms": True}, "netem.delay_ms: must be a number"),
        ({"delay_ms": -1}, "netem.delay_ms: must be >= 0"),
        ({"jitter_dist": "pareto"}, "netem.jitter_dist: must be one of"),
        ({"bandwidth_bps": 0}, "netem.bandwidth_bps: must be > 0"),
        ({"queue_limit": 0}, "netem.queue_limit: must be an integer >= 1"),
        ({"queue_limit": 2.5}, "netem.queue_limit: must be an integer, got 2.5"),
        ({"keep_order": 1}, "netem.keep_order: must be true or false"),
        ({"preset": "lte"}, "netem.preset: must be one of"),
        ({"link": [{"src": 0, "dst": 1}, {"src": 0, "dst": 2, "jitter_ms": "5"}]},
         "netem.link[1].jitter_ms: must be a number"),
        ({"link": [{"src": 0, "dst": 0}]}, "netem.link[0].dst: must differ from src"),
        ({"link": [{"src": 0}]}, "netem.link[0].dst: required key is missing"),
        ({"link": [{"src": 0, "dst": 1, "colour": 1}]}, "netem.link[0].colour: unknown key"),
        ({"partition": [{"groups": [[0, 1], [1, 2]], "start_s": 0, "end_s": 1}]},
         "netem.partition[0].groups[1]: repeats robot 1"),
        ({"partition": [{"groups": [[0], [5]], "start_s": 0, "end_s": 1}]}, "netem.partition[0].groups: names robot 5"),
        ({"partition": [{"groups": [[0]], "start_s": 2, "end_s": 1}]}, "netem.partition[0].end_s: must be >"),
        ({"neighbours": {"0": [0, 1]}}, "netem.neighbours.0: lists robot 0 itself"),
        ({"neighbours": {"x": [1]}}, "netem.neighbours.x: key must be a robot id"),
        ({"neighbours": {"0": [1, 7]}}, "netem.neighbours.0[1]: names robot 7"),
        ({"outage": 3}, "netem.outage: must be an array of tables"),
    ],
)
def test_config_from_mapping_refuses_bad_input(d, msg):
    with pytest.raises(ValueError, match=re.escape(msg)):
        config_from_mapping(d, robot_ids=[0, 1, 2])


def test_link_params_validation_direct():
    with pytest.raises(ValueError, match="LinkParams.jitter_ms: must be a finite number"):
        LinkParams(jitter_ms=math.nan)
    assert LinkParams(bandwidth_bps=math.inf).bandwidth_bps is None
