"""services/admission.FairQueue on its own: the order it serves identities in, its bounds, and
``take``, which a spare worker uses to serve only identities with nothing running."""

import queue

import pytest

from services.admission import FairQueue, OverQuota, QueueFull


def test_get_serves_the_identity_served_longest_ago_first():
    q = FairQueue(limit=10, per_identity=4, budget_s=100)
    for job in ("a1", "a2", "a3"):
        q.put("a", job, 1.0)
    q.put("b", "b1", 1.0)
    assert [q.get(0.1)[1] for _ in range(4)] == ["a1", "b1", "a2", "a3"]
    with pytest.raises(queue.Empty):
        q.get(0.01)


def test_take_serves_only_the_identities_allowed_fairly_and_never_waits():
    q = FairQueue(limit=10, per_identity=4, budget_s=100)
    q.put("hog", "h1", 1.0)
    assert q.take(lambda i: i != "hog") is None  # nothing else waits: None at once
    q.put("x", "x1", 1.0)
    q.put("y", "y1", 1.0)
    q.put("x", "x2", 1.0)
    assert q.take(lambda i: i != "hog")[1] == "x1"
    assert q.take(lambda i: i != "hog")[1] == "y1"  # x was served since: y first
    assert q.waiting() == ["hog", "x"] and q.qsize() == 2
    assert q.get(0.1)[1] == "h1"  # never served: before x, served once


def test_bounds_whole_queue_per_identity_waiting_and_budget_in_flight():
    q = FairQueue(limit=3, per_identity=2, budget_s=5.0)
    q.put("a", "a1", 2.0)
    q.put("a", "a2", 2.0)
    with pytest.raises(OverQuota, match="2 requests queued"):
        q.put("a", "a3", 1.0)
    q.get(0.1)  # a1 runs: still 4 s in flight
    with pytest.raises(OverQuota, match="4 s of repair budget in flight"):
        q.put("a", "a3", 2.0)
    q.done("a", 2.0)
    q.put("a", "a3", 2.0)
    q.put("b", "b1", 1.0)
    with pytest.raises(QueueFull):
        q.put("c", "c1", 1.0)
