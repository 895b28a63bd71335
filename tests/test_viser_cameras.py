"""Camera images in the leader's views, with real parts: an in-process router with the follower's
access control, a camera session publishing JPEGs (each frame a flat colour that names its
sequence number), a real Leader whose link subscribes only while a view wants images, and the
desktop panel in headless Chromium."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.camera_frames import LiveCameras
from ar_puppeteer.inputs.viser_cameras import caption
from ar_puppeteer.leader.loop import Leader
from ar_puppeteer.transport.camera import CameraFeed, CameraInfo, CameraPublisher
from ar_puppeteer.transport.link import LinkConfig, open_session
from ar_puppeteer.wire import image
from ar_puppeteer.wire.attachment import Attachment
from ar_puppeteer.wire.keys import Keys
from conftest import free_port, router_link
from waiting import wait_until
from browser import ARGS, CHROMIUM

KEYS = Keys()


def colour(seq: int) -> tuple[int, int, int]:
    """The flat colour of frame `seq` (distinct for neighbouring frames)."""
    return ((seq * 67) % 200 + 40, (seq * 29) % 200 + 40, (seq * 13) % 200 + 40)


class Camera:
    """Publishes flat-colour frames at `hz` on its own thread until `stop()`."""

    def __init__(self, session, name: str, hz: float = 30.0):
        self.pub = CameraPublisher(session, KEYS, CameraInfo(name, 64, 48, hz))
        self.hz, self._thread = hz, None
        self.start()

    def start(self):
        if self._thread is None or not self._thread.is_alive():
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()

    def _run(self):
        while not self._stop.wait(1.0 / self.hz):
            self.pub.publish_image(np.full((48, 64, 3), colour(self.pub.seq + 1), np.uint8))

    def stop(self):
        self._stop.set()
        self._thread.join(5)

    def close(self):
        self.stop()
        self.pub.close()


@pytest.fixture(scope="module")
def rig():
    link, endpoint = router_link(KEYS)
    with open_session(link) as router, \
            open_session(LinkConfig(mode="client", connect=(endpoint,), role="camera")) as cam:
        leader = Leader(RobotModel.load("panda"), LinkConfig(mode="client", connect=(endpoint,)),
                        KEYS).start()
        cams = [Camera(cam, "front", 10.0), Camera(cam, "wrist", 10.0)]   # light on the browser
        try:
            wait_until(lambda: leader._link.ready, 20.0, "the leader's session")
            yield {"leader": leader, "router": router, "camera_session": cam, "cams": cams,
                   "endpoint": endpoint}
        finally:
            for c in cams:
                c.close()
            leader.stop()


def test_the_leader_receives_camera_frames_only_while_a_view_wants_them(rig):
    cams: LiveCameras = rig["leader"].cameras
    time.sleep(0.3)
    assert cams.names() == () and cams.viewers == 0       # nobody watches: nothing subscribed
    cams.acquire()
    try:
        wait_until(lambda: set(cams.names()) == {"front", "wrist"}, 10.0, "both cameras")
        f = cams.latest("front")
        seq = f.seq
        wait_until(lambda: cams.latest("front").seq >= seq + 5, 10.0, "more front frames")
        f = cams.latest("front")
        assert f.jpeg[:2] == b"\xff\xd8" and 3.0 < f.rate_hz < 15.0, f.rate_hz
        assert 0.0 <= f.age_s() < 5.0
    finally:
        cams.release()
    time.sleep(0.3)
    v = cams.version
    time.sleep(0.5)
    assert cams.version == v                 # unsubscribed: no more frames arrive


def test_the_feed_refuses_bad_names_payloads_and_replays(rig):
    got = []
    s = rig["camera_session"]
    feed = CameraFeed(rig["router"], KEYS, lambda name, frame: got.append((name, frame.seq)))
    try:
        att = lambda seq: Attachment(seq, time.time_ns(), b"\x01" * 16).encode()   # noqa: E731
        jpeg = image.encode_fields(b"\xff\xd8\xff\xd9", time.time_ns())
        s.put(f"{KEYS.root}/camera/evil<b>/image", jpeg, attachment=att(1))     # not a camera name
        s.put(KEYS.camera_image("side"), b"\x00\x01\x00\x00junk", attachment=att(2))
        s.put(KEYS.camera_image("side"), jpeg)                                   # no attachment
        s.put(KEYS.camera_image("side"), jpeg, attachment=att(5))
        s.put(KEYS.camera_image("side"), jpeg, attachment=att(4))                # out of order
        wait_until(lambda: feed.counters.rejected["sequence"] >= 1, 5.0, "the replay refused")
        time.sleep(0.2)
    finally:
        feed.close()
    assert [seq for name, seq in got if name not in ("front", "wrist")] == [5]
    r = feed.counters.rejected
    assert (r["name"], r["payload"], r["attachment"], r["sequence"]) == (1, 1, 1, 1), r


def test_caption_says_rate_and_age_then_stale():
    from ar_puppeteer.inputs.camera_frames import LiveFrame

    f = LiveFrame("front", b"", 3, 1_000_000_000, 1_000_000_000, 29.94)
    assert caption(f, 1_041_000_000) == "front · 29.9 Hz · 41 ms"
    assert caption(f, 4_200_000_000) == "front · STALE 3.2 s"


JS_IMG = """(name) => {
  const img = document.querySelector(`img[data-camera="${name}"]`);
  if (!img || !img.complete || !img.naturalWidth) return null;
  const c = document.createElement('canvas'); c.width = img.naturalWidth; c.height = img.naturalHeight;
  const g = c.getContext('2d'); g.drawImage(img, 0, 0);
  const p = g.getImageData(c.width >> 1, c.height >> 1, 1, 1).data;
  return {seq: +img.dataset.seq, stale: img.dataset.stale === '1', rgb: [p[0], p[1], p[2]],
          caption: img.parentElement.querySelector('figcaption').textContent};
}"""


def test_the_desktop_panel_shows_every_camera_live_then_stale(rig):
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} not installed")
    playwright = pytest.importorskip("playwright.sync_api")
    from ar_puppeteer.inputs.viser_ui import ViserUi

    leader = rig["leader"]
    ui = ViserUi(leader, host="127.0.0.1", port=free_port())
    try:
        with playwright.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            try:
                page = browser.new_page(viewport={"width": 1100, "height": 800})
                page.goto(ui.url, timeout=120_000)
                # software WebGL on a busy machine: the viser client can take a minute to start
                wait_until(lambda: leader.cameras.viewers == 1, 120.0, "the browser connected")
                seen = {}
                for name in ("front", "wrist"):
                    page.wait_for_function(f"({JS_IMG})('{name}') !== null", timeout=120_000)
                    seen[name] = page.evaluate(JS_IMG, name)
                first = seen["front"]["seq"]
                page.wait_for_function(f"(({JS_IMG})('front') || {{seq: 0}}).seq >= {first + 5}",
                                       timeout=60_000)
                shot = page.evaluate(JS_IMG, "front")
                # the pixels are the published frame's own colour (JPEG within a few levels)
                assert np.abs(np.array(shot["rgb"]) - colour(shot["seq"])).max() <= 12, shot
                assert " Hz · " in shot["caption"] and not shot["stale"]
                assert ui.camera_view.pushed["front"] >= 5
                # pick one camera: the other leaves the page
                ui.camera_view.choice.value = "wrist"
                page.wait_for_function("!document.querySelector('img[data-camera=\"front\"]')",
                                       timeout=60_000)
                assert page.evaluate(JS_IMG, "wrist") is not None
                # a camera that stops is dimmed and says STALE, its age counting
                rig["cams"][1].stop()
                page.wait_for_function(f"(({JS_IMG})('wrist') || {{}}).stale === true", timeout=60_000)
                assert "STALE" in page.evaluate(JS_IMG, "wrist")["caption"]
            finally:
                browser.close()
        wait_until(lambda: leader.cameras.viewers == 0, 10.0, "the view let go of the cameras")
    finally:
        ui.close()
