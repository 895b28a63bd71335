"""Recorder cost and achieved rate under a 100 Hz command stream.

Starts a sim follower and an `ar-puppeteer record` subprocess, streams 100 Hz commands (and a
30 Hz leader/status stand-in) at the follower, and reads the recorder's CPU time from
/proc/<pid>/stat. Baseline, in the same run: the same recorder listening to the same traffic
without recording. Per-frame CPU = (CPU while recording - baseline CPU) / frames.

    /work/venv/bin/python bench/record.py [--seconds 6]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from ar_puppeteer.client import FollowerClient  # noqa: E402
from conftest import FollowerFactory  # noqa: E402
from test_recorder_support import RecorderFactory, control, wait_recorder  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def run(seconds: float) -> list[dict]:
    tmp = Path(tempfile.mkdtemp(prefix="bench-record-"))
    followers, recorders = FollowerFactory(tmp), RecorderFactory(tmp)
    rows = []
    try:
        f = followers()
        stop = threading.Event()
        with FollowerClient(f.endpoint, f.keys) as fc:
            q0 = fc.wait_for_state().q.copy()
            status_pub = fc.session.declare_publisher(f.keys.leader_status)

            def leader_status():
                while not stop.is_set():
                    status_pub.put(json.dumps({"locked": False, "streaming": True, "grasped": True}))
                    time.sleep(1 / 30)

            streamer = threading.Thread(target=lambda: fc.stream(
                lambda t: (q0 + 0.2 * np.sin(t) * np.eye(7)[0], 0.02), 100.0, stop=stop))
            statuser = threading.Thread(target=leader_status)
            streamer.start()
            statuser.start()
            try:
                for fps in (30, 100):
                    rec = recorders(tmp / f"ds-{fps}", f.endpoint, "--fps", str(fps))
                    wait_recorder(fc.session, f.keys, lambda st: st["follower_present"])
                    time.sleep(0.5)
                    c0, t0 = cpu_s(rec.proc.pid), time.monotonic()
                    time.sleep(seconds)
                    idle_cpu, idle_wall = cpu_s(rec.proc.pid) - c0, time.monotonic() - t0
                    c0, t0 = cpu_s(rec.proc.pid), time.monotonic()
                    control(fc.session, f.keys, "start", "bench")
                    time.sleep(seconds)
                    rec_cpu, rec_wall = cpu_s(rec.proc.pid) - c0, time.monotonic() - t0
                    control(fc.session, f.keys, "stop")
                    st = wait_recorder(fc.session, f.keys, lambda st: st["total_episodes"] == 1, 30)
                    write_cpu = cpu_s(rec.proc.pid) - c0 - rec_cpu
                    h = st["last_episode"]
                    rows.append({"fps": fps, "idle_pct": 100 * idle_cpu / idle_wall,
                                 "rec_pct": 100 * rec_cpu / rec_wall, "write_ms": 1e3 * write_cpu,
                                 "per_frame_us": 1e6 * (rec_cpu - idle_cpu * rec_wall / idle_wall) / h["frames"],
                                 "achieved_hz": h["achieved_hz"], "largest_gap_ms": 1e3 * h["largest_gap_s"],
                                 "missed": h["frames_missed"], "frames": h["frames"],
                                 "commands": st["commands_received"]})
                    rec.stop()
            finally:
                stop.set()
                streamer.join()
                statuser.join()
    finally:
        recorders.close()
        followers.close()
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=6.0)
    args = ap.parse_args()
    rows = run(args.seconds)
    print(f"recorder under a 100 Hz command stream, {args.seconds:.0f} s per phase "
          "(episode write at stop reported apart)")
    print(f"{'fps':>4} {'idle CPU %':>11} {'rec CPU %':>10} {'x idle':>7} {'CPU/frame us':>13} "
          f"{'achieved Hz':>12} {'x target':>9} {'max gap ms':>11} {'missed':>7} {'frames':>7} {'write CPU ms':>13}")
    for r in rows:
        print(f"{r['fps']:>4} {r['idle_pct']:>11.1f} {r['rec_pct']:>10.1f} "
              f"{r['rec_pct'] / max(r['idle_pct'], 1e-9):>7.2f} {r['per_frame_us']:>13.0f} "
              f"{r['achieved_hz']:>12.2f} {r['achieved_hz'] / r['fps']:>9.3f} {r['largest_gap_ms']:>11.1f} "
              f"{r['missed']:>7} {r['frames']:>7} {r['write_ms']:>13.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
