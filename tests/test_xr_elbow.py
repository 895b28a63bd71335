"""The headset's elbow handle (inputs/xr/elbow.py, web/src/main.js): which handle a message acts
on, then real Chromium with IWER (injected by the test), the real XR server and Leader and an
in-process follower node: the right controller grabs the Panda's elbow sphere with A and moves
it; the virtual arm's elbow goes toward the controller while its hand keeps its pose, and the
desktop's input-gap rule faults it (red). An arm without `[model].elbow_frame` draws no elbow
sphere."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core import frames
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.xr.elbow import HandleRoute
from ar_puppeteer.inputs.xr.protocol import Hand
from ar_puppeteer.inputs.xr.server import XrServer
from ar_puppeteer.leader.loop import Leader
from ar_puppeteer.transport.link import LinkConfig
from browser import CHROMIUM, DEVICE, IWER
from browser import XR_ARGS as CHROMIUM_ARGS
from test_xr_page import BLUE, GREEN, RED, button, page_state, received_right, set_controller
from test_xr_server import ensure_page_built, wait_aligned, wait_for

HAND_TOL_M, HAND_TOL_RAD = 2e-4, 2e-3      # the IK goal's hand: the solver's 0.1 mm / 1 mrad, doubled
ARM_HAND_TOL_M, ARM_HAND_TOL_RAD = 3e-3, 0.01   # the simulated arm's hand (PD-tracked), moving


def _hand_at(world, a: bool = False) -> Hand:
    """A right controller at a world position (the page sends XR coordinates)."""
    return Hand(tuple(frames.C_WORLD_XR.T @ np.asarray(world, float)), (0.0, 0.0, 0.0, 1.0), a=a)


def test_a_message_acts_on_the_sphere_it_is_in_the_hand_winning_and_a_grasp_keeps_it():
    status = Leader(RobotModel.load("panda"), LinkConfig(mode="peer")).status()   # not started
    ee, elbow = np.array(status.ee.position), np.array(status.elbow["position"])
    assert np.linalg.norm(ee - elbow) > 2 * status.sphere_radius_m      # apart at rest
    route = HandleRoute()
    assert route.pick(_hand_at(elbow), status) == ("elbow", "ee")       # the hand's cleared
    assert route.pick(_hand_at(elbow, a=True), status) == ("elbow", None)
    # held: the elbow keeps every event, into the hand's sphere and on the release
    assert route.pick(_hand_at(ee, a=True), status) == ("elbow", None)
    assert route.pick(_hand_at(ee), status) == ("elbow", None)
    assert route.pick(_hand_at(ee), status) == ("ee", "elbow")
    # A held outside both spheres, then swept into the elbow's: still the hand's (no grab)
    assert route.pick(_hand_at(ee + [0, 0, 1.0], a=True), status) == ("ee", None)
    assert route.pick(_hand_at(elbow, a=True), status) == ("ee", None)
    assert route.pick(_hand_at(elbow), status) == ("ee", None)           # the release
    assert route.pick(None, status) == ("ee", None)                      # not tracked
    # overlapping spheres: inside both, the hand wins; inside the elbow's only, the elbow
    near = replace(status, elbow=dict(status.elbow, position=(ee + [0.1, 0, 0]).tolist()))
    assert route.pick(_hand_at(ee + [0.05, 0, 0]), near) == ("ee", None)
    assert route.pick(_hand_at(ee + [0.12, 0, 0]), near) == ("elbow", "ee")
    # an arm without an elbow handle: always the hand
    assert HandleRoute().pick(_hand_at(elbow), replace(status, elbow=None)) == ("ee", None)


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


def _open(browser, xr: XrServer):
    context = browser.new_context(viewport={"width": 480, "height": 320}, ignore_https_errors=True)
    page = context.new_page()
    page.add_init_script(path=str(IWER))
    page.add_init_script(script=DEVICE)
    page.goto(xr.url)
    wait_for(lambda: page.evaluate("!!(window.arpState && window.arpState.statusCount > 0)"), 30,
             "the page's first status", 0.1)
    return context, page


def _elbow_xr(xr: XrServer) -> np.ndarray:
    return np.array(xr.status_message()["elbow_xr"]["p"])


def _hand_error(pose: pin.SE3, hold: pin.SE3) -> tuple[float, float]:
    err = pin.log6(pose.actInv(hold)).vector
    return float(np.linalg.norm(pose.translation - hold.translation)), float(np.linalg.norm(err[3:]))


def test_the_right_controller_swings_the_elbow_and_the_hand_stays(browser, free_port, tmp_path):
    from ar_puppeteer.follower.node import FollowerNode, FollowerOptions

    robot = RobotModel.load("panda")
    opts = FollowerOptions(robot="panda", listen=(f"tls/127.0.0.1:{free_port}",), rt_priority=0)
    with FollowerNode(opts) as node:
        leader = Leader(robot, LinkConfig(mode="client", connect=(node.listen[0],)),
                        node.keys).start()
        xr = XrServer(leader, host="127.0.0.1", port=0, cert_dir=tmp_path / "cfg", announce=False)
        context = None
        try:
            xr.start()
            wait_aligned(leader)
            context, page = _open(browser, xr)
            page.click("#enter")
            wait_for(lambda: page_state(page, "mode") == "immersive-ar", 15, "an AR session", 0.1)
            assert page.evaluate("window.arpState.views[0].elbow.visible")
            # IWER's grip pose sits a few cm from the pose set: measure it, away from both spheres
            probe = _elbow_xr(xr) + [0.0, 0.4, 0.3]
            set_controller(page, "right", probe)
            wait_for(lambda: received_right(xr) is not None
                     and np.linalg.norm(received_right(xr) - probe) < 0.2, 10, "a controller pose")
            time.sleep(0.2)
            offset = received_right(xr) - probe
            elbow0_xr = _elbow_xr(xr)
            assert np.allclose(elbow0_xr, frames.C_WORLD_XR.T @ leader.status().elbow["position"],
                               atol=1e-4)                      # the status' elbow, in XR axes
            set_controller(page, "right", elbow0_xr - offset)
            wait_for(lambda: page_state(page, "status.elbow_xr.state") == "HOVER"
                     and page_state(page, "elbowColor") == BLUE, 10, "blue elbow sphere (HOVER)")
            assert page_state(page, "status.sphere") == "IDLE"
            button(page, "right", "a-button", 1.0)
            wait_for(lambda: page_state(page, "status.elbow_xr.state") == "GRASPED"
                     and page_state(page, "elbowColor") == GREEN, 10, "green elbow (GRASPED)")
            assert page_state(page, "status.sphere") == "IDLE"   # the hand's sphere is not held
            st = leader.status()
            base = frames.se3_from_pos_wxyz(st.base.position, st.base.wxyz)
            hold = frames.se3_from_pos_wxyz(st.ee.position, st.ee.wxyz)   # the hand at the grasp
            elbow0 = np.array(st.elbow["position"])
            # 8 cm along world +Y (XR -Z) over a second, a step every 10 ms
            move = np.array([0.0, 0.08, 0.0])
            page.evaluate("""(d) => new Promise((done) => {
                const c = window.__xrDevice.controllers.right.position;
                const z0 = c.z, t0 = performance.now();
                const id = setInterval(() => {
                    const k = Math.min(1, (performance.now() - t0) / 1000);
                    c.z = z0 + d * k;
                    if (k >= 1) { clearInterval(id); done(); }
                }, 10);
            })""", float((frames.C_WORLD_XR.T @ move)[2]))
            goal = elbow0 + move                          # the rigid link: elbow + the hand's move
            worst_cmd = worst_arm = (0.0, 0.0)
            end = time.monotonic() + 8.0
            while time.monotonic() < end:
                st = leader.status()
                cmd = _hand_error(base * robot.fk(leader.teleop.goal_q), hold)   # the IK goal
                arm = _hand_error(frames.se3_from_pos_wxyz(st.ee.position, st.ee.wxyz), hold)
                worst_cmd = tuple(map(max, worst_cmd, cmd))
                worst_arm = tuple(map(max, worst_arm, arm))
                moved = np.array(st.elbow["position"]) - elbow0
                if moved[1] > 0.04 and np.linalg.norm(st.qdot) < 0.02:
                    break
                time.sleep(0.03)
            st = leader.status()
            elbow1 = np.array(st.elbow["position"])
            assert st.elbow["state"] == "GRASPED", (st.elbow, st.message)
            assert elbow1[1] - elbow0[1] > 0.04, (elbow0, elbow1, st.message)
            assert np.linalg.norm(goal - elbow1) < np.linalg.norm(goal - elbow0) - 0.03
            assert worst_cmd[0] < HAND_TOL_M and worst_cmd[1] < HAND_TOL_RAD, worst_cmd
            assert worst_arm[0] < ARM_HAND_TOL_M and worst_arm[1] < ARM_HAND_TOL_RAD, worst_arm
            # the page drew the sphere where the elbow went; release ends the drag
            wait_for(lambda: np.allclose(page_state(page, "views[0].elbow.position.toArray()"),
                                         _elbow_xr(xr), atol=2e-3), 5, "the sphere at the elbow")
            # the desktop's rules: a held elbow whose input went silent > max_input_gap_s (1 s)
            # faults (red, a vibration, the panel's way out) until A is released
            page.evaluate("(ms) => { const t = performance.now(); while (performance.now() - t"
                          " < ms) {} }", 1500)
            wait_for(lambda: page_state(page, "status.elbow_xr.state") == "FAULT"
                     and page_state(page, "elbowColor") == RED, 10, "red elbow (FAULT)")
            assert "no input for" in leader.status().elbow["fault_reason"]
            wait_for(lambda: "Let go of A, then grasp again" in
                     [d["text"] for d in page_state(page, "panel.drawn")], 5, "the panel's way out")
            assert any(h["why"] == "fault" for h in page_state(page, "haptics"))
            button(page, "right", "a-button", 0.0)
            wait_for(lambda: leader.status().operator is None
                     and leader.status().elbow["state"] in ("IDLE", "HOVER"), 5, "released")
            assert leader.status().sphere == "IDLE"
        finally:
            if context is not None:
                context.close()
            xr.stop()
            leader.stop()


def test_an_arm_without_an_elbow_frame_draws_no_elbow_sphere(browser, tmp_path):
    robot = RobotModel.load("ur5")
    assert robot.config.elbow_frame is None
    leader = Leader(robot, LinkConfig(mode="peer"))     # not started: its status is enough
    xr = XrServer(leader, host="127.0.0.1", port=0, cert_dir=tmp_path / "cfg", announce=False)
    context = None
    try:
        xr.start()
        context, page = _open(browser, xr)
        assert page_state(page, "hello.elbow_radius_m") is None
        assert page_state(page, "status.elbow_xr") is None
        assert page.evaluate("window.arpState.views.length") == 1
        assert page.evaluate("window.arpState.views[0].elbow") is None
        assert page_state(page, "elbowColor") is None
    finally:
        if context is not None:
            context.close()
        xr.stop()
