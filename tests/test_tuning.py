"""core/tuning.py and `ar-puppeteer tune`: gains from the model's inertia, a stability check that
catches what blows up, and a derived follower set whose joint 7 responds like the others."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from ar_puppeteer.core.config import ArmGains, load_robot, with_follower
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.core.tuning import check_stability, derive_gains, joint_inertia_kgm2
from ar_puppeteer.follower.controller import Controller
from ar_puppeteer.follower.sim import SimBackend

ROBOT = load_robot("panda")
SUBSTEP_S = 1.5e-3   # the follower's longest control sub-step


@pytest.fixture(scope="module")
def model():
    return RobotModel(ROBOT)


def test_derived_gains_follow_the_inertia(model):
    arm = ROBOT.follower.gains.armature_kgm2
    m = joint_inertia_kgm2(model, arm)
    g = derive_gains(model, 30.0, 1.0, arm)
    np.testing.assert_allclose(g.kp_nm_per_rad, m * 900.0, rtol=1e-4)
    np.testing.assert_allclose(g.kd_nms_per_rad, 2.0 * 30.0 * m, rtol=1e-4)
    assert ROBOT.follower.gain_set == "derived" and ROBOT.follower.gains == g   # done at load


def test_shipped_gain_sets_are_stable_and_the_check_catches_unstable_ones(model):
    fol = ROBOT.follower
    for name in ("derived", "paper"):
        gains = with_follower(ROBOT, gain_set_name=name).follower.gains
        st = check_stability(model, gains, SUBSTEP_S)
        assert st.stable and st.spectral_radius < 1.0 and st.damping_margin < 0.5, (name, st)
    va = check_stability(model, ROBOT.virtual_arm, ROBOT.virtual_arm_substep_s)
    assert va.stable
    # The same bandwidth on the bare URDF (no rotor inertia) is unstable in some postures.
    bare = derive_gains(model, 30.0, 1.0, (0.0,) * 7)
    assert not check_stability(model, bare, SUBSTEP_S).stable
    # Fifty times the damping is caught too (explicit damping diverges above dt * eig = 2).
    huge = ArmGains(fol.gains.kp_nm_per_rad, tuple(50 * x for x in fol.gains.kd_nms_per_rad),
                    fol.gains.armature_kgm2)
    assert check_stability(model, huge, SUBSTEP_S).spectral_radius > 1.0


def _t63(gain_set: str, joint: int, step: float = 0.05) -> float:
    cfg = with_follower(ROBOT, smoothing="none", gain_set_name=gain_set)
    sim = SimBackend(RobotModel(cfg))
    ctl = Controller(sim, cfg.follower)
    ctl.start(sim.connect(), 0.0)
    goal = np.array(cfg.rest_q_rad)
    goal[joint] += step
    for k in range(1, 3001):
        ctl.set_target(goal, 0.02, k * 1e-3)
        ctl.step(k * 1e-3)
        if ctl.state.q[joint] - cfg.rest_q_rad[joint] >= 0.632 * step:
            return k * 1e-3
    return float("inf")


def test_derived_gains_make_joint_7_respond_like_joint_1():
    derived = [_t63("derived", j) for j in (0, 6)]
    paper = [_t63("paper", j) for j in (0, 6)]
    assert derived[1] < 1.5 * derived[0], derived
    assert paper[1] > 5.0 * paper[0], paper     # the paper's kp 1 / kd 1 on joint 7


def test_tune_command_prints_every_set_and_its_check():
    out = subprocess.run([sys.executable, "-m", "ar_puppeteer", "tune", "panda"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "gain set 'paper' (explicit)" in text and "gain set 'derived'" in text
    assert "<- selected" in text and "UNSTABLE" not in text and text.count("STABLE") >= 4
    assert "panda_joint7" in text and "[virtual_arm]" in text


def test_tune_command_derives_a_new_set_and_flags_instability():
    out = subprocess.run([sys.executable, "-m", "ar_puppeteer", "tune", "panda", "--part", "follower",
                          "--bandwidth-rad-s", "400"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 1 and "UNSTABLE" in out.stdout
    assert "[follower.gain_sets.NAME]" in out.stdout and "kp_nm_per_rad = [" in out.stdout
    bad = subprocess.run([sys.executable, "-m", "ar_puppeteer", "tune", "nope"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "unknown robot 'nope'; available:" in bad.stderr


def test_tuning_imports_neither_viser_nor_zenoh():
    code = ("import sys, ar_puppeteer.core.tuning; "
            "print(any(m.split('.')[0] in ('viser', 'zenoh') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "False", out.stderr
