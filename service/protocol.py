"""PROTOCOL.md v1 wire codecs: msgpack bytes <-> frozen dataclasses (sans-IO).

This module is the one place that knows the byte layout of bonestream messages. It does no
I/O and imports nothing but numpy, msgpack and the standard library, so the live service,
the recorder/replayer, tests and third-party tools can all share it.

Contract
--------
* :func:`encode` turns any message dataclass into the msgpack map PROTOCOL.md describes;
  :func:`decode` (or one of the ``decode_<kind>`` functions, which also check the kind)
  turns bytes back into a dataclass. Every message the encoders write decodes to an equal
  message (``==`` compares arrays bit for bit, NaN payloads included).
* Anything malformed raises exactly one error type, :class:`ProtocolError` (a
  ``ValueError``): not msgpack, not a map, wrong ``v`` or ``k``, a missing key, a wrong
  type (``bool`` is not an ``int``; a list is not a ``bin``), a ``bin`` of the wrong length,
  an integer outside int64, ext types, ... The shell counts it and carries on. Constructors
  raise ``TypeError``/``ValueError`` for bad arguments, so a bug in our own code is not
  mistaken for bad input from the network.
* Keys a decoder does not know are ignored (PROTOCOL.md lets writers add optional fields),
  except where a kind carries free keys on purpose (``skeleton``: the whole document;
  ``status``: ``extra``).
* Optional keys (``rate``, ``tc``, ``res``) may be absent or ``nil``; encoders omit them
  when they are ``None``.

Arrays
------
Arrays travel as ``bin`` holding little-endian float32, C order. Decoded arrays are
**read-only zero-copy views** on the received bytes (``np.frombuffer``), because a copy per
frame is wasted work on the hot path; call ``.copy()`` to get a writable array. Arrays passed
to a constructor are stored as read-only float32: a writable or differently typed array is
copied, so a frozen message cannot change under a caller's feet.

Times are integer nanoseconds (``t_src`` on the source clock, ``t_pub`` on the sender's wall
clock). The encoders never read a clock: the caller stamps ``t_pub``/``seq`` (see
:func:`encode`'s overrides and :class:`Sequencer`), which keeps this module deterministic.

Where PROTOCOL.md leaves room, this module decides
----------------------------------------------------
* The envelope ``v k stage seq t_pub`` is written on every kind (the table says "on every
  message"); ``frame``/``t_src`` on ``markers`` and ``pose``; ``rate``/``tc`` are carried
  on ``markers`` and ``pose`` (on other kinds they are ordinary unknown/extra keys).
* Read leniently where nothing is lost (``markers``, ``pose``, ``command``): no ``stage``
  is stage ``"default"`` (the table's default), no ``seq``/``t_pub`` reads 0, a ``rate``
  that is not a positive finite number reads as none (a sender writing 0 for "unknown"
  keeps its frames), and a command without ``args`` (or with nil) has none.
* ``pose`` also carries ``m``, the number of joints (the table's ``m x 3``), optional on
  reading and checked against ``joints`` when present.
* Integers must fit in int64; ``seq``, ``frame`` and times may be any int64 value.
* A stage name is non-empty and has no ``/``, ``+``, ``#`` or NUL: it becomes a topic level.
* Marker ids within one frame are unique; ``n`` must match ``ids`` and every ``bin``.
* ``skeleton``: the document's keys sit at the top level beside the envelope.
* ``event`` (no body in PROTOCOL.md): ``event`` (str), ``message`` (str), ``data`` (map).
* ``reply``: ``ok=true`` with ``result`` (absent means nil), ``ok=false`` with ``error``;
  both at once is malformed.
* Free-form maps (args, result, documents, extras, event data) have str keys, carry no ext
  types and nest at most 64 levels.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, TypeAlias

import msgpack
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "KINDS",
    "PROTOCOL_VERSION",
    "Command",
    "Event",
    "Markers",
    "Message",
    "Pose",
    "ProtocolError",
    "Reply",
    "Sequencer",
    "SkeletonMessage",
    "Status",
    "decode",
    "decode_command",
    "decode_event",
    "decode_markers",
    "decode_pose",
    "decode_reply",
    "decode_skeleton",
    "decode_status",
    "encode",
    "parse_topic",
    "peek_kind",
    "topic",
    "topic_bytes",
    "topic_prefix",
]

PROTOCOL_VERSION = 1
KINDS: tuple[str, ...] = ("markers", "pose", "skeleton", "status", "event", "command", "reply")
TOPIC_ROOT = "mocap/v1"
DEFAULT_STAGE = "default"

_F32 = np.dtype("<f4")
_I64_MIN = -(2**63)
_I64_MAX = 2**63 - 1
# Stage names end up in ZeroMQ and MQTT topics: a slash would change the topic's shape
# and '+'/'#' are MQTT wildcards, so they are refused everywhere.
_BAD_STAGE = re.compile(r"[/+#\x00]")
_EMPTY_RO = np.zeros((0,), _F32)
_EMPTY_RO.flags.writeable = False


class ProtocolError(ValueError):
    """A payload is not a valid PROTOCOL.md v1 message. The only error the decoders raise.

    The message says what was expected and what came, so a log line is enough to find the
    misbehaving sender.
    """


# --------------------------------------------------------------------------- validators
# These raise TypeError/ValueError; the decoders turn them into ProtocolError.


def _i64(x: Any, what: str) -> int:
    if type(x) is not int:
        # numpy integers are accepted from Python callers (msgpack cannot pack them).
        if isinstance(x, np.integer):
            x = int(x)
        else:
            raise TypeError(f"{what} must be an int, got {type(x).__name__}")
    if not _I64_MIN <= x <= _I64_MAX:
        raise ValueError(f"{what}={x} does not fit in int64")
    return x


def _float(x: Any, what: str) -> float:
    if type(x) is float:
        return x
    if type(x) is int or isinstance(x, np.integer | np.floating):
        return float(x)
    raise TypeError(f"{what} must be a number, got {type(x).__name__}")


def _str(x: Any, what: str) -> str:
    if type(x) is not str:
        raise TypeError(f"{what} must be a str, got {type(x).__name__}")
    return x


def _stage(x: Any) -> str:
    s = _str(x, "stage")
    if not s or _BAD_STAGE.search(s):
        raise ValueError(f"stage must be a non-empty name without '/', '+', '#': got {s!r}")
    return s


def _kind(x: Any) -> str:
    k = _str(x, "kind")
    if k not in KINDS:
        raise ValueError(f"unknown kind {k!r}; expected one of {', '.join(KINDS)}")
    return k


def _f32(a: Any, cols: int | None, rows: int | None, what: str) -> NDArray[np.float32]:
    """``a`` as a read-only little-endian float32 array of shape ``(rows, cols)``.

    ``cols=None`` means a 1-D array; ``rows=None`` accepts any number of rows. An array that
    is already read-only, contiguous float32 (what the decoders make) is kept as is.
    """
    if type(a) is np.ndarray and a.dtype == _F32 and not a.flags.writeable and a.flags.c_contiguous:
        arr = a
    else:
        if isinstance(a, bytes | bytearray | memoryview | str):
            raise TypeError(f"{what} must be an array of numbers, got {type(a).__name__}")
        arr = np.array(a, dtype=_F32, order="C", copy=True)
        arr.flags.writeable = False
    shape = arr.shape
    if cols is None:
        ok = len(shape) == 1 and (rows is None or shape[0] == rows)
        want = f"({'n' if rows is None else rows},)"
    else:
        ok = len(shape) == 2 and shape[1] == cols and (rows is None or shape[0] == rows)
        want = f"({'n' if rows is None else rows}, {cols})"
    if not ok:
        raise ValueError(f"{what} must have shape {want}, got {shape}")
    return arr


_MAX_DEPTH = 64


def _plain(x: Any, what: str, depth: int = 0) -> Any:
    """Check and normalise a free-form value (command args, results, documents, extras).

    Tuples become lists and numpy scalars Python numbers, so that what a constructor stores
    is exactly what decoding the encoded bytes gives back; anything msgpack would carry
    ambiguously (non-str map keys, ext types, int beyond 64 bits, arrays) is refused, and
    so is nesting deeper than 64 levels: a bound known in advance rather than whatever the
    interpreter's stack allows.
    """
    t = type(x)
    if x is None or t is bool or t is float or t is str or t is bytes:
        return x
    if t is int:
        if not _I64_MIN <= x <= 2**64 - 1:
            raise ValueError(f"{what}: integer {x} does not fit in 64 bits")
        return x
    if depth >= _MAX_DEPTH:
        raise ValueError(f"{what}: nested deeper than {_MAX_DEPTH} levels")
    if t is dict or isinstance(x, Mapping):
        out = {}
        for k, v in x.items():
            if type(k) is not str:
                raise TypeError(f"{what}: map keys must be str, got {type(k).__name__}")
            out[k] = _plain(v, what, depth + 1)
        return out
    if t is list or t is tuple:
        return [_plain(v, what, depth + 1) for v in x]
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.integer):
        return _plain(int(x), what)
    if isinstance(x, np.floating):
        return float(x)
    if t is bytearray or t is memoryview:
        return bytes(x)
    raise TypeError(f"{what}: cannot carry a {t.__name__} (use lists, maps, str, numbers)")


def _opt_rate(x: Any) -> float | None:
    if x is None:
        return None
    r = _float(x, "rate")
    if not (math.isfinite(r) and r > 0):
        raise ValueError(f"rate must be a positive finite number of Hz, got {r}")
    return r


def _arrays_equal(a: Any, b: Any) -> bool:
    if a is None or b is None:
        return a is b
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


class _Message:
    """Shared behaviour: equality that compares numpy fields bit for bit."""

    kind: ClassVar[str]
    _ARRAYS: ClassVar[frozenset[str]] = frozenset()

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in fields(self):  # type: ignore[arg-type]
            a, b = getattr(self, f.name), getattr(other, f.name)
            if f.name in self._ARRAYS:
                if not _arrays_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


def _set(obj: object, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


# --------------------------------------------------------------------------- messages


@dataclass(frozen=True, eq=False, kw_only=True)
class Markers(_Message):
    """One capture frame of labelled markers (``k: "markers"``).

    ``xyz`` is float32 ``(n, 3)`` metres, NaN where a marker was not seen; ``res`` an
    optional float32 ``(n,)`` residual (negative = not seen). ``ids`` must be unique: two
    positions for one label cannot be told apart downstream. ``t_src``/``t_pub`` are ns.
    """

    kind: ClassVar[str] = "markers"
    _ARRAYS: ClassVar[frozenset[str]] = frozenset({"xyz", "res"})

    stage: str = DEFAULT_STAGE
    seq: int = 0
    frame: int
    t_src: int
    t_pub: int = 0
    ids: tuple[str, ...]
    xyz: NDArray[np.float32]
    res: NDArray[np.float32] | None = None
    rate: float | None = None
    tc: str | None = None

    def __post_init__(self) -> None:
        _stage(self.stage)
        _set(self, "seq", _i64(self.seq, "seq"))
        _set(self, "frame", _i64(self.frame, "frame"))
        _set(self, "t_src", _i64(self.t_src, "t_src"))
        _set(self, "t_pub", _i64(self.t_pub, "t_pub"))
        ids = self.ids
        if type(ids) is not tuple:
            if isinstance(ids, str | bytes):
                raise TypeError("ids must be a sequence of str, not one string")
            ids = tuple(ids)
            _set(self, "ids", ids)
        try:
            "".join(ids)  # a C-speed check that every id is a str
        except TypeError:
            raise TypeError("every marker id must be a str") from None
        n = len(ids)
        if len(set(ids)) != n:
            raise ValueError("marker ids must be unique within a frame")
        _set(self, "xyz", _f32(self.xyz, 3, n, "xyz"))
        if self.res is not None:
            _set(self, "res", _f32(self.res, None, n, "res"))
        _set(self, "rate", _opt_rate(self.rate))
        if self.tc is not None:
            _str(self.tc, "tc")

    @property
    def n(self) -> int:
        return len(self.ids)


@dataclass(frozen=True, eq=False, kw_only=True)
class Pose(_Message):
    """One solved frame (``k: "pose"``); bodies and joints in skeleton order.

    ``pos`` ``(n, 3)``, ``rot`` and ``wrot`` ``(n, 4)`` quaternions ``x y z w`` (local to the
    parent relative to rest, and world), ``joints`` ``(m, 3)``, ``err`` ``(n,)`` (NaN where a
    body saw no marker); all float32. Body names are not on the wire: they come with the
    ``skeleton`` message whose ``id``/``skeleton_version`` match ``skel``/``sver``.
    """

    kind: ClassVar[str] = "pose"
    _ARRAYS: ClassVar[frozenset[str]] = frozenset({"pos", "rot", "wrot", "joints", "err"})

    stage: str = DEFAULT_STAGE
    seq: int = 0
    frame: int
    t_src: int
    t_pub: int = 0
    skel: str
    sver: int
    pos: NDArray[np.float32]
    rot: NDArray[np.float32]
    wrot: NDArray[np.float32]
    joints: NDArray[np.float32]
    err: NDArray[np.float32]
    lat_ns: int = 0
    rate: float | None = None
    tc: str | None = None

    def __post_init__(self) -> None:
        _stage(self.stage)
        _set(self, "seq", _i64(self.seq, "seq"))
        _set(self, "frame", _i64(self.frame, "frame"))
        _set(self, "t_src", _i64(self.t_src, "t_src"))
        _set(self, "t_pub", _i64(self.t_pub, "t_pub"))
        _str(self.skel, "skel")
        _set(self, "sver", _i64(self.sver, "sver"))
        _set(self, "lat_ns", _i64(self.lat_ns, "lat_ns"))
        pos = _f32(self.pos, 3, None, "pos")
        n = pos.shape[0]
        _set(self, "pos", pos)
        _set(self, "rot", _f32(self.rot, 4, n, "rot"))
        _set(self, "wrot", _f32(self.wrot, 4, n, "wrot"))
        _set(self, "joints", _f32(self.joints, 3, None, "joints"))
        _set(self, "err", _f32(self.err, None, n, "err"))
        _set(self, "rate", _opt_rate(self.rate))
        if self.tc is not None:
            _str(self.tc, "tc")

    @property
    def n(self) -> int:
        return int(self.pos.shape[0])


# Keys a skeleton document must not use because the envelope owns them.
_SKELETON_ENVELOPE = frozenset({"v", "k", "stage", "seq", "t_pub"})


@dataclass(frozen=True, eq=False, kw_only=True)
class SkeletonMessage(_Message):
    """The skeleton document (``k: "skeleton"``).

    On the wire the document's keys sit at the top level of the map next to the envelope,
    so ``solver.skeleton.Skeleton.from_dict(payload)`` reads a decoded payload directly.
    ``doc`` is ``Skeleton.to_dict()`` (kept as a plain dict: this module must not import the
    solver); it may not use the envelope keys ``v k stage seq t_pub``. Treat it as read-only.
    """

    kind: ClassVar[str] = "skeleton"

    stage: str = DEFAULT_STAGE
    seq: int = 0
    t_pub: int = 0
    doc: Mapping[str, Any]

    def __post_init__(self) -> None:
        _stage(self.stage)
        _set(self, "seq", _i64(self.seq, "seq"))
        _set(self, "t_pub", _i64(self.t_pub, "t_pub"))
        if not isinstance(self.doc, Mapping):
            raise TypeError(f"skeleton doc must be a map, got {type(self.doc).__name__}")
        clash = _SKELETON_ENVELOPE.intersection(self.doc)
        if clash:
            raise ValueError(f"skeleton doc uses envelope keys {sorted(clash)}")
        _set(self, "doc", _plain(self.doc, "skeleton doc"))

    @property
    def skel(self) -> str | None:
        """The skeleton id (matches ``Pose.skel``), if the document has one."""
        v = self.doc.get("id")
        return v if isinstance(v, str) else None

    @property
    def sver(self) -> int | None:
        """The skeleton version (matches ``Pose.sver``), if the document has one."""
        v = self.doc.get("skeleton_version")
        return v if type(v) is int else None


_STATUS_KEYS = frozenset(
    {"v", "k", "stage", "seq", "t_pub", "state", "progress", "missing", "rates", "counters"}
)


@dataclass(frozen=True, eq=False, kw_only=True)
class Status(_Message):
    """Service status (``k: "status"``).

    ``state`` (``waiting``, ``calibrating``, ``tracking``, ...), ``progress`` 0..1 of the
    calibration, ``missing`` joint -> coverage 0..1 (how well its motion has been covered so
    far), ``rates`` name -> Hz (e.g. ``in``, ``out``), ``counters`` name -> count (e.g.
    ``received``, ``dropped``, ``malformed``). ``extra`` holds any other top-level keys, so a
    publisher can add fields without a protocol change. Indexing (``status["state"]``,
    ``status.get("foo")``) reads documented keys and extras alike.
    """

    kind: ClassVar[str] = "status"

    stage: str = DEFAULT_STAGE
    seq: int = 0
    t_pub: int = 0
    state: str
    progress: float = 0.0
    missing: Mapping[str, float] = field(default_factory=dict)
    rates: Mapping[str, float] = field(default_factory=dict)
    counters: Mapping[str, int] = field(default_factory=dict)
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _stage(self.stage)
        _set(self, "seq", _i64(self.seq, "seq"))
        _set(self, "t_pub", _i64(self.t_pub, "t_pub"))
        _str(self.state, "state")
        p = _float(self.progress, "progress")
        if not 0.0 <= p <= 1.0:  # also refuses NaN
            raise ValueError(f"progress must be within 0..1, got {p}")
        _set(self, "progress", p)
        _set(self, "missing", _num_map(self.missing, "missing", _float))
        _set(self, "rates", _num_map(self.rates, "rates", _float))
        _set(self, "counters", _num_map(self.counters, "counters", _i64))
        if not isinstance(self.extra, Mapping):
            raise TypeError("status extra must be a map")
        clash = _STATUS_KEYS.intersection(self.extra)
        if clash:
            raise ValueError(f"status extra uses reserved keys {sorted(clash)}")
        _set(self, "extra", _plain(self.extra, "status extra"))

    def to_dict(self) -> dict[str, Any]:
        """Documented keys and extras as one flat dict (the payload minus the envelope)."""
        d: dict[str, Any] = {
            "state": self.state,
            "progress": self.progress,
            "missing": dict(self.missing),
            "rates": dict(self.rates),
            "counters": dict(self.counters),
        }
        d.update(self.extra)
        return d

    def __getitem__(self, key: str) -> Any:
        return self.to_dict()[key]

    def get(self, key: str, default: Any = None) -> Any:
        return self.to_dict().get(key, default)


def _num_map(m: Any, what: str, conv: Any) -> dict[str, Any]:
    if not isinstance(m, Mapping):
        raise TypeError(f"{what} must be a map, got {type(m).__name__}")
    out = {}
    for k, v in m.items():
        if type(k) is not str:
            raise TypeError(f"{what} keys must be str")
        out[k] = conv(v, f"{what}[{k!r}]")
    return out


@dataclass(frozen=True, eq=False, kw_only=True)
class Event(_Message):
    """Something happened (``k: "event"``): ``event`` names it, ``data`` details it.

    PROTOCOL.md lists the kind without a body; bonestream's body is ``event`` (str, e.g.
    ``"calibrated"``, ``"skeleton_changed"``, ``"warning"``), ``message`` (str for a person,
    may be empty) and ``data`` (map). ``message``/``data`` may be absent on the wire.
    """

    kind: ClassVar[str] = "event"

    stage: str = DEFAULT_STAGE
    seq: int = 0
    t_pub: int = 0
    event: str
    message: str = ""
    data: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _stage(self.stage)
        _set(self, "seq", _i64(self.seq, "seq"))
        _set(self, "t_pub", _i64(self.t_pub, "t_pub"))
        _str(self.event, "event")
        _str(self.message, "message")
        if not isinstance(self.data, Mapping):
            raise TypeError("event data must be a map")
        _set(self, "data", _plain(self.data, "event data"))


@dataclass(frozen=True, eq=False, kw_only=True)
class Command(_Message):
    """A request to the service (``k: "command"``): ``cmd``, ``args`` (map), ``id``.

    ``id`` is chosen by the sender and echoed in the :class:`Reply`.
    """

    kind: ClassVar[str] = "command"

    stage: str = DEFAULT_STAGE
    seq: int = 0
    t_pub: int = 0
    cmd: str
    args: Mapping[str, Any] = field(default_factory=dict)
    id: str

    def __post_init__(self) -> None:
        _stage(self.stage)
        _set(self, "seq", _i64(self.seq, "seq"))
        _set(self, "t_pub", _i64(self.t_pub, "t_pub"))
        _str(self.cmd, "cmd")
        _str(self.id, "id")
        if not isinstance(self.args, Mapping):
            raise TypeError(f"command args must be a map, got {type(self.args).__name__}")
        _set(self, "args", _plain(self.args, "command args"))


@dataclass(frozen=True, eq=False, kw_only=True)
class Reply(_Message):
    """The answer to a :class:`Command` (``k: "reply"``), same ``id``.

    ``ok=True`` carries ``result`` (any plain value, ``None`` allowed) and no ``error``;
    ``ok=False`` carries ``error``, a message a person can act on, and no ``result``.
    """

    kind: ClassVar[str] = "reply"

    stage: str = DEFAULT_STAGE
    seq: int = 0
    t_pub: int = 0
    id: str
    ok: bool
    result: Any = None
    error: str | None = None

    def __post_init__(self) -> None:
        _stage(self.stage)
        _set(self, "seq", _i64(self.seq, "seq"))
        _set(self, "t_pub", _i64(self.t_pub, "t_pub"))
        _str(self.id, "id")
        if type(self.ok) is not bool:
            raise TypeError(f"ok must be a bool, got {type(self.ok).__name__}")
        if self.ok:
            if self.error is not None:
                raise ValueError("a successful reply has no error")
            _set(self, "result", _plain(self.result, "reply result"))
        else:
            _str(self.error, "error")
            if self.result is not None:
                raise ValueError("a failed reply has no result")


Message: TypeAlias = Markers | Pose | SkeletonMessage | Status | Event | Command | Reply


# --------------------------------------------------------------------------- encoding


def _envelope(msg: Any, kind: str, seq: int, t_pub: int) -> dict[str, Any]:
    return {"v": PROTOCOL_VERSION, "k": kind, "stage": msg.stage, "seq": seq, "t_pub": t_pub}


def _enc_markers(m: Markers, seq: int, t_pub: int) -> dict[str, Any]:
    d = {
        "v": PROTOCOL_VERSION,
        "k": "markers",
        "stage": m.stage,
        "seq": seq,
        "frame": m.frame,
        "t_src": m.t_src,
        "t_pub": t_pub,
        "n": len(m.ids),
        "ids": m.ids,
        "xyz": m.xyz.tobytes(),
    }
    if m.res is not None:
        d["res"] = m.res.tobytes()
    if m.rate is not None:
        d["rate"] = m.rate
    if m.tc is not None:
        d["tc"] = m.tc
    return d


def _enc_pose(p: Pose, seq: int, t_pub: int) -> dict[str, Any]:
    d = {
        "v": PROTOCOL_VERSION,
        "k": "pose",
        "stage": p.stage,
        "seq": seq,
        "frame": p.frame,
        "t_src": p.t_src,
        "t_pub": t_pub,
        "skel": p.skel,
        "sver": p.sver,
        "n": p.pos.shape[0],
        "pos": p.pos.tobytes(),
        "rot": p.rot.tobytes(),
        "wrot": p.wrot.tobytes(),
        "joints": p.joints.tobytes(),
        "m": p.joints.shape[0],  # optional (ours): the joints' count, PROTOCOL.md's m
        "err": p.err.tobytes(),
        "lat_ns": p.lat_ns,
    }
    if p.rate is not None:
        d["rate"] = p.rate
    if p.tc is not None:
        d["tc"] = p.tc
    return d


def _enc_skeleton(s: SkeletonMessage, seq: int, t_pub: int) -> dict[str, Any]:
    d = _envelope(s, "skeleton", seq, t_pub)
    d.update(s.doc)
    return d


def _enc_status(s: Status, seq: int, t_pub: int) -> dict[str, Any]:
    d = _envelope(s, "status", seq, t_pub)
    d.update(
        state=s.state,
        progress=s.progress,
        missing=s.missing,
        rates=s.rates,
        counters=s.counters,
    )
    d.update(s.extra)
    return d


def _enc_event(e: Event, seq: int, t_pub: int) -> dict[str, Any]:
    d = _envelope(e, "event", seq, t_pub)
    d.update(event=e.event, message=e.message, data=e.data)
    return d


def _enc_command(c: Command, seq: int, t_pub: int) -> dict[str, Any]:
    d = _envelope(c, "command", seq, t_pub)
    d.update(cmd=c.cmd, args=c.args, id=c.id)
    return d


def _enc_reply(r: Reply, seq: int, t_pub: int) -> dict[str, Any]:
    d = _envelope(r, "reply", seq, t_pub)
    d.update(id=r.id, ok=r.ok)
    if r.ok:
        d["result"] = r.result
    else:
        d["error"] = r.error
    return d


_ENCODERS: dict[type, Any] = {
    Markers: _enc_markers,
    Pose: _enc_pose,
    SkeletonMessage: _enc_skeleton,
    Status: _enc_status,
    Event: _enc_event,
    Command: _enc_command,
    Reply: _enc_reply,
}


def encode(msg: Message, *, seq: int | None = None, t_pub: int | None = None) -> bytes:
    """The msgpack payload of ``msg``.

    ``seq``/``t_pub`` override the message's own values without building a new frozen
    object, so a sender can stamp ``t_pub`` the moment before it writes to the socket.

    Raises ``TypeError`` for an object that is not a message, ``ValueError`` for an
    override outside int64.
    """
    enc = _ENCODERS.get(type(msg))
    if enc is None:
        raise TypeError(f"not a bonestream message: {type(msg).__name__}")
    s = msg.seq if seq is None else _i64(seq, "seq")
    t = msg.t_pub if t_pub is None else _i64(t_pub, "t_pub")
    return msgpack.packb(enc(msg, s, t), use_bin_type=True)


# --------------------------------------------------------------------------- decoding


def _no_ext(code: int, data: bytes) -> Any:
    raise ProtocolError(f"msgpack ext type {code} is not part of the protocol")


def _unpack(data: Any) -> dict[str, Any]:
    if type(data) is not bytes:
        try:  # anything with the buffer protocol (bytearray, memoryview, zmq.Frame)
            data = memoryview(data)
        except TypeError:
            raise ProtocolError(f"payload must be bytes, got {type(data).__name__}") from None
    try:
        # timestamp=3 would still build Timestamp objects for ext -1; ext_hook only sees
        # the other ext codes, so ext -1 is caught by the type checks further down.
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_no_ext)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types for bad bytes
        why = str(exc) or "the bytes do not decode"  # msgpack's FormatError says nothing
        raise ProtocolError(f"not a msgpack message: {type(exc).__name__}: {why}") from exc
    if type(obj) is not dict:
        raise ProtocolError(f"payload must be a msgpack map, got {type(obj).__name__}")
    v = obj.get("v")
    if type(v) is not int or v != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version must be {PROTOCOL_VERSION}, got {v!r}")
    return obj


def _bin(d: dict[str, Any], key: str, nbytes: int | None) -> bytes:
    b = d[key]
    if type(b) is not bytes:
        raise ProtocolError(f"{key!r} must be msgpack bin, got {type(b).__name__}")
    if nbytes is not None and len(b) != nbytes:
        raise ProtocolError(f"{key!r} must hold {nbytes} bytes, got {len(b)}")
    return b


def _count(d: dict[str, Any]) -> int:
    n = d["n"]
    if type(n) is not int or n < 0:
        raise ProtocolError(f"'n' must be a non-negative int, got {n!r}")
    return n


def _fast(cls: type, values: dict[str, Any]) -> Any:
    """Build a frozen message without ``__init__``: the decoder has validated everything.

    Skipping ``__post_init__`` is what brings a 50-marker decode down to a few
    microseconds; the decoders below therefore check exactly what the constructor checks.
    """
    obj: Any = object.__new__(cls)
    obj.__dict__.update(values)
    return obj


# Stage names seen on the wire and found valid: one regex per frame is measurable.
_STAGES_OK: set[str] = set()
# The last validated marker-id list and its tuple. Consecutive frames of a source nearly
# always carry the same ids; comparing lists is cheaper than re-validating them (str check
# + uniqueness), and all those frames then share one tuple. Replaced atomically.
_IDS_CACHE: tuple[list[str], tuple[str, ...]] = ([], ())


def _wire_stage(s: Any) -> str:
    if s is None:  # left out (PROTOCOL.md: default "default")
        return DEFAULT_STAGE
    if type(s) is str and s in _STAGES_OK:
        return s
    _stage(s)
    if len(_STAGES_OK) < 256:
        _STAGES_OK.add(s)
    return s


def _wire_ids(ids: Any, n: int) -> tuple[str, ...]:
    global _IDS_CACHE
    cache = _IDS_CACHE
    if type(ids) is not list or len(ids) != n:
        raise ProtocolError(f"'ids' must be a list of {n} str")
    if ids == cache[0]:
        return cache[1]
    try:
        "".join(ids)
    except TypeError:
        raise ProtocolError("every marker id must be a str") from None
    if len(set(ids)) != n:
        raise ProtocolError("marker ids must be unique within a frame")
    tup = tuple(ids)
    _IDS_CACHE = (ids, tup)
    return tup


def _wire_frame_ints(d: dict[str, Any]) -> tuple[int, int, int, int]:
    # ``seq`` and ``t_pub`` describe the sending, not the frame: a sender that leaves
    # them out loses nothing a reader needs, so they default to 0 (``frame`` and
    # ``t_src`` are the frame's identity and stay required).
    seq, frame, t_src, t_pub = d.get("seq", 0), d["frame"], d["t_src"], d.get("t_pub", 0)
    if not (
        type(seq) is int
        and type(frame) is int
        and type(t_src) is int
        and type(t_pub) is int
        and seq <= _I64_MAX  # msgpack cannot produce ints below int64's minimum
        and frame <= _I64_MAX
        and t_src <= _I64_MAX
        and t_pub <= _I64_MAX
    ):
        for key in ("seq", "frame", "t_src", "t_pub"):
            _i64(d[key], key)  # raises the precise error
    return seq, frame, t_src, t_pub


def _wire_rate_tc(d: dict[str, Any]) -> tuple[float | None, str | None]:
    rate = d.get("rate")
    tc = d.get("tc")
    if rate is not None:
        # optional: a sender writing 0 (or NaN) for "unknown" must not lose its frames
        try:
            rate = _opt_rate(rate)
        except (TypeError, ValueError):
            rate = None
    if tc is not None and type(tc) is not str:
        raise ProtocolError(f"'tc' must be a str, got {type(tc).__name__}")
    return rate, tc


def _dec_markers(d: dict[str, Any]) -> Markers:
    n = _count(d)
    ids = _wire_ids(d["ids"], n)
    xyz = _bin(d, "xyz", 12 * n)
    res = d.get("res")
    seq, frame, t_src, t_pub = _wire_frame_ints(d)
    rate, tc = _wire_rate_tc(d)
    return _fast(
        Markers,
        {
            "stage": _wire_stage(d.get("stage")),
            "seq": seq,
            "frame": frame,
            "t_src": t_src,
            "t_pub": t_pub,
            "ids": ids,
            "xyz": np.frombuffer(xyz, _F32).reshape(n, 3),
            "res": None if res is None else np.frombuffer(_bin(d, "res", 4 * n), _F32),
            "rate": rate,
            "tc": tc,
        },
    )


def _dec_pose(d: dict[str, Any]) -> Pose:
    n = _count(d)
    joints = _bin(d, "joints", None)
    if len(joints) % 12:
        raise ProtocolError(f"'joints' must hold a multiple of 12 bytes, got {len(joints)}")
    m = d.get("m")
    if m is not None and (type(m) is not int or 12 * m != len(joints)):
        raise ProtocolError(f"'m' ({m!r}) does not match the {len(joints) // 12} joints sent")
    seq, frame, t_src, t_pub = _wire_frame_ints(d)
    rate, tc = _wire_rate_tc(d)
    skel = d["skel"]
    if type(skel) is not str:
        raise ProtocolError(f"'skel' must be a str, got {type(skel).__name__}")
    return _fast(
        Pose,
        {
            "stage": _wire_stage(d.get("stage")),
            "seq": seq,
            "frame": frame,
            "t_src": t_src,
            "t_pub": t_pub,
            "skel": skel,
            "sver": _i64(d["sver"], "sver"),
            "pos": np.frombuffer(_bin(d, "pos", 12 * n), _F32).reshape(n, 3),
            "rot": np.frombuffer(_bin(d, "rot", 16 * n), _F32).reshape(n, 4),
            "wrot": np.frombuffer(_bin(d, "wrot", 16 * n), _F32).reshape(n, 4),
            "joints": np.frombuffer(joints, _F32).reshape(-1, 3),
            "err": np.frombuffer(_bin(d, "err", 4 * n), _F32),
            "lat_ns": _i64(d["lat_ns"], "lat_ns"),
            "rate": rate,
            "tc": tc,
        },
    )


def _dec_skeleton(d: dict[str, Any]) -> SkeletonMessage:
    doc = {k: v for k, v in d.items() if k not in _SKELETON_ENVELOPE}
    return SkeletonMessage(stage=d["stage"], seq=d["seq"], t_pub=d["t_pub"], doc=doc)


def _dec_status(d: dict[str, Any]) -> Status:
    """PROTOCOL.md names ``state`` and ``progress``; what is still missing, the rates and
    the counters it describes without naming keys, so another service's status without
    our ``missing``/``rates``/``counters`` is read with them empty (the recorder had
    dropped such statuses as malformed: an outside audit)."""
    extra = {k: v for k, v in d.items() if k not in _STATUS_KEYS}
    return Status(
        stage=d["stage"],
        seq=d["seq"],
        t_pub=d["t_pub"],
        state=d["state"],
        progress=d["progress"],
        missing=d.get("missing", {}),
        rates=d.get("rates", {}),
        counters=d.get("counters", {}),
        extra=extra,
    )


def _dec_event(d: dict[str, Any]) -> Event:
    message = d.get("message")
    data = d.get("data")
    return Event(
        stage=d["stage"],
        seq=d["seq"],
        t_pub=d["t_pub"],
        event=d["event"],
        message="" if message is None else message,
        data={} if data is None else data,
    )


def _dec_command(d: dict[str, Any]) -> Command:
    # lenient where nothing is lost: no stage = "default", no args = {}, no seq/t_pub = 0
    args = d.get("args")
    return Command(
        stage=_wire_stage(d.get("stage")),
        seq=d.get("seq", 0),
        t_pub=d.get("t_pub", 0),
        cmd=d["cmd"],
        args={} if args is None else args,
        id=d["id"],
    )


def _dec_reply(d: dict[str, Any]) -> Reply:
    ok = d["ok"]
    if type(ok) is not bool:
        raise ProtocolError(f"'ok' must be a bool, got {type(ok).__name__}")
    if ok:
        if "error" in d:
            raise ProtocolError("a reply with ok=true must not carry 'error'")
        result = d.get("result")  # absent and nil both mean "no result"
        error = None
    else:
        if "result" in d:
            raise ProtocolError("a reply with ok=false must not carry 'result'")
        result = None
        error = d["error"]
    return Reply(
        stage=d["stage"], seq=d["seq"], t_pub=d["t_pub"], id=d["id"], ok=ok, result=result,
        error=error,
    )  # fmt: skip


_DECODERS: dict[str, Any] = {
    "markers": _dec_markers,
    "pose": _dec_pose,
    "skeleton": _dec_skeleton,
    "status": _dec_status,
    "event": _dec_event,
    "command": _dec_command,
    "reply": _dec_reply,
}


def _run(kind: str, d: dict[str, Any]) -> Any:
    try:
        return _DECODERS[kind](d)
    except ProtocolError:
        raise
    except KeyError as exc:
        raise ProtocolError(f"{kind} message is missing key {exc.args[0]!r}") from None
    except (TypeError, ValueError, OverflowError, RecursionError) as exc:
        raise ProtocolError(f"bad {kind} message: {exc}") from exc


def peek_kind(data: bytes | bytearray | memoryview) -> str:
    """The ``k`` of a payload (after checking it is a v1 map), without building a message."""
    k = _unpack(data).get("k")
    if type(k) is not str or k not in _DECODERS:
        raise ProtocolError(f"unknown message kind {k!r}")
    return k


def decode(data: bytes | bytearray | memoryview) -> Message:
    """Any v1 message, by its ``k``. Raises :class:`ProtocolError` on anything malformed."""
    d = _unpack(data)
    k = d.get("k")
    if type(k) is not str or k not in _DECODERS:
        raise ProtocolError(f"unknown message kind {k!r}; expected one of {', '.join(KINDS)}")
    return _run(k, d)


def _decode_kind(data: bytes | bytearray | memoryview, kind: str) -> Any:
    d = _unpack(data)
    k = d.get("k")
    if k != kind:
        raise ProtocolError(f"expected a {kind!r} message, got k={k!r}")
    return _run(kind, d)


def decode_markers(data: bytes | bytearray | memoryview) -> Markers:
    """A ``markers`` message; arrays are read-only views on ``data``."""
    return _decode_kind(data, "markers")


def decode_pose(data: bytes | bytearray | memoryview) -> Pose:
    """A ``pose`` message; arrays are read-only views on ``data``."""
    return _decode_kind(data, "pose")


def decode_skeleton(data: bytes | bytearray | memoryview) -> SkeletonMessage:
    """A ``skeleton`` message."""
    return _decode_kind(data, "skeleton")


def decode_status(data: bytes | bytearray | memoryview) -> Status:
    """A ``status`` message."""
    return _decode_kind(data, "status")


def decode_event(data: bytes | bytearray | memoryview) -> Event:
    """An ``event`` message."""
    return _decode_kind(data, "event")


def decode_command(data: bytes | bytearray | memoryview) -> Command:
    """A ``command`` message."""
    return _decode_kind(data, "command")


def decode_reply(data: bytes | bytearray | memoryview) -> Reply:
    """A ``reply`` message."""
    return _decode_kind(data, "reply")


# --------------------------------------------------------------------------- topics


def topic(stage: str, kind: str) -> str:
    """``mocap/v1/{stage}/{kind}``; raises ``ValueError`` for a bad stage or kind."""
    return f"{TOPIC_ROOT}/{_stage(stage)}/{_kind(kind)}"


def topic_bytes(stage: str, kind: str) -> bytes:
    """:func:`topic` as UTF-8, the first frame of a ZeroMQ multipart message."""
    return topic(stage, kind).encode()


def topic_prefix(stage: str | None = None) -> str:
    """A subscription prefix: every stage (``mocap/v1/``) or one stage (with its slash,
    so ``stage="a"`` does not also match stage ``ab``)."""
    if stage is None:
        return f"{TOPIC_ROOT}/"
    return f"{TOPIC_ROOT}/{_stage(stage)}/"


def parse_topic(t: str | bytes) -> tuple[str, str]:
    """``(stage, kind)`` of a topic; raises :class:`ProtocolError` if it is not one of ours."""
    if isinstance(t, bytes | bytearray | memoryview):
        try:
            t = bytes(t).decode()
        except UnicodeDecodeError:
            raise ProtocolError("topic is not UTF-8") from None
    parts = t.split("/")
    if len(parts) != 4 or f"{parts[0]}/{parts[1]}" != TOPIC_ROOT:
        raise ProtocolError(f"not a {TOPIC_ROOT}/{{stage}}/{{kind}} topic: {t!r}")
    try:
        return _stage(parts[2]), _kind(parts[3])
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"bad topic {t!r}: {exc}") from None


class Sequencer:
    """Per-kind ``seq`` counters for one publisher (PROTOCOL.md: +1 per message and kind).

    Not thread-safe on purpose: one publisher is one task; share nothing.
    """

    def __init__(self) -> None:
        self._next: dict[str, int] = {}

    def next(self, kind: str) -> int:
        s = self._next.get(kind, 0)
        self._next[kind] = s + 1
        return s
