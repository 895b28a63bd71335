"""The headless client API and `ar-puppeteer probe` against a real follower subprocess."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from ar_puppeteer import client as client_mod
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.wire.keys import Keys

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
