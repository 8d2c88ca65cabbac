"""Episode files: framing, checksums, torn tails, truncation; and finalising to a path."""

from __future__ import annotations

import os

import msgpack
import numpy as np
import pytest

from pathmod.scenes import load_scene
from recorder import episode_file as ef
from services.net import capture as messages
from recorder.finalize import achieved_rate, episode_path, load_episode, resample


def write_episode(fn, n=50, flush_every=10):
    scene = load_scene("walls")
    info = messages.device_info("d1", "walls", scene.space.describe(), 1000.0, "scripted", "op")
    w = ef.EpisodeWriter(str(fn), flush_interval=0.0)
    w.append_map(ef.HEADER, {"episode": "e1", "device": "d1", "info": info, "s0": 0})
    for i in range(n):
        q = np.array([i * 0.01, 0, 0, 1, 0, 0, 0])
        w.append(ef.SAMPLE, messages.encode_sample("d1", i, 1_000_000 * i, 5_000_000 * i, q), 1_000_000 * i)
        if i % flush_every == flush_every - 1:
            w.flush()
    return w


def test_round_trip(tmp_path):
    fn = tmp_path / "episode.rec"
    w = write_episode(fn)
    w.append_map(ef.FOOTER, {"status": "complete"})
    w.close()
    res = ef.read_records(str(fn))
    assert res.torn_bytes == 0 and res.problem == ""
    assert [k for k, _ in res.records] == [ef.HEADER] + [ef.SAMPLE] * 50 + [ef.FOOTER]
    ep = load_episode(str(fn))
    assert list(ep["seqs"]) == list(range(50))
    assert ep["states"].shape == (50, 7) and ep["footer"]["status"] == "complete"


def test_buffer_is_not_on_disk_until_flush(tmp_path):
    fn = tmp_path / "episode.rec"
    w = ef.EpisodeWriter(str(fn), flush_interval=10.0)
    w.append(ef.SAMPLE, b"x" * 10, 123)
    assert os.path.getsize(fn) == 0 and w.due(w.last_flush + 11) and not w.due(w.last_flush + 1)
    assert w.flush() == [123]
    assert os.path.getsize(fn) == ef._HEAD.size + 10
    w.close()


def test_every_torn_tail_is_detected_and_dropped(tmp_path):
    fn = tmp_path / "episode.rec"
    write_episode(fn, n=5, flush_every=1).close()
    full = open(fn, "rb").read()
    good = ef.read_records(str(fn))
    last_start = full.rfind(ef.MAGIC)
    # cut the last record at every byte: the first four records always survive, intact
    for cut in range(last_start, len(full)):
        with open(fn, "wb") as f:
            f.write(full[:cut])
        res = ef.read_records(str(fn))
        assert len(res.records) == len(good.records) - 1
        assert res.records == good.records[:-1]
        assert res.good_bytes == last_start and res.torn_bytes == cut - last_start
        assert (res.problem != "") == (cut > last_start)


def test_corrupt_byte_is_caught_by_the_checksum(tmp_path):
    fn = tmp_path / "episode.rec"
    write_episode(fn, n=5).close()
    data = bytearray(open(fn, "rb").read())
    third = [i for i in range(len(data)) if data[i:i + 2] == ef.MAGIC][3]
    data[third + ef._HEAD.size + 3] ^= 0xFF
    open(fn, "wb").write(bytes(data))
    res = ef.read_records(str(fn))
    assert len(res.records) == 3 and "checksum" in res.problem


def test_garbage_file_reads_as_nothing(tmp_path):
    fn = tmp_path / "x.rec"
    fn.write_bytes(os.urandom(1000))
    res = ef.read_records(str(fn))
    assert res.records == [] and res.torn_bytes == 1000


def test_truncate_then_append_continues_cleanly(tmp_path):
    fn = tmp_path / "episode.rec"
    write_episode(fn, n=5).close()
    with open(fn, "ab") as f:
        f.write(ef.frame(ef.SAMPLE, b"y" * 100)[:40])  # a torn write
    res = ef.read_records(str(fn))
    ef.truncate_to(str(fn), res.good_bytes)
    w = ef.EpisodeWriter(str(fn))
    w.append_map(ef.RECOVERY, {"dropped_bytes": res.torn_bytes})
    w.close()
    res2 = ef.read_records(str(fn))
    assert res2.torn_bytes == 0 and res2.records[-1][0] == ef.RECOVERY


def test_episode_path_dedupes_sorts_and_resamples(tmp_path):
    fn = tmp_path / "episode.rec"
    w = write_episode(fn, n=20)
    q = np.array([0.05, 0, 0, 1, 0, 0, 0])
    w.append(ef.SAMPLE, messages.encode_sample("d1", 5, 5_000_000, 0, q))  # a duplicate seq: first copy wins
    w.append_map(ef.GAP, {"from": 20, "to": 24})
    w.close()
    ep = load_episode(str(fn))
    assert list(ep["seqs"]) == list(range(20))
    path, meta = episode_path(ep, None)
    assert len(path) == 20 and meta["lost"] == 5 and meta["gaps"] == [[20, 24]]
    assert meta["rate_achieved_hz"] == pytest.approx(1000.0)
    rs, _ = episode_path(ep, 0.05)
    assert len(rs) == 5 and np.allclose(rs.states[:, 0], [0, 0.05, 0.1, 0.15, 0.19])
    assert np.allclose(np.diff(rs.states[:-1, 0]), 0.05)


def test_resample_and_rate_trivial_cases():
    sp = load_scene("walls").space
    one = np.array([[0, 0, 0, 1, 0, 0, 0.0]])
    assert resample(one, sp, 0.1).shape == (1, 7)
    two = np.array([[0, 0, 0, 1, 0, 0, 0.0], [0.01, 0, 0, 1, 0, 0, 0]])
    assert len(resample(two, sp, 1.0)) == 2
    assert achieved_rate(np.array([5])) == 0.0


def test_messages_reject_bad_samples():
    ok = messages.encode_sample("d", 1, 2, 3, np.zeros(7))
    assert messages.decode_sample(ok)["seq"] == 1
    bad = [b"", b"\xc1", msgpack.packb([1, 2]), msgpack.packb({"v": 2, "type": "sample"}),
           msgpack.packb({"v": 1, "type": "path"}), b"x" * (messages.MAX_SAMPLE_BYTES + 1)]
    m = msgpack.unpackb(ok)
    for k, v in (("seq", -1), ("seq", "1"), ("device", ""), ("q", {"dtype": "<f8", "shape": [7], "data": b"12"}),
                 ("events", [{"event": "explode"}]), ("buttons", True)):
        bad.append(msgpack.packb({**m, k: v}))
    bad.append(messages.encode_sample("d", 1, 2, 3, np.full(7, np.nan)))
    for b in bad:
        with pytest.raises(messages.ProtocolError):
            messages.decode_sample(b)


def test_seqset():
    from recorder.service.gaps import SeqSet
    s = SeqSet(100, [100, 101, 5000])
    assert len(s) == 3 and 100 in s and 5000 in s and 102 not in s and 99 not in s and 10**9 not in s
    s.add(101)
    assert len(s) == 3
    with pytest.raises(ValueError):
        s.add(50)


def test_a_full_disk_keeps_the_buffer_for_the_next_flush(tmp_path):
    fn = tmp_path / "episode.rec"
    w = ef.EpisodeWriter(str(fn))
    w.append_map(ef.HEADER, {"episode": "e"})
    w.append(ef.SAMPLE, b"s" * 50, 7)
    good_fd, w.fd = w.fd, os.open("/dev/full", os.O_WRONLY)  # every write fails with ENOSPC
    with pytest.raises(OSError):
        w.flush()
    os.close(w.fd)
    w.fd = good_fd
    assert w.flush() == [7]
    w.close()
    assert [k for k, _ in ef.read_records(str(fn)).records] == [ef.HEADER, ef.SAMPLE]
