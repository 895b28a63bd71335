"""Glass-to-glass latency of the desktop camera view: source -> pixels in Chromium, by stage.

    python bench/glass.py [--seconds 20] [--fps 30] [--size 320x240]

A source thread draws frames that carry their own number as 16 black/white blocks (and a moving
marker), stamps each with the instant it drew it, JPEG-encodes it (PyAV, as every camera path
does) and publishes it on `camera/glass/image` through a zenoh router with the follower's access
control (TLS, a `camera` session). A real Leader subscribes (its desktop view is open in headless
Chromium) and the viser panel shows the frame. In the page, a MutationObserver sees each new
image element arrive, waits for the browser to decode it, reads the frame number back from the
decoded pixels (a canvas), and takes the time of the next animation frame: the frame is on screen.

Stages (ms, p50 / p99 over the frames read back):
  capture   drawing the frame (a real camera: exposure and readout, not measured here)
  jpeg      JPEG encode
  zenoh     publish -> the leader's callback (two routed hops on loopback)
  to page   the leader's view thread, viser, WebSocket -> the element in the page's DOM
  decode    DOM -> decoded image (the browser's JPEG decoder)
  paint     decoded -> the next animation frame
  total     source instant -> painted (the page's clock is the same host's wall clock)

Measuring starts `--warmup` seconds after the first image: frames published while the page was
still loading reach it in a burst (viser keeps only the newest update of an element while it is
in its own queue; what is already in the socket's buffers, it cannot take back).

Against the same run's frame period and the 100 ms p50 target, as ratios. Headless Chromium
renders with SwiftShader on the CPU here: `paint` is that of a software compositor.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from browser import ARGS, CHROMIUM  # noqa: E402  (tests/browser.py: the one Chromium set-up)
BITS, BLOCK = 16, 16          # frame number in 16 blocks of 16x16 px along the top edge

OBSERVER = """() => {
  window.__glass = [];
  const c = document.createElement('canvas');
  const g = c.getContext('2d', { willReadFrequently: true });
  const wall = () => performance.timeOrigin + performance.now();
  new MutationObserver((records) => {
    for (const r of records) for (const n of r.addedNodes) {
      const imgs = n.querySelectorAll ? [...(n.matches && n.matches('img[data-camera]') ? [n] : []),
                                          ...n.querySelectorAll('img[data-camera]')] : [];
      for (const img of imgs) {
        const tDom = wall();
        img.decode().then(() => {
          const tDecoded = wall();
          c.width = img.naturalWidth; c.height = img.naturalHeight;
          g.drawImage(img, 0, 0);
          let seq = 0;
          for (let b = 0; b < %(bits)d; b++) {
            const p = g.getImageData(b * %(block)d + %(block)d / 2, %(block)d / 2, 1, 1).data;
            if (p[0] > 128) seq |= 1 << b;
          }
          requestAnimationFrame(() => window.__glass.push({ seq, attr: +img.dataset.seq, tDom, tDecoded, tPaint: wall() }));
        }).catch(() => {});
      }
    }
  }).observe(document.body, { childList: true, subtree: true });
}""" % {"bits": BITS, "block": BLOCK}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def draw(seq: int, w: int, h: int) -> np.ndarray:
    img = np.full((h, w, 3), 60, np.uint8)
    for b in range(BITS):
        img[:BLOCK, b * BLOCK:(b + 1) * BLOCK] = 255 if seq >> b & 1 else 0
    x = int((seq * 7) % (w - 20))
    img[h // 2 - 10:h // 2 + 10, x:x + 20] = (230, 40, 40)   # the moving marker
    return img


class Source:
    """Draws, encodes and publishes frames at `fps`; records each stage's instants per seq."""

    def __init__(self, session, keys, fps: float, w: int, h: int):
        from ar_puppeteer.transport.camera import CameraInfo, CameraPublisher
        from ar_puppeteer.transport.jpeg import JpegEncoder

        self.pub = CameraPublisher(session, keys, CameraInfo("glass", w, h, fps))
        self.enc = JpegEncoder(w, h)
        self.fps, self.w, self.h = fps, w, h
        self.records: dict[int, tuple[int, int, int, int]] = {}   # seq -> (t0, drawn, encoded, published) ns
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        period, t_next = 1.0 / self.fps, time.monotonic()
        while not self.stop.is_set():
            seq = (self.pub.seq + 1) % (1 << BITS)
            t0 = time.time_ns()
            img = draw(seq, self.w, self.h)
            t1 = time.time_ns()
            jpeg = self.enc.encode(img)
            t2 = time.time_ns()
            self.pub.publish_jpeg(jpeg, t0)
            self.records[seq] = (t0, t1, t2, time.time_ns())
            t_next += period
            self.stop.wait(max(0.0, t_next - time.monotonic()))


def pct(xs, p) -> float:
    return float(np.percentile(xs, p)) if len(xs) else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--warmup", type=float, default=10.0,
                    help="seconds after the first image before measuring (the page drains what queued while it loaded)")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    if not Path(CHROMIUM).exists():
        print(f"{CHROMIUM} is needed", file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright

    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.inputs.viser_ui import ViserUi
    from ar_puppeteer.leader.loop import Leader
    from ar_puppeteer.security import pki
    from ar_puppeteer.transport.link import LinkConfig, open_session
    from ar_puppeteer.wire.keys import Keys

    pki.use_temporary_pki()
    keys = Keys()
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router_cfg = LinkConfig(mode="router", listen=(endpoint,), role="follower", acl=keys)
    with open_session(router_cfg), \
            open_session(LinkConfig(mode="client", connect=(endpoint,), role="camera")) as cam:
        leader = Leader(RobotModel.load("panda"), LinkConfig(mode="client", connect=(endpoint,)), keys).start()
        received: dict[int, int] = {}

        def on_frame() -> None:
            f = leader.cameras.latest("glass")
            if f is not None:
                received.setdefault(f.seq, f.received_ns)
        leader.cameras.add_listener(on_frame)
        ui = ViserUi(leader, host="127.0.0.1", port=free_port())
        source = Source(cam, keys, args.fps, w, h)
        source.thread.start()
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
                page = browser.new_page(viewport={"width": 1100, "height": 800})
                page.goto(ui.url, timeout=120_000)
                t_wait = time.monotonic()
                while not page.evaluate("!!document.querySelector('img[data-camera=glass]')"):
                    if time.monotonic() - t_wait > 300:
                        raise SystemExit("the page never showed the camera (a very busy machine?)")
                    print(f"waiting for the page: viewers {leader.cameras.viewers}, pushed "
                          f"{ui.camera_view.pushed}, published {source.pub.seq}", flush=True)
                    time.sleep(5.0)
                page.evaluate(OBSERVER)
                time.sleep(args.warmup)
                page.evaluate("window.__glass.length = 0")
                time.sleep(args.seconds)
                seen = page.evaluate("window.__glass")
                browser.close()
        finally:
            source.stop.set()
            source.thread.join(5)
            ui.close()
            leader.stop()
    # attachment seq (publisher, from 1) -> drawn number: drawn = seq % 65536
    by_seq = {seq % (1 << BITS): t for seq, t in received.items()}
    stages = {k: [] for k in ("capture", "jpeg", "zenoh", "to page", "decode", "paint", "total")}
    misread = 0
    for r in seen:
        rec, got = source.records.get(r["seq"]), by_seq.get(r["seq"])
        if rec is None or got is None or r["attr"] % (1 << BITS) != r["seq"]:
            misread += 1
            continue
        t0, t1, t2, t3 = (v / 1e6 for v in rec)
        recv = got / 1e6
        stages["capture"].append(t1 - t0)
        stages["jpeg"].append(t2 - t1)
        stages["zenoh"].append(recv - t3)
        stages["to page"].append(r["tDom"] - recv)
        stages["decode"].append(r["tDecoded"] - r["tDom"])
        stages["paint"].append(r["tPaint"] - r["tDecoded"])
        stages["total"].append(r["tPaint"] - t0)
    period = 1e3 / args.fps
    load = os.getloadavg()
    print(f"\nglass-to-glass, desktop view: {len(stages['total'])} frames read back from the page's "
          f"pixels ({misread} unmatched), {w}x{h} at {args.fps:.0f} fps, {args.seconds:.0f} s after "
          f"a {args.warmup:.0f} s warm-up; {len(source.records)} published in all")
    print(f"{'stage':10s} {'p50 ms':>8s} {'p99 ms':>8s} {'p50 / frame period':>19s} {'p50 / 100 ms target':>20s}")
    for name, xs in stages.items():
        print(f"{name:10s} {pct(xs, 50):8.1f} {pct(xs, 99):8.1f} {pct(xs, 50) / period:19.2f} "
              f"{pct(xs, 50) / 100.0:20.2f}")
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
