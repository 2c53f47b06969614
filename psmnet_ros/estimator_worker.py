"""A worker thread in front of a slow estimator, with a latest-only hand-off.

At most one job waits while the estimator runs; a newer job replaces it and the replaced one
is counted as dropped. A queue in front of a slow model would only grow a lag.
"""
from __future__ import annotations

import threading
from typing import Any, Callable, Optional


class EstimatorWorker:
    """Runs ``process(job)`` on its own thread, for the latest submitted job only."""

    def __init__(self, process: Callable[[Any], None], on_error: Optional[Callable[[Any, BaseException], None]] = None,
                 name: str = "psmnet-estimator") -> None:
        self._process = process
        self._on_error = on_error
        self._cond = threading.Condition()
        self._pending: Any = None
        self._has_pending = False
        self._busy = False
        self._stop = False
        self.dropped = 0
        self.processed = 0
        self.failed = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, job: Any) -> bool:
        """Hand over ``job``; returns True when it replaced (dropped) an older pending job."""
        with self._cond:
            if self._stop:
                raise RuntimeError("estimator worker has been stopped")
            replaced = self._has_pending
            if replaced:
                self.dropped += 1
            self._pending, self._has_pending = job, True
            self._cond.notify_all()
        return replaced

    @property
    def busy(self) -> bool:
        with self._cond:
            return self._busy or self._has_pending

    def wait_idle(self, timeout: Optional[float] = None) -> bool:
        """Block until nothing is pending or running; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: not (self._busy or self._has_pending), timeout)

    def stop(self, timeout: Optional[float] = 5.0) -> bool:
        """Stop after the running job (a pending one is discarded); True when the thread ended."""
        with self._cond:
            self._stop = True
            if self._has_pending:
                self._pending, self._has_pending = None, False
            self._cond.notify_all()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)
        return not self._thread.is_alive()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._stop or self._has_pending)
                if self._stop:
                    self._cond.notify_all()
                    return
                job, self._pending, self._has_pending = self._pending, None, False
                self._busy = True
            try:
                self._process(job)
                ok = True
            except BaseException as exc:  # noqa: BLE001 - a bad job must not end the thread
                ok = False
                if self._on_error is not None:
                    try:
                        self._on_error(job, exc)
                    except Exception:  # noqa: BLE001
                        pass
            with self._cond:
                self._busy = False
                if ok:
                    self.processed += 1
                else:
                    self.failed += 1
                self._cond.notify_all()
