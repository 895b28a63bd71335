"""Each validation rule, one test each: the follower does not move and counts the reason.

Every bad command carries a target 0.05 rad away from the arm on joint 1, so a command wrongly
accepted would visibly move it; the last test shows such a command does move it when valid.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.wire import auth

ROBOT = load_robot("panda")
MODEL = RobotModel(ROBOT)
OFFSET = 0.05


@pytest.fixture(scope="module")
def follower(follower_proc_module):
    return follower_proc_module()


@pytest.fixture(scope="module")
def leader(follower):
    """The bound leader: sends a few valid commands at the current position, then goes quiet."""
    with FollowerClient(follower.endpoint, follower.keys, ROBOT) as fc:
        s = fc.wait_for_state(10.0)
        for _ in range(5):
            fc.send(s.q, s.gripper_m)
            time.sleep(0.01)
        fc.wait_status(lambda st: st["bound_leader"] == fc.sender_hex and st["commands_accepted"] >= 1)
        yield fc


def _target(fc):
    s = fc.wait_for_state()
    q = s.q.copy()
    q[0] += OFFSET
    return s, q


def assert_rejected(fc, reason, send, count=1):
    """Run `send()`, wait for the follower to count `reason`, check nothing else changed."""
    before = fc.status()
    s0 = fc.wait_for_state()
    send()
    st = fc.wait_status(lambda st: st["rejected"][reason] >= before["rejected"][reason] + count, 3.0)
    assert st["last_reject_reason"] == reason
    assert st["commands_accepted"] == before["commands_accepted"]
    others = {r: n for r, n in st["rejected"].items() if r != reason}
    assert others == {r: n for r, n in before["rejected"].items() if r != reason}
    time.sleep(0.15)
    s1 = fc.wait_for_state(after_seq=fc.wait_for_state().seq)
    assert np.abs(s1.q - s0.q).max() < 1e-4, "a rejected command moved the arm"
    assert s1.gripper_m == pytest.approx(s0.gripper_m, abs=1e-5)
    assert fc.status()["holding"]
    return st


def test_missing_or_malformed_attachment(leader):
    s, q = _target(leader)
    payload = leader.encode_command(q, s.gripper_m)

    def send():
        leader.send_raw(payload, None)
        leader.send_raw(payload, b"AP\x01\x00garbage")
    st = assert_rejected(leader, "attachment", send, count=2)
    assert "bytes" in st["last_reject_detail"]


def test_malformed_payload(leader):
    assert_rejected(leader, "payload",
                    lambda: leader.send_raw(b"\x00\x01\x00\x00not a joint state", leader.make_attachment()))


def test_wrong_length(leader):
    s, q = _target(leader)
    payload = leader.encode_command(q[:6], s.gripper_m, names=ROBOT.joint_names[:6] + (ROBOT.gripper_joint,))
    assert_rejected(leader, "length", lambda: leader.send_raw(payload, leader.make_attachment()))


def test_misordered_or_unknown_joint_names(leader):
    s, q = _target(leader)
    names = list(ROBOT.joint_names)
    swapped = [names[1], names[0], *names[2:]]
    unknown = [*names[:6], "elbow", names[7]]

    def send():
        leader.send_raw(leader.encode_command(q, s.gripper_m, names=swapped), leader.make_attachment())
        leader.send_raw(leader.encode_command(q, s.gripper_m, names=unknown), leader.make_attachment())
    assert_rejected(leader, "names", send, count=2)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nan_or_inf(leader, bad):
    s, q = _target(leader)
    q[2] = bad
    assert_rejected(leader, "nonfinite", lambda: leader.send(q, s.gripper_m))


def test_outside_joint_limits(leader):
    s, q = _target(leader)
    q_lim = q.copy()
    q_lim[4] = MODEL.q_max[4] + 0.01   # also a big step: the limit is checked first

    def send():
        leader.send(q_lim, s.gripper_m)
        leader.send(q, ROBOT.gripper_open_m + 0.01)   # gripper beyond its travel
    assert_rejected(leader, "limits", send, count=2)


def test_step_larger_than_max_step(leader):
    s, q = _target(leader)
    q[0] = s.q[0] + ROBOT.follower.max_step_rad + 0.05
    assert_rejected(leader, "step", lambda: leader.send(q, s.gripper_m))


def test_stale_source_timestamp(leader):
    s, q = _target(leader)
    old = time.time_ns() - int(2 * ROBOT.follower.max_command_age_s * 1e9)
    payload = leader.encode_command(q, s.gripper_m, stamp_ns=old)
    assert_rejected(leader, "stale", lambda: leader.send_raw(
        payload, leader.make_attachment(stamp_ns=old, payload=payload)))


def test_timestamp_from_the_future(leader):
    s, q = _target(leader)
    future = time.time_ns() + 1_000_000_000
    payload = leader.encode_command(q, s.gripper_m, stamp_ns=future)
    assert_rejected(leader, "future", lambda: leader.send_raw(
        payload, leader.make_attachment(stamp_ns=future, payload=payload)))


def test_sequence_repeating_or_going_backwards(leader):
    s, q = _target(leader)
    payload = leader.encode_command(q, s.gripper_m)

    def send():
        leader.send_raw(payload, leader.make_attachment(seq=1, payload=payload))   # accepted long ago
        leader.send_raw(payload, leader.make_attachment(seq=0, payload=payload))
    assert_rejected(leader, "sequence", send, count=2)


def test_sender_other_than_bound_leader(leader, follower):
    with FollowerClient(follower.endpoint, follower.keys, ROBOT) as intruder:
        s = intruder.wait_for_state()
        q = s.q.copy()
        q[0] += OFFSET
        assert_rejected(leader, "sender", lambda: intruder.send(q, s.gripper_m))
        assert leader.status()["bound_leader"] == leader.sender_hex


def test_valid_command_is_accepted_and_moves(leader):
    """The control for all of the above: the same kind of target, valid, does move the arm."""
    s, q = _target(leader)
    before = leader.status()["commands_accepted"]
    leader.stream((q, s.gripper_m), 100.0, duration_s=0.5)
    assert leader.status()["commands_accepted"] > before
    moved = leader.wait_until(lambda st: st.q[0] - s.q[0] > OFFSET / 2, timeout_s=3.0)
    assert moved.q[0] > s.q[0]


def test_bind_requests_are_parsed_strictly_and_never_raise():
    """Pure: the bind request parser refuses anything but the exact object, counting it as
    `malformed`; it binds only this follower's boot id and moves sequences forward only."""
    import json

    from ar_puppeteer.follower.validation import CommandValidator, ValidationConfig

    boot, a, b = "b" * 32, "a" * 32, "c" * 32
    v = CommandValidator(ROBOT, MODEL, ValidationConfig(max_step_rad=0.25, max_command_age_s=0.2),
                         boot_id=boot)
    good = {"v": 1, "boot_id": boot, "sender": a, "seq": 5}
    bad = [b"", b"\xff\xfe{", b"[]", b"1" * 600, b"[" * 400 + b"]" * 400, json.dumps("x").encode(),
           *(json.dumps({**good, **change}).encode() for change in (
               {"v": True}, {"v": 1.0}, {"v": 2}, {"seq": -1}, {"seq": 2**64}, {"seq": 1.5},
               {"seq": True}, {"sender": a.upper()}, {"sender": a + "\n"}, {"boot_id": 7},
               {"extra": 1})),
           json.dumps({k: good[k] for k in ("v", "boot_id", "sender")}).encode()]
    rng = np.random.default_rng(1)
    bad += [bytes(rng.integers(0, 256, int(rng.integers(1, 80)), dtype=np.uint8)) for _ in range(300)]
    bad += [json.dumps({**good, "proof": p}).encode() for p in (7, "x", "A" * 32, "a" * 31, None)]
    for raw in bad:
        verdict = v.bind(raw, 0.0)
        assert not verdict.ok and verdict.reason == "malformed", raw
    assert v.bound_leader is None
    assert v.bind(json.dumps({**good, "boot_id": "d" * 32}).encode(), 0.0).reason == "boot_id"
    first = v.bind(json.dumps(good).encode(), 0.0)
    assert first.ok and v.bound_leader == a and len(first.key) == 32
    assert json.loads(first.to_json(boot, a))["key"] == first.key.hex()

    def proven(seq, key=first.key):
        return json.dumps({**good, "seq": seq, "proof": auth.bind_proof(key, boot, a, seq)}).encode()
    assert v.bind(proven(4), 0.0).reason == "sequence"   # backwards
    assert v.bind(proven(5 + 1001), 0.0).reason == "sequence"
    # naming the bound sender id is not enough: no proof, a wrong one, one for another seq
    for raw in (json.dumps({**good, "seq": 6}).encode(), proven(6, key=bytes(32)),
                json.dumps({**good, "seq": 7, "proof": auth.bind_proof(first.key, boot, a, 6)}).encode()):
        assert v.bind(raw, 0.0).reason == "auth"
    again = v.bind(proven(6), 0.0)
    assert again.ok and again.key is None and v.binding.key == first.key   # the key stays
    v.leader_token(a, True)
    assert v.bind(json.dumps({**good, "sender": b}).encode(), 100.0).reason == "bound"
    assert v.bind(json.dumps({**good, "seq": 9}).encode(), 100.0).reason == "auth"
    v.leader_token(a, False)
    taken = v.bind(json.dumps({**good, "sender": b}).encode(), 100.0)
    assert taken.ok and v.bound_leader == b and taken.key not in (None, first.key)


def test_commands_count_only_with_the_binding_tag_and_a_refused_one_moves_no_window():
    """Pure: the bound sender id with no tag, a tag under another key, or a payload changed
    after tagging is refused `auth`, also far ahead in sequence; the real next command is still
    accepted (the forged ones moved no window)."""
    import json

    from ar_puppeteer.follower.validation import CommandValidator, ValidationConfig
    from ar_puppeteer.wire import joint_state
    from ar_puppeteer.wire.attachment import Attachment

    boot, a = "b" * 32, "a" * 32
    v = CommandValidator(ROBOT, MODEL, ValidationConfig(max_step_rad=0.25, max_command_age_s=0.2),
                         boot_id=boot)
    key = v.bind(json.dumps({"v": 1, "boot_id": boot, "sender": a, "seq": 5}).encode(), 0.0).key
    q0 = np.array(ROBOT.rest_q_rad)
    now = time.time_ns()
    payload = joint_state.encode(joint_state.JointStateMsg(
        names=ROBOT.joint_names, position=np.append(q0 + 0.1, 0.02), stamp_ns=now))
    other = joint_state.encode(joint_state.JointStateMsg(
        names=ROBOT.joint_names, position=np.append(q0 - 0.1, 0.02), stamp_ns=now))
    sender = bytes.fromhex(a)
    forged = [Attachment(6, now, sender).encode(),
              *(Attachment.signed(5 + k, now, sender, payload, auth.new_key()) for k in (1, 500, 1000))]
    for att in forged:
        verdict = v.check(payload, att, now, 1.0, (q0,))
        assert verdict.reason == "auth" and "tag" in verdict.detail
    tampered = v.check(other, Attachment.signed(6, now, sender, payload, key), now, 1.0, (q0,))
    assert tampered.reason == "auth"
    ok = v.check(payload, Attachment.signed(6, now, sender, payload, key), now, 1.0, (q0,))
    assert ok.ok and ok.command.seq == 6
