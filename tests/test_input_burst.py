"""The leader's input path under a burst and under starvation, with real processes: a sim
follower process, a leader process (tests/leader_child.py) and the operator in this process.

- A burst of 20,000 malformed and 3,000 valid events on `leader/input`: every one the network
  delivered is counted as received, and received = applied + coalesced + refused, by reason;
  the follower is never misjudged (no lock).
- The leader process stopped (SIGSTOP) for 1 s while the operator drags with stamped events:
  poses from the stall are coalesced or refused `stale`, none is applied later than the stall
  plus two command periods, the grasp holds, and the arm goes to where the hand is now.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from ar_puppeteer.transport.link import LinkConfig, open_session
from malformed import leader_inputs
from waiting import wait_until

HERE = Path(__file__).parent
PERIOD_S = 0.02            # the leader's command period (rate_hz 50)
STALL_S = 1.0              # below the zenoh lease (LinkConfig.lease_ms, 2.5 s): a stop longer
# than the lease closes the leader's link, and the leader then rightly finds its follower gone
TOKEN_GONE = re.compile(r"leader token [0-9a-f]+ gone")   # the follower's log line


class LeaderProcess:
    def __init__(self, endpoint: str, log_path: Path):
        self.log_path = log_path
        with open(log_path, "wb") as out:
            self.proc = subprocess.Popen([sys.executable, str(HERE / "leader_child.py"), endpoint],
                                         stdin=subprocess.PIPE, stdout=out,
                                         stderr=subprocess.STDOUT,
                                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
        wait_until(lambda: "leader up" in self.log(), 60.0, "the leader process")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGCONT)
        if self.proc.stdin:
            self.proc.stdin.close()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


class Operator:
    """Input events out (blocking congestion control: the network loses none), status in."""

    def __init__(self, endpoint: str, keys):
        self.session = open_session(LinkConfig(mode="client", connect=(endpoint,)))
        self.pub = self.session.declare_publisher(
            keys.leader_input, congestion_control=zenoh.CongestionControl.BLOCK)
        self.lock = threading.Lock()
        self.statuses: list[dict] = []
        self.sub = self.session.declare_subscriber(keys.leader_status, self._on_status)

    def _on_status(self, sample) -> None:
        st = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.statuses.append(st)

    def status(self) -> dict | None:
        with self.lock:
            return self.statuses[-1] if self.statuses else None

    def since(self, i: int) -> list[dict]:
        with self.lock:
            return self.statuses[i:]

    def n(self) -> int:
        with self.lock:
            return len(self.statuses)

    def send(self, payload, stamped: bool = True) -> None:
        if stamped:
            self.pub.put(payload, timestamp=self.session.new_timestamp())
        else:
            self.pub.put(payload)

    def pose(self, position, grasp: bool, source: str = "op") -> None:
        self.send(json.dumps({"v": 1, "source": source, "grasp": grasp,
                              "pose": {"position": [float(x) for x in position],
                                       "wxyz": [1.0, 0.0, 0.0, 0.0]}}))

    def close(self) -> None:
        self.sub.undeclare()
        self.pub.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def rig(follower_proc_module, tmp_path_factory):
    fp = follower_proc_module("--state-rate-hz", "200")
    leader = LeaderProcess(fp.endpoint, tmp_path_factory.mktemp("leader") / "leader.log")
    op = Operator(fp.endpoint, fp.keys)
    try:
        wait_until(lambda: (op.status() or {}).get("streaming") and not op.status()["locked"],
                   30.0, "the leader streaming")
        yield fp, leader, op
    finally:
        op.close()
        leader.stop()


def _quiet(op: Operator, timeout_s: float) -> dict:
    return wait_until(lambda: (st := op.status()) and st["input_events"]["pending"] == 0
                      and st, timeout_s, "every input event processed")


def _ee_position(st: dict) -> np.ndarray:
    return np.array(st["ee"]["position"])


def test_a_burst_of_malformed_and_valid_input_is_all_counted_and_never_misjudges_the_follower(
        rig):
    fp, leader, op = rig
    st0 = _quiet(op, 10.0)
    ev0, rej0, locks0 = st0["input_events"], st0["rejected"], st0["lock_events"]
    where = _ee_position(st0) + np.array([0.0, 0.0, 0.15])   # hover above the sphere: no grasp
    valid = json.dumps({"v": 1, "source": "burst", "grasp": False,
                        "pose": {"position": where.tolist(), "wxyz": [1.0, 0.0, 0.0, 0.0]}})
    bad = leader_inputs(20000)
    n_valid = 0
    for i, raw in enumerate(bad):
        op.send(raw, stamped=False)
        if i % 6 == 0 and n_valid < 3000:
            op.send(valid)
            n_valid += 1
    assert n_valid == 3000
    mark = op.n()
    st = _quiet(op, 120.0)
    ev = {k: st["input_events"][k] - ev0[k] for k in ev0}
    rej = {k: v - rej0.get(k, 0) for k, v in st["rejected"].items() if v - rej0.get(k, 0)}
    assert ev["received"] == 20000 + 3000, (ev, rej)          # the network lost none: all counted
    assert ev["received"] == ev["applied"] + ev["coalesced"] + ev["refused"], ev
    assert ev["refused"] == sum(rej.values()), (ev, rej)
    full, stale = rej.get("queue_full", 0), rej.get("stale", 0)
    parsed_refusals = ev["refused"] - full - stale
    assert 20000 - full <= parsed_refusals <= 20000, rej      # every malformed one, by reason
    # ... and every valid one applied, coalesced, stale or without room
    assert ev["applied"] + ev["coalesced"] + stale + full - (20000 - parsed_refusals) == 3000, \
        (ev, rej)
    assert st["lock_events"] == locks0 and not st["locked"], st["lock_reasons"]
    assert not any(s["locked"] for s in op.since(mark)), "locked during the burst"


def test_after_a_stall_the_arm_goes_where_the_hand_is_and_nothing_is_replayed_late(rig):
    fp, leader, op = rig
    st0 = _quiet(op, 10.0)
    start = _ee_position(st0)
    op.pose(start, grasp=True)
    wait_until(lambda: op.status()["sphere"] == "GRASPED", 5.0, "the grasp")
    ev0, rej0 = op.status()["input_events"], op.status()["rejected"]
    speed = np.array([0.0, 0.04, 0.0])                      # 40 mm/s, well under the limits
    stop = threading.Event()
    hand = {"p": start, "sent": 0}
    tokens_gone = len(TOKEN_GONE.findall(fp.log()))

    def drag() -> None:
        t0 = time.monotonic()
        while not stop.is_set():
            hand["p"] = start + speed * min(time.monotonic() - t0, 2.5)
            op.pose(hand["p"], grasp=True)
            hand["sent"] += 1
            time.sleep(1 / 60)

    th = threading.Thread(target=drag)
    th.start()
    try:
        time.sleep(0.5)
        leader.proc.send_signal(signal.SIGSTOP)
        time.sleep(STALL_S)
        leader.proc.send_signal(signal.SIGCONT)
        resumed = op.n()
        time.sleep(1.5)
    finally:
        stop.set()
        th.join(5)
    sent = hand["sent"]

    def all_in() -> dict | None:
        # every pose sent has arrived (none was lost with the link) and was processed
        st = op.status()
        ev = st["input_events"]
        return st if ev["pending"] == 0 and ev["received"] - ev0["received"] >= sent else None

    try:
        st = wait_until(all_in, 10.0, "every pose sent received and processed")
    except AssertionError:
        raise AssertionError(f"sent {sent}, leader counts since the grasp "
                             f"{ {k: op.status()['input_events'][k] - ev0[k] for k in ev0} }"
                             ) from None
    after = op.since(resumed)
    assert st["sphere"] == "GRASPED" and not st["locked"], (st["fault_reason"], st["lock_reasons"])
    ev = {k: st["input_events"][k] - ev0[k] for k in ev0}
    stale = st["rejected"].get("stale", 0) - rej0.get("stale", 0)
    # The link outlived the stall (no token of it went at the router) and lost none of the
    # stall's poses: they reached the leader late, all at once.
    assert len(TOKEN_GONE.findall(fp.log())) == tokens_gone, fp.log()[-2000:]
    assert ev["received"] == sent, (ev, sent)
    assert ev["received"] == ev["applied"] + ev["coalesced"] + ev["refused"], ev
    assert ev["coalesced"] + stale >= 20, (ev, stale)        # the stall's poses were not replayed
    lags = [s["input_lag_ms"]["max"] for s in after if s.get("input_lag_ms")]
    assert lags and max(lags) <= (STALL_S + 2 * PERIOD_S) * 1e3, max(lags)
    assert st["input_lag_ms"]["p99"] <= (STALL_S + 2 * PERIOD_S) * 1e3, st["input_lag_ms"]
    # The hand stopped at hand["p"] and holds (a device repeats a held pose); the arm gets there
    # (IK to 0.1 mm, PD settled), not stuck at a pose from before the stall.
    def arrived() -> bool:
        op.pose(hand["p"], grasp=True)
        return np.linalg.norm(_ee_position(op.status()) - hand["p"]) < 0.005

    wait_until(arrived, 10.0, "the arm at the hand's pose", poll_s=1 / 60)
    op.pose(hand["p"], grasp=False)
