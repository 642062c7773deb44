"""OSC codec: PROTOCOL.md's markers-in and pose-out messages, bundles, malformed datagrams."""

from __future__ import annotations

import socket
import struct
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pythonosc.osc_bundle_builder import OscBundleBuilder
from pythonosc.osc_message import OscMessage
from pythonosc.osc_message_builder import OscMessageBuilder

from service import osc_codec as O
from service.protocol import Markers, Pose, ProtocolError

pytestmark = pytest.mark.timeout(120)
# No example database: runs stay reproducible from the seed and leave no files behind.
SETTINGS = settings(
    max_examples=150, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow]
)

ids_text = st.text(
    st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)), max_size=12
)


@st.composite
def osc_markers(draw: st.DrawFn) -> Markers:
    n = draw(st.integers(0, 60))
    return Markers(
        frame=draw(st.integers(-(2**31), 2**31 - 1)),
        # Seconds representable so that ns -> s (double) -> ns is exact.
        t_src=draw(st.integers(-(10**15), 10**15)),
        ids=tuple(draw(st.lists(ids_text, min_size=n, max_size=n, unique=True))),
        xyz=draw(hnp.arrays(np.float32, (n, 3), elements=st.floats(width=32))),
    )


def _bits_equal(a: Markers, b: Markers) -> bool:
    """Equal ignoring NaN payload bits: OSC goes through Python floats, which keep NaN but
    may not keep every payload bit on every platform."""
    return (
        a.frame == b.frame
        and a.t_src == b.t_src
        and a.ids == b.ids
        and np.array_equal(a.xyz, b.xyz, equal_nan=True)
        and b.xyz.dtype == np.float32
    )


@SETTINGS
@given(osc_markers())
def test_markers_round_trip(m: Markers) -> None:
    dgram = O.encode_markers_message(m)
    assert dgram == O.encode_markers_message_reference(m)  # fast path == python-osc builder
    (back,) = O.decode_markers_packet(dgram, stage="s1", seq=4, t_pub=9)
    assert _bits_equal(m, back)
    assert (back.stage, back.seq, back.t_pub) == ("s1", 4, 9)
    assert not back.xyz.flags.writeable


def test_markers_wire_layout_matches_protocol_md() -> None:
    m = Markers(frame=12, t_src=1_500_000_000, ids=("a", "b"), xyz=[[1, 2, 3], [np.nan, 0, 0]])
    msg = OscMessage(O.encode_markers_message(m))
    assert msg.address == "/bonestream/markers"
    assert msg.dgram.split(b"\x00")[0] == b"/bonestream/markers"
    assert b",idsfffsfff\x00" in msg.dgram
    p = msg.params
    assert p[:2] == [12, 1.5] and p[2] == "a" and p[3:6] == [1.0, 2.0, 3.0] and p[6] == "b"
    assert np.isnan(p[7])


def test_bundle_of_frames_and_foreign_messages() -> None:
    """A bundle (nested, with a timetag an hour ahead) of two frames plus an unrelated
    message: both frames come out in order at once; the other address is skipped."""
    frames = [Markers(frame=i, t_src=i * 8_333_333, ids=("a",), xyz=[[i, 0, 0]]) for i in range(2)]
    inner = OscBundleBuilder(time.time() + 3600)
    inner.add_content(OscMessage(O.encode_markers_message(frames[1])))
    outer = OscBundleBuilder(time.time() + 3600)
    outer.add_content(OscMessage(O.encode_markers_message(frames[0])))
    other = OscMessageBuilder("/ping")
    other.add_arg(1)
    outer.add_content(other.build())
    outer.add_content(inner.build())
    t0 = time.perf_counter()
    got = O.decode_markers_packet(outer.build().dgram, seq=10)
    assert time.perf_counter() - t0 < 0.1  # no waiting for the timetag
    assert [g.frame for g in got] == [0, 1] and [g.seq for g in got] == [10, 11]
    assert [a for a, _ in O.parse_packet(outer.build().dgram)] == [
        "/bonestream/markers",
        "/ping",
        "/bonestream/markers",
    ]


def _msg(*args: object, types: str | None = None) -> bytes:
    b = OscMessageBuilder("/bonestream/markers")
    for i, a in enumerate(args):
        b.add_arg(a, None if types is None else types[i])
    return bytes(b.build().dgram)


@pytest.mark.parametrize(
    "dgram",
    [
        b"",
        b"garbage",
        b"/bonestream/markers",  # unterminated address
        b"#bundle\x00\x00",
        _msg(),  # no frame/time
        _msg(1),  # no time
        _msg(1.0, 0.0, types="fd"),  # frame not an int
        _msg(1, "t"),  # time not a number
        _msg(1, 0.0, "a", 1.0, 2.0),  # short marker
        _msg(1, 0.0, 5, 1.0, 2.0, 3.0),  # id not a str
        _msg(1, 0.0, "a", "1.0", 2.0, 3.0),  # coordinate a str
        _msg(1, 0.0, "a", True, 2.0, 3.0),  # coordinate a bool
        _msg(1, 0.0, "a", 1.0, 2.0, 3.0, "a", 1.0, 2.0, 3.0),  # duplicate ids
        _msg(1, float("inf")),
        _msg(1, 0.0) + b"\xff",
        b"/bonestream/markers\x00,s\x00\x00\xff\xfe\x00\x00",  # invalid UTF-8
    ],
)
def test_malformed_markers_datagrams_raise_protocol_error(dgram: bytes) -> None:
    with pytest.raises(ProtocolError):
        O.decode_markers_packet(dgram)


@SETTINGS
@given(st.binary(max_size=200))
def test_arbitrary_datagrams_decode_or_raise_protocol_error(data: bytes) -> None:
    for fn in (O.parse_packet, O.decode_markers_packet):
        try:
            fn(data)
        except ProtocolError:
            pass


@SETTINGS
@given(st.binary(max_size=120))
def test_arbitrary_arguments_after_a_valid_header(tail: bytes) -> None:
    for head in (b"/bonestream/markers\x00,idsfff\x00\x00\x00\x00", b"#bundle\x00" + bytes(8)):
        try:
            O.decode_markers_packet(head + tail)
        except ProtocolError:
            pass


def test_nested_bundle_bomb_is_a_protocol_error() -> None:
    dgram = O.encode_markers_message(Markers(frame=0, t_src=0, ids=(), xyz=np.zeros((0, 3))))
    for _ in range(2500):
        dgram = b"#bundle\x00" + bytes(8) + struct.pack(">i", len(dgram)) + dgram
    try:
        O.decode_markers_packet(dgram)
    except ProtocolError:
        pass


def test_encoder_refuses_what_osc_cannot_carry() -> None:
    with pytest.raises(ValueError, match="int32"):
        O.encode_markers_message(Markers(frame=2**31, t_src=0, ids=(), xyz=np.zeros((0, 3))))
    nul = Markers(frame=0, t_src=0, ids=("a\x00b",), xyz=np.zeros((1, 3)))
    for enc in (O.encode_markers_message, O.encode_markers_message_reference):
        with pytest.raises(ValueError, match="NUL"):
            enc(nul)


# ------------------------------------------------------------------ pose out
def _pose(n: int, seed: int = 0, frame: int = 77) -> Pose:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Pose(
        frame=frame,
        t_src=1,
        skel="s",
        sver=1,
        pos=rng.normal(size=(n, 3)),
        rot=q,
        wrot=q[::-1].copy(),
        joints=np.zeros((max(n - 1, 0), 3)),
        err=np.zeros(n),
    )


@pytest.mark.parametrize("n", [0, 1, 16, 25, 80])
def test_pose_bundles_are_split_under_1400_bytes_and_read_back(n: int) -> None:
    pose = _pose(n)
    names = [f"body_{i:02d}" for i in range(n)]
    packets = O.encode_pose_packets(pose, names)
    assert all(len(p) < 1400 for p in packets)  # "split under 1400 bytes"
    assert packets == O.encode_pose_packets_reference(pose, names)  # fast path == builders
    frame, bodies = O.decode_pose_packets(packets)
    assert frame == 77 and list(bodies) == names
    want = np.concatenate([pose.pos, pose.wrot], axis=1)
    np.testing.assert_array_equal(np.array([bodies[k] for k in names]).reshape(n, 7), want)
    # The frame message closes the frame: it is the last message of the last bundle.
    assert O.parse_packet(packets[-1])[-1] == ("/bonestream/frame", [77])
    if n >= 25:
        assert len(packets) > 1


def test_pose_past_int32_frames_still_goes_out_with_the_frame_wrapped() -> None:
    """A source numbering past 2**31-1 (a millisecond counter does within 25 days): the
    encoder had refused the whole pose, and the service sent no body message at all once
    the frame passed int32 (an outside audit: 60 of 120 poses over OSC). The bodies go
    out as before and ``/bonestream/frame`` carries the number's low 32 bits."""
    names = ["a", "b"]
    for frame, sent in ((2**31 - 1, 2**31 - 1), (2**31, -(2**31)), (2**32 + 5, 5), (-1, -1)):
        pose = _pose(2, frame=frame)
        packets = O.encode_pose_packets(pose, names)
        assert packets == O.encode_pose_packets_reference(pose, names)
        got, bodies = O.decode_pose_packets(packets)
        assert got == sent and list(bodies) == names


def test_body_address_sanitises_reserved_characters() -> None:
    assert O.body_address("thigh_l") == "/bonestream/body/thigh_l"
    assert O.body_address("left arm/upper*") == "/bonestream/body/left_arm_upper_"
    assert O.body_address("") == "/bonestream/body/_"


def test_pose_over_real_udp_loopback() -> None:
    """What a consumer meets: datagrams on a real UDP socket, each a whole bundle."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(2.0)
        pose = _pose(25, frame=5)
        names = [f"b{i}" for i in range(25)]
        packets = O.encode_pose_packets(pose, names)
        for p in packets:
            tx.sendto(p, rx.getsockname())
        got = [rx.recv(65536) for _ in packets]
        assert O.decode_pose_packets(got) == O.decode_pose_packets(packets)
    finally:
        rx.close()
        tx.close()
