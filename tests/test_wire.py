"""The wire contract: every message round-trips, every malformed payload is refused with a clear error."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from formflight.wire.keys import Keys, parse_key
from formflight.wire.messages import Clock, Command, Event, Plan, Recorded, State, Status, Truth, WireError
from formflight.wire.poly import PiecewisePolynomial

finite = st.floats(-1e3, 1e3, allow_nan=False)
ids = st.integers(1, 64)
times = st.integers(0, 10**12)


def _unit(v):
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    return np.array([1.0, 0, 0, 0]) if n < 1e-3 else v / n


vec3 = st.lists(finite, min_size=3, max_size=3)
quat = st.lists(st.floats(-1, 1), min_size=4, max_size=4).map(_unit)


@settings(max_examples=60, deadline=None)
@given(i=ids, t=times, p=vec3, v=vec3, q=quat, w=vec3, f=st.lists(st.floats(0, 5), min_size=4, max_size=4))
def test_state_and_truth_round_trip(i, t, p, v, q, w, f):
    s = State(i, t, p, v, q, w)
    s2 = State.from_bytes(s.to_bytes(), expect_id=i)
    assert s2.id == i and s2.t_ns == t
    np.testing.assert_allclose(s2.p, p)
    np.testing.assert_allclose(s2.q, q, atol=1e-12)
    tr = Truth(i, t, p, v, q, w, f)
    tr2 = Truth.from_bytes(tr.to_bytes(), expect_id=i)
    np.testing.assert_allclose(tr2.f, f)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 9), seed=st.integers(0, 2**32 - 1), t=times, extras=st.booleans(), battery=st.booleans())
def test_the_worlds_rows_are_the_messages_bytes(n, seed, t, extras, battery):
    """The world encodes its states and truths from the sample's rows (State/Truth.encode_rows): the same
    payload, byte for byte, as each message's to_bytes."""
    rng = np.random.default_rng(seed)
    ids = sorted(rng.choice(np.arange(1, 65), n, replace=False).tolist())
    p, v, w = rng.normal(size=(3, n, 3)) * 3.0
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    f, rotor = rng.random((n, 4)) * 4.0, rng.random((n, 4)) * 2000.0
    air, down, bat = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), 10.0 + rng.random(n) * 2.0
    measured = [int(x) if x % 3 else None for x in rng.integers(0, t + 1, n)]
    rows = State.encode_rows(ids, t, p, v, q, w, measured)
    assert rows == [State(i, t, p[k], v[k], q[k], w[k], measured_ns=measured[k]).to_bytes() for k, i in enumerate(ids)]
    assert rows == [State.encode_row(i, t, p[k].tolist(), v[k].tolist(), q[k].tolist(), w[k].tolist(), measured[k])
                    for k, i in enumerate(ids)]
    assert State.encode_rows(ids, t, p, v, q, w) == [State(i, t, p[k], v[k], q[k], w[k]).to_bytes()
                                                     for k, i in enumerate(ids)]
    opt = dict(air_mps=air, downwash_mps=down, rotor_radps=rotor) if extras else None
    b = bat if extras and battery else None
    want = [Truth(i, t, p[k], v[k], q[k], w[k], f[k], **({} if opt is None else {k2: a[k] for k2, a in opt.items()}),
                  battery_v=None if b is None else float(b[k])).to_bytes() for k, i in enumerate(ids)]
    assert Truth.encode_rows(ids, t, p, v, q, w, f, opt, b) == want


@settings(max_examples=40, deadline=None)
@given(i=ids, seq=st.integers(0, 10**9), t=times, thrust=st.floats(0, 20), q=quat, w=vec3,
       f=st.lists(st.floats(0, 5), min_size=4, max_size=4))
def test_command_round_trip(i, seq, t, thrust, q, w, f):
    a = Command(i, seq, t, "attitude", thrust=thrust, q_d=q, w_d=w)
    a2 = Command.from_bytes(a.to_bytes(), expect_id=i)
    assert a2.mode == "attitude" and math.isclose(a2.thrust, thrust)
    np.testing.assert_allclose(a2.w_d, w)
    r = Command.from_bytes(Command(i, seq, t, "rotor", f=f).to_bytes(), expect_id=i)
    np.testing.assert_allclose(r.f, f)
    assert Command.from_bytes(Command(i, seq, t, "off").to_bytes()).mode == "off"


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(i=ids, m=st.integers(1, 8), n=st.integers(1, 10), seed=st.integers(0, 2**31))
def test_plan_round_trip_float32(i, m, n, seed):
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.1, 3.0, m)
    c = rng.normal(size=(m, 4, n))
    p = Plan(i, 3, 10, "follower", 5, d, c)
    p2 = Plan.from_bytes(p.to_bytes(), expect_id=i)
    np.testing.assert_allclose(p2.coeffs, c, rtol=1e-6, atol=1e-6)  # float32 on the wire
    np.testing.assert_allclose(p2.durations, d, rtol=1e-6)
    assert p2.to_polynomial().n_segments == m


def test_other_messages_round_trip():
    c = Clock.from_bytes(Clock(10, 1, 99).to_bytes())
    assert (c.t_ns, c.tick, c.epoch_ns) == (10, 1, 99)
    s = Status.from_bytes(Status(2, 5, "track", {1: 0.5, 3: 0.5}, {1: 0.01}, {"solve_us_p50": 12.0}).to_bytes(), 2)
    assert s.weights == {1: 0.5, 3: 0.5} and s.ages == {1: 0.01}
    e = Event.from_bytes(Event(5, "phase", "agent/1", {"new": "track"}).to_bytes())
    assert e.details == {"new": "track"} and e.source == "agent/1"


def test_follower_plan_fits_the_radio():
    p = Plan(2, 1, 10**10, "follower", 10**10, [1.5], np.random.default_rng(0).normal(size=(1, 4, 8)))
    assert len(p.to_bytes()) <= 300


def _good_state():
    return {"id": 1, "t_ns": 5, "p": [0, 0, 1], "v": [0, 0, 0], "q": [1, 0, 0, 0], "w": [0, 0, 0]}


@pytest.mark.parametrize(
    "mutate, needle",
    [
        (lambda d: d.pop("p"), "State.p from sender 1: missing field"),
        (lambda d: d.update(p=[0, 0]), "State.p from sender 1: must have shape 3"),
        (lambda d: d.update(p=[0, float("nan"), 1]), "NaN or Inf"),
        (lambda d: d.update(v=[0, float("inf"), 1]), "State.v"),
        (lambda d: d.update(q=[2, 0, 0, 0]), "quaternion must be unit"),
        (lambda d: d.update(id="one"), "State.id"),
        (lambda d: d.update(t_ns=-1), "State.t_ns"),
        (lambda d: d.update(t_ns=1.5), "must be an integer"),
        (lambda d: d.update(p="abc"), "State.p"),
        (lambda d: d.update(id=2), "claims sender 2 but arrived on the key of 1"),
    ],
)
def test_malformed_state_refused(mutate, needle):
    d = _good_state()
    mutate(d)
    with pytest.raises(WireError) as ei:
        State.from_bytes(msgpack.packb(d), expect_id=1)
    assert needle in str(ei.value)


@pytest.mark.parametrize(
    "payload, needle",
    [
        (b"\xc1", "not MessagePack"),
        (msgpack.packb([1, 2, 3]), "not a map"),
        (msgpack.packb({"id": 1, "seq": 0, "t_ns": 0, "mode": "warp"}), "Command.mode"),
        (msgpack.packb({"id": 1, "seq": 0, "t_ns": 0, "mode": "attitude", "thrust": -1.0, "q_d": [1, 0, 0, 0],
                        "w_d": [0, 0, 0]}), "Command.thrust"),
        (msgpack.packb({"id": 1, "seq": 0, "t_ns": 0, "mode": "rotor", "f": [1, 1, -1, 1]}), "Command.f"),
        (msgpack.packb({"id": 1, "seq": 0, "t_ns": 0, "mode": "attitude", "thrust": 5.0}), "Command.q_d"),
    ],
)
def test_malformed_command_refused(payload, needle):
    with pytest.raises(WireError) as ei:
        Command.from_bytes(payload, expect_id=1)
    assert needle in str(ei.value)


@pytest.mark.parametrize(
    "fields, needle",
    [
        ({"durations": []}, "at least one segment"),
        ({"durations": [1.0, -1.0]}, "must be > 0"),
        ({"coeffs": [[[0.0] * 8] * 3]}, "Plan.coeffs"),
        ({"coeffs": [[[0.0] * 8] * 4, [[0.0] * 8] * 4]}, "Plan.coeffs"),
        ({"role": "boss"}, "Plan.role"),
        ({"t0_ns": "soon"}, "Plan.t0_ns"),
    ],
)
def test_malformed_plan_refused(fields, needle):
    d = {"id": 2, "seq": 1, "t_ns": 0, "role": "follower", "t0_ns": 0, "durations": [1.0],
         "coeffs": [[[0.0] * 8] * 4]}
    d.update(fields)
    with pytest.raises(WireError) as ei:
        Plan.from_bytes(msgpack.packb(d), expect_id=2)
    assert needle in str(ei.value)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_garbage_never_escapes_as_another_exception(data):
    for cls in (Clock, State, Truth, Command, Plan, Status, Event, Recorded):
        try:
            cls.from_bytes(data, expect_id=1)
        except WireError:
            pass


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.sampled_from(["id", "t_ns", "p", "v", "q", "w", "f", "seq", "mode", "durations", "coeffs",
                                        "role", "t0_ns", "thrust", "q_d", "w_d", "kind"]),
                       st.one_of(st.integers(-5, 5), st.floats(), st.text(max_size=3),
                                 st.lists(st.floats(), max_size=5), st.none())))
def test_random_maps_refused_cleanly(d):
    data = msgpack.packb(d)
    for cls in (Clock, State, Truth, Command, Plan, Status, Event, Recorded):
        try:
            cls.from_bytes(data, expect_id=1)
        except WireError:
            pass


def test_keys_round_trip():
    k = Keys("f1")
    assert parse_key(k.state(3)).sender == 3
    pk = parse_key(k.rx_plan(2, 4))
    assert (pk.kind, pk.receiver, pk.sender) == ("rx", 2, 4)
    assert parse_key(k.event("agent/1")).source == "agent/1"
    with pytest.raises(ValueError, match="robot id"):
        parse_key("formflight/f1/state/x")
    with pytest.raises(ValueError, match="no meaning"):
        parse_key("formflight/f1/bogus")
    asked = k.recorded(k.event("agent/1"))
    assert asked == "formflight/f1/recorded/event/agent/1"
    assert (parse_key(asked).kind, parse_key(asked).source) == ("recorded", "event/agent/1")
    with pytest.raises(ValueError, match="not under formflight/f1/"):
        k.recorded("formflight/f2/event/world")


def test_the_recorders_answer_round_trips_and_is_refused_by_field():
    r = Recorded(key="formflight/f1/event/world", received=12)
    assert Recorded.from_bytes(r.to_bytes()) == r
    with pytest.raises(WireError, match="Recorded.*received.*must be >= -1"):
        Recorded.from_bytes(msgpack.packb({"key": "k", "received": -2}))
    with pytest.raises(WireError, match="Recorded.*key"):
        Recorded.from_bytes(msgpack.packb({"received": 3}))


# ------------------------------------------------------------------------- the polynomial plan


def _random_poly(seed=0, m=3, n=8):
    rng = np.random.default_rng(seed)
    return PiecewisePolynomial(2_000_000_000, rng.uniform(0.5, 2.0, m), rng.normal(size=(m, 4, n)))


@pytest.mark.parametrize("r", [1, 2, 3, 4])
def test_poly_derivatives_match_finite_differences(r):
    p = _random_poly()
    h_ns = 20_000  # 20 µs
    t = p.t0_ns + np.array([300_000_000, 1_200_000_000, 2_500_000_000])
    lo, hi = p.evaluate(t - h_ns, r - 1), p.evaluate(t + h_ns, r - 1)
    fd = (hi - lo) / (2 * h_ns * 1e-9)
    np.testing.assert_allclose(p.evaluate(t, r), fd, rtol=1e-5, atol=1e-5)


def test_poly_holds_beyond_its_ends():
    p = _random_poly()
    before, after = p.t0_ns - 10**9, p.t_end_ns + 10**9
    np.testing.assert_allclose(p.evaluate(before), p.evaluate(p.t0_ns))
    np.testing.assert_allclose(p.evaluate(after), p.evaluate(p.t_end_ns), rtol=1e-12)
    for r in range(1, 5):
        assert not np.any(p.evaluate(before, r)) and not np.any(p.evaluate(after, r))
    assert p.derivatives(after).shape == (5, 4)


def test_poly_vector_matches_scalar_and_horner():
    p = _random_poly(1)
    ts = np.linspace(p.t0_ns, p.t_end_ns, 17).astype(np.int64)
    vec = p.evaluate(ts)
    for k, t in enumerate(ts):
        np.testing.assert_allclose(vec[k], p.evaluate(int(t)))
    # one segment by hand, ascending powers
    c = p.coeffs[0, 0]
    tau = 0.3
    assert math.isclose(p.evaluate(p.t0_ns + 300_000_000)[0], sum(c[j] * tau**j for j in range(len(c))), rel_tol=1e-12)


@pytest.mark.parametrize("seed", range(8))
def test_poly_value_at_is_evaluate_to_the_bit(seed):
    """value_at (the guard's jump test, no derivative tables) gives evaluate's numbers exactly: inside, on the
    knots, before the start and after the end (held)."""
    p = _random_poly(seed)
    ts = [p.t0_ns - 10**9, p.t0_ns, p.t_end_ns, p.t_end_ns + 10**9]
    ts += [p.t0_ns + int(round(k * 1e9)) for k in p.knots_s.tolist()]
    ts += np.random.default_rng(seed).integers(p.t0_ns, p.t_end_ns, 20).tolist()
    for t in ts:
        fresh = PiecewisePolynomial(p.t0_ns, p.durations_s, p.coeffs)  # no tables built yet
        assert fresh.value_at(int(t)) == p.evaluate(int(t)).tolist(), t
        assert "_rows" not in vars(fresh) and "_dcoeffs" not in vars(fresh)


def test_poly_window_and_trim_are_the_same_plan_where_they_are_sent_for():
    """A broadcast sends the segments overlapping [t, t + span] at the lowest exact degree: the same values
    and derivatives over that span (to the integer-ns start), fewer bytes (a leader's course, a hold)."""
    c = np.random.default_rng(3).normal(size=(7, 4, 8))
    course = PiecewisePolynomial(5 * 10**9, np.full(7, 8.0 / 7), c)
    t = 7 * 10**9
    w = course.window(t, 3.0)
    assert w.n_segments < course.n_segments and w.t0_ns <= t and w.t_end_ns >= t + 3 * 10**9
    ts = np.linspace(t, t + 3 * 10**9, 31).astype(np.int64)
    for r in range(4):  # to within its start time on the integer-ns clock (< 0.5 ns off the float knot)
        scale = np.abs(course.evaluate(ts, r + 1)).max() * 1e-9
        np.testing.assert_allclose(w.evaluate(ts, r), course.evaluate(ts, r), rtol=0, atol=scale)
    assert course.window(course.t0_ns, 100.0) is course
    assert course.window(course.t_end_ns + 10**9, 3.0).n_segments == 1  # past the end: the last segment
    sent = Plan.from_polynomial(1, 1, t, "leader", w)
    assert len(sent.to_bytes()) < 0.6 * len(Plan.from_polynomial(1, 1, t, "leader", course).to_bytes())
    h = PiecewisePolynomial(0, np.array([1.0]), np.pad([[[1.0], [2.0], [1.0], [0.3]]], ((0, 0), (0, 0), (0, 7))))
    ht = h.trimmed()
    assert ht.degree == 0 and course.trimmed() is course
    np.testing.assert_array_equal(ht.evaluate(np.array([0, 5 * 10**8])), h.evaluate(np.array([0, 5 * 10**8])))
    assert len(Plan.from_polynomial(1, 1, 0, "leader", ht).to_bytes()) < 100


def test_poly_refuses_bad_shapes():
    with pytest.raises(ValueError):
        PiecewisePolynomial(0, [1.0], np.zeros((2, 4, 3)))
    with pytest.raises(ValueError):
        PiecewisePolynomial(0, [0.0], np.zeros((1, 4, 3)))


# ------------------------------------------------------------------------------------ bounded inputs
from formflight.wire.messages import MAX_PAYLOAD_BYTES, PLAN_MAX_SEGMENTS, max_payload, precheck  # noqa: E402


def test_precheck_refuses_size_and_non_maps_before_decoding():
    assert precheck("cmd", Command(id=1, seq=1, t_ns=0, mode="off").to_bytes()) is None
    junk = msgpack.packb({"id": 1, "seq": 1, "t_ns": 0, "mode": "off", "junk": list(range(1_000_000))})
    assert "exceeds the 1024 B limit of cmd keys" in precheck("cmd", junk)  # the 1e6-element command
    assert "not a MessagePack map" in precheck("clock", b"\x93\x01\x02\x03")
    assert precheck("state", b"") == "empty payload"
    assert max_payload("no-such-kind") == 64 * 1024 and max_payload("plan") == MAX_PAYLOAD_BYTES["plan"]


def test_the_largest_plan_the_contract_allows_fits_its_key():
    c = np.zeros((PLAN_MAX_SEGMENTS, 4, 12))
    c[:, 2, 0] = 1.0
    p = Plan(id=1, seq=1, t_ns=0, role="leader", t0_ns=0, durations=np.full(PLAN_MAX_SEGMENTS, 0.1),
             coeffs=c + 0.123456789, session=2**64 - 1)
    data = p.to_bytes()
    assert precheck("plan", data) is None, len(data)
    back = Plan.from_bytes(data, expect_id=1)
    assert back.session == 2**64 - 1 and back.durations.shape == (PLAN_MAX_SEGMENTS,)


def test_too_many_segments_or_coefficients_refused_without_conversion():
    d = {"id": 2, "seq": 1, "t_ns": 0, "role": "follower", "t0_ns": 0, "durations": [0.1] * (PLAN_MAX_SEGMENTS + 1),
         "coeffs": [[[0.0]] * 4] * (PLAN_MAX_SEGMENTS + 1)}
    with pytest.raises(WireError, match="Plan.durations from sender 2: 1025 segments exceed the contract's 1024"):
        Plan.from_bytes(msgpack.packb(d), expect_id=2)
    d.update(durations=[1.0], coeffs=[[[0.0] * 13] * 4])
    with pytest.raises(WireError, match="13 coefficients per axis exceed"):
        Plan.from_bytes(msgpack.packb(d), expect_id=2)


def test_session_ids_travel_and_default_to_0():
    c = Command(id=3, seq=5, t_ns=10, mode="attitude", thrust=4.0, session=0xDEADBEEF)
    assert Command.from_bytes(c.to_bytes(), expect_id=3).session == 0xDEADBEEF
    legacy = msgpack.packb({"id": 3, "seq": 5, "t_ns": 10, "mode": "off"})
    assert Command.from_bytes(legacy, expect_id=3).session == 0
    with pytest.raises(WireError, match="Command.session from sender 3: must be >= 0"):
        Command.from_bytes(msgpack.packb({"id": 3, "seq": 5, "t_ns": 10, "mode": "off", "session": -1}), 3)


# ------------------------------------------------------------------ the typed fast path (issue 11)
_GOOD = {
    State: {"id": 3, "t_ns": 10, "p": [1.0, 2.0, 3.0], "v": [0.0, 0.1, 0.2], "q": [1.0, 0.0, 0.0, 0.0],
            "w": [0.0, 0.0, 0.3], "measured_ns": 5},
    Command: {"id": 3, "seq": 4, "t_ns": 10, "mode": "attitude", "session": 77, "thrust": 4.9,
              "q_d": [1.0, 0.0, 0.0, 0.0], "w_d": [0.0, 0.0, 0.0], "f": [1.0, 1.0, 1.0, 1.0]},
    Plan: {"id": 3, "seq": 4, "t_ns": 10, "role": "follower", "t0_ns": 10, "durations": [1.5],
           "coeffs": [[[0.5] * 12] * 4], "session": 9},
    Clock: {"t_ns": 10, "tick": 1, "epoch_ns": 1_700_000_000_000_000_000},
}
_ODD = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1),
                 st.floats(allow_nan=True, allow_infinity=True),
                 st.text(max_size=4), st.sampled_from(["attitude", "rotor", "off", "leader", "follower"]),
                 st.lists(st.one_of(st.floats(-2.0, 2.0), st.integers(-2, 2), st.booleans()), max_size=5),
                 st.just([[[0.1] * 3] * 4, [[0.2] * 3] * 4]), st.just([[[0.1] * 3] * 4, [[0.2] * 2] * 4]),
                 st.just([0.5, -1.0]), st.just([0.6, 0.8, 0.0, 0.0]), st.just([2.0, 0.0, 0.0, 0.0]))


def _fields(m) -> dict:
    out = {}
    for k, v in vars(m).items():
        out[k] = np.asarray(v).tolist() if isinstance(v, np.ndarray) else v
    return out


def _changed(good: dict, changes: dict) -> bytes:
    """``good`` with ``changes`` applied ("DELETE" removes a key), packed."""
    d = dict(good)
    for k, v in changes.items():
        if v == "DELETE":
            d.pop(k, None)
        else:
            d[k] = v
    return msgpack.packb(d, use_bin_type=True)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cls=st.sampled_from([State, Command, Plan, Clock]), changes=st.dictionaries(
    st.sampled_from(["id", "t_ns", "tick", "epoch_ns", "seq", "mode", "session", "thrust", "q_d", "w_d", "f", "p",
                     "v", "q", "w",
                     "measured_ns", "role", "t0_ns", "durations", "coeffs", "extra"]),
    st.one_of(_ODD, st.just("DELETE")), max_size=3), expect=st.sampled_from([None, 3, 4]))
def test_fast_decoding_gives_the_readers_verdict_and_message(cls, changes, expect):
    """The msgspec path takes a payload only if the field-by-field reader takes it, with the same values;
    everything else gets the reader's error (so the messages naming field and sender are unchanged)."""
    import formflight.wire.messages as wm

    monkeypatch = pytest.MonkeyPatch()
    data = _changed(_GOOD[cls], changes)

    def outcome():
        try:
            return "ok", _fields(cls.from_bytes(data, expect_id=expect))
        except WireError as e:
            return "error", str(e)

    fast = outcome()
    with monkeypatch.context() as mp:
        mp.setattr(wm, "_fast", lambda kind, data: None)
        slow = outcome()
    assert fast == slow
