"""Both hands in the headset: real Chromium with IWER (injected by the test only), the pair's
headset server, one Leader per arm and two real sim follower processes (SO-101s).

The left controller drives the left arm and the right the right, at the same time: moving one
hand moves its arm while the other arm holds; moving both moves both.
"""

from __future__ import annotations

import time
from contextlib import ExitStack

import numpy as np
import pytest
from ar_puppeteer.apps.bimanual import make_arm_leaders
from ar_puppeteer.apps.leader import LeaderOptions
from ar_puppeteer.core.config import robots_dir
from ar_puppeteer.core.pair import load_pair
from ar_puppeteer.inputs.xr.pair import XrPairServer
from playwright.sync_api import sync_playwright
from test_xr_page import button, set_controller
from test_xr_server import ensure_page_built, wait_aligned, wait_for
from browser import DEVICE, IWER
from browser import XR_ARGS as CHROMIUM_ARGS

BLUE = 0x2F6FFF
HANDS = {"left": ("x-button",), "right": ("a-button",)}


def tolerant_pair(tmp):
    """so101_pair with 1 s of follower silence allowed (software WebGL and two 1 kHz followers
    share two busy cores here): the pair TOML names a robot TOML next to it."""
    toml = (robots_dir() / "so101.toml").read_text()
    assert "follower_timeout_s = 0.25" in toml
    (tmp / "so101.toml").write_text(toml.replace("follower_timeout_s = 0.25",
                                                 "follower_timeout_s = 1.0"))
    pair = (robots_dir() / "pairs" / "so101_pair.toml").read_text()
    (tmp / "pair.toml").write_text(pair.replace('robot = "so101"', 'robot = "so101.toml"'))
    return tmp / "pair.toml"


@pytest.fixture(scope="module")
def rig(follower_proc_module, tmp_path_factory):
    if not IWER.is_file():
        pytest.fail(f"IWER (npm devDependency) missing at {IWER}: run `npm ci` in web/")
    ensure_page_built()
    tmp = tmp_path_factory.mktemp("xrpair")
    path = tolerant_pair(tmp)
    pair = load_pair(path)
    followers = [follower_proc_module(robot="so101", prefix=pair.arm_prefix("puppeteer", a.name))
                 for a in pair.arms]
    opts = LeaderOptions(robot=str(path), connect=tuple(f.endpoint for f in followers), xr_port=0)
    with ExitStack() as stack:
        leaders = make_arm_leaders(opts, pair, opts.check(), stack)
        xr = XrPairServer({a.name: (a, leaders[a.name]) for a in pair.arms}, host="127.0.0.1",
                          port=0, cert_dir=tmp / "cfg", cache_dir=tmp / "cache", announce=False)
        xr.start()
        stack.callback(xr.stop)
        for leader in leaders.values():
            wait_aligned(leader)
        pw = stack.enter_context(sync_playwright())
        browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        stack.callback(browser.close)
        page = browser.new_context(viewport={"width": 640, "height": 400},
                                   ignore_https_errors=True).new_page()
        page.add_init_script(path=str(IWER))
        page.add_init_script(script=DEVICE)
        page.goto(xr.url)
        wait_for(lambda: page.evaluate("!!(window.arpState && window.arpState.firstRenderMs "
                                       "!== null)"), 30, "the page's first render", 0.1)
        page.click("#enter")
        wait_for(lambda: page.evaluate("window.arpState.mode !== null"), 15, "an XR session", 0.1)
        yield {"leaders": leaders, "xr": xr, "page": page, "pair": pair}


def received(xr, hand: str):
    msgs = [getattr(m, hand) for m in xr.last_input.values() if getattr(m, hand) is not None]
    return None if not msgs else np.array(msgs[-1].position)


def arm_part(xr, name: str) -> dict:
    return next(a for a in xr.status_message()["arms"] if a["name"] == name)


def follower_q(leader) -> np.ndarray:
    return np.array(leader.status().follower_q)


def test_page_draws_both_arms_and_says_each_state(rig):
    page, xr = rig["page"], rig["xr"]
    hello = page.evaluate("window.arpState.hello.arms.map((a) => [a.name, a.hand, a.links.length])")
    assert [h[:2] for h in hello] == [["left", "left"], ["right", "right"]]
    assert page.evaluate("window.arpState.views.length") == 2
    assert page.evaluate("window.arpState.views.every((v) => v.arm && v.arm.root.visible)")
    # Each sphere is drawn at its own arm's end effector, 40 cm apart (the placements).
    spheres = page.evaluate("window.arpState.views.map((v) => v.sphere.position.toArray())")
    want = [arm_part(xr, n)["sphere_xr"]["p"] for n in ("left", "right")]
    assert np.allclose(spheres, want, atol=0.01)
    assert np.linalg.norm(np.subtract(*spheres)) == pytest.approx(0.4, abs=0.01)
    lines = page.evaluate("window.arpState.panel.drawn.map((l) => l.text)")
    text = " ".join(lines)
    assert "LEFT (left)" in text and "RIGHT (right)" in text, lines


def test_two_controllers_at_once_each_drives_its_own_arm(rig):
    page, xr, leaders = rig["page"], rig["xr"], rig["leaders"]
    offsets = {}
    for hand in ("left", "right"):     # IWER's grip pose sits a few cm from the set position
        probe = np.array(arm_part(xr, hand)["sphere_xr"]["p"]) + [0.0, 0.3, 0.0]
        set_controller(page, hand, probe)
        wait_for(lambda: received(xr, hand) is not None
                 and np.linalg.norm(received(xr, hand) - probe) < 0.2, 5, f"{hand} pose")
        time.sleep(0.2)
        offsets[hand] = received(xr, hand) - probe
    for hand in ("left", "right"):
        centre = np.array(arm_part(xr, hand)["sphere_xr"]["p"])
        set_controller(page, hand, centre - offsets[hand])
        wait_for(lambda: arm_part(xr, hand)["sphere"] == "HOVER", 10, f"{hand} sphere HOVER")
    wait_for(lambda: page.evaluate("window.arpState.views.map((v) => v.sphereColor)")
             == [BLUE, BLUE], 10, "both spheres drawn blue (HOVER) on the page")
    for hand, (name,) in HANDS.items():
        button(page, hand, name, 1.0)
    wait_for(lambda: all(leaders[h].status().sphere in ("GRASPED", "PARTIAL") for h in HANDS),
             10, "both spheres grasped")
    starts = {h: np.array(arm_part(xr, h)["sphere_xr"]["p"]) - offsets[h] for h in HANDS}
    q0 = {h: follower_q(leaders[h]) for h in HANDS}

    # Only the right hand moves (XR +Y is up): the right arm follows, the left one holds.
    for k in range(1, 21):            # 4 cm in 1 s: well inside the SO-101's speed limits
        set_controller(page, "right", starts["right"] + [0.0, 0.002 * k, 0.0])
        time.sleep(0.05)
    wait_for(lambda: np.abs(follower_q(leaders["right"]) - q0["right"]).max() > 0.02, 8,
             "the right follower to move")
    time.sleep(0.3)
    assert np.abs(follower_q(leaders["left"]) - q0["left"]).max() < 0.01, "the left arm held"
    assert leaders["left"].status().sphere in ("GRASPED", "PARTIAL")

    # Both hands at once: the left one up (XR +y, world +z), the right one along XR +x (world +x).
    q1 = {h: follower_q(leaders[h]) for h in HANDS}
    ee1 = {h: np.array(leaders[h].status().ee.position) for h in HANDS}
    right_now = starts["right"] + [0.0, 0.04, 0.0]
    for k in range(1, 21):
        set_controller(page, "left", starts["left"] + [0.0, 0.002 * k, 0.0])
        set_controller(page, "right", right_now + [0.002 * k, 0.0, 0.0])
        time.sleep(0.05)
    for h in HANDS:
        wait_for(lambda: np.abs(follower_q(leaders[h]) - q1[h]).max() > 0.02, 8,
                 f"the {h} follower to move")
    time.sleep(0.3)
    d_left = np.array(leaders["left"].status().ee.position) - ee1["left"]
    d_right = np.array(leaders["right"].status().ee.position) - ee1["right"]
    assert d_left[2] > 0.03 and d_right[0] > 0.03, (d_left, d_right, [
        leaders[h].status().sphere for h in HANDS])
    for hand, (name,) in HANDS.items():
        button(page, hand, name, 0.0)
    wait_for(lambda: all(leaders[h].status().sphere in ("IDLE", "HOVER") for h in HANDS), 5,
             "both released")
    assert not any(leaders[h].status().locked for h in HANDS)


def test_pair_events_route_hands_place_the_pair_and_realign_locked_arms():
    """Plain values: each hand's pose, grasp and trigger go to its arm; B places every arm at
    its placement around the heading; Y realigns only the locked arms, once per press."""
    from ar_puppeteer.core import frames
    from ar_puppeteer.inputs.xr.pair import ArmRoute, PairButtons, pair_events
    from ar_puppeteer.inputs.xr.protocol import Hand, XrInput

    pair = load_pair("so101_pair")
    routes = tuple(ArmRoute(a.name, a.hand, a.base) for a in pair.arms)
    left = Hand((-0.2, 1.0, -0.4), (0.0, 0.0, 0.0, 1.0), trigger=0.3, a=True)
    right = Hand((0.2, 1.1, -0.5), (0.0, 0.0, 0.0, 1.0), trigger=0.9)
    buttons = PairButtons()
    out = pair_events("xr:1", XrInput(1, 10.0, right, left), buttons, 1.0, routes, {})
    assert out["left"].grasp and not out["right"].grasp
    assert (out["left"].gripper, out["right"].gripper) == (0.3, 0.9)
    assert np.allclose(out["left"].pose.translation, frames.xr_to_world(left.position,
                                                                        left.quat_xyzw).translation)
    assert not any(ev.place or ev.realign for ev in out.values())
    # B: both arms placed, 40 cm apart as in the pair, around the right controller's heading.
    pressed = Hand(right.position, right.quat_xyzw, b=True)
    out = pair_events("xr:1", XrInput(2, 20.0, pressed, left), buttons, 1.1, routes, {})
    assert out["left"].place and out["right"].place
    gap = out["left"].pose.translation - out["right"].pose.translation
    assert np.linalg.norm(gap) == pytest.approx(0.4, abs=1e-9) and abs(gap[2]) < 1e-9
    out = pair_events("xr:1", XrInput(3, 30.0, pressed, left), buttons, 1.2, routes, {})
    assert not any(ev.place for ev in out.values()), "B held: placed once"
    # Y: only the locked arm is realigned.
    y = Hand(left.position, left.quat_xyzw, b=True)
    out = pair_events("xr:1", XrInput(4, 40.0, right, y), buttons, 1.3, routes,
                      {"left": False, "right": True})
    assert out["right"].realign and not out["left"].realign
