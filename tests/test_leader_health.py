"""The leader tells a late state from a lost follower, and its screen and terminal say so, with
real processes: sim follower subprocesses (stopped, killed, restarted), the `ar-puppeteer
leader` process, a recorder process, CPU hogs.

Reaction times are checked with generous bounds (they catch "never", not "slow"); bench/load.py
measures them under load.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time

import pytest
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.leader.loop import Leader, LeaderConfig
from ar_puppeteer.transport.link import LinkConfig, open_session
from ar_puppeteer.wire.keys import Keys
from test_leader_app import Proc
from waiting import wait_until


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load("panda")


def _aligned(leader: Leader, timeout_s: float = 20.0) -> None:
    """Until streaming; realign once if a stall of this busy machine latched a lock."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        st = leader.status()
        if not st.locked and st.connection == "connected":
            return
        if st.comms_lost and st.follower_present:
            _realign(leader)
        time.sleep(0.1)
    raise AssertionError(f"never aligned: {leader.status().message}")


def _realign(leader: Leader) -> None:
    leader.submit(InputEvent(source="test", realign=True))
    leader.submit(InputEvent(source="test", realign=False))


def _locked_after(leader: Leader, t0: float, timeout_s: float):
    st = wait_until(lambda: leader.status() if leader.status().locked else None, timeout_s,
                    "the leader to lock", 0.002)
    return st, time.monotonic() - t0


def test_a_stopped_and_a_killed_follower_are_told_apart_and_shown_truly(follower_proc, robot):
    fp = follower_proc()
    with Leader(robot, LinkConfig(mode="client", connect=(fp.endpoint,)), fp.keys) as leader:
        _aligned(leader)
        st = leader.status()
        assert st.connection_line.startswith("connected · newest state ")
        assert st.connection_line.endswith("· token present") and st.follower_alive is True

        os.kill(fp.proc.pid, signal.SIGSTOP)          # hung: token stays, states stop
        try:
            st, dt = _locked_after(leader, time.monotonic(), 5.0)
            assert dt < 2.0, f"a stopped follower locked only after {dt:.2f} s"
            assert st.connection == "not answering" and st.comms_lost
            assert len(st.lock_reasons) == 1, st.lock_reasons          # each reason once
            assert st.lock_reasons[0].startswith("follower not answering: no state for ")
            assert "its liveliness token is still there" in st.lock_reasons[0]
            assert "token present" in st.connection_line
        finally:
            os.kill(fp.proc.pid, signal.SIGCONT)
        # Back: the connection line says so at once, the lock stays latched with its one
        # reason, and the line says what to do.
        st = wait_until(lambda: leader.status() if leader.status().connection == "connected"
                        else None, 5.0, "connected again")
        assert st.locked and len(st.lock_reasons) == 1
        assert st.message.endswith("the follower is back: press Realign"), st.message
        _realign(leader)
        st = wait_until(lambda: leader.status() if not leader.status().locked else None, 5.0,
                        "unlocked by the realign")
        assert st.notice == "realigned (by test): leader := follower"   # acknowledged

        _aligned(leader)
        t0 = time.monotonic()
        fp.proc.kill()                               # gone: its token goes with it
        st, dt = _locked_after(leader, t0, 5.0)
        assert dt < 1.0, f"a killed follower locked only after {dt:.2f} s"
        st = wait_until(lambda: leader.status() if leader.status().connection == "lost"
                        else None, 3.0, "connection lost")
        assert st.lock_reasons == ("follower lost: its liveliness token is gone (process ended "
                                   "or network link closed)",)
        assert "token gone" in st.connection_line and st.follower_alive is False


def _spawn_follower(endpoint: str, log_path) -> subprocess.Popen:
    with open(log_path, "wb") as out:
        return subprocess.Popen([sys.executable, "-m", "ar_puppeteer.cli", "follower",
                                 "--listen", endpoint], stdout=out, stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})


def _statuses(endpoint: str, keys: Keys):
    """A session that collects every leader/status (JSON) into a list."""
    got: list[dict] = []
    session = open_session(LinkConfig(mode="client", connect=(endpoint,)))
    sub = session.declare_subscriber(keys.leader_status,
                                     lambda s: got.append(json.loads(s.payload.to_bytes())))
    return session, sub, got


def test_leader_process_waits_says_so_and_a_starved_leader_does_not_blame_its_follower(
        free_port, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))   # (the run's PKI stays)
    from conftest import free_port as another_port

    endpoint = f"tls/127.0.0.1:{another_port()}"
    leader = Proc("leader", "--follower", endpoint, "--port", str(free_port), "--xr-port", "0")
    follower = None
    try:
        leader.wait_for(r"leader ready: open http://127\.0\.0\.1:\d+", 60.0)
        leader.wait_for(r"waiting for follower at " + endpoint.replace(".", r"\.") +
                        r" \(the arm stays locked until it answers\)", 5.0)
        mark = leader.n_lines()
        follower = _spawn_follower(endpoint, tmp_path / "follower.log")
        leader.wait_for(r"follower connected \(newest state \d+ ms old\)", 60.0, mark)
        leader.wait_for(r"first follower state: leader := follower", 5.0, mark)
        session, sub, got = _statuses(endpoint, Keys())
        try:
            wait_until(lambda: got and not got[-1]["locked"], 20.0, "streaming")
            locks0 = got[-1]["lock_events"]
            # The leader itself starved for 0.7 s (SIGSTOP): the follower published all along.
            leader.proc.send_signal(signal.SIGSTOP)
            time.sleep(0.7)
            leader.proc.send_signal(signal.SIGCONT)
            st = wait_until(lambda: got[-1] if got[-1]["leader_stalls"] >= 1 else None, 10.0,
                            "the stall counted")
            time.sleep(0.5)
            st = got[-1]
            assert st["lock_events"] == locks0 and not st["locked"], st["lock_reasons"]
            assert st["leader_stall_ms"] >= 500, st["leader_stall_ms"]
            assert "leader stalled 0." in leader.text()                # and printed
        finally:
            sub.undeclare()
            session.close()
        mark = leader.n_lines()
        follower.kill()
        follower.wait(5)
        leader.wait_for(r"LOCKED: follower lost: its liveliness token is gone", 10.0, mark)
    finally:
        if follower is not None and follower.poll() is None:
            follower.kill()
            follower.wait(5)
        code = leader.stop()
    assert code == 0, leader.text()


def _burn(stop) -> None:
    while not stop.is_set():
        pass


def test_no_flapping_under_a_cpu_hog(follower_proc, robot):
    """Before: under load the 0.25 s state timeout tripped every few seconds. With the leader
    judging state age in its own awake time, three CPU hogs on this 2-core machine for 8 s
    cause at most one lock (generous: the sim follower itself may still be starved here)."""
    fp = follower_proc()
    with Leader(robot, LinkConfig(mode="client", connect=(fp.endpoint,)), fp.keys) as leader:
        _aligned(leader)
        locks0 = leader.status().lock_events
        stop = multiprocessing.Event()
        hogs = [multiprocessing.Process(target=_burn, args=(stop,), daemon=True)
                for _ in range(3)]
        locked = samples = 0
        for h in hogs:
            h.start()
        try:
            end = time.monotonic() + 8.0
            while time.monotonic() < end:
                samples += 1
                locked += leader.status().locked
                time.sleep(0.05)
        finally:
            stop.set()
            for h in hogs:
                h.join(5)
        st = leader.status()
        assert st.lock_events - locks0 <= 1, (st.lock_events - locks0, st.lock_reasons)
        assert locked <= samples // 5, f"locked in {locked} of {samples} samples"


def test_recording_controls_follow_a_recorder_that_answers(follower_proc, recorders, robot,
                                                           tmp_path):
    fp = follower_proc()
    with Leader(robot, LinkConfig(mode="client", connect=(fp.endpoint,)), fp.keys) as leader:
        _aligned(leader)
        time.sleep(0.5)
        assert leader.status().recorder_present is False
        rec = recorders(tmp_path / "data", fp.endpoint)
        wait_until(lambda: leader.status().recorder_present, 10.0, "the recorder seen")
        rec.proc.kill()
        rec.proc.wait(5)
        t0 = time.monotonic()
        wait_until(lambda: not leader.status().recorder_present, 10.0, "the recorder gone")
        assert time.monotonic() - t0 < 5.0


def test_a_status_build_follows_a_lock_at_once(follower_proc, robot):
    """The snapshot is rebuilt on the tick that locks, not a refresh later: its seq and time
    are within one status period of the lock."""
    fp = follower_proc()
    cfg = LeaderConfig(status_rate_hz=2.0)     # a slow refresh makes a late snapshot obvious
    with Leader(robot, LinkConfig(mode="client", connect=(fp.endpoint,)), fp.keys, cfg) as leader:
        _aligned(leader)
        t0 = time.monotonic()
        fp.proc.kill()
        _, dt = _locked_after(leader, t0, 5.0)
        assert dt < 0.45, f"the locked status came {dt:.2f} s after the kill (refresh 0.5 s)"



def _disagreements(st) -> list[str]:
    """What one snapshot says twice and differently (empty when its lines tell one story)."""
    bad = []
    word, line, reasons = st.connection, st.connection_line, " ".join(st.lock_reasons)
    if word != "no follower yet" and not line.startswith(word + " · "):
        bad.append(f"connection {word!r} but line {line!r}")
    if st.streaming and (st.locked or word not in ("connected", "late")):
        bad.append(f"streaming while locked={st.locked}, connection {word!r}")
    if word in ("not answering", "lost") and not (st.locked and st.comms_lost):
        bad.append(f"{word!r} but locked={st.locked} comms_lost={st.comms_lost}")
    current = [r for r in st.lock_reasons if not r.startswith("earlier, ")]
    if "token gone" in line and any("token is still there" in r for r in current):
        bad.append(f"line {line!r} vs reasons {st.lock_reasons}")
    if "token present" in line and any("token is gone" in r for r in current):
        bad.append(f"line {line!r} vs reasons {st.lock_reasons}")
    if word in ("not answering", "lost") and not any(r.startswith(f"follower {word}")
                                                    for r in current):
        bad.append(f"{word!r} but reasons {st.lock_reasons}")
    if st.locked and reasons and reasons not in st.message:
        bad.append(f"message {st.message!r} lacks {reasons!r}")
    return bad


def test_every_line_of_a_status_tells_the_same_story(follower_proc, robot):
    """A follower stopped (SIGSTOP: not answering, its token still there), then killed while
    stopped (its token goes): every snapshot's connection word, connection line, lock reason,
    message and streaming flag agree, including the ones built in the milliseconds around each
    change; > 1 s later the lock reason says the token is gone, as the line does."""
    fp = follower_proc()
    seen: dict[int, object] = {}
    stop = multiprocessing.Event()

    with Leader(robot, LinkConfig(mode="client", connect=(fp.endpoint,)), fp.keys) as leader:
        _aligned(leader)

        def sample() -> None:
            while not stop.is_set():
                st = leader.status()
                seen.setdefault(st.seq, st)
                time.sleep(0.001)

        import threading

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            time.sleep(0.3)
            os.kill(fp.proc.pid, signal.SIGSTOP)
            wait_until(lambda: leader.status().connection == "not answering" or None, 5.0,
                       "not answering")
            time.sleep(0.3)
            fp.proc.kill()                                  # its token goes now
            fp.proc.wait(5)
            wait_until(lambda: leader.status().connection == "lost" or None, 5.0, "lost")
            time.sleep(1.2)
            last = leader.status()
        finally:
            stop.set()
            sampler.join(5)
    words = [st.connection for _, st in sorted(seen.items())]
    assert {"connected", "not answering", "lost"} <= set(words), set(words)
    bad = {seq: d for seq, st in seen.items() if (d := _disagreements(st))}
    assert not bad, f"{len(bad)} of {len(seen)} snapshots disagree: {list(bad.items())[:3]}"
    assert last.connection == "lost" and "token gone" in last.connection_line
    assert last.lock_reasons == ("follower lost: its liveliness token is gone (process ended or "
                                 "network link closed)",)
    assert last.message.startswith("LOCKED: follower lost: its liveliness token is gone")
