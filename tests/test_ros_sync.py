"""The approximate-time synchroniser (message_filters' policy, callback outside the lock), without ROS."""
from __future__ import annotations

import threading

import pytest

from psmnet_ros.estimator_worker import EstimatorWorker
from psmnet_ros.sync import NS_PER_S, ApproximateTimeSynchronizer

MS = 1_000_000


def _collect(n=3, **kw):
    out = []
    sync = ApproximateTimeSynchronizer(n, lambda *m: out.append(m), **kw)
    return sync, out


def test_matches_one_of_each_and_deletes_matched():
    sync, out = _collect(slop=0.05)
    assert not sync.add(0, 1 * NS_PER_S, "a1")
    assert not sync.add(1, 1 * NS_PER_S + 10 * MS, "b1")
    assert sync.add(2, 1 * NS_PER_S + 20 * MS, "p1")
    assert out == [("a1", "b1", "p1")]
    assert sync.queue_lengths() == [0, 0, 0]


def test_nearest_candidates_are_chosen():
    sync, out = _collect(n=2, slop=0.1)
    sync.add(1, 1000 * MS, "far")
    sync.add(1, 1080 * MS, "near")
    sync.add(0, 1090 * MS, "pivot")
    assert out == [("pivot", "near")]
    assert sync.queue_lengths() == [0, 1]  # the unmatched one stays queued


def test_slop_is_strict():
    sync, out = _collect(n=2, slop=0.05)
    sync.add(0, 0, "a")
    sync.add(1, 50 * MS, "b")  # spread == slop: not accepted
    assert out == []
    sync.add(1, 49 * MS, "c")
    assert out == [("a", "c")]


def test_spread_of_the_whole_combination_counts():
    # each candidate is within slop of the pivot, but not of each other
    sync, out = _collect(n=3, slop=0.05)
    sync.add(0, 0, "a")
    sync.add(1, 40 * MS, "b")
    sync.add(2, -40 * MS, "c")
    assert out == []
    sync.add(2, 30 * MS, "d")
    assert out == [("a", "b", "d")]


def test_queue_size_bounds_each_input_oldest_dropped():
    sync, out = _collect(n=2, slop=0.01, queue_size=3)
    for i in range(5):
        sync.add(0, i * NS_PER_S, f"a{i}")
    assert sync.queue_lengths() == [3, 0]
    assert sync.evicted == 2
    sync.add(1, 0, "b0")  # a0 was evicted: no match
    assert out == []
    sync.add(1, 4 * NS_PER_S, "b4")
    assert out == [("a4", "b4")]


def test_reset_when_clock_jumps_backwards():
    sync, out = _collect(n=2, slop=0.05)
    assert not sync.note_time(10 * NS_PER_S)
    sync.add(0, 10 * NS_PER_S, "a")
    assert not sync.note_time(11 * NS_PER_S)
    assert sync.note_time(2 * NS_PER_S)  # looped bag
    assert sync.resets == 1
    assert sync.queue_lengths() == [0, 0]
    sync.add(1, 10 * NS_PER_S, "b")
    assert out == []


def test_callback_runs_outside_the_lock():
    seen = {}

    def callback(*msgs):
        seen["locked"] = sync._lock.locked()
        # feeding the synchroniser again from its own callback must not deadlock
        seen["nested"] = sync.add(0, 99 * NS_PER_S, "again")

    sync = ApproximateTimeSynchronizer(2, callback, slop=0.05)
    sync.add(0, 0, "a")
    done = threading.Event()
    threading.Thread(target=lambda: (sync.add(1, 0, "b"), done.set()), daemon=True).start()
    assert done.wait(5.0), "callback deadlocked on the synchroniser lock"
    assert seen == {"locked": False, "nested": False}


def test_runtime_reconfigure_and_validation():
    sync, out = _collect(n=2, slop=0.01, queue_size=5)
    for i in range(5):
        sync.add(0, i * NS_PER_S, i)
    sync.configure(queue_size=2, slop=0.5)
    assert sync.queue_lengths() == [2, 0]
    sync.add(1, 4 * NS_PER_S + 400 * MS, "b")
    assert out == [(4, "b")]
    with pytest.raises(ValueError):
        ApproximateTimeSynchronizer(2, print, slop=0.0)
    with pytest.raises(ValueError):
        ApproximateTimeSynchronizer(2, print, queue_size=0)


def test_worker_is_latest_only_and_counts_drops():
    gate = threading.Event()
    done = []

    def process(job):
        gate.wait(5.0)
        done.append(job)

    worker = EstimatorWorker(process)
    try:
        assert not worker.submit(1)
        # wait until job 1 is running, then queue 2 and replace it with 3
        for _ in range(500):
            if not worker._has_pending:
                break
            threading.Event().wait(0.01)
        assert not worker.submit(2)
        assert worker.submit(3)
        gate.set()
        assert worker.wait_idle(5.0)
        assert done == [1, 3]
        assert worker.dropped == 1
    finally:
        assert worker.stop()


def test_worker_survives_a_failing_job():
    errors = []

    def process(job):
        if job == "bad":
            raise RuntimeError("boom")

    worker = EstimatorWorker(process, on_error=lambda job, exc: errors.append((job, str(exc))))
    try:
        worker.submit("bad")
        assert worker.wait_idle(5.0)
        worker.submit("good")
        assert worker.wait_idle(5.0)
        assert errors == [("bad", "boom")]
        assert (worker.processed, worker.failed) == (1, 1)
    finally:
        worker.stop()


def test_far_future_stamps_cannot_squat_in_a_full_queue():
    """Ten anchors stamped decades ahead fill the anchor queue; good pairs sent afterwards must still match
    (the oldest-stamp-first eviction of message_filters would evict each new good message instead)."""
    sync, out = _collect(n=3, slop=0.05, queue_size=10)
    year_2038 = 2_145_000_000 * NS_PER_S
    for i in range(10):
        sync.add(0, year_2038 + i * NS_PER_S, f"squatter{i}")
    for k in range(3):
        t = (100 + k) * NS_PER_S
        sync.add(0, t, f"a{k}")
        sync.add(1, t, f"b{k}")
        sync.add(2, t, f"p{k}")
    assert out == [(f"a{k}", f"b{k}", f"p{k}") for k in range(3)]
    assert sync.evicted == 1 and sync.evicted_by_input == [1, 0, 0]  # one squatter made room


def test_eviction_is_by_arrival_so_old_bags_still_replay():
    # past stamps (a replayed bag) arriving in order behave as before: the earliest arrival goes first
    sync, out = _collect(n=2, slop=0.01, queue_size=2)
    for i in range(3):
        sync.add(0, (10 + i) * NS_PER_S, f"a{i}")
    assert sync.queue_lengths() == [2, 0] and sync.evicted == 1
    sync.add(1, 12 * NS_PER_S, "b2")
    assert out == [("a2", "b2")]


def test_duplicate_stamps_are_counted_and_the_newest_kept():
    sync, out = _collect(n=2, slop=0.01, queue_size=3)
    sync.add(0, 5 * NS_PER_S, "first")
    sync.add(0, 5 * NS_PER_S, "second")
    assert sync.replaced == 1 and sync.replaced_by_input == [1, 0]
    sync.add(1, 5 * NS_PER_S, "b")
    assert out == [("second", "b")]
