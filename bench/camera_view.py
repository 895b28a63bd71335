"""The leader's tick with its camera views busy, against the same run without cameras.

    python bench/camera_view.py [--events 500] [--rate-hz 50] [--no-browser]

The topology of bench/leader.py (a sim follower subprocess as the router, the Leader in this
process, an operator session streaming grasped input events on `leader/input`), plus the
desktop view open in headless Chromium (so the leader subscribes to the cameras and pushes every
frame to a browser) and, in the second phase, two `ar-puppeteer camera` processes publishing a
320x240 FFmpeg test pattern at 30 fps each (front, wrist). Both phases measure
`Leader.event_tick_us` (owner-loop ticks that applied an event: wall time) and input -> command
latency; the camera phase also counts the frames that reached the leader and the view. Images
are never decoded in the leader and never touch the owner loop: the ratio shows what sharing
the process (GIL, CPU) with the view costs the tick.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent / "tests"))

from browser import ARGS, CHROMIUM  # noqa: E402  (tests/browser.py: the one Chromium set-up)
from leader import free_port, pct, run_leader, start_follower  # noqa: E402  (bench/leader.py)


def start_camera(name: str, endpoint: str, log: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "ar_puppeteer.cli", "camera", "--name", name, "--connect", endpoint,
           "--source", "testsrc2=size=320x240:rate=30", "--source-format", "lavfi"]
    with open(log, "wb") as out:
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--events", type=int, default=500)
    ap.add_argument("--rate-hz", type=float, default=50.0)
    ap.add_argument("--no-browser", action="store_true", help="no Chromium: the view pushes to nobody")
    args = ap.parse_args()
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.inputs.viser_ui import ViserUi
    from ar_puppeteer.leader.loop import Leader, LeaderConfig
    from ar_puppeteer.security import pki
    from ar_puppeteer.transport.link import LinkConfig, open_session
    from ar_puppeteer.wire.keys import Keys

    pki.use_temporary_pki()
    period = 1.0 / args.rate_hz
    robot = RobotModel.load("panda")
    keys = Keys(robot=robot.config.name)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    tmp = Path(tempfile.mkdtemp(prefix="bench-camview-"))
    follower = start_follower(port, tmp / "follower.log")
    cams, pw, browser = [], None, None
    rows = []
    try:
        client = LinkConfig(mode="client", connect=(endpoint,))
        with open_session(client) as op:
            leader = Leader(robot, client, keys, LeaderConfig(rate_hz=50.0, auto_realign_after_s=0.5)).start()
            ui = ViserUi(leader, host="127.0.0.1", port=free_port())
            try:
                if args.no_browser:
                    leader.cameras.acquire()
                else:
                    from playwright.sync_api import sync_playwright

                    pw = sync_playwright().start()
                    browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
                    page = browser.new_page(viewport={"width": 1100, "height": 800})
                    page.goto(ui.url, timeout=120_000)
                deadline = time.monotonic() + 120
                while (leader.status().locked or leader.cameras.viewers == 0) and time.monotonic() < deadline:
                    time.sleep(0.1)
                for phase in ("no cameras", "2 cameras x 30 fps"):
                    if phase != "no cameras":
                        cams = [start_camera(n, endpoint, tmp / f"camera-{n}.log") for n in ("front", "wrist")]
                        deadline = time.monotonic() + 60
                        while len(leader.cameras.names()) < 2 and time.monotonic() < deadline:
                            time.sleep(0.1)
                        time.sleep(2.0)
                    v0, pushed0, t0 = leader.cameras.version, sum(ui.camera_view.pushed.values()), time.monotonic()
                    leader.event_tick_us.clear()
                    lat, lost = run_leader(leader, op, keys, robot, args.events, period)
                    ticks = list(leader.event_tick_us)
                    dt = time.monotonic() - t0
                    rows.append((phase, ticks, lat, lost, (leader.cameras.version - v0) / dt,
                                 (sum(ui.camera_view.pushed.values()) - pushed0) / dt, os.getloadavg()[0]))
            finally:
                ui.close()
                leader.stop()
    finally:
        for c in cams:
            stop(c)
        if browser is not None:
            browser.close()
        if pw is not None:
            pw.stop()
        stop(follower)
    base = rows[0]
    print(f"\nleader tick with the camera view ({'no browser' if args.no_browser else 'Chromium connected'}), "
          f"{args.events} events at {args.rate_hz:.0f} Hz")
    print(f"{'phase':20s} {'tick p50 us':>11s} {'tick p99 us':>11s} {'p99 / none':>10s} "
          f"{'in->cmd p99 us':>14s} {'frames/s in':>11s} {'to view/s':>9s} {'load':>5s}")
    for phase, ticks, lat, lost, fin, fview, load in rows:
        print(f"{phase:20s} {pct(ticks, 50):11.0f} {pct(ticks, 99):11.0f} "
              f"{pct(ticks, 99) / pct(base[1], 99):10.2f} {pct(lat, 99):14.0f} {fin:11.1f} {fview:9.1f} {load:5.1f}")
    la = os.getloadavg()
    print(f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
