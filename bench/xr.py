"""XR path benchmark: page message -> follower-received latency, page bytes, time to first render.

Latency: a sim follower subprocess (its zenoh router), a real Leader and XrServer; a Python
WebSocket client in its own process (like the browser) sends page-format input messages at the
Quest's 72 Hz, each with a unique
trigger value, and a zenoh subscriber on the follower's router timestamps the `command` whose
gripper value matches (so each command is matched to the message that caused it). Baseline,
measured in the same run: the same events given to `Leader.submit()` in-process (no
WebSocket, no TLS, no JSON, no frame conversion). The ratio is the XR server's cost.

Assets: bytes of every file the page loads (uncompressed and gzip as served). First render:
headless Chromium (software WebGL) from navigation start to the first frame with the robot drawn.

Frame time with the camera panel: the page in an XR session under IWER (a Meta Quest 3), its
render loop's own work per frame (`arpState.frameWorkMs`: input, panels, draw) while no camera
publishes (the panel hidden: the baseline), then while two cameras publish 320x240 JPEGs at
30 fps each and the panel shows one (at most 15 images per second reach the page). Against the
Quest 3's 90 Hz frame budget (11.1 ms). SwiftShader draws on this CPU, so the absolute times are
far above a Quest's GPU; the ratio is what the panel adds.

Run: /work/venv/bin/python bench/xr.py [--messages N]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import ssl
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.inputs.xr.server import XrServer
from ar_puppeteer.leader.loop import Leader
from ar_puppeteer.transport.link import LinkConfig, open_session
from ar_puppeteer.wire import joint_state
from ar_puppeteer.wire.keys import Keys

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
# tests/browser.py: the one Chromium set-up (path, flags, IWER and its device)
from browser import CHROMIUM, DEVICE, IWER, XR_ARGS  # noqa: E402

RATE_HZ = 72.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_follower(tmp: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    log = tmp / "follower.log"
    out = open(log, "wb")
    proc = subprocess.Popen([sys.executable, "-m", "ar_puppeteer.cli", "follower", "--listen",
                             endpoint], stdout=out, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    out.close()
    end = time.monotonic() + 30
    while time.monotonic() < end:
        if "follower ready" in log.read_text(errors="replace"):
            return proc, endpoint
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.kill()
    raise SystemExit(f"follower did not start:\n{log.read_text(errors='replace')}")


class Arrivals:
    """gripper value (rounded) -> first arrival time of a command carrying it."""

    def __init__(self, session, keys: Keys):
        self.lock = threading.Lock()
        self.first: dict[int, float] = {}
        self._sub = session.declare_subscriber(keys.command, self._on)

    def _on(self, sample) -> None:
        t = time.perf_counter()
        g = joint_state.decode(sample.payload.to_bytes()).position[-1]
        key = int(round(g * 1e7))
        with self.lock:
            self.first.setdefault(key, t)

    def close(self) -> None:
        self._sub.undeclare()


def gripper_key(leader: Leader, trigger: float) -> int:
    rc = leader.robot.config
    g = rc.gripper_open_m + trigger * (rc.gripper_closed_m - rc.gripper_open_m)
    return int(round(g * 1e7))


def triggers(n: int, phase: int) -> list[float]:
    # Unique per message and per run (phase), 4 decimals apart so gripper values never collide.
    return [round((phase * n + i + 1) / (2 * n + 2), 4) for i in range(n)]


def collect(arrivals: Arrivals, leader: Leader, sent: list[tuple[float, float]]) -> np.ndarray:
    time.sleep(0.3)
    lat = []
    with arrivals.lock:
        for trig, t_send in sent:
            t = arrivals.first.get(gripper_key(leader, trig))
            if t is not None:
                lat.append((t - t_send) * 1e3)
    return np.asarray(lat)


def run_direct(leader: Leader, arrivals: Arrivals, n: int) -> tuple[np.ndarray, int]:
    sent = []
    for trig in triggers(n, 0):
        t0 = time.perf_counter()
        leader.submit(InputEvent(source="bench:direct", gripper=trig))
        sent.append((trig, t0))
        time.sleep(max(0.0, 1.0 / RATE_HZ - (time.perf_counter() - t0)))
    return collect(arrivals, leader, sent), n


def ws_client(url: str, cafile: str, n: int) -> list[tuple[float, float]]:
    """The page's side, in its own process (as the browser is): send n messages at 72 Hz."""
    from websockets.sync.client import connect

    ctx = ssl.create_default_context(cafile=cafile)
    ctx.maximum_version = ssl.TLSVersion.TLSv1_2  # see tls() in tests/test_xr_server.py
    sent = []
    stop = threading.Event()
    with connect(url, ssl=ctx, compression=None) as ws:
        ws.recv(timeout=5)

        def drain():  # read the status stream as a page does
            while not stop.is_set():
                try:
                    ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                except Exception:
                    return

        reader = threading.Thread(target=drain, daemon=True)
        reader.start()
        for i, trig in enumerate(triggers(n, 1)):
            msg = json.dumps({"t": "input", "seq": i, "ms": 0.0, "left": None,
                              "right": {"p": [0.3, 1.0, -0.4], "q": [0.0, 0.0, 0.0, 1.0],
                                        "trigger": trig, "a": False, "b": False}})
            t0 = time.perf_counter()  # CLOCK_MONOTONIC: comparable across processes
            ws.send(msg)
            sent.append((trig, t0))
            time.sleep(max(0.0, 1.0 / RATE_HZ - (time.perf_counter() - t0)))
        stop.set()
        reader.join(2)
    return sent


def run_ws(xr: XrServer, leader: Leader, arrivals: Arrivals, n: int) -> tuple[np.ndarray, int]:
    url = f"wss://127.0.0.1:{xr.port}/ws?token={xr.token}"
    out = subprocess.run([sys.executable, __file__, "--client", url, str(xr.cert_info.cert_path),
                          str(n)], capture_output=True, text=True, timeout=120)
    if out.returncode != 0:
        raise SystemExit(f"WebSocket client failed:\n{out.stderr}")
    sent = [tuple(x) for x in json.loads(out.stdout)]
    return collect(arrivals, leader, sent), n


def first_render_ms(url: str) -> float | None:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return None
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=XR_ARGS)
        try:
            page = browser.new_context(ignore_https_errors=True,
                                       viewport={"width": 960, "height": 640}).new_page()
            page.goto(url)
            deadline = time.monotonic() + 60.0   # polled: the page's CSP forbids eval
            while not page.evaluate("!!(window.arpState && window.arpState.firstRenderMs "
                                    "!== null)"):
                if time.monotonic() > deadline:
                    raise RuntimeError("the page never rendered")
                time.sleep(0.1)
            return float(page.evaluate("window.arpState.firstRenderMs"))
        finally:
            browser.close()


QUEST3_BUDGET_MS = 1000.0 / 90.0


class PatternCameras:
    """Two cameras (front, wrist) publishing pre-encoded 320x240 test-pattern JPEGs at 30 fps."""

    def __init__(self, endpoint: str, keys: Keys):
        import av

        from ar_puppeteer.transport.camera import CameraInfo, CameraPublisher
        from ar_puppeteer.transport.jpeg import JpegEncoder

        enc = JpegEncoder(320, 240)
        with av.open("testsrc2=size=320x240:rate=30", format="lavfi") as src:
            self.jpegs = [enc.encode(f) for _, f in zip(range(30), src.decode(video=0))]
        self.session = open_session(LinkConfig(mode="client", connect=(endpoint,), role="camera"))
        self.pubs = [CameraPublisher(self.session, keys, CameraInfo(n, 320, 240, 30.0)) for n in ("front", "wrist")]
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        k, t = 0, time.monotonic()
        while not self.stop.is_set():
            for pub in self.pubs:
                pub.publish_jpeg(self.jpegs[k % len(self.jpegs)])
            k += 1
            t += 1 / 30
            self.stop.wait(max(0.0, t - time.monotonic()))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        for pub in self.pubs:
            pub.close()
        self.session.close()


def xr_frame_times(url: str, endpoint: str, keys: Keys, seconds: float = 10.0) -> dict | None:
    """Page work per frame (ms) in an IWER XR session: without cameras, then with the panel."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return None
    if not IWER.is_file():
        print(f"(no IWER at {IWER}: run `npm ci` in web/; frame times skipped)")
        return None
    out = {}
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=XR_ARGS)
        try:
            page = browser.new_context(ignore_https_errors=True,
                                       viewport={"width": 960, "height": 640}).new_page()
            page.add_init_script(path=str(IWER))
            page.add_init_script(script=DEVICE)
            page.goto(url)
            deadline = time.monotonic() + 90.0   # polled: the page's CSP forbids eval
            while not page.evaluate("!!(window.arpState && window.arpState.hello) && "
                                    "!document.getElementById('enter').disabled"):
                if time.monotonic() > deadline:
                    raise RuntimeError("the page never connected")
                time.sleep(0.2)
            page.evaluate("document.getElementById('enter').click()")   # a busy page may never look "stable"
            while page.evaluate("window.arpState.mode === null"):
                time.sleep(0.1)
            cams = None
            try:
                for phase in ("no camera panel", "camera panel, 2 x 30 fps"):
                    if phase != "no camera panel":
                        cams = PatternCameras(endpoint, keys)
                        while page.evaluate("window.arpState.cameras.stats.decoded") < 3:
                            time.sleep(0.2)
                    time.sleep(2.0)
                    d0 = page.evaluate("window.arpState.cameras.stats.drawn")
                    page.evaluate("window.arpState.frameWorkMs.length = 0")
                    time.sleep(seconds)
                    work = np.asarray(page.evaluate("window.arpState.frameWorkMs"), dtype=float)
                    drawn = page.evaluate("window.arpState.cameras.stats.drawn") - d0
                    out[phase] = (work, drawn / seconds)
            finally:
                if cams is not None:
                    cams.close()
        finally:
            browser.close()
    return out


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


def main() -> int:
    if len(sys.argv) == 5 and sys.argv[1] == "--client":
        print(json.dumps(ws_client(sys.argv[2], sys.argv[3], int(sys.argv[4]))))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--messages", type=int, default=600)
    ap.add_argument("--no-browser", action="store_true")
    ap.add_argument("--frame-seconds", type=float, default=10.0, help="frame-time sample per phase")
    ap.add_argument("--status-hz", type=float, default=60.0, help="XR status rate to the client")
    opts = ap.parse_args()
    from ar_puppeteer.security import pki

    pki.use_temporary_pki()   # the follower's mutual TLS, without the user's own files
    tmp = Path(tempfile.mkdtemp(prefix="bench-xr-"))
    proc, endpoint = start_follower(tmp)
    try:
        keys = Keys()
        with open_session(LinkConfig(mode="client", connect=(endpoint,))) as session, \
                Leader(RobotModel.load(), LinkConfig(mode="client", connect=(endpoint,))) as leader, \
                XrServer(leader, host="127.0.0.1", port=0, cert_dir=tmp / "cfg",
                         cache_dir=tmp / "cache", announce=False, status_hz=opts.status_hz) as xr:
            arrivals = Arrivals(session, keys)
            end = time.monotonic() + 15
            while time.monotonic() < end and leader.status().locked:
                time.sleep(0.05)
            if leader.status().locked:
                raise SystemExit(f"leader stayed locked: {leader.status().lock_reasons}")
            direct, n1 = run_direct(leader, arrivals, opts.messages)
            ws, n2 = run_ws(xr, leader, arrivals, opts.messages)
            arrivals.close()
            sizes = xr.asset_bytes()
            gz = {k: len(a.gzipped if a.gzipped is not None else a.body) for k, a in xr._files.items()}
            page_files = ["/index.html", "/app.js", "/robot.glb"]
            total = sum(sizes[f] for f in page_files)
            total_gz = sum(gz[f] for f in page_files)
            render = None if opts.no_browser else first_render_ms(xr.url)
            frames = None if opts.no_browser else xr_frame_times(xr.url, endpoint, keys, opts.frame_seconds)
            rejected = dict(xr.rejected)
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
    print(f"\nmessage -> follower-received latency, {RATE_HZ:.0f} Hz, loopback (ms)")
    print(f"{'path':<42}{'n':>6}{'p50':>9}{'p90':>9}{'p99':>9}{'max':>9}")
    rows = [("baseline: Leader.submit() in-process", direct, n1),
            ("XR: WSS message -> XrServer -> Leader", ws, n2)]
    for name, a, n in rows:
        print(f"{name:<42}{a.size:>4}/{n:<1}{pct(a, 50):>9.2f}{pct(a, 90):>9.2f}{pct(a, 99):>9.2f}"
              f"{(a.max() if a.size else float('nan')):>9.2f}")
    print(f"{'ratio XR / baseline':<42}{'':>6}{pct(ws, 50) / pct(direct, 50):>9.2f}"
          f"{'':>9}{pct(ws, 99) / pct(direct, 99):>9.2f}")
    print(f"XR server overhead p50 {pct(ws, 50) - pct(direct, 50):+.2f} ms; "
          f"target p99 <= 5 ms: {'met' if pct(ws, 99) <= 5.0 else 'NOT met'} "
          f"(p99 {pct(ws, 99):.2f} ms); rejected {rejected or 'none'}")
    print("\npage assets (bytes)")
    print(f"{'file':<16}{'raw':>12}{'gzip':>12}")
    for f in page_files:
        print(f"{f:<16}{sizes[f]:>12,}{gz[f]:>12,}")
    print(f"{'total':<16}{total:>12,}{total_gz:>12,}   budget 5 MB: "
          f"{'met' if total <= 5 * 1024 * 1024 else 'NOT met'} ({total / (5 * 1024 * 1024):.2f} of it)")
    if render is not None:
        print(f"\ntime to first render (headless Chromium, software WebGL): {render:.0f} ms")
    if frames:
        base = frames["no camera panel"][0]
        print("\npage work per XR frame under IWER (Quest 3), headless Chromium, software WebGL (ms)")
        print(f"{'phase':<28}{'frames':>7}{'p50':>8}{'p99':>8}{'p99 / none':>11}{'panel redraws/s':>16}"
              f"{'p50 / 11.1 ms':>14}")
        for phase, (work, redraws) in frames.items():
            print(f"{phase:<28}{work.size:>7}{pct(work, 50):>8.2f}{pct(work, 99):>8.2f}"
                  f"{pct(work, 99) / pct(base, 99):>11.2f}{redraws:>16.1f}{pct(work, 50) / QUEST3_BUDGET_MS:>14.2f}")
    la = os.getloadavg()
    print(f"\nload average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
