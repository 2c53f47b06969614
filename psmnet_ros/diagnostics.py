"""Counters, rates and latency percentiles of the node, and their DiagnosticArray message."""
from __future__ import annotations

import threading
import time
from collections import Counter, deque
from typing import Any, Deque, Dict, List, Optional, Tuple

import numpy as np

from psmnet_ros.msg_types import MsgTypes
from psmnet_ros.pose_conversion import make_header

OK, WARN, ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels (as bytes in the message)


class RateMeter:
    """Events per second over a sliding window of wall-clock seconds."""

    def __init__(self, window_s: float = 10.0) -> None:
        self._window = float(window_s)
        self._times: Deque[float] = deque()

    def tick(self, now: Optional[float] = None) -> None:
        self._times.append(time.monotonic() if now is None else now)

    def rate(self, now: Optional[float] = None) -> float:
        now = time.monotonic() if now is None else now
        while self._times and now - self._times[0] > self._window:
            self._times.popleft()
        if len(self._times) < 2:
            return 0.0
        span = max(now - self._times[0], 1e-9)
        return (len(self._times) - 1) / span if span > 0 else 0.0


class NodeStats:
    """Thread-safe statistics shared by the subscription callbacks and the worker thread."""

    def __init__(self, window_s: float = 10.0, latency_samples: int = 200, inputs: Tuple[str, ...] = ()) -> None:
        self._lock = threading.Lock()
        # the named inputs are listed from the start, so "received 0" and "lost 0" are visible too
        self.input_rates: Dict[str, RateMeter] = {name: RateMeter(window_s) for name in inputs}
        self._inputs = tuple(inputs)
        self.output_rate = RateMeter(window_s)
        self.pair_rate = RateMeter(window_s)
        self._window = window_s
        self.latency_ms: Deque[float] = deque(maxlen=latency_samples)
        self.estimator_ms: Deque[float] = deque(maxlen=latency_samples)
        self.bad_input: Counter = Counter()
        self.received: Counter = Counter()
        self.pairs = 0
        self.outputs = 0
        self.estimator_errors = 0
        self.qos_incompatible = 0
        self.sync_resets = 0
        self.empty_layouts = 0
        self.lost: Counter = Counter()  # input name -> messages the RMW reported lost in transport
        self.lifecycle_refused = 0  # invalid change_state requests answered with an error
        self.skipped_inactive = 0  # inputs that arrived while the node was not active
        self.discarded_inactive = 0  # estimates finished after a deactivate/cleanup, not published
        self.partner_missing_episodes = 0

    def input(self, name: str) -> None:
        with self._lock:
            self.received[name] += 1
            self.input_rates.setdefault(name, RateMeter(self._window)).tick()

    def pair(self) -> None:
        with self._lock:
            self.pairs += 1
            self.pair_rate.tick()

    def bad(self, kind: str) -> None:
        with self._lock:
            self.bad_input[kind] += 1

    def output(self, latency_ms: float, estimator_ms: float, empty_layout: bool) -> None:
        with self._lock:
            self.outputs += 1
            self.output_rate.tick()
            self.latency_ms.append(float(latency_ms))
            self.estimator_ms.append(float(estimator_ms))
            if empty_layout:
                self.empty_layouts += 1

    def lost_messages(self, name: str, n: int) -> int:
        """Add ``n`` lost messages of input ``name``; returns its total."""
        with self._lock:
            self.lost[name] += int(n)
            return self.lost[name]

    def count(self, attr: str, n: int = 1) -> None:
        with self._lock:
            setattr(self, attr, getattr(self, attr) + n)

    @staticmethod
    def _pct(values: Deque[float], q: float) -> float:
        return float(np.percentile(np.asarray(values), q)) if values else float("nan")

    def snapshot(self, extra: Optional[Dict[str, Any]] = None) -> List[Tuple[str, str]]:
        """(key, value) strings of every figure, in a stable order."""
        with self._lock:
            kv: List[Tuple[str, str]] = []
            for name in sorted(self.input_rates):
                kv.append((f"input_rate_hz/{name}", f"{self.input_rates[name].rate():.3f}"))
                kv.append((f"received/{name}", str(self.received[name])))
            kv.append(("lost_total", str(sum(self.lost.values()))))
            kv += [(f"lost/{k}", str(self.lost[k])) for k in sorted(set(self.lost) | set(self._inputs))]
            kv += [
                ("pair_rate_hz", f"{self.pair_rate.rate():.3f}"),
                ("output_rate_hz", f"{self.output_rate.rate():.3f}"),
                ("pairs_matched", str(self.pairs)),
                ("outputs", str(self.outputs)),
                ("latency_ms_p50", f"{self._pct(self.latency_ms, 50):.2f}"),
                ("latency_ms_p95", f"{self._pct(self.latency_ms, 95):.2f}"),
                ("estimator_ms_p50", f"{self._pct(self.estimator_ms, 50):.2f}"),
                ("estimator_ms_p95", f"{self._pct(self.estimator_ms, 95):.2f}"),
                ("bad_input_total", str(sum(self.bad_input.values()))),
            ]
            kv += [(f"bad_input/{k}", str(v)) for k, v in sorted(self.bad_input.items())]
            kv += [
                ("estimator_errors", str(self.estimator_errors)),
                ("empty_layouts", str(self.empty_layouts)),
                ("qos_incompatible_events", str(self.qos_incompatible)),
                ("sync_resets", str(self.sync_resets)),
                ("lifecycle_refused", str(self.lifecycle_refused)),
                ("skipped_inactive", str(self.skipped_inactive)),
                ("discarded_inactive", str(self.discarded_inactive)),
                ("partner_missing_episodes", str(self.partner_missing_episodes)),
            ]
        for k, v in (extra or {}).items():
            kv.append((k, str(v)))
        return kv


def level_of(stats: NodeStats, model_loaded: bool) -> Tuple[int, str]:
    if not model_loaded:
        return ERROR, "model not loaded"
    if stats.estimator_errors:
        return WARN, f"{stats.estimator_errors} estimator errors"
    if stats.lost:
        return WARN, f"{sum(stats.lost.values())} input messages lost in transport"
    if stats.bad_input:
        return WARN, f"{sum(stats.bad_input.values())} bad inputs skipped"
    return OK, "running"


def make_diagnostic_array(types: MsgTypes, stamp_ns: int, name: str, hardware_id: str, level: int, message: str,
                          values: List[Tuple[str, str]]) -> Any:
    """``diagnostic_msgs/DiagnosticArray`` with one status holding ``values``."""
    KeyValue = types["diagnostic_msgs/msg/KeyValue"]
    status = types["diagnostic_msgs/msg/DiagnosticStatus"](
        level=bytes([level]), name=name, message=message, hardware_id=hardware_id,
        values=[KeyValue(key=k, value=v) for k, v in values],
    )
    return types["diagnostic_msgs/msg/DiagnosticArray"](header=make_header(types, stamp_ns, ""), status=[status])
