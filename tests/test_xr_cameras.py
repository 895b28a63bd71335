"""Camera images in the headset page, with real parts: the in-process router, camera session and
Leader of test_viser_cameras, the headset server, and the page under IWER in headless Chromium.
The panel must show the published frames' own pixels, cycle cameras on the right thumbstick
press, and dim a camera that stopped."""

from __future__ import annotations

import json

import numpy as np
import pytest
from ar_puppeteer.inputs.events import InputEventError
from ar_puppeteer.inputs.xr.cameras import frame_message, parse_choice
from ar_puppeteer.inputs.camera_frames import LiveFrame
from ar_puppeteer.inputs.xr.server import XrServer
from test_viser_cameras import colour, rig  # noqa: F401  (the module fixture)
from waiting import wait_until
from browser import CHROMIUM, DEVICE, IWER
from browser import XR_ARGS as ARGS


def test_camera_choice_messages_are_validated():
    assert parse_choice('{"t":"input","seq":1}') is None           # not a camera choice
    assert parse_choice('{"t":"camera","name":"wrist","seq":3,"ms":1.5}') == "wrist"
    for bad in ('{"t":"camera","name":"a/b"}', '{"t":"camera","name":7}',
                '{"t":"camera","name":"x","extra":1}', '{"t":"camera"' + " " * 5000 + "}"):
        with pytest.raises(InputEventError):
            parse_choice(bad)


def test_frame_message_is_header_then_the_jpeg_unchanged():
    f = LiveFrame("front", b"\xff\xd8jpeg\xff\xd9", 42, 1_000_000_000, 1_000_000_000, 30.0)
    raw = frame_message(f, ("front", "wrist"), now_ns=1_020_000_000)
    n = int.from_bytes(raw[:4], "little")
    assert json.loads(raw[4:4 + n]) == {"t": "camera", "name": "front", "seq": 42, "age_ms": 20.0,
                                        "rate_hz": 30.0, "names": ["front", "wrist"]}
    assert raw[4 + n:] == f.jpeg


def _stats(page) -> dict:
    return page.evaluate("window.arpState.cameras.stats")


def _centre_rgb(page) -> list[int]:
    return page.evaluate("Array.from(window.arpState.cameras.ctx.getImageData(256, 192, 1, 1).data.slice(0, 3))")


def test_the_headset_panel_shows_cycles_and_dims_cameras(rig, tmp_path):  # noqa: F811
    if not IWER.is_file():
        pytest.fail(f"IWER (npm devDependency) missing at {IWER}: run `npm ci` in web/")
    playwright = pytest.importorskip("playwright.sync_api")
    from test_xr_server import ensure_page_built

    ensure_page_built()
    for c in rig["cams"]:
        c.start()
    xr = XrServer(rig["leader"], host="127.0.0.1", port=0, cert_dir=tmp_path / "cfg",
                  cache_dir=tmp_path / "cache", announce=False)
    xr.start()
    try:
        with playwright.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            try:
                page = browser.new_context(viewport={"width": 640, "height": 400},
                                           ignore_https_errors=True).new_page()
                page.add_init_script(path=str(IWER))
                page.add_init_script(script=DEVICE)
                page.goto(xr.url)
                wait_until(lambda: page.evaluate("!!(window.arpState && window.arpState.hello) && "
                                                 "!document.getElementById('enter').disabled"),
                           90, "the page's hello", 0.2)
                page.evaluate("document.getElementById('enter').click()")   # a busy page never looks "stable"
                wait_until(lambda: page.evaluate("window.arpState.mode !== null"), 30, "an XR session", 0.1)
                # live: drawn and not dimmed (a loaded machine decodes slowly: allow time)
                wait_until(lambda: _stats(page)["decoded"] >= 3 and not _stats(page)["stale"], 90,
                           "a live camera image", 0.2)
                s = _stats(page)
                assert s["name"] == "front", s
                assert page.evaluate("window.arpState.cameras.mesh.visible")
                # the panel's pixels are the published frame's own colour
                seq, rgb = s["seq"], _centre_rgb(page)
                if _stats(page)["seq"] == seq:
                    assert np.abs(np.array(rgb) - colour(seq)).max() <= 12, (rgb, colour(seq))
                wait_until(lambda: _stats(page)["seq"] >= seq + 3, 30, "newer frames", 0.2)
                # the right thumbstick press shows the next camera
                page.evaluate("window.__xrDevice.controllers.right.updateButtonValue('thumbstick', 1)")
                wait_until(lambda: _stats(page)["name"] == "wrist", 30, "the wrist camera", 0.2)
                page.evaluate("window.__xrDevice.controllers.right.updateButtonValue('thumbstick', 0)")
                # a camera that stops is dimmed, not shown as live
                rig["cams"][1].stop()
                wait_until(lambda: _stats(page)["stale"], 30, "the stale camera dimmed", 0.2)
                assert xr.cameras.sent >= 6 and sum(xr.rejected.values()) == 0, xr.rejected
            finally:
                browser.close()
        wait_until(lambda: rig["leader"].cameras.viewers == 0, 10.0, "the headset let go of the cameras")
    finally:
        xr.stop()
