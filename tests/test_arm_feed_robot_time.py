"""One arm's feed on the robot timeline (recorder/arm_feed.py `at`), over a real zenoh router:
the state by its stamp, the command by the follower's own receipts where its status lists them
and by arrival + one way where it does not; and the receipts' parser (recorder/receipts.py)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.recorder.arm_feed import ArmFeed, RecordedArm
from ar_puppeteer.recorder.receipts import Receipts
from ar_puppeteer.transport.link import CommandPublisher, JointStatePublisher, LinkConfig, open_session
from ar_puppeteer.wire import joint_state
from ar_puppeteer.wire.attachment import Attachment
from ar_puppeteer.wire.keys import Keys
from conftest import router_link
from waiting import wait_until

KEYS = Keys("puppeteer", "panda")
MS = 1_000_000


def test_receipts_cover_what_statuses_listed_and_refuse_malformed_ones():
    r = Receipts(keep_s=3.0)
    t = 10**18
    assert not r.settled and r.interval_s() is None
    assert r.add_status({"t_ns": t, "commands_received": {"since_ns": t - 1500 * MS, "sender": "ab",
                                                          "seq_ns": [[1, t - 900 * MS], [2, t - 100 * MS]]}})
    assert r.received_ns("ab", 2) == t - 100 * MS and r.received_ns("cd", 2) is None
    assert r.covers(t - 1000 * MS) and r.covers(t) and not r.covers(t + 1)
    assert not r.settled                                  # one status: no interval yet
    r.add_status({"t_ns": t + 500 * MS, "commands_received": {"since_ns": t - 1000 * MS,
                                                              "sender": "ab", "seq_ns": []}})
    assert r.settled and r.interval_s() == pytest.approx(0.5) and r.covers(t + 400 * MS)
    for bad in ({"since_ns": "x", "sender": "ab", "seq_ns": []},
                {"since_ns": t, "sender": "ab", "seq_ns": [[1, 2, 3]]},
                {"since_ns": t, "sender": 5, "seq_ns": []}, {"sender": "ab"}):
        assert not r.add_status({"t_ns": t + 600 * MS, "commands_received": bad})
    assert r.malformed == 4
    old = Receipts()
    old.add_status({"t_ns": t})                           # a follower that does not report them
    assert old.settled and not old.reporting and not old.covers(t)


@pytest.fixture()
def feed(tmp_path):
    link, endpoint = router_link(KEYS, acl=False)
    with open_session(link) as router, \
            open_session(LinkConfig(mode="client", connect=(endpoint,), role="recorder")) as s:
        robot = load_robot("panda")
        f = ArmFeed(s, RecordedArm("", KEYS, robot), probe_period_s=30.0)
        try:
            yield f, router, robot
        finally:
            f.close()


def test_at_takes_states_by_stamp_and_commands_by_receipt_or_by_arrival_plus_one_way(feed):
    f, router, robot = feed
    names = robot.joint_names
    states = JointStatePublisher(router, KEYS.state, names)
    commands = CommandPublisher(router, KEYS, names)
    time.sleep(0.3)                                       # the subscriptions reach the router
    now_ns = time.time_ns()
    # states measured 300, 200 and 100 ms ago (stamps on the robot's clock = ours here)
    for k, ago in enumerate((300, 200, 100)):
        pos = [0.1 * (k + 1)] * 7 + [0.02]
        payload = joint_state.encode_fields(names, pos, [0.0] * 8, [0.0] * 8, now_ns - ago * MS)
        states.put_raw(payload, Attachment(k + 1, now_ns - ago * MS, states.sender).encode())
    sent = []
    for k in range(3):                                    # commands 1, 2, 3, 60 ms apart
        commands.send(np.full(7, 0.5 + 0.1 * k), 0.01)
        sent.append(time.monotonic())
        time.sleep(0.06)
    wait_until(lambda: f.states.received == 3 and f.latest.commands == 3, 5.0, "all arrived")
    mono_of = lambda wall_ns: time.monotonic() - (time.time_ns() - wall_ns) / 1e9   # noqa: E731

    v = f.at(mono_of(now_ns - 150 * MS), 0.0, 0)          # between the 2nd and 3rd state
    np.testing.assert_allclose(v.state.q, 0.2)
    assert v.state_age_s == pytest.approx(0.050, abs=2e-3)
    # no receipts: a command is at the robot one way after it arrived here
    one_way = 0.1
    v = f.at(sent[1] + one_way + 0.03, one_way, 0)
    np.testing.assert_allclose(v.command[:7], 0.6)
    assert not v.command_receipt
    assert v.command_age_s == pytest.approx(0.03, abs=0.02)
    # the follower says command 3 reached it 10 ms after command 2 arrived here and command 2
    # only 250 ms after: its own word wins over the estimate
    arrived = [c[0] for c in f.latest.commands_seen]
    to_wall = lambda m: time.time_ns() - int((time.monotonic() - m) * 1e9)   # noqa: E731
    t2, t3 = to_wall(arrived[1]) + 250 * MS, to_wall(arrived[1]) + 260 * MS
    status = {"t_ns": time.time_ns() + 400 * MS, "commands_received": {
        "since_ns": time.time_ns() - 1000 * MS, "sender": commands.sender_hex,
        "seq_ns": [[1, to_wall(arrived[0])], [2, t2], [3, t3]]}}
    router.put(KEYS.follower_status, json.dumps(status))
    wait_until(lambda: f.receipts.received_ns(commands.sender_hex, 3) is not None, 5.0, "receipts")
    v = f.at(mono_of(t2 + 5 * MS), one_way, 0)
    np.testing.assert_allclose(v.command[:7], 0.6)
    assert v.command_receipt and v.command_age_s == pytest.approx(0.005, abs=1e-3)
    v = f.at(mono_of(t3 + 1 * MS), one_way, 0)
    np.testing.assert_allclose(v.command[:7], 0.7)
    v = f.at(mono_of(to_wall(arrived[0]) - 1 * MS), one_way, 0)   # before any: nothing to pair
    assert v.command is None and v.command_age_s is None


def test_a_timeline_that_is_not_one_of_the_three_is_refused_with_the_choices(tmp_path):
    from ar_puppeteer.core.errors import ConfigError
    from ar_puppeteer.recorder.config import RecorderConfig, open_writer

    with pytest.raises(ConfigError, match="not one of auto, arrival, robot"):
        open_writer(load_robot("panda"), RecorderConfig(root=tmp_path / "ds", timeline="sideways"))
    assert not (tmp_path / "ds").exists()
