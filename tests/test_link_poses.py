"""Link poses for both UIs, checked against an independent FK of the full URDF model."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.render.link_poses import LinkPoseError, LinkPoser

LINKS = ("panda_link0", "panda_link1", "panda_link2", "panda_link3", "panda_link4",
         "panda_link5", "panda_link6", "panda_link7", "panda_hand", "panda_leftfinger",
         "panda_rightfinger")


def test_absolute_and_parent_relative_poses():
    robot = RobotModel.load("panda")
    poser = LinkPoser(robot.config, LINKS)
    assert poser.parents[:3] == (None, 0, 1)
    assert poser.parents[LINKS.index("panda_hand")] == LINKS.index("panda_link7")
    assert poser.parents[LINKS.index("panda_leftfinger")] == LINKS.index("panda_hand")
    q = robot.q_rest + 0.2
    world = poser.transforms(q, 0.03)
    hand = pin.SE3(world[LINKS.index("panda_hand")])
    tcp = robot.fk(q)                        # the core's reduced model: TCP 0.1034 m past the hand
    assert np.linalg.norm(hand.actInv(tcp).translation - [0, 0, 0.1034]) < 1e-4
    rel = poser.relative(q, 0.03)
    for i, parent in enumerate(poser.parents):
        composed = rel[i] if parent is None else world[parent] @ rel[i]
        np.testing.assert_allclose(composed, world[i], atol=1e-12)
    left = LINKS.index("panda_leftfinger")        # the gripper opening moves the fingers
    closed = poser.relative(q, 0.0)[left][:3, 3].copy()
    assert np.linalg.norm(rel[left][:3, 3] - closed) == pytest.approx(0.03, abs=1e-9)


def test_unknown_link_is_refused():
    with pytest.raises(LinkPoseError, match="nope"):
        LinkPoser(load_robot("panda"), ("panda_link0", "nope"))
