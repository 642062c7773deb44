"""PROTOCOL.md v1 codecs: round trips, the single decode error, read-only arrays, topics."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from service import protocol as P
from service.protocol import (
    Command,
    Event,
    Markers,
    Pose,
    ProtocolError,
    Reply,
    SkeletonMessage,
    Status,
    decode,
    encode,
)

pytestmark = pytest.mark.timeout(120)

# No example database: runs stay reproducible from the seed and leave no files behind.
SETTINGS = settings(
    max_examples=150, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow]
)

# ------------------------------------------------------------------ strategies
i64 = st.integers(-(2**63), 2**63 - 1)
u63 = st.integers(0, 2**63 - 1)
stage = st.text(
    st.characters(blacklist_characters="/+#\x00", blacklist_categories=("Cs",)),
    min_size=1,
    max_size=12,
)
text = st.text(st.characters(blacklist_categories=("Cs",)), max_size=16)
rate = st.none() | st.floats(1e-3, 1e6)
tc = st.none() | st.from_regex(r"\A\d\d:\d\d:\d\d:\d\d\Z")
f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


def f32_array(shape: tuple[int, ...]) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float32, shape, elements=f32)


# Free-form values: what command args, results, documents and extras may carry.
# No NaN: the dataclasses compare maps with ==, and NaN != NaN.
plain = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=False)
    | text
    | st.binary(max_size=8),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(text, kids, max_size=4),
    max_leaves=12,
)
plain_map = st.dictionaries(text, plain, max_size=5)


@st.composite
def markers(draw: st.DrawFn) -> Markers:
    n = draw(st.integers(0, 60))
    ids = draw(st.lists(text, min_size=n, max_size=n, unique=True))
    has_res = draw(st.booleans())
    return Markers(
        stage=draw(stage),
        seq=draw(u63),
        frame=draw(i64),
        t_src=draw(i64),
        t_pub=draw(i64),
        ids=tuple(ids),
        xyz=draw(f32_array((n, 3))),
        res=draw(f32_array((n,))) if has_res else None,
        rate=draw(rate),
        tc=draw(tc),
    )


@st.composite
def poses(draw: st.DrawFn) -> Pose:
    n = draw(st.integers(0, 30))
    m = draw(st.integers(0, 30))
    return Pose(
        stage=draw(stage),
        seq=draw(u63),
        frame=draw(i64),
        t_src=draw(i64),
        t_pub=draw(i64),
        skel=draw(text),
        sver=draw(i64),
        pos=draw(f32_array((n, 3))),
        rot=draw(f32_array((n, 4))),
        wrot=draw(f32_array((n, 4))),
        joints=draw(f32_array((m, 3))),
        err=draw(f32_array((n,))),
        lat_ns=draw(i64),
        rate=draw(rate),
        tc=draw(tc),
    )


skeletons = st.builds(
    SkeletonMessage,
    stage=stage,
    seq=u63,
    t_pub=i64,
    doc=st.dictionaries(text.filter(lambda k: k not in P._SKELETON_ENVELOPE), plain, max_size=6),
)
statuses = st.builds(
    Status,
    stage=stage,
    seq=u63,
    t_pub=i64,
    state=st.sampled_from(["waiting", "calibrating", "tracking"]) | text,
    progress=st.floats(0.0, 1.0),
    missing=st.dictionaries(text, st.floats(0.0, 1.0), max_size=5),
    rates=st.dictionaries(text, st.floats(allow_nan=False), max_size=3),
    counters=st.dictionaries(text, i64, max_size=3),
    extra=st.dictionaries(text.filter(lambda k: k not in P._STATUS_KEYS), plain, max_size=3),
)
events = st.builds(Event, stage=stage, seq=u63, t_pub=i64, event=text, message=text, data=plain_map)
commands = st.builds(Command, stage=stage, seq=u63, t_pub=i64, cmd=text, args=plain_map, id=text)
replies = st.one_of(
    st.builds(Reply, stage=stage, seq=u63, t_pub=i64, id=text, ok=st.just(True), result=plain),
    st.builds(Reply, stage=stage, seq=u63, t_pub=i64, id=text, ok=st.just(False), error=text),
)
messages = st.one_of(markers(), poses(), skeletons, statuses, events, commands, replies)

DECODERS = {
    "markers": P.decode_markers,
    "pose": P.decode_pose,
    "skeleton": P.decode_skeleton,
    "status": P.decode_status,
    "event": P.decode_event,
    "command": P.decode_command,
    "reply": P.decode_reply,
}


def _markers50(seed: int = 0) -> Markers:
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    xyz[3] = np.nan
    return Markers(
        frame=7,
        t_src=1_000_000_007,
        t_pub=42,
        ids=tuple(f"M{i:02d}" for i in range(50)),
        xyz=xyz,
        res=rng.random(50).astype(np.float32),
        rate=120.0,
        tc="01:02:03:04",
    )


# ------------------------------------------------------------------ round trips
@SETTINGS
@given(messages)
def test_every_encoded_message_decodes_to_an_equal_one(msg: P.Message) -> None:
    data = encode(msg)
    assert decode(data) == msg
    assert DECODERS[msg.kind](data) == msg
    assert P.peek_kind(data) == msg.kind
    # A second trip is byte-identical: encoding is a function of the message.
    assert encode(decode(data)) == data


@SETTINGS
@given(markers())
def test_decoded_markers_are_bit_exact_and_read_only(m: Markers) -> None:
    d = P.decode_markers(encode(m))
    assert d.xyz.dtype == np.float32 and d.xyz.shape == (m.n, 3)
    assert d.xyz.tobytes() == m.xyz.tobytes()  # NaN payloads included
    assert not d.xyz.flags.writeable
    assert d.ids == m.ids and d.frame == m.frame and d.t_src == m.t_src


def test_wire_layout_is_what_protocol_md_says() -> None:
    m = _markers50()
    raw = msgpack.unpackb(encode(m))
    assert raw["v"] == 1 and raw["k"] == "markers" and raw["stage"] == "default"
    assert raw["n"] == 50 and raw["ids"] == list(m.ids)
    assert type(raw["xyz"]) is bytes and len(raw["xyz"]) == 600
    np.testing.assert_array_equal(np.frombuffer(raw["xyz"], "<f4").reshape(50, 3), m.xyz)
    assert raw["rate"] == 120.0 and raw["tc"] == "01:02:03:04"
    # Optional keys are omitted, not nil, when absent.
    bare = Markers(frame=0, t_src=0, ids=(), xyz=np.zeros((0, 3)))
    assert set(msgpack.unpackb(encode(bare))) == {
        "v", "k", "stage", "seq", "frame", "t_src", "t_pub", "n", "ids", "xyz"
    }  # fmt: skip


def test_foreign_writer_with_nil_optionals_and_extra_keys_is_accepted() -> None:
    """PROTOCOL.md lets writers add optional fields; other msgpack writers emit nil."""
    raw = msgpack.unpackb(encode(_markers50()))
    raw.update(rate=None, tc=None, res=None, vendor_extension={"x": 1})
    m = P.decode_markers(msgpack.packb(raw))
    assert m.rate is None and m.tc is None and m.res is None and m.n == 50


def test_skeleton_doc_sits_at_top_level_so_from_dict_reads_the_payload() -> None:
    from solver.skeleton import Body, Joint, MarkerModel, Skeleton

    sk = Skeleton(
        bodies=(Body("pelvis", None, ("a",)), Body("thigh", "pelvis", ("b",))),
        joints=(Joint("hip", "pelvis", "thigh", (0.1, 0.0, 0.0), (0.0, 0.0, 0.0)),),
        markers=(
            ("a", MarkerModel("pelvis", (0.0, 0.0, 0.1))),
            ("b", MarkerModel("thigh", (0.0, 0.1, 0.0))),
        ),
        id="subject1",
        skeleton_version=3,
    )  # fmt: skip
    msg = SkeletonMessage(stage="s1", seq=2, t_pub=5, doc=sk.to_dict())
    data = encode(msg)
    payload = msgpack.unpackb(data)
    assert payload["format"] == "bonestream.skeleton" and payload["k"] == "skeleton"
    back = P.decode_skeleton(data)
    assert back == msg and back.skel == "subject1" and back.sver == 3
    assert Skeleton.from_dict(back.doc) == sk
    assert Skeleton.from_dict(payload) == sk  # envelope keys are ignored by from_dict


def test_status_is_dict_like_with_extras() -> None:
    s = Status(
        state="calibrating",
        progress=0.25,
        missing={"knee_l": 0.1},
        rates={"in": 120.0},
        counters={"received": 10, "malformed": 1},
        extra={"note": "move the left knee"},
    )
    back = P.decode_status(encode(s))
    assert back == s
    assert back["state"] == "calibrating" and back["note"] == "move the left knee"
    assert back.get("nothing", 3) == 3
    with pytest.raises(ValueError, match="reserved"):
        Status(state="x", extra={"state": "y"})


def test_a_status_with_only_the_keys_protocol_md_names_is_read() -> None:
    """PROTOCOL.md names ``state`` and ``progress`` and describes the rest (what is
    missing, rates, counters) without keys: another service's status carrying only those
    two had been refused as malformed, and ``record`` dropped it (an outside audit)."""
    import msgpack

    raw = msgpack.packb(
        {"v": 1, "k": "status", "stage": "default", "seq": 3, "t_pub": 5,
         "state": "tracking", "progress": 1.0, "fps": 120.0}
    )  # fmt: skip
    st = P.decode_status(raw)
    assert (st.state, st.progress, st.seq) == ("tracking", 1.0, 3)
    assert st.missing == {} and st.rates == {} and st.counters == {} and st["fps"] == 120.0


def test_encode_overrides_seq_and_t_pub_without_a_new_object() -> None:
    m = _markers50()
    d = P.decode_markers(encode(m, seq=9, t_pub=123))
    assert (d.seq, d.t_pub) == (9, 123) and (m.seq, m.t_pub) == (0, 42)


def test_constructor_copies_writable_arrays_so_a_message_cannot_change() -> None:
    xyz = np.zeros((2, 3))
    m = Markers(frame=0, t_src=0, ids=("a", "b"), xyz=xyz)
    xyz[0, 0] = 5.0
    assert m.xyz[0, 0] == 0.0 and m.xyz.dtype == np.float32 and not m.xyz.flags.writeable


@pytest.mark.parametrize(
    ("kwargs", "err"),
    [
        ({"ids": ("a", "a")}, ValueError),
        ({"ids": ("a", 1)}, TypeError),
        ({"xyz": np.zeros((3, 3))}, ValueError),
        ({"frame": 1.5}, TypeError),
        ({"frame": True}, TypeError),
        ({"t_src": 2**63}, ValueError),
        ({"stage": "a/b"}, ValueError),
        ({"stage": ""}, ValueError),
        ({"rate": -1.0}, ValueError),
        ({"res": np.zeros(3)}, ValueError),
    ],
)
def test_constructor_refuses_bad_arguments(kwargs: dict, err: type) -> None:
    base = {"frame": 0, "t_src": 0, "ids": ("a", "b"), "xyz": np.zeros((2, 3))}
    base.update(kwargs)
    with pytest.raises(err):
        Markers(**base)


def test_reply_needs_result_or_error_not_both() -> None:
    with pytest.raises(ValueError):
        Reply(id="1", ok=True, error="x")
    with pytest.raises(TypeError):
        Reply(id="1", ok=False)
    raw = msgpack.unpackb(encode(Reply(id="1", ok=True, result=None)))
    raw["error"] = "both"
    with pytest.raises(ProtocolError, match="must not carry"):
        decode(msgpack.packb(raw))


# ------------------------------------------------------------------ malformed input
@SETTINGS
@given(st.binary(max_size=300))
def test_arbitrary_bytes_decode_or_raise_protocol_error(data: bytes) -> None:
    for dec in (decode, *DECODERS.values()):
        try:
            dec(data)
        except ProtocolError:
            pass


# Values that are wrong for almost every key: wrong types, overflow, lists for bins.
wrong = st.one_of(
    plain,
    st.integers(2**63, 2**64 - 1),
    st.lists(st.floats(width=32), max_size=8),
    st.binary(max_size=40),
)


@SETTINGS
@given(messages, st.data())
def test_mutated_messages_decode_or_raise_protocol_error(
    msg: P.Message, data: st.DataObject
) -> None:
    """Near-valid maps (a key dropped, retyped or added) reach deeper than random bytes."""
    raw = msgpack.unpackb(encode(msg))
    keys = sorted(raw)
    for _ in range(data.draw(st.integers(1, 3))):
        op = data.draw(st.sampled_from(["drop", "retype", "add"]))
        if op == "drop" and raw:
            raw.pop(data.draw(st.sampled_from(sorted(raw))), None)
        elif op == "retype":
            raw[data.draw(st.sampled_from(keys))] = data.draw(wrong)
        else:
            raw[data.draw(text)] = data.draw(wrong)
    blob = msgpack.packb(raw)
    for dec in (decode, DECODERS[msg.kind]):
        try:
            out = dec(blob)
        except ProtocolError:
            continue
        assert out.kind in P.KINDS
        # Whatever decodes is a valid message and re-encodes stably (compared as bytes:
        # a mutation may put NaN in a free-form map, and NaN != NaN).
        assert encode(decode(encode(out))) == encode(out)


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1",
        b"\x81",  # truncated map
        msgpack.packb([1, 2, 3]),
        msgpack.packb("markers"),
        msgpack.packb({"v": 2, "k": "markers"}),
        msgpack.packb({"v": True, "k": "markers"}),
        msgpack.packb({"v": 1, "k": "nonsense"}),
        msgpack.packb({"v": 1}),
        msgpack.packb(msgpack.ExtType(3, b"xx")),
        msgpack.packb({1: 2}, strict_types=False),
        msgpack.packb({"v": 1, "k": "markers"}) + b"\x00",  # trailing bytes
    ],
)
def test_garbage_is_a_protocol_error(payload: bytes) -> None:
    with pytest.raises(ProtocolError):
        decode(payload)


def test_undecodable_bytes_say_so() -> None:
    """msgpack's FormatError carries no message; the error must still say something
    after its colon (it is what a status line and a reply show)."""
    with pytest.raises(ProtocolError) as info:
        decode(b"\xc1")
    assert str(info.value).split(":")[-1].strip()


def test_specific_malformations_of_a_markers_frame() -> None:
    good = msgpack.unpackb(encode(_markers50()))
    cases = {
        "xyz": [0.0] * 150,  # list where bin is required
        "n": 49,
        "ids": ["a"] * 50,
        "seq": 2**64 - 1,
        "frame": 1.0,
        "t_src": "1",
        "stage": "a/b",
        "res": b"\x00" * 12,
        "tc": 12,
        "k": "pose",
    }
    for key, value in cases.items():
        bad = dict(good)
        bad[key] = value
        with pytest.raises(ProtocolError):
            P.decode_markers(msgpack.packb(bad))
    bad = dict(good)
    del bad["t_src"]
    with pytest.raises(ProtocolError, match="t_src"):
        P.decode_markers(msgpack.packb(bad))


def test_what_a_sender_may_leave_out_or_leave_unknown() -> None:
    """Lenient where nothing is lost: no ``stage`` is stage "default" (PROTOCOL.md), no
    ``seq``/``t_pub`` is 0, a ``rate`` of 0, NaN or text ("unknown") is no rate, and a
    command without ``args`` has none. The frame itself is never dropped for these."""
    good = msgpack.unpackb(encode(_markers50()))
    for key in ("stage", "seq", "t_pub"):
        lean = {k: v for k, v in good.items() if k != key}
        m = P.decode_markers(msgpack.packb(lean))
        assert m.frame == good["frame"] and m.ids == tuple(good["ids"])
        assert getattr(m, key) == ("default" if key == "stage" else 0)
    for unknown in (0.0, -1.0, float("nan"), float("inf"), "unknown"):
        m = P.decode_markers(msgpack.packb({**good, "rate": unknown}))
        assert m.rate is None and m.n == 50
    raw = {"v": 1, "k": "command", "cmd": "status", "id": "q1"}
    c = P.decode_command(msgpack.packb(raw))
    assert (c.stage, c.args, c.id, c.seq) == ("default", {}, "q1", 0)
    c = P.decode_command(msgpack.packb({**raw, "args": None}))
    assert c.args == {}


def test_timestamp_ext_in_free_form_is_refused() -> None:
    raw = msgpack.unpackb(encode(Command(cmd="save", args={"path": "x"}, id="1")))
    raw["args"] = {"when": msgpack.Timestamp(1, 0)}
    with pytest.raises(ProtocolError):
        decode(msgpack.packb(raw, datetime=False))


@pytest.mark.parametrize("depth", [50, 63, 64, 900, 3000, 100_000])
def test_deep_nesting_decodes_or_is_a_protocol_error(depth: int) -> None:
    """msgpack itself refuses to write such depths, so the bytes are made by hand."""
    head = msgpack.packb({"v": 1, "k": "command", "stage": "s", "seq": 0, "t_pub": 0})
    head += msgpack.packb("cmd") + msgpack.packb("x") + msgpack.packb("id") + msgpack.packb("1")
    head = bytes([head[0] + 3]) + head[1:]  # fixmap: three more entries
    blob = (
        head + msgpack.packb("args") + b"\x81" + msgpack.packb("deep") + b"\x91" * depth + b"\x00"
    )
    try:
        cmd = P.decode_command(blob)
    except ProtocolError:
        assert depth >= 64  # args map + 64 lists passes the documented 64-level bound
    else:
        assert depth < 64 and isinstance(cmd.args["deep"], list)


def test_protocol_error_is_a_value_error() -> None:
    assert issubclass(ProtocolError, ValueError)


# ------------------------------------------------------------------ topics
def test_topics() -> None:
    assert P.topic("default", "markers") == "mocap/v1/default/markers"
    assert P.topic_bytes("s1", "pose") == b"mocap/v1/s1/pose"
    assert P.parse_topic(b"mocap/v1/s1/pose") == ("s1", "pose")
    assert P.topic_prefix() == "mocap/v1/" and P.topic_prefix("a") == "mocap/v1/a/"
    for bad in ("mocap/v2/a/pose", "mocap/v1/a/nonsense", "mocap/v1/a/b/pose", b"\xff"):
        with pytest.raises(ProtocolError):
            P.parse_topic(bad)
    with pytest.raises(ValueError):
        P.topic("a/b", "pose")


def test_sequencer_counts_per_kind() -> None:
    s = P.Sequencer()
    assert [s.next("pose"), s.next("pose"), s.next("status")] == [0, 1, 0]


# ------------------------------------------------------------------ speed
def test_hot_path_stays_in_microseconds() -> None:
    """A guard against a tolist() or a per-marker loop creeping in (bound is 10x slack)."""
    m = _markers50()
    data = encode(m)
    best_dec = best_enc = 1.0
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(2000):
            P.decode_markers(data)
        t1 = time.perf_counter()
        for _ in range(2000):
            encode(m)
        t2 = time.perf_counter()
        best_dec, best_enc = min(best_dec, (t1 - t0) / 2000), min(best_enc, (t2 - t1) / 2000)
    assert best_dec < 60e-6 and best_enc < 60e-6, (best_dec, best_enc)


def test_buffers_other_than_bytes_are_accepted() -> None:
    """zmq frames, bytearrays and memoryviews all carry the buffer protocol."""
    m = _markers50()
    data = encode(m)
    assert P.decode_markers(bytearray(data)) == m
    assert P.decode_markers(memoryview(data)) == m
    with pytest.raises(ProtocolError, match="bytes"):
        decode("not bytes")  # type: ignore[arg-type]


def test_reply_without_result_key_means_no_result() -> None:
    raw = msgpack.unpackb(encode(Reply(id="7", ok=True, result=None)))
    del raw["result"]
    assert P.decode_reply(msgpack.packb(raw)) == Reply(id="7", ok=True)


def test_pose_carries_its_joint_count() -> None:
    """``m`` (PROTOCOL.md's ``joints: m x 3``) travels with the pose; a reader may use it
    instead of dividing byte lengths, and a wrong one is refused."""
    p = Pose(
        skel="s",
        sver=1,
        frame=1,
        t_src=1,
        pos=np.zeros((2, 3), np.float32),
        rot=np.zeros((2, 4), np.float32),
        wrot=np.zeros((2, 4), np.float32),
        joints=np.zeros((5, 3), np.float32),
        err=np.zeros(2, np.float32),
        lat_ns=0,
    )
    raw = msgpack.unpackb(encode(p))
    assert raw["m"] == 5 and raw["n"] == 2
    assert P.decode_pose(encode(p)).joints.shape == (5, 3)
    del raw["m"]
    assert P.decode_pose(msgpack.packb(raw)).joints.shape == (5, 3)  # optional
    with pytest.raises(ProtocolError, match="'m'"):
        P.decode_pose(msgpack.packb({**raw, "m": 4}))
