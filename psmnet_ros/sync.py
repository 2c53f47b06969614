"""Approximate-time synchronisation of several message streams by header stamp.

A port of the policy of message_filters' Python ``ApproximateTimeSynchronizer``
(ROS 2 Jazzy), written without ROS so it can be tested alone and shared by the
node and the bag replay:

- each input keeps a dict ``stamp -> message``, bounded by ``queue_size``;
- a new message is the pivot: for every other input, the stamps within
  ``slop`` of the pivot are candidates, nearest first;
- the first combination (in that order) whose spread ``max - min`` is strictly
  below ``slop`` is emitted, and its entries are deleted from their queues.

Unlike the original, the callback runs after the lock is released, so a slow
consumer never blocks the inputs (or deadlocks when it feeds messages back), and a
full queue drops its earliest *arrival*, not its oldest stamp: with oldest-stamp
eviction a few messages stamped far in the future, sent once, stay queued for good
and each new (older-stamped) good message is the one evicted, so nothing ever
matches again. For streams that arrive in stamp order (live cameras, replayed
bags) the two rules drop the same message. A second message with a stamp already
queued on its input replaces the first (counted in ``replaced``).
Stamps are integer nanoseconds so that equality is exact.
"""
from __future__ import annotations

import itertools
import threading
from typing import Any, Callable, Dict, List, Optional, Sequence

NS_PER_S = 1_000_000_000


def stamp_to_ns(stamp: Any) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time`` (rclpy or rosbags message)."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def valid_stamp_ns(stamp: Any) -> int:
    """:func:`stamp_to_ns` of a stamp a ROS clock can make; ValueError otherwise (nanosec outside
    [0, 1e9) or sec < 0), which would come back as a different stamp on the outputs."""
    sec, nanosec = int(stamp.sec), int(stamp.nanosec)
    if not 0 <= nanosec < NS_PER_S or sec < 0:
        raise ValueError(f"header stamp sec={sec} nanosec={nanosec} is not a valid time "
                         "(nanosec must be in [0, 999999999], sec >= 0)")
    return sec * NS_PER_S + nanosec


class ApproximateTimeSynchronizer:
    """Match one message from each of ``n_inputs`` streams whose stamps lie within ``slop`` seconds.

    ``callback(*messages)`` receives one message per input, in input order, and is called
    outside the internal lock (on the thread that called :meth:`add`).
    """

    def __init__(
        self,
        n_inputs: int,
        callback: Callable[..., None],
        queue_size: int = 10,
        slop: float = 0.1,
    ) -> None:
        if n_inputs < 1:
            raise ValueError(f"n_inputs must be >= 1, got {n_inputs}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        if not slop > 0.0:
            raise ValueError(f"slop must be > 0 seconds, got {slop}")
        self._callback = callback
        self._queue_size = int(queue_size)
        self._slop_ns = int(round(float(slop) * NS_PER_S))
        self._queues: List[Dict[int, Any]] = [dict() for _ in range(n_inputs)]
        self._lock = threading.Lock()
        self._last_time_ns: Optional[int] = None
        self.matched = 0
        self.resets = 0
        self.evicted = 0
        self.evicted_by_input = [0] * n_inputs
        self.replaced = 0
        self.replaced_by_input = [0] * n_inputs

    @property
    def slop(self) -> float:
        return self._slop_ns / NS_PER_S

    @property
    def queue_size(self) -> int:
        return self._queue_size

    def configure(self, slop: Optional[float] = None, queue_size: Optional[int] = None) -> None:
        """Change slop and/or queue size at run time (queues shrink to the new bound)."""
        with self._lock:
            if slop is not None:
                if not slop > 0.0:
                    raise ValueError(f"slop must be > 0 seconds, got {slop}")
                self._slop_ns = int(round(float(slop) * NS_PER_S))
            if queue_size is not None:
                if queue_size < 1:
                    raise ValueError(f"queue_size must be >= 1, got {queue_size}")
                self._queue_size = int(queue_size)
                for i in range(len(self._queues)):
                    self._trim(i)

    def queue_lengths(self) -> List[int]:
        with self._lock:
            return [len(q) for q in self._queues]

    def reset(self) -> None:
        """Forget every queued message (for example after the clock jumped backwards)."""
        with self._lock:
            for q in self._queues:
                q.clear()
            self.resets += 1

    def note_time(self, now_ns: int) -> bool:
        """Tell the synchroniser the current clock time; resets and returns True when it went backwards."""
        with self._lock:
            jumped = self._last_time_ns is not None and now_ns < self._last_time_ns
            self._last_time_ns = int(now_ns)
            if jumped:
                for q in self._queues:
                    q.clear()
                self.resets += 1
        return jumped

    def _trim(self, index: int) -> None:
        queue = self._queues[index]
        while len(queue) > self._queue_size:
            del queue[next(iter(queue))]  # dicts keep insertion order: the earliest arrival
            self.evicted += 1
            self.evicted_by_input[index] += 1

    def add(self, index: int, stamp_ns: int, msg: Any) -> bool:
        """Add ``msg`` with stamp ``stamp_ns`` (int nanoseconds) to input ``index``.

        Returns True when it completed a match (the callback has then been called).
        """
        if not 0 <= index < len(self._queues):
            raise IndexError(f"input index {index} out of range 0..{len(self._queues) - 1}")
        stamp_ns = int(stamp_ns)
        matched: Optional[Sequence[Any]] = None
        with self._lock:
            mine = self._queues[index]
            if stamp_ns in mine:  # re-inserted below, so it counts as the newest arrival
                self.replaced += 1
                self.replaced_by_input[index] += 1
                del mine[stamp_ns]
            mine[stamp_ns] = msg
            self._trim(index)
            matched = self._match(index, stamp_ns)
            if matched is not None:
                self.matched += 1
        if matched is None:
            return False
        self._callback(*matched)
        return True

    def _match(self, index: int, pivot: int) -> Optional[List[Any]]:
        """Find and remove the first combination around ``pivot``; caller holds the lock."""
        slop = self._slop_ns
        candidates: List[List[int]] = []
        for i, q in enumerate(self._queues):
            if i == index:
                continue
            near = sorted((s for s in q if abs(s - pivot) <= slop), key=lambda s: abs(s - pivot))
            if not near:
                return None
            candidates.append(near)
        for combo in itertools.product(*candidates):
            stamps = list(combo)
            stamps.insert(index, pivot)
            if max(stamps) - min(stamps) < slop:
                msgs = [q.pop(s) for q, s in zip(self._queues, stamps)]
                return msgs
        return None
