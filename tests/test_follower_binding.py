"""Leader binding: a leader binds with a bind request naming the follower's boot id; another
takes over only after the bound leader's liveliness token is gone (or, without a token, after
--rebind-after-s of silence); forged sequence numbers, squatted tokens and streams from before a
follower restart are refused."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from ar_puppeteer.client import BindError, FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.transport.binding import request_bind
from ar_puppeteer.wire import auth
from ar_puppeteer.wire.attachment import Attachment
from waiting import wait_until

ROBOT = load_robot("panda")
REBIND_S = 0.5


@pytest.fixture(scope="module")
def follower(follower_proc_module):
    return follower_proc_module("--rebind-after-s", str(REBIND_S))


def _client(follower, token=True, **kw):
    fc = FollowerClient(follower.endpoint, follower.keys, ROBOT, leader_token=token, **kw)
    fc.wait_for_state(10.0)
    return fc


def _bind(fc, timeout_s: float = 3.0) -> None:
    """Bind, waiting out a token-less leader of an earlier test (--rebind-after-s)."""
    end = time.monotonic() + timeout_s
    while True:
        try:
            fc.bind()
            return
        except BindError:
            if time.monotonic() > end:
                raise
            time.sleep(0.1)


def _send_once(fc, q=None):
    """One command; returns the status once the follower counted it (accepted or refused)."""
    before = fc.status()
    s = fc.wait_for_state()
    fc.send(s.q if q is None else q, s.gripper_m)
    total = lambda st: st["commands_accepted"] + sum(st["rejected"].values())   # noqa: E731
    return fc.wait_status(lambda st: total(st) > total(before), 3.0)


def test_commands_count_only_after_a_bind_naming_this_boot_id(follower):
    with _client(follower, auto_bind=False) as fc:
        st = _send_once(fc)
        assert st["last_reject_reason"] == "sender" and "not bound" in st["last_reject_detail"]
        real_boot = fc.boot_id
        assert real_boot == st["boot_id"] and len(real_boot) == 32
        fc.wait_status(lambda st: fc.sender_hex in st["leaders_alive"])
        with pytest.raises(BindError, match="boot_id"):
            fc._states._latest_sender = "ab" * 16   # as if the state came from another follower
            fc.bind()
        assert fc.status()["binds"]["refused"]["boot_id"] >= 1
        fc._states._latest_sender = real_boot
        answer = fc.bind()
        assert answer["ok"] and answer["bound_leader"] == fc.sender_hex == fc.status()["bound_leader"]
        st = _send_once(fc)
        assert st["last_command_age_s"] is not None and st["last_command_age_s"] < 1.0


def test_rebind_only_after_the_leader_token_is_gone(follower):
    with _client(follower) as a, _client(follower) as b:
        _bind(a)
        time.sleep(REBIND_S * 2)   # silence alone does not unbind a leader whose token is alive
        with pytest.raises(BindError, match="bound"):
            b.bind()
        st = _send_once(b)
        assert st["bound_leader"] == a.sender_hex and st["last_reject_reason"] == "sender"
        a.drop_leader_token()
        wait_until(lambda: a.sender_hex not in b.status()["leaders_alive"], 3.0, "token gone")
        b.bind()
        assert b.status()["bound_leader"] == b.sender_hex


def test_tokenless_leader_is_replaced_after_silence(follower):
    with _client(follower, token=False) as c, _client(follower, token=False) as d:
        _bind(c)
        _send_once(c)
        with pytest.raises(BindError, match="bound"):
            d.bind()
        time.sleep(REBIND_S + 0.3)
        d.bind()
        assert _send_once(d)["bound_leader"] == d.sender_hex


def test_a_second_leader_session_forging_the_sender_id_gets_nothing_accepted(follower):
    """#20: another session holding the leader certificate writes the bound leader's sender id
    (public in its token) with sequence numbers +1..+1000 ahead, untagged or tagged under a key
    of its own, while the real leader streams: none is accepted (all refused `auth`), the arm
    does not go where they point, the real leader's window is untouched (no `sequence`
    refusal) and it keeps streaming; re-binding the leader's id needs the leader's key."""
    with _client(follower) as leader, _client(follower, auto_bind=False) as forger:
        _bind(leader)
        s = leader.wait_for_state()
        home, g = s.q.copy(), s.gripper_m
        away = home.copy()
        away[0] += 0.2
        stop = threading.Event()
        streamer = threading.Thread(target=leader.stream, args=((home, g), 100.0),
                                    kwargs={"stop": stop}, daemon=True)
        before = leader.status()
        streamer.start()
        try:
            fake_key, moved = auth.new_key(), []
            for k in range(1, 1001):
                stamp = time.time_ns()
                payload = forger.encode_command(away, g, stamp_ns=stamp)
                seq = leader.last_seq + k
                att = (Attachment(seq, stamp, leader.sender).encode() if k % 2 else
                       Attachment.signed(seq, stamp, leader.sender, payload, fake_key))
                forger.send_raw(payload, att)
                if k % 100 == 0:
                    moved.append(leader.latest_state().q[0] - home[0])
                    time.sleep(0.005)
            st = leader.wait_status(lambda st: st["rejected"]["auth"] >= before["rejected"]["auth"] + 1000,
                                    5.0)
            for proof in (None, "0" * 32):
                answer = request_bind(forger.session, forger.keys, leader.boot_id, leader.sender_hex,
                                      leader.last_seq + 10, 3.0, proof)
                assert not answer["ok"] and answer["reason"] == "auth" and answer["key"] is None
            accepted = st["commands_accepted"]
            time.sleep(0.3)
            after = leader.status()
        finally:
            stop.set()
            streamer.join(5.0)
        assert st["rejected"]["auth"] - before["rejected"]["auth"] == 1000
        assert after["commands_accepted"] > accepted, "the real leader stopped being accepted"
        for reason in ("sequence", "sender", "step"):
            assert after["rejected"][reason] == before["rejected"][reason], reason
        assert after["bound_leader"] == leader.sender_hex and after["binds"]["refused"]["auth"] >= 2
        assert max(np.abs(moved)) < 0.02 and abs(leader.wait_for_state().q[0] - home[0]) < 0.02
        assert "command rejected (auth): command from " + leader.sender_hex in follower.log()
        assert leader.bind()["key"] is None   # the real leader re-binds with its proof: key kept
        n = leader.status()["commands_accepted"]
        st = _send_once(leader)
        assert st["commands_accepted"] == n + 1 and st["rejected"] == after["rejected"]


def test_squatted_leader_token_does_not_block_a_new_leader(follower):
    """A viewer re-declaring a departed leader's token is dropped by the router's access
    control, so a new leader can bind."""
    with _client(follower) as a:
        _bind(a)
        gone = a.sender_hex
    with _client(follower, role="viewer") as squatter, _client(follower) as b:
        token = squatter.session.liveliness().declare_token(follower.keys.leader_alive(gone))
        time.sleep(0.5)
        assert gone not in b.status()["leaders_alive"]
        assert squatter.sender_hex not in b.status()["leaders_alive"]   # its own token neither
        b.bind()
        assert b.status()["bound_leader"] == b.sender_hex
        token.undeclare()


def test_restarted_follower_ignores_the_old_stream_until_rebound(follower_proc):
    """kill -9 the follower and start it again on the same port while an old client keeps
    streaming a target away from the rest pose: the new follower does not move until the client
    has seen its state and bound again."""
    first = follower_proc()
    with FollowerClient(first.endpoint, first.keys, ROBOT) as fc:
        s = fc.wait_for_state(10.0)
        rest = s.q.copy()
        target = rest.copy()
        target[0] += 0.15
        stop = threading.Event()
        streamer = threading.Thread(target=fc.stream, args=((target, s.gripper_m), 100.0),
                                    kwargs={"stop": stop}, daemon=True)
        streamer.start()
        try:
            fc.wait_until(lambda st: st.q[0] - rest[0] > 0.1, 5.0)
            old_boot = fc.boot_id
            first.kill()
            second = follower_proc(port=first.port, ready_timeout_s=180.0)
            new = fc.wait_until(lambda st: fc.boot_id != old_boot, 20.0)
            time.sleep(1.0)
            st = fc.status()
            assert st["boot_id"] == fc.boot_id != old_boot
            assert st["commands_accepted"] == 0 and st["rejected"]["sender"] > 20, st
            assert np.abs(fc.wait_for_state().q - new.q).max() < 1e-3, "the old stream moved the arm"
            assert np.abs(new.q - rest).max() < 1e-3
            fc.bind()   # the script has looked at the new follower: from now on it follows
            fc.wait_until(lambda st: st.q[0] - rest[0] > 0.1, 5.0)
        finally:
            stop.set()
            streamer.join(5.0)
    assert second.alive()


def test_leader_after_a_follower_restart_moves_it_only_once_realigned_and_rebound(follower_proc):
    """The real leader: after kill -9 and a restart of its follower it sends the new follower
    nothing (locked, and not bound to it) until the operator realigns; then it binds and
    streams the new follower's own pose, so the arm does not jump."""
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.inputs.events import InputEvent
    from ar_puppeteer.leader.loop import Leader
    from ar_puppeteer.transport.link import LinkConfig

    first = follower_proc()
    link = LinkConfig(mode="client", connect=(first.endpoint,))
    with Leader(RobotModel.load("panda"), link, first.keys) as leader:
        wait_until(lambda: leader.status().streaming, 30.0, "the leader streaming")
        me = leader._link.sender_hex
        first.kill()
        second = follower_proc(port=first.port, ready_timeout_s=180.0)
        with FollowerClient(second.endpoint, second.keys, ROBOT, role="viewer") as viewer:
            s0 = viewer.wait_for_state(10.0)
            wait_until(lambda: leader.status().follower_present, 20.0, "the leader sees the new follower")
            time.sleep(1.0)
            st = viewer.status()
            assert leader.status().locked and not leader.status().streaming
            assert st["commands_accepted"] == 0 and st["rejected"]["sender"] == 0, st
            assert st["bound_leader"] is None
            leader.submit(InputEvent(source="op", realign=True))
            leader.submit(InputEvent(source="op", realign=False))
            st = viewer.wait_status(lambda st: st["bound_leader"] == me and st["commands_accepted"] > 10, 10.0)
            assert st["binds"]["accepted"] == 1
            assert np.abs(viewer.wait_for_state().q - s0.q).max() < 0.01, "the arm jumped"
