"""VirtualArm: simulated (not teleported) tracking, gravity compensation, stability, clamping."""


import numpy as np
import pytest
from ar_puppeteer.core.config import ArmGains
from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError, UnstableGainsError
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.core.virtual_arm import MAX_ELAPSED_S, VirtualArm

FRAME_S = 0.02  # the leader loop runs at 50 Hz


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load("panda")


def run_frames(arm: VirtualArm, seconds: float, record_joint: int | None = None):
    """Step at the leader frame rate; returns per-frame q of one joint when asked."""
    trace = []
    for _ in range(int(round(seconds / FRAME_S))):
        arm.step(FRAME_S)
        if record_joint is not None:
            trace.append(arm.q[record_joint])
    return np.array(trace)


def test_from_config_uses_robot_config(robot):
    arm = VirtualArm.from_config(robot)
    cfg = robot.config
    assert arm.gains == cfg.virtual_arm
    assert arm.substep_s == pytest.approx(cfg.virtual_arm_substep_s) == pytest.approx(1e-3)
    assert 0.0 < arm.stability_margin < 1.0
    np.testing.assert_array_equal(arm.q, robot.q_rest)
    np.testing.assert_array_equal(arm.qdot, np.zeros(robot.nq))


@pytest.mark.parametrize("joint", range(7))
def test_step_response_settles_without_teleporting(robot, joint):
    arm = VirtualArm.from_config(robot)
    target = robot.q_rest.copy()
    target[joint] += 0.1
    arm.set_target(target)
    trace = run_frames(arm, 0.5, record_joint=joint) - robot.q_rest[joint]
    # Simulated, not teleported: after one 20 ms frame the joint has moved, but not most of the way.
    assert 0.001 < trace[0] < 0.05
    # Settled: every joint (coupling included) within 2 mrad by 0.3 s and 0.1 mrad by 0.5 s.
    err_03 = np.abs(_q_after(robot, target, 0.3) - target).max()
    assert err_03 < 2e-3
    assert np.abs(arm.q - target).max() < 1e-4
    # Overshoot of the stepped joint below 2 mrad (2% of the step).
    assert trace.max() - 0.1 < 2e-3


def _q_after(robot, target, seconds):
    arm = VirtualArm.from_config(robot)
    arm.set_target(target)
    run_frames(arm, seconds)
    return arm.q


@pytest.mark.parametrize("loaded", [False, True], ids=["rest", "stretched"])
def test_no_drift_at_rest_under_gravity(robot, loaded):
    q0 = robot.q_rest.copy()
    if loaded:  # arm reaching forward: ~51 N m of gravity torque on joint 2
        q0[1], q0[3] = 0.8, -1.0
    arm = VirtualArm(robot, robot.config.virtual_arm, q0=q0)
    arm.set_target(q0)
    worst = 0.0
    for _ in range(100):  # 2 s
        arm.step(FRAME_S)
        worst = max(worst, float(np.abs(arm.q - q0).max()))
    assert worst < 1e-6
    assert np.abs(arm.qdot).max() < 1e-6


def test_huge_damping_without_armature_is_rejected(robot):
    n = robot.nq
    gains = ArmGains(kp_nm_per_rad=(600.0,) * n, kd_nms_per_rad=(5000.0,) * n,
                     armature_kgm2=(0.0,) * n)
    with pytest.raises(UnstableGainsError, match=r"dt \* max eig\(M\^-1 Kd\)") as info:
        VirtualArm(robot, gains, substep_s=1e-3)
    assert isinstance(info.value, ArPuppeteerError)
    assert "armature" in str(info.value)


def test_libfranka_gains_need_armature(robot):
    """The usual libfranka set is unstable on bare URDF inertias at 1 ms unless joint armature
    (rotor inertia, ~0.2-0.6 kg m^2) is added."""
    n = robot.nq
    kp = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)
    kd = (50.0, 50.0, 50.0, 50.0, 30.0, 25.0, 15.0)
    with pytest.raises(UnstableGainsError):
        VirtualArm(robot, ArmGains(kp, kd, (0.0,) * n))
    arm = VirtualArm(robot, ArmGains(kp, kd, (0.3,) * 4 + (0.2,) * 3))
    assert arm.stability_margin < 1.0


def test_negative_or_malformed_gains_rejected(robot):
    cfg = robot.config.virtual_arm
    neg = ArmGains(cfg.kp_nm_per_rad, (-1.0,) + cfg.kd_nms_per_rad[1:], cfg.armature_kgm2)
    with pytest.raises(UnstableGainsError, match=">= 0"):
        VirtualArm(robot, neg)
    short = ArmGains(cfg.kp_nm_per_rad[:6], cfg.kd_nms_per_rad, cfg.armature_kgm2)
    with pytest.raises(ConfigError, match="expected 7 values"):
        VirtualArm(robot, short)
    with pytest.raises(ConfigError, match="substep_s"):
        VirtualArm(robot, cfg, substep_s=0.0)


def test_elapsed_is_clamped(robot):
    a, b = VirtualArm.from_config(robot), VirtualArm.from_config(robot)
    target = robot.q_rest + 0.05
    a.set_target(target)
    b.set_target(target)
    a.step(5.0)  # a stalled loop: integrates 0.1 s, not 5 s
    b.step(MAX_ELAPSED_S)
    assert MAX_ELAPSED_S == pytest.approx(0.1)
    assert a.sim_time_s == pytest.approx(0.1)
    assert a.substeps == 100
    assert a.clamped_steps == 1 and b.clamped_steps == 0
    np.testing.assert_allclose(a.q, b.q, atol=1e-12)
    np.testing.assert_allclose(a.qdot, b.qdot, atol=1e-12)


def test_fractional_elapsed_is_carried_over(robot):
    arm = VirtualArm.from_config(robot)
    arm.step(0.0005)
    assert arm.substeps == 0
    arm.step(0.0005)
    assert arm.substeps == 1
    for _ in range(3):
        arm.step(0.0015)
    assert arm.substeps == 5  # 5.5 ms elapsed -> 5 substeps, 0.5 ms carried
    for _ in range(50):
        arm.step(FRAME_S)
    assert arm.substeps == 1005
    assert arm.sim_time_s == pytest.approx(1.005)


@pytest.mark.parametrize("elapsed", [-0.01, float("nan"), float("inf")])
def test_bad_elapsed_rejected(robot, elapsed):
    arm = VirtualArm.from_config(robot)
    with pytest.raises(ValueError, match="elapsed_s"):
        arm.step(elapsed)
    assert arm.substeps == 0


@pytest.mark.parametrize("bad, reason", [
    (np.zeros(6), r"shape \(7,\)"),
    (np.zeros((7, 1)), r"shape \(7,\)"),
    (np.array([0, 0, 0, np.nan, 0, 0, 0.0]), r"non-finite value at joint index \[3\]"),
    (np.array([0, np.inf, 0, 0, 0, 0, -np.inf]), r"joint index \[1, 6\]"),
    (["a"] * 7, "expected 7 numbers"),
    (None, r"shape \(7,\), got \(\)"),
])
def test_bad_target_rejected(robot, bad, reason):
    arm = VirtualArm.from_config(robot)
    before = arm.target
    with pytest.raises(ValueError, match=reason):
        arm.set_target(bad)
    np.testing.assert_array_equal(arm.target, before)
    with pytest.raises(ValueError):
        arm.reset(bad)


def test_target_clipped_into_limits(robot):
    arm = VirtualArm.from_config(robot)
    target = robot.q_rest.copy()
    target[3] = 0.5  # joint 4 upper limit is -0.07 rad
    arm.set_target(target)
    assert arm.target[3] == pytest.approx(robot.q_max[3])
    run_frames(arm, 1.0)
    assert robot.within_limits(arm.q, tol=1e-3)
    assert arm.q[3] == pytest.approx(robot.q_max[3], abs=1e-3)


def test_reset_teleports_and_state_is_copied(robot):
    arm = VirtualArm.from_config(robot)
    q = robot.q_rest + 0.1
    arm.reset(q, qdot=np.full(robot.nq, 0.2))
    np.testing.assert_array_equal(arm.q, q)
    np.testing.assert_array_equal(arm.target, q)
    np.testing.assert_array_equal(arm.qdot, np.full(robot.nq, 0.2))
    view = arm.q
    view[:] = 0.0
    np.testing.assert_array_equal(arm.q, q)
    arm.reset(q)
    run_frames(arm, 0.5)  # target followed the reset: nothing moves
    np.testing.assert_allclose(arm.q, q, atol=1e-9)


def test_velocity_feed_forward_removes_the_pd_lag_behind_a_ramp(robot):
    """A target ramping at 0.2 rad/s on joint 1: without its velocity the PD trails by about
    2 zeta / wn (60 ms with the derived gains); with it, by almost nothing."""
    lag = {}
    for ff in (False, True):
        arm = VirtualArm.from_config(robot)
        q0 = robot.q_rest.copy()
        arm.reset(q0)
        v = np.zeros(7)
        v[0] = 0.2
        for k in range(1, 301):                     # 1.5 s in 5 ms steps
            arm.set_target(q0 + v * k * 0.005, v if ff else None)
            arm.step(0.005)
        lag[ff] = (q0[0] + 0.2 * 1.5 - arm.q[0]) / 0.2   # s behind the ramp
        if ff:
            assert np.allclose(arm.target_velocity, v)
    assert 0.045 < lag[False] < 0.075, lag
    assert abs(lag[True]) < 0.005, lag
    arm.set_target(arm.q)                            # a target at rest: no feed-forward left
    assert not arm.target_velocity.any()
