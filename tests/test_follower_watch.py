"""Replay's judgement of follower/status: others' refusals are never held against us."""

from __future__ import annotations

import time

from ar_puppeteer.recorder.follower_watch import StatusWatch


class _Client:
    """A status source with the fields replay reads (the judgement is pure arithmetic)."""

    sender_hex = "ab" * 16

    def __init__(self, status: dict):
        self._status = status

    def status(self, timeout_s: float = 1.0) -> dict:
        return self._status


def _status(**rejected) -> dict:
    return {"commands_accepted": 0, "rejected": dict(rejected), "bound_leader": "ab" * 16,
            "holding": False, "last_reject_reason": next(iter(rejected), None),
            "last_reject_detail": ""}


def test_forged_and_foreign_commands_do_not_abort_a_replay_but_our_refusals_do():
    watch = StatusWatch(_Client(_status()))
    since = time.monotonic() - 1.0
    forged = _status(auth=900, sender=300)
    assert watch.refused(100, since, forged) is None
    ours = _status(auth=900, step=80)
    verdict = watch.refused(100, since, ours)
    assert verdict is not None and "80 of our 100" in verdict
