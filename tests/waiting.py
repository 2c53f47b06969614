"""Polling for the ROS tests: a condition that other threads make true."""
from __future__ import annotations

import time
from typing import Callable


def wait_for(cond: Callable[[], bool], timeout: float = 10.0) -> bool:
    """True as soon as ``cond()`` is, polling every 10 ms; its last value after ``timeout`` seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()
