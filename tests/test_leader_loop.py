"""The leader's owner loop pays for simulated time as it passes, not inside event ticks."""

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
        arm = leader._arm
        seen, t_end = set(), time.monotonic() + 1.2
        sim0, wall0 = arm.sim_time_s, time.monotonic()
        lags = []
        while time.monotonic() < t_end:
            seen.add(id(leader.status()))     # a new snapshot per tick
            time.sleep(0.05)
            lags.append((time.monotonic() - wall0) - (arm.sim_time_s - sim0))
    # Ticks (and status snapshots) stay at rate_hz ...
    assert len(seen) <= 5
    # ... while the simulation kept up with the wall clock all along (generous: a 2-core VM
    # may stall a thread for tens of ms), not in 0.5 s lumps at each tick.
    assert max(lags) < 0.25
    assert sorted(lags)[len(lags) // 2] < 0.05


def test_sim_advance_rate_is_checked(robot):
    with pytest.raises(ConfigError, match="sim_advance_hz"):
        Leader(robot, ISOLATED, config=LeaderConfig(sim_advance_hz=0.0))
