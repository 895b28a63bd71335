"""The headset places an arm other than the Panda with B: real Chromium with IWER (injected by the test),
the real XR server and Leader, and an in-process follower node per robot.

One browser for all arms listed, one page per arm: the page loads that robot's GLB (every link gets
meshes), enters AR, and a B press at a controller pose puts the robot's base there (upright, the
leader's `base` equal to the controller heading of the pose the page sent). The Panda's B
placement and the rest of the headset are tested in tests/test_xr_page.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from ar_puppeteer.core import frames
from ar_puppeteer.core.config import available_robots
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.xr.server import XrServer
from ar_puppeteer.leader.loop import Leader
from ar_puppeteer.transport.link import LinkConfig
from browser import CHROMIUM, DEVICE, IWER
from browser import XR_ARGS as CHROMIUM_ARGS
from test_xr_page import button, set_controller
from test_xr_server import ensure_page_built, wait_for


# Every shipped arm (a page costs ~5 s on a quiet machine: GLB decode and software WebGL).
HEADSET_ARMS = sorted(available_robots())


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    if not IWER.is_file():
        pytest.fail(f"IWER (npm devDependency) missing at {IWER}: run `npm ci` in web/")
    ensure_page_built()
    pw = sync_playwright().start()
    try:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()
    finally:
        pw.stop()


@pytest.mark.parametrize("name", HEADSET_ARMS)
def test_the_headset_draws_the_arm_and_b_places_it(name, browser, free_port, tmp_path):
    from ar_puppeteer.follower.node import FollowerNode, FollowerOptions

    robot = RobotModel.load(name)
    opts = FollowerOptions(robot=name, listen=(f"tls/127.0.0.1:{free_port}",), rt_priority=0)
    with FollowerNode(opts) as node:
        leader = Leader(robot, LinkConfig(mode="client", connect=(node.listen[0],)),
                        node.keys).start()
        xr = XrServer(leader, host="127.0.0.1", port=0, cert_dir=tmp_path / "cfg",
                      announce=False)   # the user mesh cache, as tests/test_robots.py
        context = None
        try:
            xr.start()
            context = browser.new_context(viewport={"width": 480, "height": 320},
                                          ignore_https_errors=True)
            page = context.new_page()
            page.add_init_script(path=str(IWER))
            page.add_init_script(script=DEVICE)
            page.goto(xr.url)
            wait_for(lambda: page.evaluate("!!(window.arpState && window.arpState.arm)"), 30,
                     f"{name}: the page built the arm", 0.1)
            links = page.evaluate("window.arpState.arm.links.map((g) => g.children.filter("
                                  "(c) => c.isMesh).length)")
            assert len(links) > 0 and min(links) > 0, f"{name}: links without meshes {links}"
            page.click("#enter")
            wait_for(lambda: page.evaluate("window.arpState.mode") == "immersive-ar", 15,
                     f"{name}: an AR session", 0.1)
            set_p = np.array([0.2, 0.7, -0.6])
            set_controller(page, "right", set_p)
            wait_for(lambda: any(m.right is not None for m in xr.last_input.values()), 10,
                     f"{name}: a controller pose at the server")
            assert leader.status().base.position == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
            button(page, "right", "b-button", 1.0)
            wait_for(lambda: np.linalg.norm(leader.status().base.position) > 0.5, 10,
                     f"{name}: base placed")
            button(page, "right", "b-button", 0.0)
            msg = next(m for m in xr.last_input.values() if m.right is not None)
            want = frames.controller_heading(frames.xr_to_world(msg.right.position,
                                                                msg.right.quat_xyzw))
            base = leader.status().base
            assert np.allclose(base.position, want.translation, atol=5e-3), (base, want)
            x_axis = frames.se3_from_pos_wxyz(base.position, base.wxyz).rotation[:, 0]
            assert abs(x_axis[2]) < 1e-9                                     # upright
            wait_for(lambda: np.allclose(page.evaluate("window.arpState.status.base_xr.p"),
                                         msg.right.position, atol=1e-2), 5,
                     f"{name}: the page draws the base marker where the leader put it")
        finally:
            if context is not None:
                context.close()
            xr.stop()
            leader.stop()
