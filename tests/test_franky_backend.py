"""The `franky` backend. What runs here, and what it proves:

- Command shaping, gripper decisions and error mapping: unit tests, on franky's own types
  (franky.JointImpedanceTrackingMotion, JointReference, Errors, its exception classes), which
  the wheel lets us build without a robot.
- `--robot-ip` with nothing behind it: one clear error from franky's real libfranka.
- The backend end to end against franky-sim (PyPI): a MuJoCo FR3 that speaks the libfranka
  network protocol, so franky connects to it as to an arm. franky-sim enforces no limits and
  raises no reflexes, so reflexes are covered by the unit tests only.
None of this ran on a Franka arm: see docs/real-robot.md for what has.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower import franky as fb
from conftest import free_port
from waiting import wait_until

franky = pytest.importorskip("franky")
ROBOT = load_robot("panda")
SIM = Path(__file__).with_name("franky_sim_server.py")


def test_speed_cap_and_reference_steps():
    cap = fb.speed_cap_rad_s(ROBOT.velocity_max_rad_s, 0.1)
    assert cap == pytest.approx([0.2175] * 4 + [0.261] * 3)
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ConfigError, match="speed-factor"):
            fb.speed_cap_rad_s(ROBOT.velocity_max_rad_s, bad)
    ref, target = [0.0] * 7, [1.0, -1.0, 0.0001, 0.0, 0.0, 0.0, 0.0]
    out = fb.step_toward(ref, target, cap, 0.001)
    assert out[0] == pytest.approx(0.0002175) and out[1] == pytest.approx(-0.0002175)
    assert out[2] == pytest.approx(0.0001) and out[3:] == [0.0] * 4   # within the cap: reached
    for _ in range(3999):   # 4 s at 1 kHz: joint 1 has travelled cap x 4 s, never more
        out = fb.step_toward(out, target, cap, 0.001)
    assert out[0] == pytest.approx(4 * 0.2175)
    for _ in range(1000):   # then it stops on the target, without overshoot
        out = fb.step_toward(out, target, cap, 0.001)
    assert out[0] == 1.0 and out[1] == -1.0


def test_reference_and_gains_as_franky_takes_them():
    """The exact objects the backend builds: the paper's PD is franky's impedance law."""
    gains = ROBOT.follower.gains
    m = franky.JointImpedanceTrackingMotion(stiffness=np.array(gains.kp_nm_per_rad),
                                            damping=np.array(gains.kd_nms_per_rad), max_delta_tau=1.0)
    got = m.get_gains()
    assert got.stiffness.tolist() == list(gains.kp_nm_per_rad)
    assert got.damping.tolist() == list(gains.kd_nms_per_rad)
    ref = fb.step_toward(list(ROBOT.rest_q_rad), [x + 1.0 for x in ROBOT.rest_q_rad],
                         fb.speed_cap_rad_s(ROBOT.velocity_max_rad_s, 0.5), 0.002)
    m.set_reference(franky.JointReference(q=np.array(ref)))
    r = m.get_reference()
    assert r.q.tolist() == pytest.approx(ref) and r.dq.tolist() == [0.0] * 7   # qdot damped to 0
    with pytest.raises(ValueError, match="finite"):   # franky refuses a NaN reference itself
        m.set_reference(franky.JointReference(q=np.full(7, np.nan)))


def test_gripper_decisions():
    assert fb.gripper_action(0.0, 0.08, 0.005) == ("grasp", 0.0)
    assert fb.gripper_action(0.08, 0.0, 0.005) == ("move", 0.08)
    assert fb.gripper_action(0.043, 0.04, 0.005) is None        # within the deadband
    assert fb.gripper_action(0.5, 0.02, 0.005) == ("move", fb.HAND_MAX_WIDTH_M)   # clamped
    assert fb.gripper_action(-1.0, 0.02, 0.005) == ("grasp", 0.0)
    # with a command in flight, closing 0.08 -> 0.02 (the width read before it: 0.08)
    closing = (0.08, 0.02)
    assert fb.gripper_decision(0.022, 0.08, closing, 0.005) == "wait"     # its own target
    assert fb.gripper_decision(0.0, 0.08, closing, 0.005) == "wait"       # further: next command
    assert fb.gripper_decision(0.08, 0.08, closing, 0.005) == "stop"      # hold: stop where it is
    assert fb.gripper_decision(0.05, 0.08, closing, 0.005) == "stop"      # part way
    opening = (0.02, 0.06)
    assert fb.gripper_decision(0.0, 0.02, opening, 0.005) == "reverse"    # back past the start
    assert fb.gripper_decision(0.07, 0.02, opening, 0.005) == "wait"
    assert fb.gripper_decision(0.04, 0.02, None, 0.005) == ("move", 0.04)  # idle: as above


def test_reflexes_and_errors_map_to_one_line_reasons():
    reflex = franky.ControlException(
        'libfranka: Move command aborted: motion aborted by reflex! ["cartesian_reflex", '
        '"joint_velocity_violation"]\ncontrol_command_success_rate: 0.98')
    text = fb.describe_error(reflex)
    assert text.startswith("reflex; collision reflex: external force on the end effector")
    assert "a joint exceeded its velocity limit" in text and "\n" not in text
    assert fb.error_flags(reflex) == ("cartesian_reflex", "joint_velocity_violation")
    comm = franky.ControlException('libfranka: Move command aborted: motion aborted by reflex! '
                                   '["communication_constraints_violation"]')
    assert "PREEMPT_RT" in fb.describe_error(comm)
    net = fb.describe_error(franky.NetworkException("libfranka: UDP receive: Timeout"))
    assert net == "connection to the arm lost; libfranka: UDP receive: Timeout"
    assert "PREEMPT_RT" in fb.describe_error(franky.RealtimeException("libfranka: unable to set realtime"))
    assert fb.error_flags(franky.Errors()) == ()   # a healthy arm's error set
    stopped = fb.describe_error(franky.ControlException("libfranka: Move command aborted"),
                                robot_mode="UserStopped")
    assert stopped.startswith("user stop pressed")
    assert fb.describe_error(flags=["joint_reflex"]) == \
        "collision reflex: external joint torque above --collision-torque-nm"


def test_backend_refuses_bad_options_before_touching_any_robot():
    model = RobotModel(ROBOT)
    with pytest.raises(ConfigError, match="speed-factor"):
        fb.FrankyBackend(model, fb.FrankyOptions(robot_ip="127.0.0.1", speed_factor=2.0))
    b = fb.FrankyBackend(model, fb.FrankyOptions(robot_ip="127.0.0.1"))
    assert b.mode == "position" and b.fault is None and b.cap_rad_s[0] == pytest.approx(0.2175)


def test_unreachable_robot_ip_is_one_clear_error():
    """Nothing listens on 127.254.0.1:1337, so libfranka's connect is refused at once."""
    out = subprocess.run([sys.executable, "-m", "ar_puppeteer.cli", "follower", "--backend", "franky",
                          "--robot-ip", "127.254.0.1", "--listen", f"tls/127.0.0.1:{free_port()}"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    errors = [line for line in out.stderr.splitlines() if " ERROR " in line]
    assert len(errors) == 1 and "Traceback" not in out.stderr, out.stderr
    assert "cannot connect to the Franka arm at --robot-ip 127.254.0.1" in errors[0]
    assert "Connection to FCI refused" in errors[0] and "FCI is activated in Desk" in errors[0]
    rt = fb.connect_error("10.0.0.2", franky.RealtimeException(
        "libfranka: Running kernel does not have realtime capabilities."))
    assert "PREEMPT_RT" in str(rt) and "ping" not in str(rt)   # this PC's set-up, not the link


def test_robot_ip_is_required_and_every_option_is_documented(capsys):
    from ar_puppeteer.apps.follower import parse_cli
    with pytest.raises(SystemExit) as exc:
        parse_cli(["--backend", "franky"])
    assert exc.value.code == 2 and "--robot-ip" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_cli(["--backend", "franky", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for name, f in fb.FrankyOptions.__dataclass_fields__.items():
        assert f"--{name.replace('_', '-')}" in text
    assert "FCI address of the arm" in text and "(default: 0.1)" in text
    opts, backend = parse_cli(["--backend", "franky", "--robot-ip", "10.0.0.2", "--speed-factor", "0.3",
                               "--listen", "tcp/127.0.0.1:1"])
    assert opts.backend == "franky" and opts.listen == ("tcp/127.0.0.1:1",)
    assert backend == fb.FrankyOptions(robot_ip="10.0.0.2", speed_factor=0.3)


# --- against franky-sim ---------------------------------------------------------------------

class FrankySim:
    def __init__(self, tmp: Path, hostname: str | None = None):
        self.log_path = tmp / f"franky-sim-{time.monotonic_ns()}.log"
        args = [] if hostname is None else ["--hostname", hostname]
        with open(self.log_path, "wb") as out:
            self.proc = subprocess.Popen([sys.executable, str(SIM), *args], stdout=out,
                                         stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        line = wait_until(lambda: self._ready() or self.proc.poll() is not None, 60.0, "franky-sim")
        assert self.proc.poll() is None, self.log_path.read_text()
        self.ip = line.split()[-1]

    def _ready(self):
        return next((x for x in self.log_path.read_text().splitlines() if "franky-sim ready" in x), None)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(5.0)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()


@contextlib.contextmanager
def _streaming(fc: FollowerClient, q, gripper_m: float):
    """Stream a fixed target at 100 Hz for as long as the block runs (a leader holding still)."""
    stop = threading.Event()
    t = threading.Thread(target=fc.stream, args=((q, gripper_m), 100.0), kwargs={"stop": stop}, daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        t.join(5.0)


@pytest.fixture(scope="module")
def sims(tmp_path_factory):
    """The module's franky-sim (a list: a test that kills it puts its replacement there)."""
    pytest.importorskip("franky_sim")
    running = [FrankySim(tmp_path_factory.mktemp("franky-sim"))]
    try:
        yield running
    finally:
        for sim in running:
            sim.close()


def test_franky_sim_preempted_motion_is_a_control_fault_and_recovers(sims):
    """In-process: stopping franky's motion from outside is a real libfranka ControlException in
    franky's control thread, the kind a reflex raises; the node must hold, report and recover."""
    from ar_puppeteer.follower.node import FollowerNode, FollowerOptions
    node = FollowerNode(FollowerOptions(backend="franky", listen=(f"tls/127.0.0.1:{free_port()}",)),
                        backend_options=fb.FrankyOptions(robot_ip=sims[0].ip, realtime="ignore",
                                                         gripper=False))
    with node:
        wait_until(lambda: node.status()["backend_status"]["robot_mode"] == "Move", 5.0, "torque control")
        q0 = np.array(node.controller.state.q)
        node.backend._robot.stop()
        st = wait_until(lambda: (x := node.status())["fault"] and x, 5.0, "the fault")
        assert st["status"] == "holding" and st["fault"].startswith("control error"), st["fault"]
        assert "preempted" in st["fault"]
        assert node.backend.state_fresh   # the link is fine: state keeps flowing
        res = node.recover(10.0)
        assert res["ok"] and "recovery done" in res["detail"], res
        wait_until(lambda: node.status()["backend_status"]["robot_mode"] == "Move", 5.0, "torque control again")
        assert node.status()["fault"] is None
        assert np.max(np.abs(np.array(node.controller.q_filt) - q0)) < 0.01   # restarted where it was


def test_franky_sim_follow_gripper_fault_and_recover(tmp_path, follower_proc, sims):
    sim = sims[0]
    fp = follower_proc("--backend", "franky", "--robot-ip", sim.ip, "--realtime", "ignore",
                       "--speed-factor", "0.2")
    with FollowerClient(fp.endpoint, fp.keys, ROBOT) as fc:
        s = fc.wait_for_state(5.0)
        assert np.max(np.abs(s.q - np.array(ROBOT.rest_q_rad))) < 0.01
        assert s.gripper_m == pytest.approx(0.02, abs=1e-3)   # the hand's width / 2
        st = fc.status()
        assert st["status"] == "waiting" and st["fault"] is None
        assert st["backend_status"]["robot_mode"] == "Move"   # torque control, holding
        assert st["backend_status"]["gripper"]["commands"] == 0   # nothing moved at start
        time.sleep(0.3)   # no leader has bound: the arm holds what it measured at start
        still = fc.wait_for_state(2.0, after_seq=fc.latest_state().seq)
        assert np.max(np.abs(still.q - s.q)) < 2e-3 and abs(still.gripper_m - s.gripper_m) < 1e-6

        q = s.q.copy()
        q[3] += 0.1
        t0 = time.monotonic()
        with _streaming(fc, q, 0.03):   # the sim runs slower than real time on a busy machine
            end = fc.wait_until(lambda x: abs(x.q[3] - q[3]) < 0.01, 10.0)
            # speed factor 0.2: at most 0.435 rad/s, so 0.1 rad takes >= 0.23 s
            assert time.monotonic() - t0 > 0.23
            assert np.max(np.abs(np.delete(end.q - s.q, 3))) < 0.01
            fc.wait_until(lambda x: abs(x.gripper_m - 0.03) < 2e-3, 10.0)   # opened 4 -> 6 cm (move)
        with _streaming(fc, q, 0.01):
            fc.wait_until(lambda x: abs(x.gripper_m - 0.01) < 2e-3, 10.0)   # closed to 2 cm (grasp)
        assert fc.status()["backend_status"]["gripper"]["commands"] == 2
        end = fc.wait_for_state()

        sim.kill()
        st = fc.wait_status(lambda x: x["fault"] is not None, 10.0)
        assert st["holding"] and st["status"] == "holding"
        assert st["fault"].startswith("connection to the arm lost"), st["fault"]
        fc.send(end.q, 0.03)
        st = fc.wait_status(lambda x: x["rejected"]["fault"] >= 1, 3.0)
        assert st["last_reject_reason"] == "fault"
        n = fc.states_received
        time.sleep(0.2)
        assert fc.states_received == n, "no stale state while the link is down"
        assert not fc.recover(20.0)["ok"]   # nothing to reconnect to

        sim = sims[0] = FrankySim(tmp_path, sim.ip)   # the "arm" comes back (at its start posture)
        res = fc.recover(20.0)
        assert res["ok"], res
        st = fc.wait_status(lambda x: x["backend_status"]["robot_mode"] == "Move", 3.0)
        assert st["fault"] is None
        back = fc.wait_for_state(5.0, after_seq=fc.latest_state().seq)
        assert np.max(np.abs(back.q - np.array(ROBOT.rest_q_rad))) < 0.01   # held where it is
