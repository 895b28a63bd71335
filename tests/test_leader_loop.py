"""The leader's owner loop: simulated time paid as it passes (not inside event ticks), the
status built at its own rate, and its configuration checked."""

import time

import pytest
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.leader.loop import Leader, LeaderConfig
from ar_puppeteer.transport.link import LinkConfig

ISOLATED = LinkConfig(mode="peer", listen=(), connect=())   # no follower anywhere


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load("panda")


def test_virtual_arm_advances_between_ticks_without_publishing(robot):
    cfg = LeaderConfig(rate_hz=2.0, sim_advance_hz=200.0)
    with Leader(robot, ISOLATED, config=cfg) as leader:
        arm = leader.teleop.arm
        t_end = time.monotonic() + 1.2
        sim0, wall0, ticks0 = arm.sim_time_s, time.monotonic(), leader.ticks
        lags = []
        while time.monotonic() < t_end:
            time.sleep(0.05)
            lags.append((time.monotonic() - wall0) - (arm.sim_time_s - sim0))
        ticks = leader.ticks - ticks0
    # Ticks stay at rate_hz ...
    assert ticks <= 4
    # ... while the simulation kept up with the wall clock all along (generous: a 2-core VM
    # may stall a thread for tens of ms), not in 0.5 s lumps at each tick.
    assert max(lags) < 0.25
    assert sorted(lags)[len(lags) // 2] < 0.05


def test_sim_advance_rate_is_checked(robot):
    with pytest.raises(ConfigError, match="sim_advance_hz"):
        Leader(robot, ISOLATED, config=LeaderConfig(sim_advance_hz=0.0))


def test_status_is_built_at_its_own_rate_not_per_tick(robot):
    """2 Hz ticks, 20 Hz status: UIs see fresh snapshots although little else happens."""
    cfg = LeaderConfig(rate_hz=2.0, status_rate_hz=20.0)
    with Leader(robot, ISOLATED, config=cfg) as leader:
        seq0, ticks0 = leader.status().seq, leader.ticks
        time.sleep(1.0)
        snapshots, ticks = leader.status().seq - seq0, leader.ticks - ticks0
    assert ticks <= 4
    assert snapshots >= 8, snapshots       # ~20 on a quiet machine
