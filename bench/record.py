"""Recorder benchmarks: dataset write/open/load cost as a dataset grows, and live sampling cost.

Part 1, dataset (no network): writes `--episodes` recorder-shaped episodes (the recorder's own
features for the Panda, `--frames` frames each) with the aggregated layout (episodes share
size-bounded files, the default) and, as the same-run baseline, one file per episode (the
layout before it). Reports the write cost per episode around episode 10 and around the last
episode (wall and CPU), opening (lock + full validation) the grown dataset, and the time the
LeRobot reader (lerobot-dataset, fresh cache, imports excluded) takes to load it.

Part 2, live (`--live-seconds`, 0 skips it): a sim follower and an `ar-puppeteer record`
subprocess under a 100 Hz command stream and a 30 Hz leader/status stand-in; recorder CPU from
/proc while recording vs the same recorder idle on the same traffic.

    python bench/record.py [--episodes 400] [--frames 600] [--live-seconds 6]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from ar_puppeteer.core.config import load_robot  # noqa: E402
from lerobot_reader import reader_command  # noqa: E402
from ar_puppeteer.recorder.dataset import DatasetWriter  # noqa: E402
from ar_puppeteer.recorder.recorder import FLAGS, dataset_features, episode_fields  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")

_LOAD = """
import json, sys, time
#STANDIN
from ledataset.datasets.lerobot_dataset import LeRobotDataset
t0 = time.perf_counter()
ds = LeRobotDataset("local/bench", root=sys.argv[1])
t1 = time.perf_counter()
last = ds[len(ds) - 1]
print(json.dumps({"load_s": t1 - t0, "item_s": time.perf_counter() - t1, "frames": len(ds),
                  "episodes": ds.num_episodes}))
"""


def _episode(rng: np.random.Generator, frames: int, fps: int) -> dict[str, np.ndarray]:
    t = np.arange(frames) / fps
    q = np.sin(t[:, None] * rng.uniform(0.3, 1.5, 15)) + rng.normal(0, 1e-3, (frames, 15))
    cols = {"timestamp": t, "observation.state": q, "action": q[:, [0, 1, 2, 3, 4, 5, 6, 14]],
            "sample.time_s": t + rng.uniform(0, 2e-3, frames), "sample.state_age_s": rng.uniform(0, 0.01, frames)}
    for name in FLAGS:
        cols[f"flags.{name}"] = rng.random(frames) < 0.02
    return cols


def _fields(frames: int, fps: int) -> dict:
    return {"health/frames": frames, "health/achieved_hz": float(fps), "health/rate_ok": True,
            "health/start_unix_s": time.time()}


def dataset_part(episodes: int, frames: int, fps: int = 30) -> list[dict]:
    robot = load_robot("panda")
    feats, fields = dataset_features(robot), episode_fields()
    rng = np.random.default_rng(0)
    pool = [_episode(rng, frames, fps) for _ in range(8)]
    rows = []
    for label, size_mb, meta_eps in (("one file per episode (baseline)", 0.0, 1),
                                     ("aggregated, 4 MB files (default)", 4.0, 100)):
        root = Path(tempfile.mkdtemp(prefix="bench-record-ds-")) / "ds"
        wall, cpu = [], []
        with DatasetWriter(root, fps, feats, robot_type="panda", file_size_mb=size_mb, meta_episodes=meta_eps,
                           episode_fields=fields) as w:
            for e in range(episodes):
                c0, t0 = time.process_time(), time.perf_counter()
                w.write_episode(pool[e % len(pool)], "bench", _fields(frames, fps))
                wall.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
        t0 = time.perf_counter()
        DatasetWriter(root, fps, feats, robot_type="panda", file_size_mb=size_mb, meta_episodes=meta_eps,
                      episode_fields=fields).close()
        open_s = time.perf_counter() - t0
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1",
               "HF_HOME": tempfile.mkdtemp(prefix="bench-record-hf-")}
        out = subprocess.run(reader_command(_LOAD, str(root)), capture_output=True, text=True, env=env)
        load = json.loads(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else {"load_s": float("nan")}
        k = min(10, episodes)
        rows.append({"layout": label, "files": len(list(root.glob("data/*/*.parquet"))) +
                     len(list(root.glob("meta/episodes/*/*.parquet"))),
                     "mb": sum(p.stat().st_size for p in root.rglob("*.parquet")) / 1e6,
                     "first_ms": 1e3 * np.mean(wall[:k]), "last_ms": 1e3 * np.mean(wall[-k:]),
                     "first_cpu_ms": 1e3 * np.mean(cpu[:k]), "last_cpu_ms": 1e3 * np.mean(cpu[-k:]),
                     "max_ms": 1e3 * max(wall), "open_s": open_s, "load_s": load["load_s"],
                     "loaded": load.get("frames"), "error": None if out.returncode == 0 else out.stderr[-500:]})
    return rows


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def live_part(seconds: float) -> list[dict]:
    from ar_puppeteer.client import FollowerClient
    from conftest import FollowerFactory
    from test_recorder_support import RecorderFactory, control, wait_recorder

    from ar_puppeteer.security import pki

    pki.use_temporary_pki()   # the follower's mutual TLS, without the user's own files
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
                    h = st["last_episode"]
                    rows.append({"fps": fps, "idle_pct": 100 * idle_cpu / idle_wall,
                                 "rec_pct": 100 * rec_cpu / rec_wall,
                                 "per_frame_us": 1e6 * (rec_cpu - idle_cpu * rec_wall / idle_wall) / h["frames"],
                                 "achieved_hz": h["achieved_hz"], "largest_gap_ms": 1e3 * h["largest_gap_s"],
                                 "missed": h["frames_missed"], "late": h["frames_late"], "frames": h["frames"]})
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
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--frames", type=int, default=600, help="frames per episode (600 = 20 s at 30 fps)")
    ap.add_argument("--live-seconds", type=float, default=6.0)
    args = ap.parse_args()
    rows = dataset_part(args.episodes, args.frames)
    base = rows[0]
    k = min(10, args.episodes)
    print(f"dataset of {args.episodes} episodes x {args.frames} frames (recorder features, Panda); "
          f"write = mean of episodes 1-{k} and {args.episodes - k + 1}-{args.episodes}; ratios vs the first row")
    print(f"{'layout':<34}{'files':>6}{'MB':>7}{'write@10 ms':>12}{'write@N ms':>11}{'growth':>7}"
          f"{'CPU@10':>8}{'CPU@N':>7}{'max ms':>8}{'open s':>8}{'load s':>8}{'x base':>7}")
    for r in rows:
        print(f"{r['layout']:<34}{r['files']:>6}{r['mb']:>7.1f}{r['first_ms']:>12.1f}{r['last_ms']:>11.1f}"
              f"{r['last_ms'] / r['first_ms']:>7.2f}{r['first_cpu_ms']:>8.1f}{r['last_cpu_ms']:>7.1f}"
              f"{r['max_ms']:>8.1f}{r['open_s']:>8.2f}{r['load_s']:>8.2f}{r['load_s'] / base['load_s']:>7.2f}")
        if r["error"]:
            print(f"  reader failed: {r['error']}")
    if args.live_seconds > 0:
        live = live_part(args.live_seconds)
        print(f"\nrecorder under a 100 Hz command stream, {args.live_seconds:.0f} s per phase")
        print(f"{'fps':>4} {'idle CPU %':>11} {'rec CPU %':>10} {'x idle':>7} {'CPU/frame us':>13} "
              f"{'achieved Hz':>12} {'x target':>9} {'max gap ms':>11} {'missed':>7} {'late':>5} {'frames':>7}")
        for r in live:
            print(f"{r['fps']:>4} {r['idle_pct']:>11.1f} {r['rec_pct']:>10.1f} "
                  f"{r['rec_pct'] / max(r['idle_pct'], 1e-9):>7.2f} {r['per_frame_us']:>13.0f} "
                  f"{r['achieved_hz']:>12.2f} {r['achieved_hz'] / r['fps']:>9.3f} {r['largest_gap_ms']:>11.1f} "
                  f"{r['missed']:>7} {r['late']:>5} {r['frames']:>7}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
