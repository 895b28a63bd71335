"""A headless leader process for tests: `python tests/leader_child.py ENDPOINT`.

The real `Leader` (owner loop, zenoh link as a client of the follower's router, no UI), so a
test can starve it (SIGSTOP) or flood its input as a separate process. Prints "leader up" and
runs until its stdin closes.
"""

from __future__ import annotations

import sys

from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.leader.loop import Leader, LeaderConfig
from ar_puppeteer.transport.link import LinkConfig
from ar_puppeteer.wire.keys import Keys


def main(endpoint: str) -> int:
    robot = RobotModel.load("panda")
    link = LinkConfig(mode="client", connect=(endpoint,))
    with Leader(robot, link, Keys(robot=robot.config.name), LeaderConfig(rate_hz=50.0)):
        print("leader up", flush=True)
        sys.stdin.read()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1]))
