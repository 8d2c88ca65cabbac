"""Operators as their own processes (benchmarks.support.operators), as ``pathmod bench streaming``
records: each scripted operator a ``pathmod teleop`` process with its realtime pacing and
feedback, into a recorder process over real loopback zenoh; a couple of seconds per episode."""

from __future__ import annotations

import pytest

from benchmarks.recorder import stored_counts
from benchmarks.streaming import record, recorder_bus
from benchmarks.support.operators import OperatorRun, run_operators


def test_two_operator_processes_record_whole_episodes_with_nothing_lost(tmp_path):
    store = str(tmp_path / "rec")
    with recorder_bus(store) as port:
        got = record(port, store, ["walls", "hook_rigid"], [1], 2.0, lambda m: None)
    for scene in ("walls", "hook_rigid"):
        (summ,) = got[scene]
        op = summ["operator"]
        n = op["samples"]
        # feedback slows the operator in contact: an episode can last longer than its 2 s
        assert n >= 2000 and op["ticks"] == n and op["published"] == n
        assert 0 <= op["late_ticks"] <= n and op["seconds"] > 0 and "realtime" in op
        # the episode is complete: every sequence number the process sent, in order, none lost
        assert summ["recorded"] and not summ["interrupted"], summ
        assert (summ["samples"], summ["seq_first"], summ["seq_last"], summ["lost"], summ["gaps"]) == (n, 0, n - 1, 0, [])
        assert summ["live_repair"]["accepted"] and summ["repair_ready_ms"] >= 0
        # and so say the episode files themselves
        counts = stored_counts(store, {summ["device"]: n})["per_device"][summ["device"]]
        assert (counts["stored"], counts["lost"], counts["duplicates"], counts["unexpected"]) == (n, 0, 0, 0)


def test_an_operator_process_that_fails_is_reported_with_its_error(tmp_path):
    with pytest.raises(RuntimeError, match="unknown scene|no_such_scene"):
        run_operators([OperatorRun("no_such_scene", "bad-scene")], 1, str(tmp_path), timeout=60)
