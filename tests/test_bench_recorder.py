"""The counting of ``pathmod bench recorder`` (benchmarks.recorder.stored_counts) on a real recording:
three devices of different lengths into a recorder on loopback zenoh, one losing samples for
good, the numbers checked against the episode files themselves."""

from __future__ import annotations

import os

import msgpack
from _recorder_net import recorder_net, run_channels

from pathmod.scenes import load_scene
from recorder import episode_file as ef
from benchmarks.recorder import published_by, read_store, stored_counts
from recorder.devices import make_device
from recorder.finalize import load_episode
from recorder.teleop import DeviceChannel
from _lossy import lossy
from _support import wait_until

FORGET = set(range(100, 105)) | {300}  # neither published nor kept in history: lost for good


def _episode_file(store, device):
    for d in os.listdir(store):
        fn = os.path.join(store, d, "episode.rec")
        if os.path.isfile(fn) and load_episode(fn)["header"]["device"] == device:
            return fn
    raise AssertionError(f"no episode of {device}")


def test_bench_counts_match_the_episode_files(tmp_path):
    store = str(tmp_path / "store")
    with recorder_net(store, live_repair=False, publish=False, recovery_delay=0.01) as net:
        # the operator with feedback records longer than its duration: each device counts
        # against its own length (the benchmark once took device 0's length for all)
        specs = [("cnt-fb", "walls", 1, 0.3, True, None), ("cnt-lossy", "hook_rigid", 2, 0.5, False, FORGET),
                 ("cnt-plain", "walls", 3, 0.4, False, None)]
        chans = []
        for name, scene, seed, dur, fb, forget in specs:
            d = make_device("scripted", load_scene(scene), seed=seed, duration=dur).open()
            chans.append((lossy(forget=forget) if forget else DeviceChannel)(net["dev"], d, name, feedback=fb))
        run_channels(chans, linger=0.5)
        names = {c.id for c in chans}
        assert wait_until(lambda: names <= {e.get("device") for e in net["rec"].done.values()}, 30), "not finalised"
        sent = {c.id: c.seq for c in chans}
        assert len(set(sent.values())) == 3 and sent["cnt-fb"] != 301, sent
        done = {e["device"]: e for e in net["rec"].done.values() if e.get("device") in names}

    got = stored_counts(store, sent)
    # what each device had stamped by a given moment, from the stamps in the files (the crash
    # phase's "published before the kill"): all of it by the end; exactly 0..k by seq k's stamp
    read = read_store(store)
    assert published_by(read, 2 ** 62) == sent
    stamps = read[0]["cnt-lossy"]
    assert published_by(read, stamps[250])["cnt-lossy"] == 251 and published_by(read, stamps[0] - 1)["cnt-lossy"] == 0
    assert stored_counts(store, sent, read) == got
    for dev, n in sent.items():
        seqs = set(load_episode(_episode_file(store, dev))["seqs"].tolist())
        c = got["per_device"][dev]
        assert c == {"sent": n, "stored": len(seqs), "lost": len(set(range(n)) - seqs), "duplicates": 0,
                     "unexpected": 0}, (dev, c)
        assert c["lost"] == (len(FORGET) if dev == "cnt-lossy" else 0)
        assert c["lost"] == done[dev]["lost"]  # the recorder declared exactly these lost (GAP records)
    assert got["sent"] == sum(sent.values()) and got["lost"] == len(FORGET)
    assert got["stored"] == got["sent"] - got["lost"]

    # a sample record written twice is a duplicate, not a stored sample more (and not a negative
    # loss); one numbered beyond what the device sent is unexpected
    fn = _episode_file(store, "cnt-plain")
    sample = next(p for k, p in ef.read_records(fn).records if k == ef.SAMPLE)
    beyond = msgpack.packb({**msgpack.unpackb(sample), "seq": sent["cnt-plain"] + 5})
    with open(fn, "ab") as f:
        f.write(ef.frame(ef.SAMPLE, sample) + ef.frame(ef.SAMPLE, beyond))
    again = stored_counts(store, sent)["per_device"]["cnt-plain"]
    assert again == {"sent": sent["cnt-plain"], "stored": sent["cnt-plain"] + 1, "lost": 0, "duplicates": 1,
                     "unexpected": 1}
    # counted against fewer sent numbers (the crash phase's "published before the kill"), the
    # rest of the file is unexpected, never a negative loss
    half = stored_counts(store, {"cnt-lossy": 200})["per_device"]["cnt-lossy"]
    assert half["lost"] == 5 and half["stored"] == sent["cnt-lossy"] - len(FORGET)
    assert half["unexpected"] == half["stored"] - (200 - 5)


def test_against_runs_the_recorder_from_the_other_code(tmp_path):
    """``pathmod bench recorder --against REF``: the recorder process imports REF's code, not
    this checkout's (the other code's folder first on its PYTHONPATH)."""
    import subprocess
    import sys
    from benchmarks.recorder import recorder_env
    (tmp_path / "recorder").mkdir()
    (tmp_path / "recorder" / "__init__.py").write_text("")
    code = "import recorder; print(recorder.__file__)"
    other = subprocess.run([sys.executable, "-c", code], env=recorder_env(str(tmp_path)), capture_output=True,
                           text=True, check=True, cwd=str(tmp_path.parent)).stdout.strip()
    mine = subprocess.run([sys.executable, "-c", code], env=recorder_env(), capture_output=True, text=True,
                          check=True, cwd=str(tmp_path.parent)).stdout.strip()
    assert other == str(tmp_path / "recorder" / "__init__.py")
    assert mine != other and mine.endswith(os.path.join("recorder", "__init__.py"))
