"""The recorder's store under faults (issue 23): descriptors, a full disk, bad stores, symlinks.

The disk-full tests run on a small tmpfs mounted for the test (root only; skipped with the
reason otherwise) and filled by a file of zeros; freeing it is deleting that file.
"""

from __future__ import annotations

import os
import subprocess
import sys

import msgpack
import numpy as np
import pytest
import zenoh

from _recorder_net import recorder_net
from conftest import ROOT, run_cli
from pathmod.scenes import load_scene
from recorder import episode_file as ef
from services.net import capture as messages
from recorder.finalize import load_episode
from services.net.keys import Keys
from services.net.procs import wait_until


def wait_for(pred, timeout=30.0, step=0.02):
    v = wait_until(pred, timeout, step)
    assert v, "timed out"
    return v


class Raw:
    """A device session's bytes, with its own token (the zenoh attachment a real device sends)."""

    def __init__(self, session, name, run=1):
        sc = load_scene("walls")
        self.name, self.s, self.token = name, session, os.urandom(16)
        self.info = messages.device_info(name, "walls", sc.space.describe(), 1000.0, "test", "tester", run=run)
        self.q = np.array(sc.start)

    def put(self, seq, events=()):
        ev = [dict(e, info=self.info) if e.get("event") == "start" else e for e in events]
        raw = messages.encode_sample(self.name, seq, 0, 0, self.q, 0, ev)
        self.s.put(Keys().teleop(self.name, "state"), raw, attachment=self.token,
                   congestion_control=zenoh.CongestionControl.BLOCK)


def store_fds(store: str) -> int:
    """Descriptors of this process open on files under ``store``."""
    n = 0
    for fd in os.listdir("/proc/self/fd"):
        try:
            if os.readlink(f"/proc/self/fd/{fd}").startswith(os.path.realpath(store)):
                n += 1
        except OSError:
            pass
    return n


def done_of(rec, device):
    return [e for e in rec.done.values() if e.get("device") == device]


# --- descriptors -----------------------------------------------------------------------------
def test_open_episodes_do_not_hold_a_descriptor_each(tmp_path):
    """200 started episodes (200 device sessions) hold at most the pool's 32 descriptors; each
    held one before (1,000 reached EMFILE and took zenoh down: issue 23). Their samples are all
    in their files once written."""
    store = str(tmp_path / "store")
    with recorder_net(store, live_repair=False) as net:
        rec = net["rec"]
        devs = [Raw(net["dev"], f"fd-{i}") for i in range(200)]
        for d in devs:
            d.put(0, [{"event": "start"}])
        wait_for(lambda: len(rec.status()["episodes_active"]) == 200)
        for d in devs:
            d.put(1)
        wait_for(lambda: rec.counters["stored"] >= 400)
        assert store_fds(store) <= 32, store_fds(store)  # the pool (RecorderSettings.open_files)
        for d in devs:
            d.put(2, [{"event": "stop"}])
        wait_for(lambda: len([e for e in rec.done.values() if e.get("status") == "complete"]) == 200, 60)
        assert all(e["samples"] == 3 and e["lost"] == 0 for e in rec.done.values())
        assert rec.counters["internal_errors"] == 0, list(rec.errors)


def test_the_file_pool_gives_back_descriptors_at_emfile(tmp_path):
    """A pool out of process descriptors closes its own and tries once more, instead of failing."""
    import resource
    pool = ef.FilePool(limit=1000)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    ws = []
    code = (
        "import resource, os, sys\n"
        "sys.path.insert(0, %r)\n"
        "from recorder import episode_file as ef\n"
        "resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64))\n"
        "pool = ef.FilePool(limit=1000)\n"
        "ws = [ef.EpisodeWriter(os.path.join(%r, f'e{i}.rec'), pool=pool) for i in range(200)]\n"
        "for w in ws:\n"
        "    w.append(ef.SAMPLE, b'x'); w.flush()\n"
        "print(len(pool), sum(os.path.getsize(w.filename) for w in ws))\n") % (ROOT, str(tmp_path))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    held, size = map(int, r.stdout.split())
    assert held < 64 and size == 200 * len(ef.frame(ef.SAMPLE, b"x"))
    del pool, ws, soft, hard


# --- a full disk -----------------------------------------------------------------------------
@pytest.fixture
def small_disk(tmp_path):
    """A 6 MB tmpfs; yields (dir, fill, free): fill() writes zeros until ENOSPC, free() deletes them."""
    d = tmp_path / "disk"
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(d)], capture_output=True, text=True)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip() or r.returncode}")
    filler = d / "filler"

    def fill():
        from benchmarks.support.faults import fill_to_the_last_byte
        fill_to_the_last_byte(str(filler))  # to the last byte: a full disk is full

    def free():
        os.unlink(filler)
    try:
        yield str(d), fill, free
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def test_a_disk_that_fills_at_an_episodes_end_loses_nothing(small_disk):
    """The disk fills while an episode ends: its samples wait in memory, the episode stays listed,
    status and the errors say disk full (never ``internal``), ``stored`` counts only what is on
    disk; once space returns the episode is written and finalised with every sample, and its file
    ends in a clean footer (issue 23: the episode dropped out of list, 39,564 of 60,001 samples
    were finalised with lost 0 and a torn record)."""
    disk, fill, free = small_disk
    store = os.path.join(disk, "store")
    with recorder_net(store, live_repair=False) as net:
        rec, d = net["rec"], Raw(net["dev"], "full-end")
        d.put(0, [{"event": "start"}])
        for seq in range(1, 500):
            d.put(seq)
        wait_for(lambda: rec.counters["stored"] >= 500)
        fill()
        for seq in range(500, 3000):
            d.put(seq)
        d.put(3000, [{"event": "stop"}])
        wait_for(lambda: rec.status()["store"]["state"] == "disk_full")
        # the stopped episode is listed while it cannot be written
        listed = wait_for(lambda: [e for e in rec.status()["episodes_active"] if e["device"] == "full-end"])
        assert listed[0]["status"] in ("writing", "closing", "recording"), listed
        st = rec.status()
        assert st["internal_errors"] == 0 and st["disk_full"] >= 1, list(rec.errors)
        assert st["stored"] < 3001 and st["store"]["held_samples"] > 0
        assert any("disk full" in e or "No space" in e for e in rec.errors)
        assert not done_of(rec, "full-end")
        free()
        (ep,) = wait_for(lambda: [e for e in done_of(rec, "full-end") if e.get("status") == "complete"], 30)
        assert ep["samples"] == 3001 and ep["lost"] == 0, ep
        assert rec.status()["store"]["state"] == "ok" and rec.counters["stored"] == 3001
        res = ef.read_records(os.path.join(store, ep["episode"], "episode.rec"))
        assert res.torn_bytes == 0 and res.records[-1][0] == ef.FOOTER
        assert rec.counters["internal_errors"] == 0, list(rec.errors)


def test_a_device_says_when_its_recorders_disk_is_full(small_disk):
    """The device's watch reads each recorder's status and tells the operator when the store is
    full and when it is writable again (its status query named the recorder id ``*`` with the
    id rule, which refuses wildcards: the error was swallowed and nothing was ever said)."""
    import threading

    from recorder.devices import make_device
    from recorder.teleop import teleop
    disk, fill, free = small_disk
    said: list = []
    with recorder_net(os.path.join(disk, "store"), live_repair=False) as net:
        rec = net["rec"]
        t = threading.Thread(target=teleop, args=(net["dev"], make_device("scripted", load_scene("walls"), seed=1,
                                                                           duration=6.0), "watch-full"),
                             kwargs=dict(linger=0.5, feedback=False, warn=said.append), daemon=True)
        t.start()
        wait_for(lambda: rec.counters["stored"] >= 200)
        fill()
        wait_for(lambda: any("disk full" in m for m in said), 20)
        free()
        wait_for(lambda: any("store writable again" in m for m in said), 20)
        t.join(30)
        (ep,) = wait_for(lambda: [e for e in done_of(rec, "watch-full") if e.get("status") == "complete"], 30)
        assert ep["lost"] == 0, ep


def test_beyond_the_memory_bound_a_full_disk_loses_samples_and_says_so(small_disk):
    """With only ~40 samples' worth of memory for a full disk, the rest are lost and counted as
    lost, in the summary and as GAP records, never reported as stored."""
    disk, fill, free = small_disk
    store = os.path.join(disk, "store")
    with recorder_net(store, live_repair=False, max_held_bytes=4000) as net:
        rec, d = net["rec"], Raw(net["dev"], "full-bound")
        d.put(0, [{"event": "start"}])
        wait_for(lambda: rec.counters["stored"] >= 1)
        fill()
        for seq in range(1, 1000):
            d.put(seq)
        d.put(1000, [{"event": "stop"}])
        wait_for(lambda: rec.counters["lost_disk_full"] > 0 and rec.counters["received"] >= 1001)
        free()
        (ep,) = wait_for(lambda: [e for e in done_of(rec, "full-bound") if e.get("status") == "complete"], 30)
        lost = rec.counters["lost_disk_full"]
        assert 0 < lost < 1001 and ep["lost"] == lost and ep["samples"] + lost == 1001, (ep, lost)
        data = load_episode(os.path.join(store, ep["episode"], "episode.rec"))
        assert sum(g["to"] - g["from"] + 1 for g in data["gaps"]) == lost
        assert all(g.get("reason") == "disk full" for g in data["gaps"])
        assert rec.counters["internal_errors"] == 0


# --- bad stores --------------------------------------------------------------------------------
def test_a_store_that_cannot_be_written_is_one_line_and_exit_2(tmp_path):
    f = tmp_path / "a-file"
    f.write_text("x")
    p = run_cli("serve", "recorder", "--store", f, "-e", "tcp/127.0.0.1:1", timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "not a directory" in p.stderr
    ro = tmp_path / "ro"
    ro.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(ro)], capture_output=True, text=True)
    if r.returncode:
        pytest.skip(f"cannot mount a read-only tmpfs: {r.stderr.strip()}")
    try:
        p = run_cli("serve", "recorder", "--store", ro, "-e", "tcp/127.0.0.1:1", timeout=60)
        assert p.returncode == 2 and "not writable" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    finally:
        subprocess.run(["umount", "-l", str(ro)], capture_output=True)


def test_symlinks_planted_in_the_store_are_refused(tmp_path):
    """An unfinished 'episode' whose folder (or file) is a link outside the store is left alone:
    recovery used to truncate and append to the file the link pointed at."""
    outside = tmp_path / "outside"
    outside.mkdir()
    victim = outside / "episode.rec"
    victim.write_bytes(ef.frame(ef.HEADER, msgpack.packb({"episode": "x"})) + b"torn!")
    before = victim.read_bytes()
    store = tmp_path / "store"
    (store / "linked-file").mkdir(parents=True)
    os.symlink(outside, store / "linked-dir")
    os.symlink(victim, store / "linked-file" / "episode.rec")
    with recorder_net(str(store), live_repair=False) as net:
        errs = list(net["rec"].errors)
    assert victim.read_bytes() == before
    assert sum("symbolic link" in e for e in errs) == 2, errs


# --- gaps as ranges ----------------------------------------------------------------------------
def test_gaps_match_a_set_of_numbers():
    import random
    from recorder.service.gaps import Gaps
    rnd = random.Random(7)
    for _ in range(200):
        g, ref = Gaps(), set()
        for _ in range(40):
            a = rnd.randrange(200)
            b = a + rnd.randrange(30)
            op = rnd.random()
            if op < 0.5:
                g.add(a, b)
                ref.update(range(a, b + 1))
            elif op < 0.8:
                g.remove(a, b)
                ref.difference_update(range(a, b + 1))
            else:
                g.discard(a)
                ref.discard(a)
            lo = rnd.randrange(200)
            hi = lo + rnd.randrange(60)
            assert [x for r in g.within(lo, hi) for x in range(r[0], r[1] + 1)] == sorted(x for x in ref if lo <= x <= hi)
            assert len(g) == len(ref) and g.any_in(lo, hi) == any(lo <= x <= hi for x in ref)
            assert (a in g) == (a in ref)


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


def test_far_sequence_jumps_cost_a_range_each_not_a_number_each(tmp_path):
    """20 samples whose numbers jump by 299,999 each: 6 million missing numbers, kept as 20 ranges
    (a set of them grew the recorder by hundreds of MB: issue 23); all of them end up lost,
    counted, as 20 GAP records."""
    with recorder_net(str(tmp_path), live_repair=False, recovery_timeout=0.3, recovery_retries=1) as net:
        rec, d = net["rec"], Raw(net["dev"], "jumper")
        rss0 = _rss_mb()
        d.put(0, [{"event": "start"}])
        for k in range(1, 21):
            d.put(k * 299_999)
        wait_for(lambda: rec.counters["received"] >= 21)
        assert _rss_mb() - rss0 < 100
        assert len(rec.streams["jumper"].missing.ranges()) <= 20
        d.put(20 * 299_999 + 1, [{"event": "stop"}])
        (ep,) = wait_for(lambda: [e for e in rec.done.values() if e.get("device") == "jumper"], 60)
        assert ep["samples"] == 22 and ep["lost"] == 20 * 299_998, ep
        assert len(load_episode(os.path.join(str(tmp_path), ep["episode"], "episode.rec"))["gaps"]) == 20
