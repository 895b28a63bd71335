"""The leader's zenoh link (transport/leader_link.py) and its bind thread (transport/binding.py)
against a real in-process follower or a stand-in: a bind whose reply never reaches the leader
must not leave the follower bound to a sender id whose key the leader never learnt, and a bind
waiting for a reply must not outlive `close()`."""

from __future__ import annotations

import json
import threading
import time
from contextlib import closing

import pytest
from ar_puppeteer.client import BindError, FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.transport import binding
from ar_puppeteer.transport.leader_link import LeaderLink
from ar_puppeteer.transport.link import CommandPublisher, LinkConfig, open_session
from ar_puppeteer.wire.keys import Keys
from lost_reply import follower_losing_first_reply
from waiting import wait_until

ROBOT = load_robot("panda")


def test_a_lost_bind_reply_is_followed_by_a_fresh_sender_id_that_binds():
    with follower_losing_first_reply(ROBOT) as (node, endpoint, lost), \
            closing(LeaderLink(LinkConfig(mode="client", connect=(endpoint,)), node.keys,
                               ROBOT.joint_names, ROBOT.n_joints)) as link:
        assert link.wait_ready(10.0)
        state = wait_until(link.state.latest, 10.0, "a follower state at the leader")
        first = link.sender_hex
        wait_until(lambda: first in node.status()["leaders_alive"], 5.0, "the leader's token")
        link.on_aligned(state)
        wait_until(lambda: node.status()["bound_leader"] == first, 5.0,
                   "the follower binding the first sender id (its reply dropped)")
        assert lost[0].replies == 1 and not link.bound()
        wait_until(link.bound, 10.0, "the leader bound after the unanswered bind")
        st = node.status()
        assert link.sender_hex != first and st["bound_leader"] == link.sender_hex
        assert st["binds"]["accepted"] == 2 and st["binds"]["refused"]["auth"] == 0
        assert first not in st["leaders_alive"] and link.sender_hex in st["leaders_alive"]
        assert link._binder.retired == [first] and link.bind_problem is None
        link.send_command(state.q, state.gripper_m)   # tagged under the new binding's key
        st = wait_until(lambda: (s := node.status())["commands_accepted"] >= 1 and s, 5.0,
                        "the new sender's command accepted")
        assert sum(st["rejected"].values()) == 0
        with FollowerClient(endpoint, node.keys, ROBOT, auto_bind=False) as other:
            other.wait_for_state(5.0)         # another leader: refused while this one is bound
            with pytest.raises(BindError, match="bound"):
                other.bind()
        assert node.status()["bound_leader"] == link.sender_hex


def test_a_refusal_naming_the_retired_sender_is_retried_not_settled():
    """The follower may judge the fresh id's request before it has seen the old token go: its
    refusal `bound` naming the retired id is retried (with the same fresh id), not taken as
    final; a refusal naming anyone else is final. A stand-in follower answers in that order."""
    keys, boot = Keys(robot="panda"), "ab" * 16
    session = open_session(LinkConfig(mode="peer", listen=(), connect=()))
    commands = CommandPublisher(session, keys, ROBOT.joint_names)
    first = commands.sender_hex
    asked, settled = [], threading.Event()
    answers = [None, {"ok": False, "reason": "bound", "bound_leader": first, "detail": "token"},
               {"ok": True, "reason": None, "key": "cd" * 32}]

    def on_bind(query) -> None:
        asked.append(json.loads(query.payload.to_bytes())["sender"])
        answer = answers[min(len(asked), len(answers)) - 1]
        if answer is not None:
            query.reply(keys.follower_bind, json.dumps({"v": 1, "boot_id": boot, **answer}))
        if len(asked) >= len(answers):
            settled.set()
    queryable = session.declare_queryable(keys.follower_bind, on_bind)
    binder = binding.Binder(session, keys, commands, lambda: boot, "(in process)",
                            renew_sender=commands.renew_sender)
    try:
        binder.request()
        assert settled.wait(10.0), asked
        wait_until(binder.bound, 5.0, "bound after the retried refusal")
        fresh = commands.sender_hex
        assert asked == [first, fresh, fresh] and fresh != first
        assert binder.retired == [first] and commands.key_for(boot) == bytes.fromhex("cd" * 32)
    finally:
        binder.close()
        queryable.undeclare()
        commands.close()
        session.close()


def test_close_ends_the_bind_thread_while_its_request_waits_for_a_reply():
    """A stand-in follower keeps the bind query open and never answers. `close()` ends the
    bind thread anyway, well before the request's own timeout, and a request cut short by the
    close is not taken for an unanswered one (no fresh sender id while closing)."""
    keys, boot = Keys(robot="panda"), "ab" * 16
    session = open_session(LinkConfig(mode="peer", listen=(), connect=()))
    commands = CommandPublisher(session, keys, ROBOT.joint_names)
    first = commands.sender_hex
    held, asked = [], threading.Event()

    def on_bind(query) -> None:
        held.append(query)            # a query held is not finished: the leader keeps waiting
        asked.set()
    queryable = session.declare_queryable(keys.follower_bind, on_bind)
    binder = binding.Binder(session, keys, commands, lambda: boot, "(in process)",
                            renew_sender=commands.renew_sender, timeout_s=20.0)
    try:
        binder.request()
        assert asked.wait(5.0)
        start = time.monotonic()
        binder.close()
        closed_in_s = time.monotonic() - start
        assert not binder._thread.is_alive()
        assert closed_in_s < binder.timeout_s / 2   # the wait was interrupted, not waited out
        assert commands.sender_hex == first and binder.retired == [] and len(held) == 1
    finally:
        held.clear()
        queryable.undeclare()
        commands.close()
        session.close()
