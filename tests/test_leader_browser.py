"""The desktop UI in a real browser: headless Chromium renders the viser scene, and a mouse drag
on the grasp sphere moves the (subprocess) follower.

The camera is set per client on connect to look at the end effector, so the sphere is in the
middle of the canvas. Software WebGL is slow here: waits are generous and the drag is retried.
Screenshots land in artifacts/ for a human to look at.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.viser_ui import ViserUi
from ar_puppeteer.leader.loop import Leader, LeaderConfig
from ar_puppeteer.transport.link import LinkConfig
import pixels
from waiting import wait_until as _wait
from browser import ARGS, CHROMIUM

playwright = pytest.importorskip("playwright.sync_api")

ARTIFACTS = Path(__file__).resolve().parent.parent / "artifacts"
W, H = 960, 640


def _pixels(png: bytes) -> np.ndarray:
    from io import BytesIO

    from PIL import Image

    return np.asarray(Image.open(BytesIO(png)).convert("RGB")).astype(int)


@pytest.fixture
def ui_rig(follower_proc, free_port):
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} not installed")
    fp = follower_proc()
    robot = RobotModel.load("panda")
    # As in `ar-puppeteer demo`: a page load can starve the sim follower past the state timeout
    # on this machine; the leader then realigns by itself once nobody holds the arm.
    leader = Leader(robot, LinkConfig(mode="client", connect=(fp.endpoint,)), fp.keys,
                    LeaderConfig(auto_realign_after_s=1.0)).start()
    ui = None
    try:
        ui = ViserUi(leader, host="127.0.0.1", port=free_port)
        ui.follower_pid = fp.proc.pid
        _wait(lambda: not leader.status().locked, 15.0, "leader aligned with the follower")
        yield leader, ui, robot
    finally:
        if ui is not None:
            ui.close()
        leader.stop()


def test_browser_renders_scene_and_mouse_drag_moves_follower(ui_rig):
    leader, ui, robot = ui_rig
    ARTIFACTS.mkdir(exist_ok=True)
    ee0 = np.array(leader.status().ee.position)
    fq0 = np.array(leader.status().follower_q)
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": W, "height": H})
            page.goto(ui.url, timeout=60_000)
            # The scene's canvas (viser also has a 0x0 one, and uPlot draws small ones).
            page.wait_for_function("[...document.querySelectorAll('canvas')].some("
                                   "(c) => c.width >= 400 && c.height >= 300)", timeout=60_000)

            counts = []

            def rendered():
                png = page.screenshot(timeout=60_000)
                (ARTIFACTS / "leader_browser_last.png").write_bytes(png)
                img = _pixels(png)
                centre = img[H // 2 - 160:H // 2 + 160, W // 2 - 240:W // 2 + 160]
                dark = int(np.sum(np.sum(centre, axis=-1) < 330))             # arm shading and dark parts
                spread = np.max(centre, axis=-1) - np.min(centre, axis=-1)
                ghost = int(np.sum(spread > 40))   # the tinted ghost (green aligned / red locked)
                counts.append((dark, ghost))
                return (dark, ghost) if dark > 100 and ghost > 300 else None

            try:
                _wait(rendered, 90.0, "robot and ghost pixels on the canvas", 1.0)
            except AssertionError:
                raise AssertionError(f"(dark, ghost) pixel counts seen: {counts[-5:]}") from None
            page.screenshot(path=str(ARTIFACTS / "leader_browser_before_drag.png"))

            cam = np.array(ui.camera_offset, dtype=float)
            forward = -cam / np.linalg.norm(cam)
            right = np.cross(forward, [0.0, 0.0, 1.0])
            right /= np.linalg.norm(right)
            moved = None
            for _attempt in range(3):
                _wait(lambda: not leader.status().locked, 15.0, "aligned before dragging")
                before = ui.drag_events
                page.mouse.move(W / 2, H / 2)
                time.sleep(0.3)
                page.mouse.down()
                # Small steps, slow enough for the velocity gate (software WebGL makes each
                # move wait for a frame anyway).
                for k in range(1, 13):
                    page.mouse.move(W / 2 + 4 * k, H / 2)
                    time.sleep(0.08)
                page.mouse.up()
                try:
                    moved = _wait(lambda: _follower_moved(leader, robot, fq0, right), 8.0,
                                  "the follower to move")
                    break
                except AssertionError:
                    if ui.drag_events > before and leader.status().sphere == "FAULT":
                        leader.submit_json('{"source": "test", "grasp": false}')
                    continue
            assert moved is not None, (f"drag did not move the follower (drag events "
                                       f"{ui.drag_events}, status {leader.status().message})")
            assert ui.drag_events >= 3
            page.screenshot(path=str(ARTIFACTS / "leader_browser_after_drag.png"))
            _plots_update(page, ui)
            _colours_say_one_thing_each(page, leader, ui)
        finally:
            browser.close()
    st = leader.status()
    assert st.sphere in ("IDLE", "HOVER"), "drag end released the grasp"
    ee1 = np.array(st.ee.position)
    assert np.dot(ee1 - ee0, right) > 0.02, (ee0, ee1)


SCENE = (slice(H // 2 - 200, H // 2 + 200), slice(60, 600))   # the arm, left of the GUI panel


def _plots_update(page, ui) -> None:
    """The three uPlot charts are in the panel, and what they draw changes as time passes."""
    charts = page.locator(".uplot")
    _wait(lambda: charts.count() == 3 or None, 30.0, "three uPlot charts in the panel")
    for title in ("Tracking error |leader - follower| per joint (mrad)",
                  "Command rate streamed (Hz)", "Lag by stage, hand -> follower (ms)"):
        assert page.get_by_text(title).count() >= 1, title
    rate = charts.nth(1)
    rate.scroll_into_view_if_needed()
    first = rate.screenshot()
    updates = ui.plots.updates
    _wait(lambda: ui.plots.updates >= updates + 3 or None, 20.0, "chart updates sent")
    _wait(lambda: rate.screenshot() != first or None, 30.0, "the command-rate chart to redraw",
          1.0)


def _scene_counts(page, name: str) -> dict:
    png = page.screenshot(timeout=60_000)
    (ARTIFACTS / f"leader_browser_{name}.png").write_bytes(png)
    return pixels.counts(png, SCENE)


def _colours_say_one_thing_each(page, leader, ui) -> None:
    """Aligned: grey arm, amber sphere, teal ghost. A FAULT makes the sphere red (the ghost
    stays teal); a stopped follower LOCKS: the ghost turns violet, nothing turns red."""
    page.mouse.move(5, H - 5)
    _wait(lambda: (not leader.status().locked and leader.status().sphere == "IDLE") or None,
          20.0, "aligned and idle")
    seen = []

    def aligned():
        c = _scene_counts(page, "aligned")
        seen.append(c)
        return c if c["amber"] > 200 and c["teal"] > 100 and c["grey"] > 2000 else None

    try:
        c = _wait(aligned, 30.0, "grey arm, amber sphere, teal ghost outline", 1.0)
    except AssertionError:
        raise AssertionError(f"colour counts: {seen[-3:]}") from None
    assert c["red"] < 50 and c["violet"] < 50, c
    covered, arm_px = _ghost_cover(page, ui, "aligned")
    assert arm_px > 2000, arm_px
    assert covered < 0.2, f"the aligned ghost changes {covered:.0%} of the arm's pixels"
    ee = leader.status().ee
    grab = {"source": "test:colours", "grasp": True,
            "pose": {"position": list(ee.position), "wxyz": list(ee.wxyz)}}
    leader.submit_json(json.dumps(grab))
    _wait(lambda: leader.status().sphere == "GRASPED" or None, 10.0, "grasped")
    far = dict(grab, pose={"position": [ee.position[0] + 1.0, *ee.position[1:]],
                           "wxyz": list(ee.wxyz)})
    leader.submit_json(json.dumps(far))
    _wait(lambda: leader.status().sphere == "FAULT" or None, 10.0, "FAULT")
    c = _wait(lambda: (lambda c: c if c["red"] > 200 else None)(_scene_counts(page, "fault")),
              30.0, "a red sphere", 1.0)
    assert c["violet"] < 50, "a FAULT does not lock"
    leader.submit_json('{"source": "test:colours", "grasp": false}')
    fp_pid = ui.follower_pid
    os.kill(fp_pid, signal.SIGSTOP)
    try:
        _wait(lambda: leader.status().locked or None, 10.0, "LOCKED (follower stopped)")
        c = _wait(lambda: (lambda c: c if c["violet"] > 500 else None)(
            _scene_counts(page, "locked")), 30.0, "a violet ghost", 1.0)
        covered, _ = _ghost_cover(page, ui, "locked")
        assert covered > 0.6, f"a locked ghost covers only {covered:.0%} of the arm"
    finally:
        os.kill(fp_pid, signal.SIGCONT)
    assert c["red"] < 50 and c["teal"] < 200, c
    assert c["amber"] > 200, "the idle sphere keeps its colour while locked"


def _ghost_cover(page, ui, name: str) -> tuple[float, int]:
    """The fraction of the leader arm's pixels the ghost changes (> 0.1 in a channel), from
    pictures with and without the ghost, and without the arm too (where the arm is drawn)."""
    def shot(tag):
        time.sleep(1.5)                     # software WebGL: let a frame or two render
        png = page.screenshot(timeout=60_000)
        (ARTIFACTS / f"leader_browser_ghost_{name}_{tag}.png").write_bytes(png)
        return pixels.rgb(png)[SCENE]

    full = shot("both")
    ui.ghost.root.visible = False
    try:
        arm = shot("arm")
        ui.robot_arm.root.visible = False
        empty = shot("none")
    finally:
        ui.ghost.root.visible = True
        ui.robot_arm.root.visible = True
    where = np.abs(arm - empty).max(axis=-1) > 0.1
    changed = np.abs(full - arm).max(axis=-1) > 0.1
    n = int(where.sum())
    return float((changed & where).sum()) / max(n, 1), n


def _follower_moved(leader, robot, fq0, right) -> float | None:
    st = leader.status()
    if st.follower_q is None:
        return None
    base = leader.base_pose()
    p0 = (base * robot.fk(fq0, robot.new_data())).translation
    p1 = (base * robot.fk(np.array(st.follower_q), robot.new_data())).translation
    d = float(np.dot(p1 - p0, right))
    return d if d > 0.02 else None
