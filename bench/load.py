"""The demo under CPU load: spurious locks, the follower's tick rate and overruns, and how fast a
real follower failure still locks.

    python bench/load.py [--seconds 60] [--hogs 4]

Runs the demo's two processes as `ar-puppeteer demo` does (a sim follower process and the
leader process `ar-puppeteer leader`, viser UI up, no headset server, auto-realign after 1 s),
twice: the follower with its real-time scheduling (the default: SCHED_FIFO control and state
threads where the OS allows it) and, as the same-run baseline, with `--rt-priority 0`. For each:

- no load, idle, 10 s (reference tick rate);
- `--hogs` CPU hogs (Debian `stress-ng --cpu N` when installed, else busy Python processes of
  this script's own), idle for `--seconds`, then during a scripted drag (an operator session
  grasps the sphere and moves it on a 5 cm circle at 0.25 Hz, 60 events/s on `leader/input`)
  for `--seconds`.

Counted from `leader/status` (~30 Hz): spurious locks (rising edges of `locked` while nothing
failed) with their reasons, and seconds locked. From `follower/status`: ticks/s, overruns/s,
dropped (stall time the sim skipped), the follower's own longest gap between state samples; from
an observer session: the longest gap between `state` samples it received.

Still under load, with the real-time follower: SIGKILL the follower (3 times; the bench restarts
it, the leader realigns by itself) and SIGSTOP it (3 times, then SIGCONT): ms from the signal to
the first `leader/status` that is locked (its own stamp). Targets: 0 spurious locks, kill <= 150
ms, SIGSTOP <= 300 ms. What the leader does (liveliness, state age) is the leader's code: this
measures whatever it does.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _burn() -> None:
    while True:
        pass


class Hogs:
    """N CPU-bound processes, SCHED_OTHER nice 0, like other users' work."""

    def __init__(self, n: int):
        self.n = n
        self.kind = "stress-ng" if shutil.which("stress-ng") else "python"
        if self.kind == "stress-ng":
            self.procs = [subprocess.Popen(["stress-ng", "--cpu", str(n), "--quiet"],
                                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                           start_new_session=True)]
        else:
            self.procs = [multiprocessing.Process(target=_burn, daemon=True) for _ in range(n)]
            for p in self.procs:
                p.start()

    def close(self) -> None:
        for p in self.procs:
            if isinstance(p, subprocess.Popen):
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(10)
            else:
                p.terminate()
                p.join(5)


class Proc:
    def __init__(self, cmd: list[str], log: Path, ready: str, env: dict | None = None):
        self.cmd, self.log, self.ready, self.env = cmd, log, ready, env
        self.start()

    def start(self) -> None:
        with open(self.log, "ab") as out:
            self.p = subprocess.Popen(self.cmd, stdout=out, stderr=subprocess.STDOUT,
                                      env={**os.environ, "PYTHONUNBUFFERED": "1", **(self.env or {})})
        size0 = 0
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and self.p.poll() is None:
            text = self.log.read_text(errors="replace")
            if self.ready in text[size0:] and text.count(self.ready) > getattr(self, "_seen", 0):
                self._seen = text.count(self.ready)
                return
            time.sleep(0.05)
        raise RuntimeError(f"{self.cmd[:5]} did not start:\n{self.log.read_text(errors='replace')}")

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGCONT)
            self.p.terminate()
            try:
                self.p.wait(5)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)


class Watch:
    """leader/status, follower/status and state arrivals, from one client session."""

    def __init__(self, session, keys):
        self.lock = threading.Lock()
        self.leader: list[dict] = []
        self.follower: list[dict] = []
        self.state_t: list[float] = []
        self.last_leader = None

        def on_leader(s):
            st = json.loads(s.payload.to_bytes())
            st["_rx"] = time.time_ns() * 1e-9
            self.last_leader = st
            with self.lock:
                self.leader.append(st)

        def on_follower(s):
            st = json.loads(s.payload.to_bytes())
            with self.lock:
                self.follower.append(st)

        def on_state(_s):
            t = time.monotonic()
            with self.lock:
                self.state_t.append(t)

        self.subs = [session.declare_subscriber(keys.leader_status, on_leader),
                     session.declare_subscriber(keys.follower_status, on_follower),
                     session.declare_subscriber(keys.state, on_state)]

    def mark(self) -> tuple[int, int, int]:
        with self.lock:
            return len(self.leader), len(self.follower), len(self.state_t)

    def since(self, mark):
        with self.lock:
            return self.leader[mark[0]:], self.follower[mark[1]:], self.state_t[mark[2]:]

    def wait_leader(self, pred, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = self.last_leader
            if st is not None and pred(st):
                return st
            time.sleep(0.005)
        return None

    def close(self):
        for s in self.subs:
            s.undeclare()


def drag(session, keys, watch: Watch, seconds: float, stop: threading.Event) -> None:
    """Grasp at the sphere's centre and move it on a 5 cm circle at 0.25 Hz, 60 events/s."""
    pub = session.declare_publisher(keys.leader_input)
    try:
        st = watch.wait_leader(lambda s: not s.get("locked") and s.get("ee"), 20.0)
        if st is None:
            return
        c = np.array(st["ee"]["position"])
        wxyz = st["ee"]["wxyz"]
        start, k = time.monotonic(), 0
        while not stop.is_set() and time.monotonic() - start < seconds:
            t = k / 60.0
            a = 2 * math.pi * 0.25 * t
            p = c + 0.05 * np.array([math.cos(a) - 1.0, math.sin(a), 0.0])
            pub.put(json.dumps({"v": 1, "source": "load", "grasp": True,
                                "pose": {"position": p.tolist(), "wxyz": wxyz}}))
            k += 1
            time.sleep(max(0.0, start + k / 60.0 - time.monotonic()))
        pub.put(json.dumps({"v": 1, "source": "load", "grasp": False}))
    finally:
        pub.undeclare()


def summarize(leaders, followers, state_t, seconds: float) -> dict:
    locks, reasons, locked_s, prev = 0, {}, 0.0, None
    for st in leaders:
        if st.get("locked") and (prev is None or not prev.get("locked")):
            locks += 1
            for r in st.get("lock_reasons") or ["?"]:
                key = r.split(" (")[0][:60]
                reasons[key] = reasons.get(key, 0) + 1
        if prev is not None and prev.get("locked"):
            locked_s += (st["t_ns"] - prev["t_ns"]) * 1e-9
        prev = st
    out = {"locks": locks, "reasons": reasons, "locked_s": locked_s}
    if len(followers) >= 2:
        a, b = followers[0], followers[-1]
        dt = (b["t_ns"] - a["t_ns"]) * 1e-9
        out["ticks_hz"] = (b["ticks"] - a["ticks"]) / dt
        out["overruns_hz"] = (b["overruns"] - a["overruns"]) / dt
        out["dropped_s"] = b["dropped_s"] - a["dropped_s"]
        out["rate_min"] = min(f["control_rate_hz_measured"] for f in followers[1:])
        out["follower_gap_s"] = max(f.get("state_gap_max_recent_s", math.nan) for f in followers[1:])
        out["tick_gap_s"] = max(f.get("tick_gap_max_recent_s", math.nan) for f in followers[1:])
        out["realtime"] = b.get("realtime", {})
    gaps = np.diff(state_t) if len(state_t) > 1 else np.array([math.nan])
    out["gap_p99_ms"] = float(np.percentile(gaps, 99) * 1e3)
    out["gap_max_ms"] = float(gaps.max() * 1e3)
    return out


def run(rt: bool, args, tmp: Path) -> tuple[list, dict]:
    from ar_puppeteer.transport.link import LinkConfig, open_session
    from ar_puppeteer.wire.keys import Keys

    keys = Keys()
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    fcmd = [sys.executable, "-m", "ar_puppeteer.cli", "follower", "--listen", endpoint]
    if not rt:
        fcmd += ["--rt-priority", "0"]
    tag = "rt" if rt else "nort"
    follower = Proc(fcmd, tmp / f"follower-{tag}.log", "follower ready")
    env = {"XDG_CACHE_HOME": str(tmp / "cache")}   # XDG_CONFIG_HOME: the bench's throwaway PKI
    leader = Proc([sys.executable, "-m", "ar_puppeteer.cli", "leader", "--follower", endpoint,
                   "--port", str(free_port()), "--xr-port", "0", "--auto-realign-s", "1.0"],
                  tmp / f"leader-{tag}.log", "leader ready", env)
    rows, kills = [], {}
    try:
        with open_session(LinkConfig(mode="client", connect=(endpoint,))) as session:
            watch = Watch(session, keys)
            if watch.wait_leader(lambda s: not s.get("locked") and s.get("follower_q"), 30.0) is None:
                raise RuntimeError("the leader never became ready and unlocked")
            phases = [("no load, idle", 0, False, min(10.0, args.seconds)),
                      (f"{args.hogs} hogs, idle", args.hogs, False, args.seconds),
                      (f"{args.hogs} hogs, drag", args.hogs, True, args.seconds)]
            hogs = None
            try:
                for name, n_hogs, dragging, seconds in phases:
                    if n_hogs and hogs is None:
                        hogs = Hogs(n_hogs)
                        time.sleep(2.0)
                    print(f"  {'RT' if rt else 'no RT'}: {name} for {seconds:.0f} s", flush=True)
                    mark = watch.mark()
                    stop = threading.Event()
                    if dragging:
                        drag(session, keys, watch, seconds, stop)
                    else:
                        time.sleep(seconds)
                    time.sleep(0.6)    # a follower/status sample after the phase
                    rows.append((name, summarize(*watch.since(mark), seconds)))
                watch.close()
                if rt:
                    leader.stop()
                    kills = failure_reactions(follower, endpoint, keys)
            finally:
                if hogs is not None:
                    hogs.close()
    finally:
        leader.stop()
        follower.stop()
    return rows, kills


def failure_reactions(follower: Proc, endpoint: str, keys, trials: int = 3) -> dict:
    """ms from SIGKILL / SIGSTOP of the follower to the leader's status saying locked.

    The leader's status travels through the follower's router, which dies with it, so this part
    runs the real `Leader` in this process (as `bench/leader.py` does) and polls `status()`
    every millisecond; the demo's leader process was stopped first (one leader per follower)."""
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.leader.loop import Leader, LeaderConfig
    from ar_puppeteer.transport.link import LinkConfig

    def wait(leader, pred, timeout_s):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pred(leader.status()):
                return time.time_ns() * 1e-9
            time.sleep(0.001)
        return None

    out = {"kill": [], "stop": []}
    robot = RobotModel.load("panda")
    with Leader(robot, LinkConfig(mode="client", connect=(endpoint,)), keys,
                LeaderConfig(auto_realign_after_s=1.0)) as leader:
        for kind in ("kill", "stop"):
            for _ in range(trials):
                if wait(leader, lambda s: not s.locked, 30.0) is None:
                    break
                time.sleep(0.5)
                t0 = time.time_ns() * 1e-9
                follower.p.send_signal(signal.SIGKILL if kind == "kill" else signal.SIGSTOP)
                t1 = wait(leader, lambda s: s.locked, 5.0)
                out[kind].append(math.nan if t1 is None else (t1 - t0) * 1e3)
                if kind == "kill":
                    follower.p.wait(5)
                    follower.start()
                else:
                    follower.p.send_signal(signal.SIGCONT)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="per loaded phase")
    ap.add_argument("--hogs", type=int, default=4)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-load-"))
    from ar_puppeteer.security import pki

    pki.use_temporary_pki()   # mutual TLS for the follower and the leader, not the user's files
    results = {}
    for rt in (False, True):
        results[rt] = run(rt, args, tmp)
    hog_kind = "stress-ng" if shutil.which("stress-ng") else "python busy loops"
    print(f"\nload bench: demo processes, {os.cpu_count()} CPUs, {args.hogs} CPU hogs ({hog_kind}), "
          f"{args.seconds:.0f} s per loaded phase; baseline = the same follower without real-time "
          "scheduling (--rt-priority 0)")
    print(f"{'follower':<9} {'phase':<16} {'ticks/s':>7} {'min':>6} {'overr/s':>7} {'drop s':>6} "
          f"{'tick':>5} {'gap f':>6} {'gap p99':>7} {'gap max':>7} {'locks':>5} {'locked s':>8}  reasons")
    base_rows = dict(results[False][0])
    for rt in (False, True):
        for name, r in results[rt][0]:
            print(f"{'RT' if rt else 'no RT':<9} {name:<16} {r.get('ticks_hz', math.nan):>7.0f} "
                  f"{r.get('rate_min', math.nan):>6.0f} {r.get('overruns_hz', math.nan):>7.1f} "
                  f"{r.get('dropped_s', math.nan):>6.2f} {r.get('tick_gap_s', math.nan) * 1e3:>5.0f} "
                  f"{r.get('follower_gap_s', math.nan) * 1e3:>6.0f} "
                  f"{r['gap_p99_ms']:>7.1f} {r['gap_max_ms']:>7.0f} {r['locks']:>5} "
                  f"{r['locked_s']:>8.1f}  {r['reasons'] or ''}")
    print("(ticks/s and its min over 0.5 s windows, overruns/s and dropped s: the follower's 1 kHz "
          "loop; tick: its longest tick interval, ms; gap f: longest interval between the states it "
          "published, ms; gap p99/max: "
          "state arrival gaps at an observer, ms; locks: leader lock rising edges, none of them "
          "caused by a failure)")
    for name, r in results[True][0]:
        b = base_rows.get(name)
        if b and b.get("ticks_hz"):
            print(f"ratio RT / no RT, {name}: ticks/s {r.get('ticks_hz', 0) / b['ticks_hz']:.2f}, "
                  f"max state gap {r['gap_max_ms'] / b['gap_max_ms']:.2f}, locks {r['locks']} vs "
                  f"{b['locks']}")
    rt_notes = next((r.get("realtime") for _, r in results[True][0] if r.get("realtime")), {})
    print(f"real-time: {rt_notes}")
    kills = results[True][1]
    for kind, target in (("kill", 150.0), ("stop", 300.0)):
        xs = kills.get(kind, [])
        what = "SIGKILL" if kind == "kill" else "SIGSTOP"
        print(f"follower {what} under load -> leader locked: "
              f"{', '.join(f'{x:.0f}' for x in xs) or 'none'} ms (target <= {target:.0f} ms): "
              f"{'OK' if xs and max(xs) <= target else 'MISSED'}")
    print(f"logs in {tmp}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
