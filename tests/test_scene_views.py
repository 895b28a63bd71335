"""The follower's world in both leader views, with real parts: a MuJoCo follower process
(`--scene stack`), a real Leader, the viser UI rendered by headless Chromium, and the headset
page under IWER. The cubes must be drawn, and move when the follower moves them (a scene reset
re-places every cube; the views learn it from `scene/description` and `scene/poses` only).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from ar_puppeteer.core import frames
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.viser_ui import ViserUi
from ar_puppeteer.inputs.xr.server import XrServer
from ar_puppeteer.leader.loop import Leader, LeaderConfig
from ar_puppeteer.transport.link import LinkConfig
from conftest import free_port
from mujoco_support import cache_home
from waiting import wait_until
from browser import CHROMIUM, DEVICE, IWER, ROOT
from browser import XR_ARGS as ARGS

playwright = pytest.importorskip("playwright.sync_api")

ARTIFACTS = ROOT / "artifacts"
W, H = 960, 640
CUBES = {"cube_red", "cube_green", "cube_blue"}


@pytest.fixture(scope="module")
def rig(follower_proc_module, tmp_path_factory):
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} not installed")
    from test_xr_server import ensure_page_built

    ensure_page_built()
    ARTIFACTS.mkdir(exist_ok=True)
    tmp = tmp_path_factory.mktemp("sceneviews")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("XDG_CACHE_HOME", str(cache_home()))
        fp = follower_proc_module("--backend", "mujoco", "--scene", "stack", "--seed", "5",
                                  ready_timeout_s=120.0)
    robot = RobotModel.load("panda")
    leader = Leader(robot, LinkConfig(mode="client", connect=(fp.endpoint,)), fp.keys,
                    LeaderConfig(auto_realign_after_s=1.0)).start()
    ui = xr = pw = browser = None
    try:
        ui = ViserUi(leader, host="127.0.0.1", port=free_port())
        xr = XrServer(leader, host="127.0.0.1", port=0, cert_dir=tmp / "cfg",
                      cache_dir=tmp / "cache", announce=False)
        xr.start()
        wait_until(lambda: leader.status().trial, 30.0, "the scene reached the leader")
        pw = playwright.sync_playwright().start()
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield {"leader": leader, "ui": ui, "xr": xr, "browser": browser, "keys": fp.keys}
    finally:
        if browser is not None:
            browser.close()
        if pw is not None:
            pw.stop()
        if xr is not None:
            xr.stop()
        if ui is not None:
            ui.close()
        leader.stop()


def _reset(leader, seed: int | None = None) -> int:
    """A new placement through the leader's input path (`seed`: that placement, None: a fresh
    random one); returns the new generation."""
    gen = leader.status().trial["generation"]
    assert leader.submit_json(json.dumps({"source": "test", "reset_scene": True, "seed": seed}))
    wait_until(lambda: leader.status().trial["generation"] == gen + 1, 20.0, "the reset")
    return gen + 1


def _red(png: bytes) -> tuple[int, np.ndarray]:
    from io import BytesIO

    from PIL import Image

    img = np.asarray(Image.open(BytesIO(png)).convert("RGB")).astype(int)
    img = img[100:H - 60, 80:W - 340]      # the 3D view: no panel, no axes widget (red x axis)
    mask = img[..., 0] - np.maximum(img[..., 1], img[..., 2]) > 40
    ys, xs = np.nonzero(mask)
    return int(mask.sum()), (np.array([xs.mean(), ys.mean()]) if len(xs) else np.zeros(2))


def test_the_desktop_view_draws_the_cubes_and_they_move_on_the_follower(rig):
    leader, ui = rig["leader"], rig["ui"]
    wait_until(lambda: CUBES <= set(ui.world.nodes) and "table" in ui.world.nodes, 10.0,
               "viser scene nodes for the table and the cubes")
    page = rig["browser"].new_page(viewport={"width": W, "height": H})
    try:
        page.goto(ui.url, timeout=60_000)
        page.wait_for_selector("canvas", timeout=60_000)
        wait_until(lambda: not leader.status().locked, 20.0, "aligned (the ghost is not red)")
        seen = []

        def red_cube():
            png = page.screenshot(timeout=60_000)
            (ARTIFACTS / "scene_views_desktop.png").write_bytes(png)
            n, c = _red(png)
            seen.append(n)
            return (n, c) if n > 30 else None

        try:
            n0, c0 = wait_until(red_cube, 90.0, "the red cube on the canvas", 1.0)
        except AssertionError:
            raise AssertionError(f"red pixel counts seen: {seen[-5:]}") from None
        red0 = np.array(leader.status().scene["poses"]["cube_red"][:3])
        # a fixed placement: seed 16 moves the red cube 16 cm, to the middle of the spawn area,
        # in sight (a random one could put it under the panel's edge or behind the arm)
        _reset(leader, seed=16)
        try:
            red1 = np.array(wait_until(
                lambda: (p := leader.status().scene["poses"].get("cube_red")) and
                np.linalg.norm(np.array(p[:3]) - red0) > 0.02 and p[:3], 10.0,
                "the red cube moved"))
        except AssertionError:
            raise AssertionError(f"red was {red0}, scene now {leader.status().scene}, "
                                 f"trial {leader.status().trial}") from None
        # (the reset's new description may rebuild the nodes instead of moving them: either way
        # the node named cube_red must end where the follower says the cube is)
        wait_until(lambda: np.allclose(ui.world.nodes["cube_red"].position, red1, atol=1e-3), 5.0,
                   "node follows")

        def moved_on_canvas():
            n, c = _red(page.screenshot(timeout=60_000))
            return np.linalg.norm(c - c0) if n > 30 and np.linalg.norm(c - c0) > 5 else None

        wait_until(moved_on_canvas, 60.0, "the red cube drawn at its new place", 1.0)
        page.screenshot(path=str(ARTIFACTS / "scene_views_desktop_after_reset.png"))
    finally:
        page.close()


def _expected_xr(leader, name: str) -> np.ndarray:
    st = leader.status()
    x, y, z, qx, qy, qz, qw = st.scene["poses"][name]
    world = leader.base_pose() * frames.se3_from_pos_wxyz((x, y, z), (qw, qx, qy, qz))
    return frames.world_to_xr_object(world)[0]


def test_the_headset_page_draws_the_cubes_and_the_left_trigger_resets_them(rig):
    if not IWER.is_file():
        pytest.fail(f"IWER (npm devDependency) missing at {IWER}: run `npm ci` in web/")
    leader, xr = rig["leader"], rig["xr"]
    context = rig["browser"].new_context(viewport={"width": 720, "height": 480},
                                         ignore_https_errors=True)
    page = context.new_page()
    try:
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.add_init_script(path=str(IWER))
        page.add_init_script(script=DEVICE)
        page.goto(xr.url)
        # Polled with evaluate (the DevTools protocol): the page's CSP forbids the string
        # evaluation wait_for_function relies on.
        wait_until(lambda: page.evaluate("!!(window.arpState && window.arpState.objects"
                                         " && window.arpState.objects.meshes.size >= 4)"),
                   30.0, "the scene's meshes in the page", 0.1)

        def drawn():
            pos = page.evaluate("window.arpState.objects.positions()")
            return pos if CUBES <= set(pos) else None

        pos = wait_until(drawn, 10.0, "cube meshes in the page's scene")
        assert "table" in pos and "floor" not in pos        # an infinite plane is not drawn
        assert page.evaluate("window.arpState.objects.root.parent === null") is False
        for name in CUBES:
            assert np.allclose(pos[name], _expected_xr(leader, name), atol=0.01), name
        before = np.array(pos["cube_red"])

        page.click("#enter")
        wait_until(lambda: page.evaluate("window.arpState.mode !== null"), 15.0, "an XR session", 0.1)
        gen = leader.status().trial["generation"]
        page.evaluate("window.__xrDevice.controllers.left.updateButtonValue('trigger', 1.0)")
        wait_until(lambda: leader.status().trial["generation"] == gen + 1, 20.0,
                   "the left trigger reset the scene")
        page.evaluate("window.__xrDevice.controllers.left.updateButtonValue('trigger', 0.0)")
        moved = wait_until(lambda: (p := np.array(drawn()["cube_red"])) is not None and
                           np.linalg.norm(p - before) > 0.02 and p.tolist(), 10.0,
                           "the page's red cube moved")
        assert np.allclose(moved, _expected_xr(leader, "cube_red"), atol=0.01)
        assert page.evaluate("window.arpState.status.trial.elapsed_s") < 10.0
        assert not errors, errors
    finally:
        context.close()
