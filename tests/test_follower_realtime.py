"""#10.1, follower side: the control and state threads run SCHED_FIFO where the OS allows it and
never spin; a refusal is one clear line and the follower works on; the state publisher only
sends states the controller measured (a hung control loop goes silent instead of repeating an
old state)."""

from __future__ import annotations

import os
import shutil
import socket
import threading
import time

import pytest
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.node import FollowerNode, FollowerOptions
from ar_puppeteer.follower.sim import SimBackend
from waiting import wait_until

ROBOT = load_robot("panda")


def _fifo_allowed() -> bool:
    try:
        param = os.sched_getparam(0)
        policy = os.sched_getscheduler(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, policy, param)
        return True
    except (OSError, AttributeError):
        return False


def _thread_policies(pid: int) -> dict[str, int]:
    """Thread name -> scheduling policy (0 other, 1 FIFO), from /proc."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                stat = f.read()
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                name = f.read().strip()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        out[f"{name}:{tid}"] = int(fields[38])   # field 41 of stat: policy
    return out


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        stat = f.read()
    fields = stat[stat.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.skipif(not _fifo_allowed(), reason="SCHED_FIFO not permitted here")
def test_control_and_state_threads_run_fifo_and_never_spin(follower_proc):
    f = follower_proc()
    with FollowerClient(f.endpoint, f.keys, ROBOT, leader_token=False) as fc:
        fc.wait_for_state(10.0)
        st = fc.status()
    assert "SCHED_FIFO priority 80" in st["realtime"]["control"]
    assert "SCHED_FIFO priority 79" in st["realtime"]["state"]
    assert "follower control thread: SCHED_FIFO priority 80" in f.log()
    fifo = [name for name, policy in _thread_policies(f.proc.pid).items() if policy == 1]
    assert len(fifo) == 2, _thread_policies(f.proc.pid)
    # A spinning FIFO thread would burn a whole core: the follower uses a fraction of one.
    c0, t0 = _cpu_s(f.proc.pid), time.monotonic()
    time.sleep(2.0)
    share = (_cpu_s(f.proc.pid) - c0) / (time.monotonic() - t0)
    assert share < 0.7, f"follower used {share:.0%} of a core while idle"


@pytest.mark.skipif(shutil.which("setpriv") is None, reason="needs util-linux setpriv")
def test_refused_realtime_is_one_clear_line_and_the_follower_works(tmp_path):
    """Without CAP_SYS_NICE (dropped with setpriv) and RLIMIT_RTPRIO 0 the request fails."""
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tls/127.0.0.1:{port}"
    log = tmp_path / "follower.log"
    cmd = ["setpriv", "--inh-caps=-sys_nice", "--bounding-set=-sys_nice", sys.executable, "-m",
           "ar_puppeteer.cli", "follower", "--listen", endpoint]
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        wait_until(lambda: "follower ready" in log.read_text() or proc.poll() is not None, 30.0,
                   "follower ready")
        text = log.read_text()
        if "SCHED_FIFO priority 80" in text:
            pytest.skip("setpriv could not take the capability away here")
        lines = [ln for ln in text.splitlines() if "control thread: SCHED_FIFO 80 refused" in ln]
        assert len(lines) == 1 and "normal scheduling" in lines[0] and "CAP_SYS_NICE" in lines[0]
        with FollowerClient(endpoint, robot=ROBOT, leader_token=False) as fc:
            fc.wait_for_state(10.0)
            assert "refused" in fc.status()["realtime"]["control"]
    finally:
        proc.terminate()
        proc.wait(10)


class HangableSim(SimBackend):
    """The sim arm whose state reads can be made to block (a hung driver)."""

    def __init__(self, robot):
        super().__init__(robot)
        self.running = threading.Event()
        self.running.set()

    def read_state(self):
        self.running.wait()
        return super().read_state()


def test_a_hung_control_loop_stops_the_state_stream_and_it_resumes():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tls/127.0.0.1:{port}"
    backend = HangableSim(RobotModel(ROBOT))
    opts = FollowerOptions(listen=(endpoint,), rt_priority=0)   # no FIFO inside pytest
    with FollowerNode(opts, robot=ROBOT, backend=backend), \
            FollowerClient(endpoint, robot=ROBOT, leader_token=False) as fc:
        fc.wait_for_state(10.0)
        backend.running.clear()          # the control loop blocks in read_state
        time.sleep(0.1)
        n = fc.states_received
        time.sleep(0.5)
        assert fc.states_received - n <= 1, "states kept coming from a hung control loop"
        backend.running.set()
        wait_until(lambda: fc.states_received - n > 20, 5.0, "states after the loop resumed")
