"""The follower's query payloads: `reset_scene` requests (untrusted input) and the hand-off of a
recover / reset request from a zenoh callback thread to the control thread."""

from __future__ import annotations

import json
import threading

MAX_SEED = 2**31 - 1


def parse_reset_request(raw: bytes) -> tuple[int | None, str | None]:
    """(seed or None for a fresh one, error) of an untrusted `reset_scene` query payload."""
    if not raw.strip():
        return None, None
    if len(raw) > 256:
        return None, "reset_scene payload longer than 256 bytes"
    try:
        obj = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        return None, 'reset_scene payload is not JSON; send {"seed": <0..2^31-1>} or nothing'
    if not isinstance(obj, dict) or set(obj) - {"seed"}:
        return None, 'reset_scene payload must be {"seed": <int>} (or empty)'
    seed = obj.get("seed")
    if seed is None:
        return None, None
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        return None, f"seed must be an integer in [0, {MAX_SEED}], got {seed!r}"
    return seed, None


class _RecoverRequest:
    def __init__(self):
        self.done = threading.Event()
        self.result: dict = {}
