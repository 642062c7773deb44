"""The MCAP recording format: round trips, metadata, and reading truncated/corrupt files."""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest

from replay_tools import recording as R
from replay_tools.errors import ReaderError, RecordingError
from replay_tools.take import Take, load_take
from service import protocol as P

pytestmark = pytest.mark.timeout(60)


def random_walk_take(
    seconds: float = 10.0, rate: float = 120.0, n_markers: int = 50, seed: int = 0
) -> Take:
    """A synthetic take: 50 markers random-walking around a 1.7 m volume, 5 % occluded."""
    rng = np.random.default_rng(seed)
    n = round(seconds * rate)
    start = rng.normal(scale=0.5, size=(1, n_markers, 3)) + np.array([0.0, 0.0, 1.0])
    xyz = start + np.cumsum(rng.normal(scale=2e-3, size=(n, n_markers, 3)), axis=0)
    xyz[rng.random((n, n_markers)) < 0.05] = np.nan
    frames = np.arange(n, dtype=np.int64) + 1000
    return Take(
        markers=xyz,
        labels=tuple(f"M{i:02d}" for i in range(n_markers)),
        rate=rate,
        frames=frames,
        times=frames / rate + 0.25,
        source="synthetic random walk",
    )


def as_f32(a: np.ndarray) -> np.ndarray:
    return a.astype(np.float32).astype(np.float64)


def assert_same_take(got: Take, want: Take) -> None:
    """Frame for frame, bit for bit at float32, same ids, frame numbers and ns times."""
    assert got.labels == want.labels
    assert got.rate == want.rate
    np.testing.assert_array_equal(got.frames, want.frames)
    assert got.markers.tobytes() == as_f32(want.markers).tobytes()
    np.testing.assert_array_equal(
        np.round(got.times * 1e9).astype(np.int64), np.round(want.times * 1e9).astype(np.int64)
    )


def test_write_take_read_take_round_trip(tmp_path) -> None:
    take = random_walk_take(5.0)
    path = tmp_path / "take.mcap"
    R.write_take(path, take, stage="s1")
    got = load_take(path)  # take.py dispatches .mcap to read_take
    assert_same_take(got, take)
    assert got.notes == () and got.source == str(path)
    info = R.scan_recording(path)
    assert info.complete and info.topics == {"mocap/v1/s1/markers": take.n_frames}
    meta = info.metadata["bonestream"]
    assert meta["format"] == "bonestream.recording" and meta["rate"] == "120.0"
    assert meta["source"] == "synthetic random walk" and meta["stage"] == "s1"
    assert "bonestream.summary" in info.metadata


def test_finished_files_are_standard_mcap(tmp_path) -> None:
    """Other MCAP tools (Foxglove, the mcap CLI) read a finished file through its summary."""
    from mcap.reader import make_reader

    take = random_walk_take(2.0)
    path = tmp_path / "take.mcap"
    R.write_take(path, take)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == take.n_frames
        (channel,) = summary.channels.values()
        assert channel.topic == "mocap/v1/default/markers"
        assert channel.message_encoding == "msgpack" and channel.metadata["kind"] == "markers"
        msgs = [m for _, _, m in reader.iter_messages()]
    assert len(msgs) == take.n_frames
    assert P.decode_markers(msgs[5].data).frame == take.frames[5]


def test_payloads_are_protocol_messages_and_log_times_are_kept(tmp_path) -> None:
    take = random_walk_take(1.0)
    path = tmp_path / "take.mcap"
    R.write_take(path, take)
    msgs = list(R.read_messages(path))
    assert len(msgs) == take.n_frames
    topic, log0, payload = msgs[0]
    m = P.decode_markers(payload)
    # nothing was sent: the log times and t_pub are the wall clock at writing plus each
    # frame's time after the first (PROTOCOL.md's t_pub is a wall-clock time)
    assert topic == "mocap/v1/default/markers" and abs(log0 - time.time_ns()) < 600e9
    assert m.t_pub == log0
    assert m.frame == 1000 and m.t_src == round(take.times[0] * 1e9) and m.rate == 120.0
    assert msgs[1][1] - log0 == round(take.times[1] * 1e9) - round(take.times[0] * 1e9)


def test_writer_channels_topics_filter_and_summary(tmp_path) -> None:
    path = tmp_path / "mixed.mcap"
    marker = P.Markers(stage="a", frame=1, t_src=5, t_pub=9, ids=("x",), xyz=[[1, 2, 3]])
    status = P.Status(stage="a", state="waiting", t_pub=10)
    other = P.Markers(stage="b", frame=1, t_src=5, ids=("y",), xyz=[[4, 5, 6]])
    with R.RecordingWriter(path, source="unit test", labels=["x"], metadata={"k": [1]}) as w:
        w.write_message(marker, 100)
        w.write_message(status, 101)
        w.write_message(other, 102)
        assert w.count("markers") == 2 and w.messages_written == 3
        with pytest.raises(P.ProtocolError):
            w.write("not/our/topic", b"", 0)
    assert [t for t, _, _ in R.read_messages(path)] == [
        "mocap/v1/a/markers",
        "mocap/v1/a/status",
        "mocap/v1/b/markers",
    ]
    assert [t for t, _, _ in R.read_messages(path, topics=["markers"])] == [
        "mocap/v1/a/markers",
        "mocap/v1/b/markers",
    ]
    assert [t for t, _, _ in R.read_messages(path, topics=["mocap/v1/a/status"])] == [
        "mocap/v1/a/status"
    ]
    (_, log, data) = next(R.read_messages(path))
    assert log == 100 and P.decode(data) == marker
    meta = R.read_metadata(path)
    assert meta["bonestream"]["k"] == "[1]" and meta["bonestream"]["labels"] == '["x"]'
    with pytest.raises(RecordingError, match="stages a, b"):
        R.read_take(path)
    assert R.read_take(path, stage="b").labels == ("y",)


def test_union_of_ids_in_first_seen_order_nan_where_absent(tmp_path) -> None:
    path = tmp_path / "ids.mcap"
    frames = [
        (("b", "a"), [[1, 1, 1], [2, 2, 2]]),
        (("a",), [[3, 3, 3]]),
        (("c", "b"), [[4, 4, 4], [np.nan, 0, 0]]),
    ]
    with R.RecordingWriter(path) as w:
        for i, (ids, xyz) in enumerate(frames):
            m = P.Markers(frame=10 + i, t_src=i * 10_000_000, ids=ids, xyz=xyz)
            w.write_message(m, i)
    take = R.read_take(path)
    assert take.labels == ("b", "a", "c")
    want = np.full((3, 3, 3), np.nan)
    want[0, 0], want[0, 1] = 1, 2
    want[1, 1] = 3
    want[2, 2] = 4  # and b's (nan, 0, 0) counts as not seen: all NaN
    np.testing.assert_array_equal(take.markers, want)
    np.testing.assert_array_equal(take.frames, [10, 11, 12])
    np.testing.assert_array_equal(take.times, [0.0, 0.01, 0.02])
    assert take.rate == 100.0 and "estimated 100 Hz" in take.notes[0]


def test_a_negative_res_reads_as_not_seen_and_epoch_nanoseconds_stay_exact(tmp_path) -> None:
    """Two things an outside audit saw ``convert`` and ``replay`` change. A marker sent
    with ``res = -1`` (PROTOCOL.md: not seen), its last position repeated, came back seen:
    it is NaN now, as the service reads it. And a source stamping epoch nanoseconds got
    every ``t_src`` back changed by up to 123 ns (through float64 seconds): a recording's
    nanoseconds now travel as integers, through ``write_take`` and the replayer too."""
    from replay_tools.replayer import CallbackSender, Replayer

    path = tmp_path / "res.mcap"
    t0 = 1_798_168_868_474_177_946
    with R.RecordingWriter(path, rate=120.0) as w:
        for i in range(6):
            res = np.array([0.001, -1.0 if i >= 3 else 0.001], np.float32)
            xyz = np.array([[0.1 * i, 0, 1], [0.5, 0.5, 1]], np.float32)
            m = P.Markers(frame=i, t_src=t0 + i * 8_333_333, ids=("a", "b"), xyz=xyz, res=res)
            w.write_message(m, i)
    take = R.read_take(path)
    assert np.isnan(take.markers[3:, 1]).all() and np.isfinite(take.markers[:3, 1]).all()
    assert np.isfinite(take.markers[:, 0]).all()
    assert any("negative residual read as not seen" in n for n in take.notes), take.notes
    want = t0 + np.arange(6, dtype=np.int64) * 8_333_333
    np.testing.assert_array_equal(take.source_ns(), want)
    assert (np.round(take.times * 1e9).astype(np.int64) != want).any()  # float64 rounds them
    again = tmp_path / "again.mcap"
    R.write_take(again, take)
    np.testing.assert_array_equal(R.read_take(again).source_ns(), want)
    np.testing.assert_array_equal(take.slice(2, 5).source_ns(), want[2:5])

    sent: list[P.Markers] = []
    Replayer(take, CallbackSender(sent.append), fast=True).run()
    assert [m.t_src for m in sent] == want.tolist()


def _small_chunk_recording(path, take: Take) -> None:
    """``take`` as a recording of small chunks (16 KiB), so a 4 s take makes many."""
    with R.RecordingWriter(path, rate=take.rate, chunk_bytes=16 * 1024) as w:
        for i in range(take.n_frames):
            m = P.Markers(
                frame=int(take.frames[i]),
                t_src=round(take.times[i] * 1e9),
                ids=take.labels,
                xyz=take.markers[i],
                rate=take.rate,
            )
            w.write_message(m, i)


def _chunks(path) -> list[tuple[int, int]]:
    """(start, end) byte offsets of each top-level chunk record, up to the footer."""
    data = path.read_bytes()
    pos, out = 8, []
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            out.append((pos, pos + 9 + length))
        pos += 9 + length
        if op == 0x02:
            break
    return out


def _chunk_ends(path) -> list[int]:
    """Byte offsets just past each top-level chunk record."""
    return [end for _, end in _chunks(path)]


def test_a_finished_recording_damaged_in_a_chunk_is_called_damaged(tmp_path) -> None:
    """One bad byte in a finished recording: in a chunk's length the read stopped there and
    the note called the file unfinished (the recorder killed), in its opcode the chunk
    vanished with no note at all (an outside audit). Both now say what happened."""
    take = random_walk_take(4.0)
    full = tmp_path / "full.mcap"
    _small_chunk_recording(full, take)
    data = bytearray(full.read_bytes())
    chunks = _chunks(full)
    start = chunks[len(chunks) // 2][0]  # a chunk record in the middle of the file
    bad_len = bytearray(data)
    bad_len[start + 8] ^= 0x40  # the length's high byte: far past the file's end
    (tmp_path / "len.mcap").write_bytes(bad_len)
    got = R.read_take(tmp_path / "len.mcap")
    assert 0 < got.n_frames < take.n_frames
    assert any("damaged at byte" in n for n in got.notes), got.notes
    assert not any("not finished" in n for n in got.notes)
    bad_op = bytearray(data)
    bad_op[start] = 0x55
    (tmp_path / "op.mcap").write_bytes(bad_op)
    got = R.read_take(tmp_path / "op.mcap")
    assert got.n_frames < take.n_frames
    assert any("opcode 0x55, which MCAP does not define" in n for n in got.notes), got.notes


def test_truncated_file_reads_up_to_its_last_complete_chunk(tmp_path) -> None:
    """A real file cut at every chunk boundary, just before it and at random offsets: the
    reader returns exactly the frames of the complete chunks, as a prefix, never raises."""
    take = random_walk_take(4.0)
    full = tmp_path / "full.mcap"
    _small_chunk_recording(full, take)
    ends = _chunk_ends(full)
    assert len(ends) > 10
    data = full.read_bytes()
    frames_before = {}
    count = 0
    for end in ends:
        count = sum(1 for _ in R.read_messages(_cut(tmp_path, data, end)))
        frames_before[end] = count
    rng = np.random.default_rng(1)
    cuts = [e for end in ends for e in (end - 1, end, end + 5)]
    cuts += [int(c) for c in rng.integers(ends[0], len(data), 20)]
    for cut in cuts:
        path = _cut(tmp_path, data, cut)
        complete = [e for e in ends if e <= cut]
        if not complete:  # not even one chunk: nothing to make a take of
            with pytest.raises(RecordingError, match="no markers"):
                R.read_take(path)
            continue
        got = R.read_take(path)
        n = got.n_frames
        assert n == frames_before[complete[-1]], cut
        assert_same_take(got, take.slice(0, n))
        assert got.rate == 120.0  # from the messages, the summary is gone
        info = R.scan_recording(path)
        assert not info.complete and info.stopped_at is not None
        assert any("not finished" in note for note in got.notes)
    # The full file's last chunk holds the tail: all frames come back.
    assert R.read_take(full).n_frames == take.n_frames


def _cut(tmp_path, data: bytes, n: int):
    path = tmp_path / f"cut_{n}.mcap"
    path.write_bytes(data[:n])
    return path


def test_corrupt_chunk_is_skipped_and_reported(tmp_path) -> None:
    take = random_walk_take(2.0)
    path = tmp_path / "c.mcap"
    with R.RecordingWriter(path, chunk_bytes=16 * 1024, compress=False) as w:
        for i in range(take.n_frames):
            w.write_message(P.Markers(frame=i, t_src=i, ids=take.labels, xyz=take.markers[i]), i)
    ends = _chunk_ends(path)
    data = bytearray(path.read_bytes())
    data[ends[1] - 100] ^= 0xFF  # flip a byte inside the second chunk's payload
    path.write_bytes(bytes(data))
    info = R.scan_recording(path)
    assert info.complete and len(info.skipped) == 1 and "CRC" in info.skipped[0]
    got = R.read_take(path)
    assert 0 < got.n_frames < take.n_frames
    assert any("CRC" in note for note in got.notes)


def test_not_a_recording(tmp_path) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="empty"):
        R.read_take(empty)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello world, not mcap")
    with pytest.raises(RecordingError, match="not an MCAP"):
        R.read_take(junk)
    with pytest.raises(ReaderError):
        load_take(tmp_path / "missing.mcap")
    # Header only: the writer started but no message was written before the crash.
    started = tmp_path / "started.mcap"
    w = R.RecordingWriter(started)
    with pytest.raises(RecordingError, match="no markers"):
        R.read_take(started)
    w.close()


def test_malformed_payloads_in_a_recording_are_skipped(tmp_path) -> None:
    path = tmp_path / "bad.mcap"
    good = P.Markers(frame=1, t_src=0, ids=("a",), xyz=[[1, 2, 3]], rate=50.0)
    with R.RecordingWriter(path) as w:
        w.write("mocap/v1/default/markers", b"\xc1garbage", 0)
        w.write_message(good, 1)
    take = R.read_take(path)
    assert take.n_frames == 1 and take.rate == 50.0
    assert any("1 malformed" in n for n in take.notes)
