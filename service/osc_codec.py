"""OSC encoding and decoding of the PROTOCOL.md OSC messages (sans-IO).

In (capture -> bonestream)
    ``/bonestream/markers`` with ``frame (i), t_src seconds (d)``, then per marker
    ``id (s), x (f), y (f), z (f)`` in metres (NaN = not seen). A datagram may be one such
    message or a bundle (nested bundles too) of them. :func:`decode_markers_packet` turns a
    datagram into :class:`service.protocol.Markers` messages, so everything after the socket
    sees the same dataclass whichever transport the frame came by.
Out (bonestream -> consumers)
    per body ``/bonestream/body/{name}`` with ``x y z qx qy qz qw`` (world position and
    world rotation), then ``/bonestream/frame`` with ``frame (i)`` as the last message of
    the frame, so a consumer can apply the bodies when the frame message arrives.
    :func:`encode_pose_packets` packs them into bundles smaller than ``max_bytes`` (1400 by
    default: under a typical 1500-byte MTU, so no IP fragmentation, where a lost fragment
    would lose the whole datagram).

Bundle timetags are written as "immediately" and ignored when reading. That is deliberate:
python-osc's default ``Dispatcher(strict_timing=True)`` sleeps until a bundle's timetag on
the event loop (see DESIGN.md); we never use a Dispatcher and parse bundles ourselves with
python-osc's ``OscBundle``/``OscMessage`` parsers.

Everything malformed raises :class:`service.protocol.ProtocolError`, the one decode error
of the project. Messages with addresses other than ``/bonestream/markers`` are skipped by
:func:`decode_markers_packet` (a capture tool may multiplex other messages on the port);
:func:`parse_packet` returns them all.

OSC carries ``frame`` as int32 and positions as float32. A markers frame outside int32 is
refused by its encoder (the service would take a wrapped number for a restarted source);
a pose's ``/bonestream/frame`` carries the number's low 32 bits as int32
(:func:`wrap_int32`), so poses keep going out once a source's numbering passes 2**31-1
(a counter of milliseconds does within 25 days): refusing them had stopped every body
message with it. ``t_src`` travels as float64 seconds: exact to the
nanosecond for source clocks below about 100 days; above that (epoch nanoseconds) it is
rounded to a few hundred nanoseconds.
"""

from __future__ import annotations

import functools
import math
import re
import struct
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message import OscMessage
from pythonosc.osc_message_builder import OscMessageBuilder
from pythonosc.parsing import osc_types

from service.protocol import DEFAULT_STAGE, Markers, Pose, ProtocolError

__all__ = [
    "BODY_PREFIX",
    "FRAME_ADDRESS",
    "MARKERS_ADDRESS",
    "MAX_BUNDLE_BYTES",
    "body_address",
    "decode_markers_packet",
    "decode_markers_packet_with_skipped",
    "decode_pose_packets",
    "encode_markers_message",
    "encode_markers_message_reference",
    "encode_pose_packets",
    "encode_pose_packets_reference",
    "markers_from_osc_args",
    "pack_bundles",
    "parse_packet",
]

MARKERS_ADDRESS = "/bonestream/markers"
BODY_PREFIX = "/bonestream/body/"
FRAME_ADDRESS = "/bonestream/frame"
MAX_BUNDLE_BYTES = 1400

_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
_BUNDLE_HEADER = 16  # "#bundle\0" + 8-byte timetag
# Characters OSC 1.0 reserves in address patterns (plus whitespace, which breaks tools).
_ADDRESS_RESERVED = re.compile(r"[\s#*,/?\[\]{}!\x00]")


# --------------------------------------------------------------------------- parsing


def parse_packet(dgram: bytes) -> list[tuple[str, list[Any]]]:
    """Every message of a datagram, bundles flattened in order, as ``(address, args)``.

    Raises :class:`ProtocolError` for anything python-osc cannot parse (it raises several
    unrelated exception types, and logs rather than raises for some oddities).
    """
    if not isinstance(dgram, bytes | bytearray | memoryview):
        raise ProtocolError(f"OSC datagram must be bytes, got {type(dgram).__name__}")
    dgram = bytes(dgram)
    if len(dgram) % 4:
        # OSC 1.0: every packet's size is a multiple of 4. python-osc would silently ignore
        # the trailing bytes; they mean the sender and we disagree on the layout.
        raise ProtocolError(f"OSC packet size must be a multiple of 4, got {len(dgram)} bytes")
    try:
        if OscBundle.dgram_is_bundle(dgram):
            out: list[tuple[str, list[Any]]] = []
            _flatten(OscBundle(dgram), out)
            return out
        if OscMessage.dgram_is_message(dgram):
            msg = OscMessage(dgram)
            return [(msg.address, msg.params)]
    except ProtocolError:
        raise
    except Exception as exc:  # ParseError, UnicodeDecodeError, RecursionError, struct.error
        raise ProtocolError(f"not an OSC packet: {type(exc).__name__}: {exc}") from exc
    raise ProtocolError("not an OSC packet: neither a message ('/...') nor a '#bundle'")


def _flatten(bundle: OscBundle, out: list[tuple[str, list[Any]]]) -> None:
    for content in bundle:
        if isinstance(content, OscBundle):
            _flatten(content, out)
        else:
            out.append((content.address, content.params))


def _num(x: Any, what: str) -> float:
    # bool is an int subclass (OSC 'T'/'F'); refuse it like any other non-number.
    if type(x) is float or type(x) is int:
        return float(x)
    raise ProtocolError(f"{what} must be a number, got {type(x).__name__}")


def markers_from_osc_args(
    args: Sequence[Any], *, stage: str = DEFAULT_STAGE, seq: int = 0, t_pub: int = 0
) -> Markers:
    """A :class:`Markers` message from the arguments of one ``/bonestream/markers`` message.

    ``t_src`` seconds become integer nanoseconds (rounded). ``stage``, ``seq`` and ``t_pub``
    are not on the OSC wire, so the receiver supplies them.
    """
    if len(args) < 2 or (len(args) - 2) % 4:
        raise ProtocolError(
            f"{MARKERS_ADDRESS} needs frame, t_src, then 4 arguments per marker; "
            f"got {len(args)} arguments"
        )
    frame, t = args[0], args[1]
    if type(frame) is not int:
        raise ProtocolError(f"{MARKERS_ADDRESS}: frame must be an int, got {type(frame).__name__}")
    t_s = _num(t, "t_src")
    if not math.isfinite(t_s) or abs(t_s) > 9.2e9:
        raise ProtocolError(f"{MARKERS_ADDRESS}: t_src {t_s} s is not a usable time")
    ids = args[2::4]
    n = len(ids)
    coords = [v for i, v in enumerate(args[2:]) if i % 4]
    for v in coords:
        # Checked one by one: numpy would happily turn "1.5" or True into a float.
        if type(v) is not float and type(v) is not int:
            raise ProtocolError(
                f"{MARKERS_ADDRESS}: marker coordinates must be numbers, got {type(v).__name__}"
            )
    xyz = np.array(coords, np.float32).reshape(n, 3)
    xyz.flags.writeable = False
    try:
        return Markers(
            stage=stage,
            seq=seq,
            frame=frame,
            t_src=round(t_s * 1e9),
            t_pub=t_pub,
            ids=tuple(ids),
            xyz=xyz,
        )
    except (TypeError, ValueError) as exc:  # non-str ids, duplicate ids, int32 overflow...
        raise ProtocolError(f"{MARKERS_ADDRESS}: {exc}") from exc


def decode_markers_packet(
    dgram: bytes, *, stage: str = DEFAULT_STAGE, seq: int = 0, t_pub: int = 0
) -> list[Markers]:
    """The ``markers`` frames in one datagram (a message or a bundle), in order.

    Consecutive frames of one bundle get ``seq, seq + 1, ...``. Other addresses are
    skipped. Raises :class:`ProtocolError` if the datagram or any markers message in it is
    malformed (one bad message spoils the datagram: a half-read bundle is worse than none).
    """
    return decode_markers_packet_with_skipped(dgram, stage=stage, seq=seq, t_pub=t_pub)[0]


def decode_markers_packet_with_skipped(
    dgram: bytes, *, stage: str = DEFAULT_STAGE, seq: int = 0, t_pub: int = 0
) -> tuple[list[Markers], list[str]]:
    """:func:`decode_markers_packet` and the addresses of the messages it skipped, so
    that a sender writing to a wrong address can be told (the live service names them)."""
    out: list[Markers] = []
    skipped: list[str] = []
    for address, args in parse_packet(dgram):
        if address == MARKERS_ADDRESS:
            out.append(markers_from_osc_args(args, stage=stage, seq=seq + len(out), t_pub=t_pub))
        else:
            skipped.append(address)
    return out, skipped


# --------------------------------------------------------------------------- building


def _int32(x: int, what: str) -> int:
    if not _INT32_MIN <= x <= _INT32_MAX:
        raise ValueError(f"{what}={x} does not fit in OSC int32")
    return x


def wrap_int32(x: int) -> int:
    """``x``'s low 32 bits as a signed int32 (two's complement): 2**31 -> -2**31."""
    return (x + 2**31) % 2**32 - 2**31


def encode_markers_message(m: Markers) -> bytes:
    """One ``/bonestream/markers`` datagram for a markers frame (float32 positions).

    The replayer sends one per frame, so this avoids python-osc's per-argument builder
    (0.18 ms for 50 markers): the address and type tags for ``n`` markers and each id's
    padded OSC string are built once with python-osc and cached; per frame only numbers
    are packed. :func:`encode_markers_message_reference` is the builder-only version the
    tests compare with, byte for byte.

    Raises ``ValueError`` for a frame outside int32 or an id containing NUL (OSC strings
    are NUL-terminated: the id would silently come out cut).
    """
    n = len(m.ids)
    parts = [_markers_prefix(n), struct.pack(">id", _int32(m.frame, "frame"), m.t_src / 1e9)]
    raw = m.xyz.astype(">f4").tobytes()
    for k, label in enumerate(m.ids):
        parts.append(_osc_string(label))
        parts.append(raw[12 * k : 12 * k + 12])
    return b"".join(parts)


def encode_markers_message_reference(m: Markers) -> bytes:
    """:func:`encode_markers_message` through python-osc's ``OscMessageBuilder`` only."""
    for label in m.ids:
        _check_id(label)
    b = OscMessageBuilder(address=MARKERS_ADDRESS)
    b.add_arg(_int32(m.frame, "frame"), OscMessageBuilder.ARG_TYPE_INT)
    b.add_arg(m.t_src / 1e9, OscMessageBuilder.ARG_TYPE_DOUBLE)
    f = OscMessageBuilder.ARG_TYPE_FLOAT
    s = OscMessageBuilder.ARG_TYPE_STRING
    for label, (x, y, z) in zip(m.ids, m.xyz.tolist(), strict=True):
        b.add_arg(label, s)
        b.add_arg(x, f)
        b.add_arg(y, f)
        b.add_arg(z, f)
    return bytes(b.build().dgram)


def _check_id(label: str) -> None:
    if "\x00" in label:
        raise ValueError(f"marker id {label!r} contains NUL, which OSC cannot carry")


@functools.lru_cache(maxsize=64)
def _markers_prefix(n: int) -> bytes:
    b = OscMessageBuilder(address=MARKERS_ADDRESS)
    b.add_arg(0, OscMessageBuilder.ARG_TYPE_INT)
    b.add_arg(0.0, OscMessageBuilder.ARG_TYPE_DOUBLE)
    dgram = bytes(b.build().dgram)[:-12]  # address + ",id", without the two values
    tags = ",id" + "sfff" * n
    address = dgram[: dgram.index(b",id")]
    return address + osc_types.write_string(tags)


@functools.lru_cache(maxsize=4096)
def _osc_string(label: str) -> bytes:
    _check_id(label)
    return osc_types.write_string(label)


def body_address(name: str) -> str:
    """``/bonestream/body/{name}``, with OSC-reserved characters replaced by ``_``.

    Replacing rather than refusing keeps the output running for a skeleton with an odd
    body name; the mapping is documented so consumers can predict it.
    """
    return BODY_PREFIX + (_ADDRESS_RESERVED.sub("_", name) or "_")


def encode_pose_packets(
    pose: Pose, body_names: Sequence[str], *, max_bytes: int = MAX_BUNDLE_BYTES
) -> list[bytes]:
    """The OSC output of one pose: bundles each smaller than ``max_bytes``.

    One ``/bonestream/body/{name}`` message per body (``x y z qx qy qz qw``: ``pos`` and
    ``wrot``), then ``/bonestream/frame`` last. Messages are never split across bundles; a
    bundle holds as many whole messages as fit.

    This is the live output path, so it does not run python-osc's builders per frame (they
    re-parse every datagram they build: 0.4 ms for 25 bodies). The address and type-tag
    bytes of each body message are built once by ``OscMessageBuilder`` and cached; per frame
    only the float32 values are packed. :func:`encode_pose_packets_reference` is the
    builder-only version the tests compare this with, byte for byte.
    """
    if len(body_names) != pose.n:
        raise ValueError(f"{len(body_names)} body names for a pose of {pose.n} bodies")
    vals = np.concatenate([pose.pos, pose.wrot], axis=1).astype(">f4")
    msgs = [_body_prefix(name) + row.tobytes() for name, row in zip(body_names, vals, strict=True)]
    msgs.append(_FRAME_PREFIX + struct.pack(">i", wrap_int32(pose.frame)))
    return _bundles_fast(msgs, max_bytes)


def encode_pose_packets_reference(
    pose: Pose, body_names: Sequence[str], *, max_bytes: int = MAX_BUNDLE_BYTES
) -> list[bytes]:
    """:func:`encode_pose_packets` through python-osc's builders only (slow, reference)."""
    if len(body_names) != pose.n:
        raise ValueError(f"{len(body_names)} body names for a pose of {pose.n} bodies")
    f = OscMessageBuilder.ARG_TYPE_FLOAT
    msgs: list[OscMessage] = []
    for name, p, q in zip(body_names, pose.pos.tolist(), pose.wrot.tolist(), strict=True):
        b = OscMessageBuilder(address=body_address(name))
        for v in (*p, *q):
            b.add_arg(v, f)
        msgs.append(b.build())
    fb = OscMessageBuilder(address=FRAME_ADDRESS)
    fb.add_arg(wrap_int32(pose.frame), OscMessageBuilder.ARG_TYPE_INT)
    msgs.append(fb.build())
    return _bundles(msgs, max_bytes)


def _bundles(msgs: Iterable[OscMessage], max_bytes: int) -> list[bytes]:
    out: list[bytes] = []
    builder: OscBundleBuilder | None = None
    size = 0
    for msg in msgs:
        need = 4 + msg.size
        if builder is not None and size + need >= max_bytes:
            out.append(bytes(builder.build().dgram))
            builder = None
        if builder is None:
            builder = OscBundleBuilder(IMMEDIATELY)
            size = _BUNDLE_HEADER
        builder.add_content(msg)
        size += need
    if builder is not None:
        out.append(bytes(builder.build().dgram))
    return out


@functools.lru_cache(maxsize=1024)
def _body_prefix(name: str) -> bytes:
    b = OscMessageBuilder(address=body_address(name))
    for _ in range(7):
        b.add_arg(0.0, OscMessageBuilder.ARG_TYPE_FLOAT)
    return bytes(b.build().dgram[:-28])  # address + ",fffffff", without the 7 floats


def _frame_prefix() -> bytes:
    b = OscMessageBuilder(address=FRAME_ADDRESS)
    b.add_arg(0, OscMessageBuilder.ARG_TYPE_INT)
    return bytes(b.build().dgram[:-4])


_FRAME_PREFIX = _frame_prefix()
_BUNDLE_START = bytes(OscBundleBuilder(IMMEDIATELY).build().dgram)  # "#bundle\0" + timetag


def pack_bundles(msgs: Iterable[bytes], max_bytes: int = MAX_BUNDLE_BYTES) -> list[bytes]:
    """Encoded OSC messages into as few bundles under ``max_bytes`` as keep each whole
    (the VMC output shares the bundling of the pose output)."""
    return _bundles_fast(msgs, max_bytes)


def _bundles_fast(msgs: Iterable[bytes], max_bytes: int) -> list[bytes]:
    out: list[bytes] = []
    parts: list[bytes] = []
    size = 0
    for msg in msgs:
        need = 4 + len(msg)
        if parts and size + need >= max_bytes:
            out.append(b"".join(parts))
            parts = []
        if not parts:
            parts.append(_BUNDLE_START)
            size = len(_BUNDLE_START)
        parts.append(struct.pack(">i", len(msg)))
        parts.append(msg)
        size += need
    if parts:
        out.append(b"".join(parts))
    return out


def decode_pose_packets(
    dgrams: Iterable[bytes],
) -> tuple[int | None, dict[str, tuple[float, ...]]]:
    """Read back :func:`encode_pose_packets` output (for consumers' tests and tools).

    Returns ``(frame, {body address suffix: (x, y, z, qx, qy, qz, qw)})``; ``frame`` is
    ``None`` if no frame message was among the datagrams.
    """
    frame: int | None = None
    bodies: dict[str, tuple[float, ...]] = {}
    for dgram in dgrams:
        for address, args in parse_packet(dgram):
            if address == FRAME_ADDRESS:
                if len(args) != 1 or type(args[0]) is not int:
                    raise ProtocolError(f"{FRAME_ADDRESS} takes one int")
                frame = args[0]
            elif address.startswith(BODY_PREFIX):
                if len(args) != 7:
                    raise ProtocolError(f"{address} takes 7 numbers, got {len(args)}")
                bodies[address[len(BODY_PREFIX) :]] = tuple(_num(a, address) for a in args)
    return frame, bodies
