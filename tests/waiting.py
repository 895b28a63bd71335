"""Polling for a condition in tests: bounded, with a message that says what never happened."""

from __future__ import annotations

import time


def wait_until(predicate, timeout_s: float = 5.0, what: str = "condition", poll_s: float = 0.02):
    """Return the first truthy value of `predicate()`; AssertionError after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
