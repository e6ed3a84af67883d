"""The messages of the wire contract (DESIGN.md): one frozen dataclass per message, codec beside it.

Payloads are MessagePack maps with the contract's field names; units are SI, angles in radians,
quaternions ``[w, x, y, z]`` world-from-body, world frame z up. ``from_bytes`` validates everything a
process relies on (fields present, types, shapes, finite values, the sender id against the key) and
raises :class:`WireError` naming the message, the field and the sender, so a shell can drop and count
a bad message without it ever reaching a core.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import msgspec
import numpy as np

from formflight.wire.poly import PiecewisePolynomial

__all__ = [
    "WireError",
    "Clock",
    "State",
    "Truth",
    "Command",
    "Plan",
    "Status",
    "Event",
    "FormationChangeRequest",
    "Recorded",
    "MESSAGE_TYPES",
    "COMMAND_MODES",
    "PLAN_ROLES",
    "PLAN_MAX_SEGMENTS",
    "PLAN_MAX_COEFFS",
    "MAX_PAYLOAD_BYTES",
    "max_payload",
    "precheck",
    "MAP_MARKERS",
]

COMMAND_MODES = ("attitude", "rotor", "off")
PLAN_ROLES = ("leader", "follower")
_QUAT_NORM_TOL = 1e-3
# The contract's bounds on a plan: at most this many segments (a 1 024-keyframe leader course) and
# coefficients per axis (degree ≤ 11: the follower horizon's 5..11, minimum snap's 7).
PLAN_MAX_SEGMENTS = 1024
PLAN_MAX_COEFFS = 12
_U64 = 2**64
# Largest payload per key kind, checked before anything is decoded (docs/security.md). A plan at the
# bounds above is 1024 × 4 × 12 float32 (5 B each) ≈ 246 KB; an event holds at most a scenario with
# 1 024 keyframes or a fleet's netem statistics.
MAX_PAYLOAD_BYTES: dict[str, int] = {
    "clock": 256, "ack": 256, "done": 256, "state": 1024, "truth": 1024, "cmd": 1024, "plan": 320 * 1024,
    "rx": 320 * 1024, "status": 16 * 1024, "event": 1024 * 1024, "netem/config": 64 * 1024,
    "recorded": 4096,
}
_MAX_PAYLOAD_OTHER = 64 * 1024
# First byte of a MessagePack map: fixmap 0x80..0x8f, map16 0xde, map32 0xdf.
MAP_MARKERS = frozenset([*range(0x80, 0x90), 0xDE, 0xDF])


def max_payload(kind: str) -> int:
    """The largest payload (bytes) the contract allows on a key of ``kind`` (``parse_key(...).kind``)."""
    return MAX_PAYLOAD_BYTES.get(kind, _MAX_PAYLOAD_OTHER)


def precheck(kind: str, data: bytes) -> str | None:
    """The cheap test every receiver runs before decoding: None when ``data`` may be a message of
    ``kind``, else why not (too large for the key, or not a MessagePack map). A few hundred ns."""
    n = len(data)
    cap = MAX_PAYLOAD_BYTES.get(kind, _MAX_PAYLOAD_OTHER)
    if n > cap:
        return f"payload of {n} B exceeds the {cap} B limit of {kind} keys"
    if n == 0 or data[0] not in MAP_MARKERS:
        return "payload is not a MessagePack map" if n else "empty payload"
    return None


# Plans are packed with 32-bit floats: a follower plan then fits the paper's 57.6 kbps radio at
# 20 Hz (≈ 230 B); float32 keeps 7 significant digits, sub-micrometre over a plan's span.
_PLAN_PACKER_OPTS = {"use_single_float": True}


class WireError(ValueError):
    """A payload that breaks the wire contract; the message says what, which field, which sender."""


def _pack(d: dict[str, Any], single: bool = False) -> bytes:
    return msgpack.packb(d, use_bin_type=True, **(_PLAN_PACKER_OPTS if single else {}))


def _unpack(name: str, data: bytes) -> dict[str, Any]:
    try:
        d = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise WireError(f"{name}: payload is not MessagePack ({type(exc).__name__}: {exc})") from None
    if not isinstance(d, dict):
        raise WireError(f"{name}: payload is a {type(d).__name__}, not a map")
    return d


class _Reader:
    """Field access with errors that name the message, field and sender."""

    def __init__(self, name: str, d: dict[str, Any]) -> None:
        self.name, self.d = name, d
        sid = d.get("id")
        self.who = f" from sender {sid!r}" if sid is not None else ""

    def fail(self, fld: str, why: str) -> WireError:
        return WireError(f"{self.name}.{fld}{self.who}: {why}")

    def get(self, fld: str) -> Any:
        if fld not in self.d:
            raise self.fail(fld, "missing field")
        return self.d[fld]

    def int(self, fld: str, lo: int | None = None) -> int:
        v = self.get(fld)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(fld, f"must be an integer, got {type(v).__name__}")
        if lo is not None and v < lo:
            raise self.fail(fld, f"must be >= {lo}, got {v}")
        return v

    def session(self) -> int:
        """The optional ``session`` field (a sender's random 64-bit id per process life; 0 when absent)."""
        if "session" not in self.d:
            return 0
        v = self.int("session", 0)
        if v >= _U64:
            raise self.fail("session", f"must fit 64 bits, got {v}")
        return v

    def str(self, fld: str, allowed: tuple[str, ...] | None = None) -> str:
        v = self.get(fld)
        if not isinstance(v, str):
            raise self.fail(fld, f"must be a string, got {type(v).__name__}")
        if allowed is not None and v not in allowed:
            raise self.fail(fld, f"must be one of {allowed}, got {v!r}")
        return v

    def float(self, fld: str) -> float:
        v = self.get(fld)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.fail(fld, f"must be a number, got {type(v).__name__}")
        if not np.isfinite(v):
            raise self.fail(fld, f"must be finite, got {v}")
        return float(v)

    def array(self, fld: str, shape: tuple[int | None, ...], value=None) -> np.ndarray:
        v = self.get(fld) if value is None else value
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise self.fail(fld, "must be a (nested) list of numbers") from None
        if a.dtype == object or a.ndim != len(shape) or any(
            s is not None and s != n for s, n in zip(shape, a.shape, strict=True)
        ):
            want = "×".join("m" if s is None else str(s) for s in shape)
            raise self.fail(fld, f"must have shape {want}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise self.fail(fld, "holds NaN or Inf")
        return a

    def quat(self, fld: str) -> np.ndarray:
        q = self.array(fld, (4,))
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > _QUAT_NORM_TOL:
            raise self.fail(fld, f"quaternion must be unit, norm is {n:.6g}")
        return q / n


def _check_sender(name: str, msg_id: int, expect_id: int | None) -> None:
    if expect_id is not None and msg_id != expect_id:
        raise WireError(f"{name}.id: payload claims sender {msg_id} but arrived on the key of {expect_id}")


def _vec(a: np.ndarray) -> list[float]:
    # tolist(): the same Python floats as float(x) per element, in one C call (the world encodes 2N a tick)
    return np.asarray(a, dtype=float).reshape(-1).tolist()


def _state_fields(i: int, t_ns: int, p: list[float], v: list[float], q: list[float], w: list[float],
                  measured_ns: int | None) -> dict[str, Any]:
    """A state's map in the contract's field order (one definition for the message and the world's rows)."""
    d: dict[str, Any] = {"id": i, "t_ns": t_ns, "p": p, "v": v, "q": q, "w": w}
    if measured_ns is not None:
        d["measured_ns"] = int(measured_ns)
    return d


def _truth_fields(state: dict[str, Any], f: list[float], optional: list[tuple[str, list[float]]],
                  battery_v: float | None) -> dict[str, Any]:
    """A truth's map: the state's, then ``f``, the optional vectors present (in _TRUTH_OPTIONAL's order) and the
    battery voltage (one definition for the message and the world's rows)."""
    state["f"] = f
    for name, vec in optional:
        state[name] = vec
    if battery_v is not None:
        state["battery_v"] = battery_v
    return state


def _frozen_array(a, shape: tuple[int, ...] | None = None) -> np.ndarray:
    out = np.array(a, dtype=float)
    if shape is not None and out.shape != shape:
        out = out.reshape(shape)
    out.setflags(write=False)
    return out


# ------------------------------------------------------------------ typed fast path (issue 11)
# The hot messages (state, cmd, plan) are first decoded by msgspec into typed structs (a few µs, 3-5×
# faster than msgpack → dict → the field-by-field reader) and checked for what the reader checks
# (ranges, finite values, unit quaternions, the sender). Anything the fast path does not take — a wrong
# type, a missing field, NaN, a non-unit quaternion, an integer beyond 64 bits — is decoded again by the
# reader below, which takes what it takes and raises the error that names the message, field and
# sender: the fast path changes the cost, never the verdict or the message.
_UNSET = msgspec.UNSET
_V3 = tuple[float, float, float]
_V4 = tuple[float, float, float, float]


class _StateWire(msgspec.Struct):
    id: int
    t_ns: int
    p: _V3
    v: _V3
    q: _V4
    w: _V3
    measured_ns: int | msgspec.UnsetType = _UNSET


class _CommandWire(msgspec.Struct):
    id: int
    seq: int
    t_ns: int
    mode: str
    session: int | msgspec.UnsetType = _UNSET
    thrust: float | msgspec.UnsetType = _UNSET
    q_d: _V4 | msgspec.UnsetType = _UNSET
    w_d: _V3 | msgspec.UnsetType = _UNSET
    f: _V4 | msgspec.UnsetType = _UNSET


class _PlanWire(msgspec.Struct):
    id: int
    seq: int
    t_ns: int
    role: str
    t0_ns: int
    durations: list[float]
    coeffs: list[list[list[float]]]
    session: int | msgspec.UnsetType = _UNSET


class _ClockWire(msgspec.Struct):
    t_ns: int
    tick: int
    epoch_ns: int | msgspec.UnsetType = _UNSET


_FAST_DECODERS = {name: msgspec.msgpack.Decoder(t) for name, t in
                  (("state", _StateWire), ("cmd", _CommandWire), ("plan", _PlanWire), ("clock", _ClockWire))}


def _fast(kind: str, data: bytes) -> Any:
    """The typed struct of ``data``, or None when the reader must look at it."""
    try:
        return _FAST_DECODERS[kind].decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None


def _finite(*vs: tuple[float, ...]) -> bool:
    # One C-level sum per vector: NaN and Inf survive a sum. A sum that overflows says False for finite
    # values, which only sends the payload to the reader (which takes it): the verdict never changes.
    return math.isfinite(sum(map(sum, vs)))


def _unit(q: tuple[float, ...]) -> tuple[float, ...] | None:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return None if abs(n - 1.0) > _QUAT_NORM_TOL else (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _id_ok(i: int, expect_id: int | None) -> bool:
    return i >= 1 and (expect_id is None or i == expect_id)


def _session_ok(m: Any) -> bool:
    return m.session is _UNSET or 0 <= m.session < _U64


@dataclass(frozen=True)
class Clock:
    """``clock`` (and ``ack/<name>``): the fleet clock.

    ``t_ns`` fleet time (ns since the run began), ``tick`` lockstep tick counter, ``epoch_ns`` the
    wall-clock time (Unix ns) of fleet time 0 — in realtime mode fleet time is
    ``time.time_ns() - epoch_ns`` on every host's synchronised clock.
    """

    KIND: ClassVar[str] = "clock"
    t_ns: int
    tick: int
    epoch_ns: int = 0

    def to_bytes(self) -> bytes:
        return _pack({"t_ns": int(self.t_ns), "tick": int(self.tick), "epoch_ns": int(self.epoch_ns)})

    @classmethod
    def from_bytes(cls, data: bytes, expect_id: int | None = None) -> Clock:
        # The clock, the acks and the done markers: 1.3 of a follower's 3 messages a tick.
        m = _fast("clock", data)
        if m is not None and m.t_ns >= 0 and m.tick >= 0 and (m.epoch_ns is _UNSET or m.epoch_ns >= 0):
            return cls(t_ns=m.t_ns, tick=m.tick, epoch_ns=0 if m.epoch_ns is _UNSET else m.epoch_ns)
        r = _Reader("Clock", _unpack("Clock", data))
        epoch = r.int("epoch_ns", 0) if "epoch_ns" in r.d else 0
        return cls(t_ns=r.int("t_ns", 0), tick=r.int("tick", 0), epoch_ns=epoch)


@dataclass(frozen=True, eq=False)
class State:
    """``state/<i>``: the estimate agent i sees (mocap emulation). p (m), v (m/s), q [w,x,y,z], w (rad/s, body).

    ``t_ns`` is the tick it is published for (the lockstep answer is stamped with it);
    ``measured_ns``, when present, is when the estimate was taken — earlier than ``t_ns`` when an
    impaired vehicle state link delivered an old sample (``[netem.vehicle.state]``).
    """

    KIND: ClassVar[str] = "state"
    id: int
    t_ns: int
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    w: np.ndarray
    measured_ns: int | None = field(default=None, kw_only=True)

    def __post_init__(self) -> None:
        for f, n in (("p", 3), ("v", 3), ("q", 4), ("w", 3)):
            object.__setattr__(self, f, _frozen_array(getattr(self, f), (n,)))

    def _fields(self) -> dict[str, Any]:
        return _state_fields(int(self.id), int(self.t_ns), _vec(self.p), _vec(self.v), _vec(self.q), _vec(self.w),
                             self.measured_ns)

    def to_bytes(self) -> bytes:
        return _pack(self._fields())

    @staticmethod
    def encode_rows(ids: list[int], t_ns: int, p: np.ndarray, v: np.ndarray, q: np.ndarray, w: np.ndarray,
                    measured_ns: list[int | None] | None = None) -> list[bytes]:
        """The payloads of ``State(id=ids[k], t_ns=t_ns, p=p[k], ...).to_bytes()`` for every k, byte for byte,
        without building the messages: the world publishes N a tick (issue 11: 23 → 3 µs a vehicle with
        the truths). p, v, w (N, 3), q (N, 4) float arrays; ``measured_ns`` one per row (None: absent)."""
        P, V, Q, W = p.tolist(), v.tolist(), q.tolist(), w.tolist()
        t = int(t_ns)
        m = measured_ns or [None] * len(ids)
        return [State.encode_row(i, t, P[k], V[k], Q[k], W[k], m[k]) for k, i in enumerate(ids)]

    @staticmethod
    def encode_row(i: int, t_ns: int, p: list[float], v: list[float], q: list[float], w: list[float],
                   measured_ns: int | None = None) -> bytes:
        """One row of :meth:`encode_rows`: p, v, q, w as lists of floats."""
        return _pack(_state_fields(int(i), int(t_ns), p, v, q, w, measured_ns))

    @classmethod
    def _read(cls, name: str, data: bytes, expect_id: int | None) -> tuple[_Reader, dict[str, Any]]:
        r = _Reader(name, _unpack(name, data))
        vals = {"id": r.int("id", 1), "t_ns": r.int("t_ns", 0), "p": r.array("p", (3,)),
                "v": r.array("v", (3,)), "q": r.quat("q"), "w": r.array("w", (3,))}
        if "measured_ns" in r.d:
            vals["measured_ns"] = r.int("measured_ns", 0)
        _check_sender(name, vals["id"], expect_id)
        return r, vals

    @classmethod
    def from_bytes(cls, data: bytes, expect_id: int | None = None) -> State:
        m = _fast("state", data) if cls is State else None
        if m is not None and _id_ok(m.id, expect_id) and m.t_ns >= 0 and _finite(m.p, m.v, m.q, m.w) and (
                m.measured_ns is _UNSET or m.measured_ns >= 0) and (q := _unit(m.q)) is not None:
            return cls(id=m.id, t_ns=m.t_ns, p=m.p, v=m.v, q=q, w=m.w,
                       measured_ns=None if m.measured_ns is _UNSET else m.measured_ns)
        _, vals = cls._read("State", data, expect_id)
        return cls(**vals)


@dataclass(frozen=True, eq=False)
class Truth(State):
    """``truth/<i>``: ground truth from the physics, plus ``f`` the four rotor thrusts (N).

    Optional (present when the world models them, e.g. under ``world.preset = "lab"``): ``air_mps`` the
    air velocity at the vehicle (wind + gust + others' downwash, world frame, m/s), ``downwash_mps`` its
    downwash part, ``rotor_radps`` the four rotor speeds (rad/s), ``battery_v`` the pack voltage (V).
    """

    KIND: ClassVar[str] = "truth"
    f: np.ndarray = field(default_factory=lambda: np.zeros(4))
    air_mps: np.ndarray | None = field(default=None, kw_only=True)
    downwash_mps: np.ndarray | None = field(default=None, kw_only=True)
    rotor_radps: np.ndarray | None = field(default=None, kw_only=True)
    battery_v: float | None = field(default=None, kw_only=True)

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "f", _frozen_array(self.f, (4,)))
        for name, n in _TRUTH_OPTIONAL:
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _frozen_array(getattr(self, name), (n,)))

    def to_bytes(self) -> bytes:
        opt = [(name, _vec(getattr(self, name))) for name, _ in _TRUTH_OPTIONAL if getattr(self, name) is not None]
        return _pack(_truth_fields(self._fields(), _vec(self.f), opt,
                                   None if self.battery_v is None else float(self.battery_v)))

    @staticmethod
    def encode_rows(ids: list[int], t_ns: int, p: np.ndarray, v: np.ndarray, q: np.ndarray, w: np.ndarray,
                    f: np.ndarray, optional: dict[str, np.ndarray] | None = None,
                    battery_v: np.ndarray | None = None) -> list[bytes]:
        """The payloads of ``Truth(...).to_bytes()`` for every row k, byte for byte (as
        :meth:`State.encode_rows`); ``optional`` maps names of the optional vectors (``air_mps``,
        ``downwash_mps``, ``rotor_radps``) to (N, n) arrays, in that order; ``battery_v`` (N,) volts."""
        P, V, Q, W, F = p.tolist(), v.tolist(), q.tolist(), w.tolist(), f.tolist()
        opt = [(name, optional[name].tolist()) for name, _ in _TRUTH_OPTIONAL if optional and name in optional]
        bat = None if battery_v is None else np.asarray(battery_v, dtype=float).tolist()
        t = int(t_ns)
        out = []
        for k, i in enumerate(ids):
            d = _state_fields(int(i), t, P[k], V[k], Q[k], W[k], None)
            out.append(_pack(_truth_fields(d, F[k], [(name, rows[k]) for name, rows in opt],
                                           None if bat is None else bat[k])))
        return out

    @classmethod
    def from_bytes(cls, data: bytes, expect_id: int | None = None) -> Truth:
        r, vals = cls._read("Truth", data, expect_id)
        opt = {name: r.array(name, (n,)) for name, n in _TRUTH_OPTIONAL if name in r.d}
        if "battery_v" in r.d:
            opt["battery_v"] = r.float("battery_v")
        return cls(**vals, f=r.array("f", (4,)), **opt)


_TRUTH_OPTIONAL = (("air_mps", 3), ("downwash_mps", 3), ("rotor_radps", 4))


@dataclass(frozen=True, eq=False)
class Command:
    """``cmd/<i>``: agent i's command to its vehicle.

    ``t_ns`` is the stamp of the state it answers (the lockstep barrier counts on it). ``mode``:
    ``attitude`` — collective ``thrust`` (N), ``q_d`` [w,x,y,z], ``w_d`` (rad/s, body) for the
    firmware's attitude loop; ``rotor`` — the four rotor thrusts ``f`` (N); ``off`` — motors off.
    ``session``: the agent's random id for this process life (a restart starts a new session);
    ``seq`` counts up within it.
    """

    KIND: ClassVar[str] = "cmd"
    id: int
    seq: int
    t_ns: int
    mode: str
    thrust: float = 0.0
    q_d: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    w_d: np.ndarray = field(default_factory=lambda: np.zeros(3))
    f: np.ndarray = field(default_factory=lambda: np.zeros(4))
    session: int = 0

    def __post_init__(self) -> None:
        if self.mode not in COMMAND_MODES:
            raise WireError(f"Command.mode: must be one of {COMMAND_MODES}, got {self.mode!r}")
        object.__setattr__(self, "q_d", _frozen_array(self.q_d, (4,)))
        object.__setattr__(self, "w_d", _frozen_array(self.w_d, (3,)))
        object.__setattr__(self, "f", _frozen_array(self.f, (4,)))

    def to_bytes(self) -> bytes:
        d: dict[str, Any] = {"id": int(self.id), "seq": int(self.seq), "t_ns": int(self.t_ns), "mode": self.mode}
        if self.session:
            d["session"] = int(self.session)
        if self.mode == "attitude":
            d.update(thrust=float(self.thrust), q_d=_vec(self.q_d), w_d=_vec(self.w_d))
        elif self.mode == "rotor":
            d.update(f=_vec(self.f))
        return _pack(d)

    @classmethod
    def _from_fast(cls, data: bytes, expect_id: int | None) -> Command | None:
        m = _fast("cmd", data)
        if m is None or not (_id_ok(m.id, expect_id) and m.seq >= 0 and m.t_ns >= 0 and _session_ok(m)):
            return None
        vals: dict[str, Any] = {"id": m.id, "seq": m.seq, "t_ns": m.t_ns, "mode": m.mode,
                                "session": 0 if m.session is _UNSET else m.session}
        if m.mode == "attitude":
            if m.thrust is _UNSET or m.q_d is _UNSET or m.w_d is _UNSET or not (
                    _finite((m.thrust,), m.q_d, m.w_d) and m.thrust >= 0) or (q := _unit(m.q_d)) is None:
                return None
            vals.update(thrust=float(m.thrust), q_d=q, w_d=m.w_d)
        elif m.mode == "rotor":
            if m.f is _UNSET or not _finite(m.f) or min(m.f) < 0:
                return None
            vals.update(f=m.f)
        elif m.mode != "off":
            return None
        return cls(**vals)

    @classmethod
    def from_bytes(cls, data: bytes, expect_id: int | None = None) -> Command:
        fast = cls._from_fast(data, expect_id)
        if fast is not None:
            return fast
        r = _Reader("Command", _unpack("Command", data))
        vals: dict[str, Any] = {"id": r.int("id", 1), "seq": r.int("seq", 0), "t_ns": r.int("t_ns", 0),
                                "mode": r.str("mode", COMMAND_MODES), "session": r.session()}
        _check_sender("Command", vals["id"], expect_id)
        if vals["mode"] == "attitude":
            vals.update(thrust=r.float("thrust"), q_d=r.quat("q_d"), w_d=r.array("w_d", (3,)))
            if vals["thrust"] < 0:
                raise r.fail("thrust", f"must be >= 0 N, got {vals['thrust']}")
        elif vals["mode"] == "rotor":
            vals.update(f=r.array("f", (4,)))
            if np.any(vals["f"] < 0):
                raise r.fail("f", "rotor thrusts must be >= 0 N")
        return cls(**vals)


@dataclass(frozen=True, eq=False)
class Plan:
    """``plan/<i>`` (and ``rx/<j>/plan/<i>``): a robot's trajectory as polynomial pieces (paper Sect. 4).

    ``t_ns`` when sent; ``t0_ns`` absolute start of segment 0; ``durations`` (m,) seconds;
    ``coeffs`` (m, 4, n+1) ascending powers of local segment time for x, y, z, ψ; m ≤
    :data:`PLAN_MAX_SEGMENTS`, n+1 ≤ :data:`PLAN_MAX_COEFFS`. ``session``: the sender's random id
    for this process life; ``seq`` counts its plans up within it (the newest plan is the highest seq).
    """

    KIND: ClassVar[str] = "plan"
    id: int
    seq: int
    t_ns: int
    role: str
    t0_ns: int
    durations: np.ndarray
    coeffs: np.ndarray
    session: int = 0

    def __post_init__(self) -> None:
        if self.role not in PLAN_ROLES:
            raise WireError(f"Plan.role: must be one of {PLAN_ROLES}, got {self.role!r}")
        object.__setattr__(self, "durations", _frozen_array(self.durations))
        object.__setattr__(self, "coeffs", _frozen_array(self.coeffs))

    @classmethod
    def from_polynomial(cls, id: int, seq: int, t_ns: int, role: str, poly: PiecewisePolynomial,
                        session: int = 0) -> Plan:
        return cls(id=id, seq=seq, t_ns=t_ns, role=role, t0_ns=poly.t0_ns, durations=poly.durations_s,
                   coeffs=poly.coeffs, session=session)

    def to_polynomial(self) -> PiecewisePolynomial:
        return PiecewisePolynomial(self.t0_ns, self.durations, self.coeffs)

    @classmethod
    def size_of(cls, poly: PiecewisePolynomial, role: str = "follower") -> int:
        """The payload bytes of a plan carrying ``poly``, at most: exact for the polynomial, its integers
        (id, seq, stamps, session) at their widest — what it costs on the radio (leader.radio_kbps)."""
        wide = 2**63 - 1
        return len(cls(id=wide, seq=wide, t_ns=wide, role=role, t0_ns=max(wide, poly.t0_ns), durations=poly.durations_s,
                       coeffs=poly.coeffs, session=2**64 - 1).to_bytes())

    def to_bytes(self) -> bytes:
        d: dict[str, Any] = {"id": int(self.id), "seq": int(self.seq), "t_ns": int(self.t_ns), "role": self.role,
                             "t0_ns": int(self.t0_ns), "durations": _vec(self.durations),
                             "coeffs": self.coeffs.tolist()}
        if self.session:
            d["session"] = int(self.session)
        return _pack(d, single=True)

    @classmethod
    def _from_fast(cls, data: bytes, expect_id: int | None) -> Plan | None:
        m = _fast("plan", data)
        if m is None or not (_id_ok(m.id, expect_id) and m.seq >= 0 and m.t_ns >= 0 and m.t0_ns >= 0
                             and _session_ok(m) and m.role in PLAN_ROLES):
            return None
        n = len(m.durations)
        if not 1 <= n <= PLAN_MAX_SEGMENTS or len(m.coeffs) != n:
            return None
        try:
            c = np.array(m.coeffs, dtype=float)
        except ValueError:  # ragged
            return None
        d = np.array(m.durations, dtype=float)
        if c.ndim != 3 or c.shape[1] != 4 or not 1 <= c.shape[2] <= PLAN_MAX_COEFFS or not (
                np.isfinite(d).all() and (d > 0).all() and np.isfinite(c).all()):
            return None
        return cls(id=m.id, seq=m.seq, t_ns=m.t_ns, role=m.role, t0_ns=m.t0_ns, durations=d, coeffs=c,
                   session=0 if m.session is _UNSET else m.session)

    @classmethod
    def from_bytes(cls, data: bytes, expect_id: int | None = None) -> Plan:
        fast = cls._from_fast(data, expect_id)
        if fast is not None:
            return fast
        r = _Reader("Plan", _unpack("Plan", data))
        vals: dict[str, Any] = {"id": r.int("id", 1), "seq": r.int("seq", 0), "t_ns": r.int("t_ns", 0),
                                "role": r.str("role", PLAN_ROLES), "t0_ns": r.int("t0_ns", 0),
                                "session": r.session()}
        _check_sender("Plan", vals["id"], expect_id)
        # Sizes before any conversion: a huge plan costs nothing but this check.
        raw_d, raw_c = r.get("durations"), r.get("coeffs")
        if isinstance(raw_d, list) and len(raw_d) > PLAN_MAX_SEGMENTS:
            raise r.fail("durations", f"{len(raw_d)} segments exceed the contract's {PLAN_MAX_SEGMENTS}")
        if (isinstance(raw_c, list) and raw_c and isinstance(raw_c[0], list) and raw_c[0]
                and isinstance(raw_c[0][0], list) and len(raw_c[0][0]) > PLAN_MAX_COEFFS):
            raise r.fail("coeffs", f"{len(raw_c[0][0])} coefficients per axis exceed the contract's {PLAN_MAX_COEFFS}")
        d = r.array("durations", (None,))
        if d.shape[0] == 0:
            raise r.fail("durations", "must hold at least one segment")
        if np.any(d <= 0):
            raise r.fail("durations", "segment durations must be > 0 s")
        c = r.array("coeffs", (d.shape[0], 4, None))
        if c.shape[2] == 0:
            raise r.fail("coeffs", "needs at least one coefficient per axis")
        if c.shape[2] > PLAN_MAX_COEFFS:
            raise r.fail("coeffs", f"{c.shape[2]} coefficients per axis exceed the contract's {PLAN_MAX_COEFFS}")
        return cls(**vals, durations=d, coeffs=c)


def _check_str_float_map(r: _Reader, fld: str) -> dict[int, float]:
    v = r.get(fld)
    if not isinstance(v, dict):
        raise r.fail(fld, f"must be a map, got {type(v).__name__}")
    out: dict[int, float] = {}
    for k, x in v.items():
        try:
            kk = int(k)
        except (TypeError, ValueError):
            raise r.fail(fld, f"key {k!r} is not a robot id") from None
        if isinstance(x, bool) or not isinstance(x, int | float) or not np.isfinite(x):
            raise r.fail(fld, f"value for {k!r} must be a finite number")
        out[kk] = float(x)
    return out


@dataclass(frozen=True)
class Status:
    """``status/<i>``: agent i's flight phase, confidence row ``weights{j: c_ij}``, plan ``ages{j: s}``,
    and planner figures in ``figures`` (e.g. ``solve_us_p50``)."""

    KIND: ClassVar[str] = "status"
    id: int
    t_ns: int
    mode: str
    weights: dict[int, float] = field(default_factory=dict)
    ages: dict[int, float] = field(default_factory=dict)
    figures: dict[str, float] = field(default_factory=dict)

    def to_bytes(self) -> bytes:
        return _pack({"id": int(self.id), "t_ns": int(self.t_ns), "mode": self.mode,
                      "weights": {str(k): float(v) for k, v in self.weights.items()},
                      "ages": {str(k): float(v) for k, v in self.ages.items()},
                      "figures": {str(k): float(v) for k, v in self.figures.items()}})

    @classmethod
    def from_bytes(cls, data: bytes, expect_id: int | None = None) -> Status:
        r = _Reader("Status", _unpack("Status", data))
        sid = r.int("id", 1)
        _check_sender("Status", sid, expect_id)
        figs = r.d.get("figures", {})
        if not isinstance(figs, dict):
            raise r.fail("figures", "must be a map")
        return cls(id=sid, t_ns=r.int("t_ns", 0), mode=r.str("mode"), weights=_check_str_float_map(r, "weights"),
                   ages=_check_str_float_map(r, "ages"), figures={str(k): v for k, v in figs.items()})


@dataclass(frozen=True)
class Event:
    """``event/<source>``: something that happened — ``kind`` plus free-form ``details`` (JSON-like)."""

    KIND: ClassVar[str] = "event"
    t_ns: int
    kind: str
    source: str = ""
    details: dict[str, Any] = field(default_factory=dict)

    def to_bytes(self) -> bytes:
        return _pack({"t_ns": int(self.t_ns), "kind": self.kind, "source": self.source,
                      "details": self.details})

    @classmethod
    def from_bytes(cls, data: bytes, expect_id: int | None = None) -> Event:
        r = _Reader("Event", _unpack("Event", data))
        details = r.d.get("details", {})
        if not isinstance(details, dict):
            raise r.fail("details", "must be a map")
        src = r.d.get("source", "")
        return cls(t_ns=r.int("t_ns", 0), kind=r.str("kind"), source=str(src), details=details)


@dataclass(frozen=True)
class Recorded:
    """The recorder's answer to a query on ``recorded/<key>``: ``received``, how many samples on the
    fleet key ``key`` it has taken in so far (written, or counted in its drops); −1 when ``key`` is
    beyond the table of keys it counts. A process that has put ``n`` messages on ``key`` knows they
    reached the recorder once ``received >= n`` (the shutdown handshake, docs/wire.md)."""

    KIND: ClassVar[str] = "recorded"
    key: str
    received: int

    def to_bytes(self) -> bytes:
        return _pack({"key": str(self.key), "received": int(self.received)})

    @classmethod
    def from_bytes(cls, data: bytes, expect_id: int | None = None) -> Recorded:
        r = _Reader("Recorded", _unpack("Recorded", data))
        return cls(key=r.str("key"), received=r.int("received", -1))


@dataclass(frozen=True)
class FormationChangeRequest:
    """``formation/change``: a run-time change of formation (wire/formation_change.py), from the leader
    (``id`` its robot id) or an operator (``id`` 0). ``t_ns`` when sent; the change starts at fleet time
    ``t_s`` (s) and blends over ``transition_s`` (s) to ``shape`` (``{"<id>": [dx, dy, dz, dψ]}`` from
    the leader, every follower); optional ``confidence`` (``"equal"`` or an N×N matrix) and ``graph``
    (``{"<id>": [ids it hears]}``). Decoding checks the form only; whether the shape is consistent and
    can be held is each agent's check against its schedule (a bad change is answered with an event)."""

    KIND: ClassVar[str] = "formation/change"
    id: int
    t_ns: int
    t_s: float
    transition_s: float
    shape: dict[str, tuple[float, float, float, float]]
    confidence: Any = None
    graph: dict[str, tuple[int, ...]] | None = None

    def to_bytes(self) -> bytes:
        d: dict[str, Any] = {"id": int(self.id), "t_ns": int(self.t_ns), "t_s": float(self.t_s),
                             "transition_s": float(self.transition_s),
                             "shape": {str(k): _vec(v) for k, v in self.shape.items()}}
        if self.confidence is not None:
            d["confidence"] = self.confidence if isinstance(self.confidence, str) else np.asarray(
                self.confidence, dtype=float).tolist()
        if self.graph is not None:
            d["graph"] = {str(k): [int(j) for j in v] for k, v in self.graph.items()}
        return _pack(d)

    @classmethod
    def from_bytes(cls, data: bytes, expect_id: int | None = None) -> FormationChangeRequest:
        name = "FormationChangeRequest"
        r = _Reader(name, _unpack(name, data))
        vals: dict[str, Any] = {"id": r.int("id", 0), "t_ns": r.int("t_ns", 0), "t_s": r.float("t_s"),
                                "transition_s": r.float("transition_s")}
        if vals["t_s"] < 0:
            raise r.fail("t_s", f"must be >= 0 s, got {vals['t_s']}")
        if vals["transition_s"] <= 0:
            raise r.fail("transition_s", f"must be > 0 s, got {vals['transition_s']}")
        shape = r.get("shape")
        if not isinstance(shape, dict) or not shape:
            raise r.fail("shape", "must be a non-empty map of robot id to [dx, dy, dz, dyaw]")
        out: dict[str, tuple[float, float, float, float]] = {}
        for k, v in shape.items():
            if not str(k).isdigit():
                raise r.fail("shape", f"key {k!r} is not a robot id")
            out[str(k)] = tuple(float(x) for x in r.array(f"shape.{k}", (4,), value=v))
        vals["shape"] = out
        if r.d.get("confidence") is not None:
            c = r.d["confidence"]
            if isinstance(c, str):
                if c != "equal":
                    raise r.fail("confidence", f"must be \"equal\" or an N×N matrix, got {c!r}")
                vals["confidence"] = c
            else:
                m = r.array("confidence", (None, None))
                if m.shape[0] != m.shape[1]:
                    raise r.fail("confidence", f"must be square, got shape {m.shape}")
                vals["confidence"] = m.tolist()
        if r.d.get("graph") is not None:
            g = r.d["graph"]
            if not isinstance(g, dict):
                raise r.fail("graph", "must be a map of robot id to [ids]")
            graph: dict[str, tuple[int, ...]] = {}
            for k, v in g.items():
                if not str(k).isdigit() or not isinstance(v, list) or not all(
                        isinstance(j, int) and not isinstance(j, bool) and j >= 1 for j in v):
                    raise r.fail("graph", f"entry {k!r}: must be a robot id mapped to a list of robot ids")
                graph[str(k)] = tuple(v)
            vals["graph"] = graph
        return cls(**vals)


MESSAGE_TYPES: dict[str, type] = {
    "clock": Clock, "ack": Clock, "done": Clock, "state": State, "truth": Truth, "cmd": Command, "plan": Plan,
    "rx": Plan, "status": Status, "event": Event, "formation/change": FormationChangeRequest,
    "recorded": Recorded,
}
