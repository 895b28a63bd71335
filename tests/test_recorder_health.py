"""The recorder's per-frame judgement: leader statuses judged by when they were made."""

from __future__ import annotations

import pytest
from ar_puppeteer.recorder.health import FLAGS, Judgement, SenderClock, frame_flags

J = Judgement()


def flags(**kw) -> dict[str, bool]:
    args = dict(late_s=0.0, period_s=1 / 30, state_age_s=0.01, follower_token=True, command_age_s=0.01,
                leader_age_s=0.05, leader={"streaming": True, "locked": False}, leader_ever=True)
    args.update(kw)
    return dict(zip(FLAGS, frame_flags(J, **args)))


def test_sender_clock_takes_the_fastest_transit_as_no_delay():
    c = SenderClock()
    offset = 3_000_000_000                         # sender's wall clock 3 s behind ours
    assert c.made_at(100.0, 10**12, 10**12 - offset - 2_000_000) == pytest.approx(100.0)
    # the same offset, but 0.4 s longer in transit: queued in a stalled router
    assert c.made_at(101.0, 10**12 + 10**9, 10**12 + 10**9 - offset - 402_000_000) == pytest.approx(100.6)
    assert c.made_at(102.0, 5, None) == 102.0      # no stamp: judged on arrival


def test_a_status_written_before_the_follower_came_back_cannot_unlock():
    assert not flags()["locked"] and flags()["streaming"]
    f = flags(leader_predates_loss=True)
    assert f["locked"] and not f["streaming"]
    # the recorder's own view of a lost follower locks whatever the leader says
    f = flags(state_age_s=0.3)
    assert f["locked"] and f["comms_lost"] and f["state_stale"]


def test_a_status_that_spent_long_in_transit_is_stale():
    f = flags(leader_age_s=0.6)
    assert f["leader_stale"] and f["locked"] and not f["streaming"]
