"""Leader pipeline cost and input -> command latency, against a plain zenoh relay in the same run.

    python bench/leader.py [--events 500] [--rate-hz 50] [--kill-trials 5]

Topology (all on loopback): a sim follower subprocess (its session is the zenoh router), the
Leader in this process (client of the router), and an operator session (client) that puts JSON
input events on `leader/input` and listens on `command`. Each event carries a unique gripper
value and a small grasped motion (so IK runs); its latency is put -> the first command carrying
that gripper value, i.e. two routed hops plus the pipeline. The command is taken one hop after
the follower's router, so it bounds what the follower sees from above.

Baseline: the same two hops without the pipeline: a relay session in this process re-publishes
every ping from the operator, and the operator times put -> echo.

Pipeline cost: `Leader.event_tick_us`, the owner-loop ticks that applied at least one event
(grasp, IK, velocity check, set point, gate, publish; the virtual arm's 1 kHz substeps are
time-driven and run between ticks, every 5 ms), wall time and the owner thread's CPU time (the
difference is time other threads held the GIL or the CPU). The p99 of 500 events moves with
machine noise: run it a few times and read the spread.
Targets: pipeline p99 <= 0.5 ms, input -> command p99 <= 3 ms.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import zenoh
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.events import InputEvent, event_to_json
from ar_puppeteer.leader.loop import Leader, LeaderConfig
from ar_puppeteer.security import pki
from ar_puppeteer.transport.link import LinkConfig, open_session
from ar_puppeteer.wire import joint_state
from ar_puppeteer.wire.keys import Keys


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_follower(port: int, log: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "ar_puppeteer.cli", "follower", "--listen",
           f"tls/127.0.0.1:{port}"]
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if "follower ready" in log.read_text(errors="replace"):
            return proc
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError(f"follower did not start:\n{log.read_text(errors='replace')}")


def pct(xs, p) -> float:
    return float(np.percentile(np.asarray(xs, dtype=float), p)) if len(xs) else math.nan


class Waiter:
    """Maps a key (gripper value or ping id) to the perf_counter time it was first seen."""

    def __init__(self):
        self.cond = threading.Condition()
        self.seen: dict = {}

    def mark(self, key) -> None:
        t = time.perf_counter()
        with self.cond:
            if key not in self.seen:
                self.seen[key] = t
                self.cond.notify_all()

    def wait(self, key, timeout_s: float) -> float | None:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while key not in self.seen:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)
            return self.seen[key]


def run_floor(op, relay, keys: Keys, n: int, period_s: float) -> list[float]:
    # Two keys a leader may publish on the follower's router (its access control denies the
    # rest); nothing listens to them before the leader starts.
    ping_key, pong_key = keys.leader_input, keys.recorder_control
    waiter = Waiter()
    sub = relay.declare_subscriber(ping_key, lambda s: relay_pub.put(s.payload.to_bytes()))
    relay_pub = relay.declare_publisher(pong_key)
    back = op.declare_subscriber(pong_key, lambda s: waiter.mark(s.payload.to_bytes()))
    ping = op.declare_publisher(ping_key)
    time.sleep(0.5)
    out = []
    for i in range(n):
        key = f"p{i}".encode()
        t0 = time.perf_counter()
        ping.put(key)
        t1 = waiter.wait(key, 1.0)
        if t1 is not None:
            out.append((t1 - t0) * 1e6)
        time.sleep(period_s)
    for ent in (sub, relay_pub, back, ping):
        ent.undeclare()
    return out


def run_leader(leader: Leader, op, keys: Keys, robot: RobotModel, n: int,
               period_s: float) -> tuple[list[float], int]:
    waiter = Waiter()
    cfg = robot.config

    def on_command(sample) -> None:
        msg = joint_state.decode(sample.payload.to_bytes())
        waiter.mark(round(float(msg.position[cfg.n_joints]), 12))

    sub = op.declare_subscriber(keys.command, on_command)
    pub = op.declare_publisher(keys.leader_input)
    time.sleep(0.5)
    st = leader.status()
    centre = np.array(st.ee.position)
    pub.put(event_to_json(InputEvent("bench", pin.SE3(np.eye(3), centre), grasp=True)))
    time.sleep(0.2)
    out, lost = [], 0
    for i in range(n):
        g = (i % 997 + 1) / 1000.0
        expect = round(cfg.gripper_open_m + g * (cfg.gripper_closed_m - cfg.gripper_open_m), 12)
        a = 2 * math.pi * i * period_s * 0.5           # 1 cm circle at 0.5 Hz
        p = centre + 0.01 * np.array([math.cos(a) - 1.0, math.sin(a), 0.0])
        raw = event_to_json(InputEvent("bench", pin.SE3(np.eye(3), p), grasp=True, gripper=g))
        t0 = time.perf_counter()
        pub.put(raw)
        t1 = waiter.wait(expect, 1.0)
        if t1 is None:
            lost += 1
        else:
            out.append((t1 - t0) * 1e6)
        time.sleep(period_s)
    pub.put(event_to_json(InputEvent("bench", None, grasp=False)))
    sub.undeclare()
    pub.undeclare()
    return out, lost


def run_kill_reaction(robot: RobotModel, keys: Keys, trials: int) -> tuple[list[float], list[float]]:
    """SIGKILL the follower mid-grasp: ms until the leader reports locked + comms_lost, and, as
    the floor, ms until a plain liveliness subscriber in this process sees the token go."""
    leader_ms, floor_ms = [], []
    for _ in range(trials):
        port = free_port()
        endpoint = f"tls/127.0.0.1:{port}"
        log = Path(tempfile.mkdtemp(prefix="bench-leader-kill-")) / "follower.log"
        follower = start_follower(port, log)
        client = LinkConfig(mode="client", connect=(endpoint,))
        gone = Waiter()
        try:
            with open_session(client) as watch, Leader(robot, client, keys) as leader:
                sub = watch.liveliness().declare_subscriber(
                    keys.follower_alive,
                    lambda s: gone.mark("gone") if s.kind == zenoh.SampleKind.DELETE else None,
                    history=True)
                deadline = time.monotonic() + 20
                while leader.status().locked and time.monotonic() < deadline:
                    time.sleep(0.02)
                centre = np.array(leader.status().ee.position)
                leader.submit(InputEvent("bench", pin.SE3(np.eye(3), centre), grasp=True))
                time.sleep(0.3)
                t0 = time.perf_counter()
                follower.kill()
                t_leader = None
                while time.perf_counter() - t0 < 5.0:
                    st = leader.status()
                    if st.locked and st.comms_lost:
                        t_leader = time.perf_counter()
                        break
                    time.sleep(0.001)
                t_floor = gone.wait("gone", 2.0)
                if t_leader is not None:
                    leader_ms.append((t_leader - t0) * 1e3)
                if t_floor is not None:
                    floor_ms.append((t_floor - t0) * 1e3)
                sub.undeclare()
        finally:
            follower.kill()
            follower.wait(5)
    return leader_ms, floor_ms


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--events", type=int, default=500)
    ap.add_argument("--rate-hz", type=float, default=50.0)
    ap.add_argument("--kill-trials", type=int, default=5)
    args = ap.parse_args()
    pki.use_temporary_pki()   # the follower's mutual TLS, without the user's own files
    period = 1.0 / args.rate_hz
    robot = RobotModel.load("panda")
    keys = Keys(robot=robot.config.name)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    log = Path(tempfile.mkdtemp(prefix="bench-leader-")) / "follower.log"
    follower = start_follower(port, log)
    try:
        client = LinkConfig(mode="client", connect=(endpoint,))
        with open_session(client) as op, open_session(client) as relay:
            floor = run_floor(op, relay, keys, args.events, period)
            leader = Leader(robot, client, keys,
                            LeaderConfig(rate_hz=50.0, auto_realign_after_s=0.5)).start()
            try:
                deadline = time.monotonic() + 20
                while leader.status().locked and time.monotonic() < deadline:
                    time.sleep(0.05)
                leader.event_tick_us.clear()
                leader.event_tick_cpu_us.clear()
                lat, lost = run_leader(leader, op, keys, robot, args.events, period)
                ticks = list(leader.event_tick_us)
                cpu = list(leader.event_tick_cpu_us)
                st = leader.status()
            finally:
                leader.stop()
    finally:
        follower.send_signal(signal.SIGTERM)
        try:
            follower.wait(5)
        except subprocess.TimeoutExpired:
            follower.kill()
    kill_ms, kill_floor_ms = run_kill_reaction(robot, keys, args.kill_trials)
    f50, f99 = pct(floor, 50), pct(floor, 99)
    rows = [
        ("zenoh relay round (baseline)", f50, f99, "", ""),
        ("input -> command (leader)", pct(lat, 50), pct(lat, 99), "3000",
         f"{pct(lat, 50) / f50:.1f}x / {pct(lat, 99) / f99:.1f}x"),
        ("pipeline tick per event (wall)", pct(ticks, 50), pct(ticks, 99), "500",
         f"{pct(ticks, 50) / f50:.2f}x / {pct(ticks, 99) / f99:.2f}x"),
        ("pipeline tick per event (CPU)", pct(cpu, 50), pct(cpu, 99), "",
         f"{pct(cpu, 50) / f50:.2f}x / {pct(cpu, 99) / f99:.2f}x"),
    ]
    print(f"\nleader bench: {args.events} events at {args.rate_hz:.0f} Hz, loopback, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    print(f"{'what':<32} {'p50 us':>9} {'p99 us':>9} {'target p99':>11}  ratio to baseline p50/p99")
    for name, p50, p99, target, ratio in rows:
        print(f"{name:<32} {p50:>9.0f} {p99:>9.0f} {target:>11}  {ratio}")
    print(f"samples: baseline {len(floor)}, latency {len(lat)} (lost {lost}), ticks {len(ticks)}; "
          f"leader commands sent {st.commands_sent}, rejected events {sum(st.rejected.values())}, "
          f"last sphere {st.sphere}" + (f" ({st.fault_reason})" if st.fault_reason else "")
          + (f"; locked: {'; '.join(st.lock_reasons)}" if st.locked else ""))
    k50, kmax, l50 = pct(kill_ms, 50), max(kill_ms, default=math.nan), pct(kill_floor_ms, 50)
    print(f"\nfollower SIGKILLed mid-grasp ({len(kill_ms)}/{args.kill_trials} trials): leader "
          f"locked + comms_lost after p50 {k50:.1f} ms, max {kmax:.1f} ms (target <= 150 ms); "
          f"liveliness token gone (baseline) p50 {l50:.1f} ms; ratio {k50 / l50:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
