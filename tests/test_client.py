"""The headless client API and `ar-puppeteer probe` against a real follower subprocess; its
binding after a lost bind reply against an in-process follower and a stand-in."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from contextlib import closing, contextmanager

import pytest
from ar_puppeteer import client as client_mod
from ar_puppeteer.client import BindError, FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.transport.link import JointStatePublisher, open_session
from ar_puppeteer.wire.keys import Keys
from conftest import router_link
from lost_reply import follower_losing_first_reply
from waiting import wait_until

ROBOT = load_robot("panda")


@pytest.fixture(scope="module")
def follower(follower_proc_module):
    return follower_proc_module()


def _probe(capsys, *args):
    code = client_mod.main(list(args))
    return code, capsys.readouterr()


def test_probe_state_status_alive(follower, capsys):
    code, out = _probe(capsys, "state", "--connect", follower.endpoint)
    assert code == 0
    state = json.loads(out.out)
    assert state["names"] == list(ROBOT.joint_names) and len(state["q"]) == 7
    code, out = _probe(capsys, "status", "--connect", follower.endpoint)
    assert code == 0 and json.loads(out.out)["backend"] == "sim"
    code, out = _probe(capsys, "alive", "--connect", follower.endpoint)
    assert code == 0 and "alive" in out.out


def test_probe_step_moves_the_joint(follower, capsys):
    code, out = _probe(capsys, "step", "--connect", follower.endpoint, "--joint", "2",
                       "--delta", "0.05", "--duration-s", "1.5")
    assert code == 0, out.err
    res = json.loads(out.out)
    assert res["joint"] == "panda_joint2" and res["accepted"] > 50
    assert abs(res["error_rad"]) < 0.005
    assert res["target_rad"] - res["start_rad"] == pytest.approx(0.05)


def test_probe_rejects_bad_joint_number(follower, capsys):
    code, out = _probe(capsys, "step", "--connect", follower.endpoint, "--joint", "8")
    assert code == 2 and "1..7" in out.err


def test_probe_through_the_cli_entry_point(follower):
    out = subprocess.run([sys.executable, "-m", "ar_puppeteer.cli", "probe", "alive", "--connect",
                          follower.endpoint], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "alive" in out.stdout


def test_wrong_prefix_times_out_cleanly(follower):
    with FollowerClient(follower.endpoint, Keys("nobody", "panda"), ROBOT) as fc:
        with pytest.raises(TimeoutError):
            fc.wait_for_state(0.5)
        with pytest.raises(TimeoutError):
            fc.status(timeout_s=0.5)
        assert not fc.follower_alive()


def test_client_api_roundtrip(follower):
    with FollowerClient(follower.endpoint, follower.keys, ROBOT) as fc:
        s = fc.wait_for_state(5.0)
        assert s.names == ROBOT.joint_names and s.q.shape == (7,)
        fc.wait_follower_alive(True, 3.0)
        seq = fc.send(s.q, s.gripper_m)
        assert seq == fc.last_seq >= 1
        later = fc.wait_for_state(after_seq=s.seq)
        assert later.seq > s.seq and later.received_s >= s.received_s
    with pytest.raises(Exception):
        fc.send(s.q, s.gripper_m)   # closed session


def test_an_unanswered_bind_gives_the_client_a_fresh_sender_id_that_binds():
    """The follower bound the client's first sender id but its reply (with the key) was lost:
    the client gives that id up (its token goes) and binds again as a fresh one."""
    with follower_losing_first_reply(ROBOT) as (node, endpoint, lost), \
            FollowerClient(endpoint, node.keys, ROBOT, auto_bind=False) as fc:
        state = fc.wait_for_state(10.0)
        first = fc.sender_hex
        wait_until(lambda: first in node.status()["leaders_alive"], 5.0, "the client's token")
        with pytest.raises(BindError, match="no answer"):
            fc.bind()
        assert lost[0].replies == 1 and node.status()["bound_leader"] == first
        assert fc.sender_hex != first and fc.sender == bytes.fromhex(fc.sender_hex)
        assert fc.bound_boot_id is None
        answer = fc.bind()          # a refusal 'bound' naming `first` on the way is retried
        st = node.status()
        assert answer["ok"] is True and fc.bound_boot_id == fc.boot_id
        assert st["bound_leader"] == fc.sender_hex and st["binds"]["accepted"] == 2
        assert st["binds"]["refused"]["auth"] == 0
        assert first not in st["leaders_alive"] and fc.sender_hex in st["leaders_alive"]
        fc.send(state.q, state.gripper_m)           # tagged under the new binding's key
        st = wait_until(lambda: (s := node.status())["commands_accepted"] >= 1 and s, 5.0,
                        "the fresh sender's command accepted")
        assert sum(st["rejected"].values()) == 0


@contextmanager
def _stand_in_follower(on_bind):
    """An in-process router standing in for a follower: its state publisher (boot id: its
    session's) and each bind query handed to `on_bind(query, asked, boot)`, `asked` holding
    the sender ids of the requests so far. Yields (endpoint, keys, session, states, asked)."""
    keys = Keys(robot="panda")
    cfg, endpoint = router_link(keys, acl=False)
    asked: list[str] = []
    with open_session(cfg) as session:
        states = JointStatePublisher(session, keys.state, ROBOT.joint_names)

        def handle(query) -> None:
            asked.append(json.loads(query.payload.to_bytes())["sender"])
            on_bind(query, asked, states.sender_hex)
        queryable = session.declare_queryable(keys.follower_bind, handle)
        try:
            yield endpoint, keys, session, states, asked
        finally:
            queryable.undeclare()
            states.close()


def _client_with_state(endpoint: str, keys: Keys, states: JointStatePublisher) -> FollowerClient:
    fc = FollowerClient(endpoint, keys, ROBOT, auto_bind=False)
    wait_until(lambda: (states.publish([0.0] * 8), fc.latest_state())[1], 5.0,
               "the stand-in's state at the client")
    return fc


def test_client_retries_a_refusal_naming_its_retired_sender_id():
    """A stand-in follower answers the client's bind requests with: nothing, a refusal 'bound'
    naming the client's first (retired) id, then acceptance. The second bind() retries the
    refusal with the fresh id and binds; the first id's token is gone, the fresh one's is up."""
    answers = [None, {"ok": False, "reason": "bound", "detail": "token alive"},
               {"ok": True, "reason": None, "key": "cd" * 32}]

    def on_bind(query, asked, boot) -> None:
        answer = answers[min(len(asked), len(answers)) - 1]
        if answer is not None:
            named = {"bound_leader": asked[0]} if answer["reason"] == "bound" else {}
            query.reply(query.key_expr, json.dumps({"v": 1, "boot_id": boot, **answer, **named}))
    with _stand_in_follower(on_bind) as (endpoint, keys, session, states, asked), \
            closing(_client_with_state(endpoint, keys, states)) as fc:
        first = fc.sender_hex
        with pytest.raises(BindError, match="no answer"):
            fc.bind(1.0)
        fresh = fc.sender_hex
        assert fresh != first and asked == [first]
        assert fc.bind(2.0)["ok"] is True
        assert asked == [first, fresh, fresh] and fc.bound_boot_id == states.sender_hex
        assert not _token_alive(session, keys, first) and _token_alive(session, keys, fresh)


def test_close_ends_a_bind_waiting_for_a_reply_on_another_thread():
    """The stand-in keeps the bind query open and never answers: `close()` cancels the wait,
    the waiting `bind()` raises at once, and the cancelled request retires no sender id."""
    held = []
    with _stand_in_follower(lambda query, asked, boot: held.append(query)) as (
            endpoint, keys, _session, states, asked), \
            closing(_client_with_state(endpoint, keys, states)) as fc:
        first, outcome = fc.sender_hex, []

        def bind() -> None:
            try:
                outcome.append(fc.bind(20.0))
            except BindError as exc:
                outcome.append(exc)
        waiter = threading.Thread(target=bind)
        waiter.start()
        wait_until(lambda: asked, 5.0, "the bind request at the stand-in")
        start = time.monotonic()
        fc.close()
        waiter.join(10.0)
        assert not waiter.is_alive() and time.monotonic() - start < 10.0
        assert isinstance(outcome[0], BindError) and fc.sender_hex == first
        held.clear()


def _token_alive(session, keys: Keys, sender_hex: str) -> bool:
    return any(r.ok is not None for r in
               session.liveliness().get(keys.leader_alive(sender_hex), timeout=1.0))
