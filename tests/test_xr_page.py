"""The headset page end to end: real Chromium, IWER (injected by the test only), the real XR
server and Leader, and a real sim follower subprocess whose published state and received
commands are read over zenoh.

IWER emulates a Quest 3; controllers are driven with `device.controllers.<hand>.position` and
`updateButtonValue(...)`, exactly the buttons the page maps (A/B/X, trigger).
"""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core import frames
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.inputs.xr.server import XrServer
from ar_puppeteer.leader.loop import Leader
from ar_puppeteer.transport.link import LinkConfig, StateSubscriber, open_session
from ar_puppeteer.wire import joint_state
from playwright.sync_api import sync_playwright
import pixels
from test_xr_server import ensure_page_built, tolerant_model, wait_aligned, wait_for
from browser import CHROMIUM, DEVICE, IWER, ROOT
from browser import XR_ARGS as CHROMIUM_ARGS

ARTIFACTS = ROOT / "artifacts"
BLUE, GREEN, RED = 0x2F6FFF, 0x22CC55, 0xFF2020
GHOST_OK, GHOST_LOCKED = 0x00AFBE, 0x9632E6


class CommandWatch:
    """Every command the follower's router delivers, with its arrival time (own zenoh session)."""

    def __init__(self, session, keys):
        self.lock = threading.Lock()
        self.samples: list[tuple[float, np.ndarray]] = []
        self._sub = session.declare_subscriber(keys.command, self._on)

    def _on(self, sample) -> None:
        msg = joint_state.decode(sample.payload.to_bytes())
        with self.lock:
            self.samples.append((time.monotonic(), msg.position.copy()))

    def since(self, t: float) -> list[np.ndarray]:
        with self.lock:
            return [p for ts, p in self.samples if ts >= t]

    def close(self) -> None:
        self._sub.undeclare()


@pytest.fixture(scope="module")
def rig(follower_proc_module, tmp_path_factory):
    if not IWER.is_file():
        pytest.fail(f"IWER (npm devDependency) missing at {IWER}: run `npm ci` in web/")
    ensure_page_built()
    ARTIFACTS.mkdir(exist_ok=True)
    tmp = tmp_path_factory.mktemp("xrpage")
    f = follower_proc_module()
    model = tolerant_model(tmp)
    session = open_session(LinkConfig(mode="client", connect=(f.endpoint,)))
    state = StateSubscriber(session, f.keys, model.config.n_joints)
    commands = CommandWatch(session, f.keys)
    leader = Leader(model, LinkConfig(mode="client", connect=(f.endpoint,))).start()
    xr = XrServer(leader, host="127.0.0.1", port=0, cert_dir=tmp / "cfg", cache_dir=tmp / "cache",
                  announce=False)
    pw = browser = None
    try:
        xr.start()
        wait_aligned(leader)
        pw = sync_playwright().start()
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        context = browser.new_context(viewport={"width": 720, "height": 480},
                                      ignore_https_errors=True)
        page = context.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("console", lambda m: errors.append(m.text)
                if "Content Security Policy" in m.text else None)   # the CSP allows the page
        page.add_init_script(path=str(IWER))
        page.add_init_script(script=DEVICE)
        page.goto(xr.url)
        # Polled with evaluate (the DevTools protocol): the page's CSP forbids the string
        # evaluation wait_for_function uses, as it should.
        wait_for(lambda: page.evaluate("!!(window.arpState && window.arpState.firstRenderMs "
                                       "!== null)"), 30, "the page's first render", 0.1)
        assert page.inner_text("#st-server") == "Server: connected"
        assert page.inner_text("#st-follower").startswith("Follower: connected · newest state")
        page.screenshot(path=str(ARTIFACTS / "xr_connect.png"))
        page.click("#enter")
        wait_for(lambda: page.evaluate("window.arpState.mode !== null"), 15, "an XR session", 0.1)
        yield {"leader": leader, "xr": xr, "page": page, "state": state, "commands": commands,
               "model": model, "browser": browser, "errors": errors, "follower": f}
    finally:
        if browser is not None:
            browser.close()
        if pw is not None:
            pw.stop()
        xr.stop()
        leader.stop()
        commands.close()
        state.close()
        session.close()


PANEL_TEXT_PX = 512 - 2 * 22      # web/src/panel.js: canvas width less its margins


def ghost_cover(page, name: str, full_png: bytes) -> tuple[float, int]:
    """How much of the leader arm the ghost changes on screen: `full_png` (everything drawn,
    the panel hidden: its numbers change between pictures), then pictures without the ghost's
    meshes and without the arm's too (that difference is where the arm is drawn). Returns the
    fraction of arm pixels the ghost changes (> 0.1 in a channel), and their count."""
    import numpy as np_

    def shot(tag):
        time.sleep(0.4)
        return pixels.rgb(page.screenshot(path=str(ARTIFACTS / f"xr_ghost_{name}_{tag}.png")))

    meshes = "(r, v) => r.traverse((o) => { if (o.isMesh) o.visible = v; })"
    try:
        page.evaluate(f"({meshes})(window.arpState.ghost.root, false)")
        arm = shot("arm")
        page.evaluate(f"({meshes})(window.arpState.arm.root, false)")
        empty = shot("none")
    finally:
        page.evaluate(f"({meshes})(window.arpState.ghost.root, true)")
        page.evaluate(f"({meshes})(window.arpState.arm.root, true)")
    where = np_.abs(arm - empty).max(axis=-1) > 0.1
    changed = np_.abs(pixels.rgb(full_png) - arm).max(axis=-1) > 0.1
    n = int(where.sum())
    return (float((changed & where).sum()) / max(n, 1)), n


def show_panel(page, shown: bool) -> None:
    page.evaluate(f"window.arpState.panel.mesh.visible = {'true' if shown else 'false'}")


def set_controller(page, side: str, p) -> None:
    page.evaluate(f"([x, y, z]) => window.__xrDevice.controllers.{side}.position.set(x, y, z)",
                  [float(v) for v in p])


def button(page, side: str, name: str, value: float) -> None:
    page.evaluate(f"(v) => window.__xrDevice.controllers.{side}.updateButtonValue('{name}', v)",
                  float(value))


def page_state(page, key: str):
    return page.evaluate(f"window.arpState.{key}")


def received_right(xr: XrServer):
    """The newest right-hand grip position (XR) the server received from the page."""
    msgs = [m for m in xr.last_input.values() if m.right is not None]
    return None if not msgs else np.array(msgs[-1].right.position)


def grip_offset(rig, set_p) -> np.ndarray:
    """IWER's grip pose sits a few cm from the set (target-ray) position: measure it."""
    page, xr = rig["page"], rig["xr"]
    set_controller(page, "right", set_p)
    wait_for(lambda: received_right(xr) is not None and
             np.linalg.norm(received_right(xr) - set_p) < 0.2, 5, "controller pose at the server")
    time.sleep(0.2)
    return received_right(xr) - np.asarray(set_p)


def sphere_xr(xr: XrServer) -> np.ndarray:
    return np.array(xr.status_message()["sphere_xr"]["p"])


def follower_ee_world(rig) -> np.ndarray:
    st = rig["state"].latest()
    base = rig["leader"].base_pose()
    return (base * rig["model"].fk(st.q)).translation


def move_into_sphere(rig, offset) -> None:
    page, xr = rig["page"], rig["xr"]
    set_controller(page, "right", sphere_xr(xr) - offset)
    wait_for(lambda: page_state(page, "status.sphere") == "HOVER" and
             page_state(page, "sphereColor") == BLUE, 15, "blue sphere (HOVER)")


def test_enter_ar_and_place_base_with_b(rig):
    page, xr, leader = rig["page"], rig["xr"], rig["leader"]
    assert page_state(page, "mode") == "immersive-ar"
    assert page.evaluate("document.getElementById('connect').style.display") == "none"
    set_p = np.array([0.3, 0.8, -0.7])
    grip_offset(rig, set_p)
    assert leader.status().base.position == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    button(page, "right", "b-button", 1.0)
    wait_for(lambda: np.linalg.norm(leader.status().base.position) > 0.5, 5, "base placed")
    button(page, "right", "b-button", 0.0)
    msg = next(m for m in xr.last_input.values() if m.right is not None)
    want = frames.controller_heading(frames.xr_to_world(msg.right.position, msg.right.quat_xyzw))
    assert np.allclose(leader.status().base.position, want.translation, atol=2e-3)
    b = leader.status().base
    assert b.position[2] == pytest.approx(want.translation[2], abs=2e-3)  # XR y -> world z
    # The page draws the base marker where the leader put it (in XR coordinates), once the
    # next status reaches it (statuses stream on their own clock, not with the B press).
    marker_js = "(() => { const s = window.arpState.status; return s.base_xr.p; })()"
    wait_for(lambda: np.allclose(page.evaluate(marker_js), msg.right.position, atol=5e-3), 5,
             "the page's base marker at the placed base", 0.05)


B_POSES = {   # (yaw, pitch, roll) of the pointing ray, degrees: IWER's set pose is the ray
    "level": (60.0, 0.0, 0.0),
    "pitched down": (-35.0, -45.0, 0.0),
    "rolled": (120.0, -20.0, 90.0),
    "pitched 70 up": (30.0, 70.0, 0.0),
}


def test_b_heading_robot_x_where_the_controller_points(rig):
    """B places the robot with +X along where the controller points (its target ray's forward
    projected on the floor), not along the grip's -Z, which on IWER's Quest 3 is ~45 degrees
    off the ray (pointing 70 degrees up, the grip's forward tips over backwards). Four poses,
    each within 10 degrees. Put back at the origin afterwards (later tests expect it)."""
    page, leader = rig["page"], rig["leader"]
    base0 = leader.status().base
    set_controller(page, "right", [0.1, 0.9, -0.6])
    errors = {}
    for name, (yaw, pitch, roll) in B_POSES.items():
        r = (pin.utils.rpyToMatrix(0.0, np.radians(yaw), 0.0)
             @ pin.utils.rpyToMatrix(np.radians(pitch), 0.0, 0.0)
             @ pin.utils.rpyToMatrix(0.0, 0.0, np.radians(roll)))
        q = pin.Quaternion(r)
        page.evaluate("([x, y, z, w]) => window.__xrDevice.controllers.right.quaternion"
                      ".set(x, y, z, w)", [q.x, q.y, q.z, q.w])
        time.sleep(0.3)
        before = leader.status().base
        button(page, "right", "b-button", 1.0)
        wait_for(lambda: leader.status().base != before, 5, f"base placed ({name})")
        button(page, "right", "b-button", 0.0)
        b = leader.status().base
        x_axis = frames.se3_from_pos_wxyz(b.position, b.wxyz).rotation[:, 0]
        assert abs(x_axis[2]) < 1e-9                     # upright
        forward = frames.C_WORLD_XR @ (r @ np.array([0.0, 0.0, -1.0]))
        want = forward[:2] / np.linalg.norm(forward[:2])
        errors[name] = float(np.degrees(np.arccos(np.clip(np.dot(x_axis[:2], want), -1, 1))))
        time.sleep(0.2)
    msg = next(m for m in rig["xr"].last_input.values() if m.right is not None)
    assert msg.right.ray_xyzw is not None, "the page sends its target ray"
    page.evaluate("window.__xrDevice.controllers.right.quaternion.set(0, 0, 0, 1)")
    leader.submit(InputEvent(source="test:base", pose=frames.se3_from_pos_wxyz(
        base0.position, base0.wxyz), place=True))
    leader.submit(InputEvent(source="test:base", place=False))
    wait_for(lambda: leader.status().base == base0, 5, "base back at the origin")
    assert max(errors.values()) < 10.0, {k: round(v, 1) for k, v in errors.items()}


def test_grasp_move_fault_and_regrasp(rig):
    page, xr, leader, commands = rig["page"], rig["xr"], rig["leader"], rig["commands"]
    offset = grip_offset(rig, sphere_xr(xr) + np.array([0.0, 0.3, 0.0]))
    assert page_state(page, "status.sphere") == "IDLE"
    move_into_sphere(rig, offset)
    button(page, "right", "a-button", 1.0)
    wait_for(lambda: page_state(page, "status.sphere") == "GRASPED" and
             page_state(page, "sphereColor") == GREEN, 5, "green sphere (GRASPED)")
    page.screenshot(path=str(ARTIFACTS / "xr_grasped.png"))
    start = follower_ee_world(rig)
    # 5 cm along XR +X (= world +X) over one second, a step every 10 ms.
    page.evaluate("""(d) => new Promise((done) => {
        const c = window.__xrDevice.controllers.right.position;
        const x0 = c.x, t0 = performance.now();
        const id = setInterval(() => {
            const k = Math.min(1, (performance.now() - t0) / 1000);
            c.x = x0 + d * k;
            if (k >= 1) { clearInterval(id); done(); }
        }, 10);
    })""", 0.05)
    end = time.monotonic() + 6.0
    moved = follower_ee_world(rig) - start
    while moved[0] < 0.04 and time.monotonic() < end:
        time.sleep(0.05)
        moved = follower_ee_world(rig) - start
    st = leader.status()
    assert moved[0] >= 0.04, (f"follower moved {moved.round(4).tolist()} m; leader: sphere "
                              f"{st.sphere} fault {st.fault_reason} locked {st.lock_reasons}")
    assert abs(moved[1]) < 0.015 and abs(moved[2]) < 0.015, moved
    assert leader.status().sphere == "GRASPED" and not leader.status().locked
    time.sleep(1.0)  # let the virtual arm settle so the held target is constant
    # Teleport the controller 1 m: the grasp faults, the sphere turns red, no new target goes out.
    before_fault = follower_ee_world(rig)
    p = np.array(page.evaluate("(() => { const c = window.__xrDevice.controllers.right.position;"
                               " return [c.x, c.y, c.z]; })()"))
    set_controller(page, "right", p + np.array([1.0, 0.0, 0.0]))
    wait_for(lambda: page_state(page, "status.sphere") == "FAULT" and
             page_state(page, "sphereColor") == RED, 5, "red sphere (FAULT)")
    assert leader.status().fault_reason
    t_fault = time.monotonic()
    held = np.array(leader.status().command_q)
    time.sleep(0.8)
    after = commands.since(t_fault)
    assert after, "the leader keeps streaming its (held) target"
    drift = max(float(np.max(np.abs(c[:7] - held))) for c in after)
    assert drift < 2e-3, f"a new target reached the follower after the fault ({drift:.4f} rad)"
    assert np.linalg.norm(follower_ee_world(rig) - before_fault) < 0.01
    shot = pixels.counts(page.screenshot(path=str(ARTIFACTS / "xr_fault.png")))
    assert shot["red"] > 100, shot                  # a FAULT is red, and only the sphere
    assert shot["violet"] < 30, "a fault does not lock the ghost"
    assert any(h["why"] == "fault" for h in page_state(page, "haptics")), "a fault vibration"
    wait_for(lambda: "Let go of A, then grasp again" in
             [d["text"] for d in page_state(page, "panel.drawn")], 5, "the panel's way out")
    # Release A, come back into the sphere, press again: grasped (green) again.
    button(page, "right", "a-button", 0.0)
    wait_for(lambda: page_state(page, "status.sphere") in ("IDLE", "HOVER"), 5, "fault cleared")
    move_into_sphere(rig, offset)
    button(page, "right", "a-button", 1.0)
    wait_for(lambda: page_state(page, "status.sphere") == "GRASPED" and
             page_state(page, "sphereColor") == GREEN, 5, "green again after regrasp")
    button(page, "right", "a-button", 0.0)
    wait_for(lambda: leader.status().operator is None, 5, "released")


def test_trigger_drives_gripper(rig):
    page, leader, commands = rig["page"], rig["leader"], rig["commands"]
    rc = rig["model"].config
    want = rc.gripper_open_m + 0.8 * (rc.gripper_closed_m - rc.gripper_open_m)
    button(page, "right", "trigger", 0.8)
    wait_for(lambda: abs(leader.status().command_gripper_m - want) < 1e-6, 5, "gripper command")
    t = time.monotonic()
    sent = wait_for(lambda: commands.since(t), 5, "a command with the gripper")
    assert sent[-1][7] == pytest.approx(want, abs=1e-6)
    button(page, "right", "trigger", 0.0)
    wait_for(lambda: abs(leader.status().command_gripper_m - rc.gripper_open_m) < 1e-6, 5,
             "gripper open again")


def test_left_x_realigns(rig):
    page, xr, leader = rig["page"], rig["xr"], rig["leader"]
    offset = grip_offset(rig, sphere_xr(xr) + np.array([0.0, 0.3, 0.0]))
    move_into_sphere(rig, offset)
    button(page, "right", "a-button", 1.0)
    wait_for(lambda: leader.status().sphere == "GRASPED", 5, "GRASPED")
    applied = leader.status().events_applied
    button(page, "left", "x-button", 1.0)
    # Realign releases the grasp although A is still held, and sets leader := follower.
    wait_for(lambda: leader.status().sphere != "GRASPED", 5, "grasp released by realign")
    st = leader.status()
    assert st.events_applied > applied and st.operator is None
    assert np.allclose(st.q, st.follower_q, atol=0.02)
    button(page, "left", "x-button", 0.0)
    button(page, "right", "a-button", 0.0)
    time.sleep(0.3)
    assert leader.status().sphere != "GRASPED"


def test_colours_and_vibration_say_fault_and_lock_apart(rig):
    """In the headset's view: the leader arm in its own greys, the idle sphere amber, the
    aligned ghost teal; a stopped follower locks the leader: the ghost turns violet (never the
    FAULT red), and the controllers get a 'lock' pulse through WebXR's hapticActuators."""
    page, leader, xr = rig["page"], rig["leader"], rig["xr"]
    button(page, "right", "a-button", 0.0)
    # The robot 0.9 m ahead, right of the head-locked panel, on a 0.8 m table, facing the
    # headset (large in view); the controller out of the sphere.
    ahead = pin.SE3(pin.utils.rpyToMatrix(0.0, 0.0, -np.pi / 2), np.array([0.4, 0.9, 0.8]))
    leader.submit(InputEvent(source="test:base", pose=ahead, place=True))
    leader.submit(InputEvent(source="test:base", place=False))
    wait_for(lambda: np.allclose(leader.status().base.position, ahead.translation), 15, "placed")
    set_controller(page, "right", sphere_xr(xr) + np.array([0.35, 0.35, 0.0]))
    wait_aligned(leader)
    wait_for(lambda: page_state(page, "status.locked") is False and
             page_state(page, "status.sphere") == "IDLE", 10, "aligned and idle on the page")
    show_panel(page, False)               # (the panel's numbers change from picture to picture)
    time.sleep(0.5)
    aligned_png = page.screenshot(path=str(ARTIFACTS / "xr_aligned.png"))
    aligned = pixels.counts(aligned_png)
    assert aligned["amber"] > 150, aligned          # the idle sphere
    assert aligned["teal"] > 100, aligned           # the aligned ghost's outline
    assert aligned["grey"] > 2000, aligned          # the leader arm's own materials
    assert aligned["red"] < 30 and aligned["violet"] < 30, aligned
    assert page_state(page, "ghostColor") == GHOST_OK
    covered, arm_px = ghost_cover(page, "aligned", aligned_png)
    assert arm_px > 2000, arm_px
    assert covered < 0.2, f"the aligned ghost changes {covered:.0%} of the arm's pixels"
    pulses = len(page_state(page, "haptics"))
    proc = rig["follower"].proc
    os.kill(proc.pid, signal.SIGSTOP)
    try:
        wait_for(lambda: page_state(page, "status.locked") and
                 page_state(page, "ghostColor") == GHOST_LOCKED, 10, "violet ghost (LOCKED)")
        wait_for(lambda: any(h["why"] == "lock" for h in page_state(page, "haptics")[pulses:]),
                 5, "a lock vibration")
        time.sleep(0.3)
        locked_png = page.screenshot(path=str(ARTIFACTS / "xr_locked.png"))
        locked = pixels.counts(locked_png)
        covered_locked, _ = ghost_cover(page, "locked", locked_png)
        drawn = page_state(page, "panel.drawn")
        reason = page_state(page, "status.lock_reasons")[0]
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        show_panel(page, True)
    assert covered_locked > 0.6, f"a locked ghost covers only {covered_locked:.0%} of the arm"
    # The headset panel shows the whole reason, wrapped within the panel, and what to do.
    text = " ".join(d["text"] for d in drawn)
    # (not answering; or lost once the stopped follower's zenoh lease ran out meanwhile)
    assert reason.startswith(("follower not answering", "follower lost")), reason
    assert reason in text, (reason, text)
    assert "Press X" in text, text
    assert max(d["width"] for d in drawn) <= PANEL_TEXT_PX, drawn
    assert locked["violet"] > 500 and locked["teal"] < 100, locked
    assert locked["red"] < 30, "a lock is not drawn in the fault colour"
    assert locked["amber"] > 150, "the sphere keeps its own colour while locked"
    wait_aligned(leader)


def test_page_reconnects_after_dropped_socket(rig):
    page, xr = rig["page"], rig["xr"]
    sources_before = set(xr.last_input)
    xr.drop_connections(1012, "test restart")
    wait_for(lambda: page_state(page, "link.reconnects") >= 1 and page_state(page, "connected"),
             10, "the page to reconnect")
    wait_for(lambda: set(xr.last_input) - sources_before, 5, "input from the new connection")
    count = page_state(page, "statusCount")
    wait_for(lambda: page_state(page, "statusCount") > count + 5, 5, "status flowing again")
    assert not rig["errors"], rig["errors"]


def test_wrong_token_refused(rig):
    xr, browser = rig["xr"], rig["browser"]
    context = browser.new_context(ignore_https_errors=True)
    try:
        page = context.new_page()
        resp = page.goto(f"https://127.0.0.1:{xr.port}/?token=wrong")
        assert resp.status == 403
        assert "token" in page.inner_text("body")
        page.screenshot(path=str(ARTIFACTS / "xr_refused.png"))
    finally:
        context.close()
    # A page whose token stops being valid (leader restarted) shows the refusal, no retry loop.
    page, good = rig["page"], xr.token
    xr.token = "rotated-" + good
    try:
        xr.drop_connections(1012, "token rotated")
        wait_for(lambda: page_state(page, "refused"), 10, "the page to show the refusal")
        assert "token" in page_state(page, "refused")
        assert "refused" in page.evaluate("document.getElementById('st-server').textContent")
    finally:
        xr.token = good


def test_the_paper_palette_reaches_the_headset(rig):
    """`--palette paper` (here set on the running server): a page that connects gets the paper's
    colours in its hello and draws the sphere and the ghost in them."""
    from ar_puppeteer.inputs.palette import PALETTES

    xr, browser = rig["xr"], rig["browser"]
    paper = PALETTES["paper"].to_web()
    xr.palette = PALETTES["paper"]
    context = browser.new_context(viewport={"width": 360, "height": 240}, ignore_https_errors=True)
    try:
        page = context.new_page()
        page.add_init_script(path=str(IWER))
        page.add_init_script(script=DEVICE)
        page.goto(xr.url)
        wait_for(lambda: page.evaluate("!!(window.arpState && window.arpState.ghostColor "
                                       "!= null && window.arpState.status)"), 30,
                 "the page drew the ghost", 0.1)
        def drawn():
            s = page_state(page, "status")
            return (page_state(page, "sphereColor") == paper["sphere"][s["sphere"]] and
                    page_state(page, "ghostColor") == paper["ghost"][
                        "aligned" if s["ghost_ok"] else "locked"])
        wait_for(drawn, 10, "the paper's colours on the page")
        assert page_state(page, "hello.palette.name") == "paper"
    finally:
        xr.palette = PALETTES["default"]
        context.close()
