"""A robot in another building: command rate, lag by stage and locks across a shaped link.

    python bench/remote.py [--rtts 20,80,150] [--jitter-ms 10] [--loss 0.01] [--schemes tls,quic]
                           [--drag-s 60]

One sim follower process (the robot site, listening on tls/ and quic/), and for every cell a relay
(`ar-puppeteer router`'s session) reaching it through a userspace delaying proxy
(tools/delay_proxy.py: one-way delay RTT/2 with +-jitter each way; for quic/ a UDP proxy that also
drops `--loss` of the datagrams each way; TCP carries no loss here, its retransmissions would only
show up as delay), a real Leader behind the relay and the operator from this process: a hand
dragging the end-effector back and forth (6 cm, 0.25 Hz) on `leader/input` at 60 Hz. The first row,
the leader connected straight to the follower (no proxy, no relay), is the baseline; lag columns
are also given as a ratio to it.

Columns: measured round trip (leader/status `network_rtt_ms`); commands arriving at the robot site
per second and the longest gap between two; locks (leader `lock_events`) and the share of
follower status samples (10 Hz) that were holding (its watchdog: no valid command for 90 ms);
commands the follower refused; lag by stage, medians of leader/status `stage_lag_ms`: input
(event -> command), virtual arm (behind its IK target), follower (measured joints behind the
commands, as seen at the leader: includes the round trip) and network (half the round trip);
realigns the cell pressed before it streamed (the previous cell's leader can hold the binding
until its token lapses).
Everything runs on this machine: compare rows of one run, with the load average beside them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

EVENT_HZ = 60.0
RATE_HZ = 50.0


def start_follower(port: int, log: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "ar_puppeteer.cli", "follower", "--listen",
           f"tls/127.0.0.1:{port}", f"quic/127.0.0.1:{port}"]
    out = open(log, "wb")
    proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    end = time.monotonic() + 120
    while time.monotonic() < end:
        if "follower ready" in log.read_text(errors="replace"):
            return proc
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    proc.kill()
    raise SystemExit(f"follower did not start:\n{log.read_text(errors='replace')}")


def median(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def run_cell(robot, follower_port: int, keys, shape, scheme: str | None, drag_s: float) -> dict:
    from ar_puppeteer.client import FollowerClient
    from ar_puppeteer.inputs import events as ev
    from ar_puppeteer.leader.loop import Leader, LeaderConfig
    from ar_puppeteer.tools.two_sites import TwoSites
    from ar_puppeteer.transport.link import LinkConfig, open_session

    direct = f"tls/127.0.0.1:{follower_port}"
    sites = TwoSites(follower_port, shape, scheme) if scheme else None
    endpoint = sites.endpoint if sites else direct
    watcher = FollowerClient(direct, keys, robot.config, role="viewer")
    arrivals: list[float] = []
    sub = watcher.session.declare_subscriber(keys.command, lambda _s: arrivals.append(time.monotonic()))
    leader = Leader(robot, LinkConfig(mode="client", connect=(endpoint,)), keys,
                    LeaderConfig(rate_hz=RATE_HZ, auto_realign_after_s=None))
    op = open_session(LinkConfig(mode="client", connect=(endpoint,)))
    pub = op.declare_publisher(keys.leader_input)
    leader.start()
    out: dict = {}
    try:
        # The previous cell's leader may still hold the follower's binding until its token
        # lapses (a relay torn down: the zenoh lease, 2.5 s); a refused bind waits for a
        # realign, so press it every 3 s as an operator would (counted in the table).
        end, next_realign, realigns = time.monotonic() + 30, time.monotonic() + 3, 0
        while time.monotonic() < end and (leader.status().locked or not leader.status().streaming):
            if time.monotonic() >= next_realign:
                for flag in (True, False):
                    pub.put(ev.event_to_json(ev.InputEvent(source="bench", realign=flag)),
                            timestamp=op.new_timestamp())
                next_realign, realigns = time.monotonic() + 3, realigns + 1
            time.sleep(0.05)
        st0 = leader.status()
        start = pin.SE3(np.eye(3), np.array(st0.ee.position))

        def send(pose):
            pub.put(ev.event_to_json(ev.InputEvent(source="bench", pose=pose, grasp=True)),
                    timestamp=op.new_timestamp())

        send(start)
        time.sleep(0.3)
        rejected0 = sum(watcher.status()["rejected"].values())
        stages, rtts, holding = [], [], []
        stop = threading.Event()

        def sample():
            while not stop.is_set():
                s = leader.status()
                stages.append(s.stage_lag_ms or {})
                rtts.append(s.network_rtt_ms)
                try:
                    holding.append(bool(watcher.status(timeout_s=0.5)["holding"]))
                except Exception:
                    pass
                stop.wait(0.1)
        sampler = threading.Thread(target=sample, daemon=True)
        t0 = time.monotonic()
        sampler.start()
        k = 0
        while time.monotonic() - t0 < drag_s:
            phase = 2 * np.pi * 0.25 * (k / EVENT_HZ)
            s = 0.5 - 0.5 * np.cos(phase)
            send(pin.SE3(np.eye(3), start.translation + np.array([0.0, 0.06 * s, 0.0])))
            k += 1
            time.sleep(max(0.0, t0 + k / EVENT_HZ - time.monotonic()))
        t1 = time.monotonic()
        stop.set()
        sampler.join(2.0)
        st1 = leader.status()
        window = [t for t in arrivals if t0 + 0.5 <= t <= t1]
        gaps = np.diff(window) if len(window) > 1 else np.array([np.nan])
        out = {
            "rtt": median(rtts),
            "rate": (len(window) - 1) / (window[-1] - window[0]) if len(window) > 1 else 0.0,
            "gap": float(np.max(gaps)) * 1e3,
            "locks": st1.lock_events - st0.lock_events,
            "holding": 100.0 * sum(holding) / max(1, len(holding)),
            "refused": sum(watcher.status()["rejected"].values()) - rejected0,
            "realigns": realigns,
            **{k: median(s.get(k) for s in stages)
               for k in ("input", "virtual_arm", "follower", "network")},
        }
    finally:
        leader.stop()
        op.close()
        sub.undeclare()
        watcher.close()
        if sites:
            sites.close()
    return out


def fmt(x, d=0, w=7) -> str:
    return f"{'-':>{w}}" if x is None else f"{x:{w}.{d}f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rtts", default="20,80,150", help="round trips to emulate, ms")
    ap.add_argument("--jitter-ms", type=float, default=10.0, help="+- per direction")
    ap.add_argument("--loss", type=float, default=0.01, help="UDP (quic/) datagram loss each way")
    ap.add_argument("--schemes", default="tls,quic")
    ap.add_argument("--drag-s", type=float, default=60.0, help="seconds of dragging per cell")
    args = ap.parse_args()

    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.security import pki
    from ar_puppeteer.tools.delay_proxy import LinkShape
    from ar_puppeteer.tools.two_sites import free_port
    from ar_puppeteer.wire.keys import Keys

    pki.use_temporary_pki("ar-puppeteer-bench-remote-")
    robot = RobotModel.load("panda")
    keys = Keys("puppeteer", robot.config.name)
    tmp = Path(tempfile.mkdtemp(prefix="bench-remote-"))
    port = free_port()
    follower = start_follower(port, tmp / "follower.log")
    cells = [("direct", None, LinkShape())]
    for scheme in args.schemes.split(","):
        for rtt in (float(r) for r in args.rtts.split(",")):
            cells.append((scheme, scheme, LinkShape(delay_ms=rtt / 2, jitter_ms=args.jitter_ms,
                                                    loss=args.loss if scheme == "quic" else 0.0)))
    print(f"bench/remote.py: drag {args.drag_s:g} s per cell, hand at {EVENT_HZ:g} Hz, leader "
          f"{RATE_HZ:g} Hz, jitter +-{args.jitter_ms:g} ms each way, quic loss {args.loss:.1%} "
          "each way")
    print(f"{'link':>6} {'rtt set':>7} {'rtt':>7} {'cmd Hz':>7} {'gap ms':>7} {'locks':>5} "
          f"{'hold %':>6} {'refused':>7} {'input':>7} {'v.arm':>7} {'follow':>7} {'x base':>6} "
          f"{'net':>7} {'realign':>7}  load")
    base = None
    try:
        for name, scheme, shape in cells:
            r = run_cell(robot, port, keys, shape, scheme, args.drag_s)
            base = base or r
            ratio = (None if not base.get("follower") or r.get("follower") is None
                     else r["follower"] / base["follower"])
            load = os.getloadavg()[0]
            print(f"{name:>6} {fmt(shape.rtt_ms)} {fmt(r['rtt'], 1)} {fmt(r['rate'], 1)} "
                  f"{fmt(r['gap'])} {r['locks']:>5} {r['holding']:>6.1f} {r['refused']:>7} "
                  f"{fmt(r['input'])} {fmt(r['virtual_arm'])} {fmt(r['follower'])} "
                  f"{fmt(ratio, 2, 6)} {fmt(r['network'])} {r['realigns']:>7}  {load:.2f}", flush=True)
    finally:
        follower.terminate()
        follower.wait(10)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
