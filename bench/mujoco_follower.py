"""Benchmark of the MuJoCo follower against the sim follower, in the same run.

    python bench/mujoco_follower.py [--seconds 10] [--ticks 5000]

(Not `bench/mujoco.py`: a script of that name would shadow the `mujoco` package.)

1. Step cost, in this process: the follower's own `Controller` ticking a backend on simulated
   1 ms time as fast as it can (no pacing, no zenoh), per tick p50/p99 in microseconds:
   `sim` (Pinocchio ABA), `mujoco` with the empty scene, with `stack` (three cubes resting on
   the table: 12+ contacts), with `stack10` (the paper's ten cubes), with a cube held in
   the fingers, and with `rice` (32 grains resting; the spoon pushed into them: the heaviest
   contact case).
   The bare `mj_step` of the stack model is the floor. Ratios are against `sim`.
2. The 1 kHz loop, as a process: a real `ar-puppeteer follower` per backend (one after the
   other), a client streaming valid commands at 50 Hz for `--seconds`, and the follower's
   `follower/status` before/after: ticks, overruns (> 1.5 periods), dropped stall time, the
   measured rate and the process's CPU share (`stack`, `stack10` and `rice`: the issue's < 2 % overrun
   target on a quiet machine). Ratios are against `sim`; the run with the two
   simulated cameras (front + wrist, 320x240 at 30 Hz, rendered on their own thread) is also
   given against the same scene without cameras. The cameras render only for subscribers, so a
   viewer session subscribes to both and counts the frames it receives (target >= 28 Hz each
   with the stack scene, overruns < 2 %); camera info's `delivered_fps` is printed beside it.
   `pair, handover` (`--robot panda_pair`): one process hosting both Pandas of the pair in one
   world (one control thread ticks both arms' controllers and the shared physics); the left arm
   streams, the right holds; the status is the left arm's (its ticks are the shared loop's).
3. Simulated camera cost: both cameras rendered once plus their JPEGs, ms per pass, with the
   old render settings (visual meshes, MuJoCo's 4x MSAA and 640x480 offscreen buffer), visual
   meshes without MSAA, and the follower's settings now (collision geometry, no MSAA, a buffer
   of the camera's size), as ratios to the old ones in the same run.

On a shared VM the loop numbers depend on the load (stalls are the VM's, not the backend's:
compare the two columns of the same run).
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _stats(us: list[float]) -> tuple[float, float]:
    a = np.asarray(us)
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def step_costs(ticks: int, cache: Path) -> list[tuple[str, float, float]]:
    import mujoco
    import pinocchio as pin
    from ar_puppeteer.core.ik import IkSolver
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.follower.controller import Controller
    from ar_puppeteer.follower.mujoco.backend import MujocoBackend
    from ar_puppeteer.follower.sim import SimBackend

    robot = RobotModel.load("panda")
    rows = []

    def timed(backend, prepare=None, label=""):
        c = Controller(backend, robot.config.follower)
        t = 0.0
        c.start(backend.connect(), t)
        q, g = robot.q_rest.copy(), robot.config.rest_gripper_m
        if prepare is not None:
            q, g, t = prepare(c, t)
        out = []
        for _ in range(ticks):
            t += 0.001
            c.set_target(q, g, t)
            t0 = time.perf_counter()
            c.step(t)
            out.append((time.perf_counter() - t0) * 1e6)
        rows.append((label, *_stats(out)))

    timed(SimBackend(robot), label="sim (Pinocchio ABA)")
    timed(MujocoBackend(robot, scene="empty", cache_dir=cache), label="mujoco, empty table")
    stack = MujocoBackend(robot, scene="stack", seed=5, cache_dir=cache)
    timed(stack, label="mujoco, stack: 3 cubes resting")
    timed(MujocoBackend(robot, scene="stack10", seed=5, cache_dir=cache),
          label="mujoco, stack10: 10 cubes resting")

    def grasp(c, t):
        """Drive the hand onto the first cube and close the fingers on it (simulated time)."""
        ik = IkSolver(robot)
        x, y, _, qx, qy, qz, qw = stack.object_poses()[0]
        down = robot.fk(robot.q_rest).rotation
        turn = (2 * math.atan2(qz, qw) + math.pi / 4) % (math.pi / 2) - math.pi / 4
        rot = pin.utils.rpyToMatrix(0, 0, turn) @ down
        q = robot.q_rest.copy()
        for z, g, seconds in ((0.10, 0.04, 3.0), (0.02, 0.04, 2.0), (0.02, 0.0, 1.0), (0.12, 0.0, 1.5)):
            start = robot.fk(q).translation
            n = round(seconds / 0.02)
            for k in range(1, n + 1):
                q = ik.solve(pin.SE3(rot, start + (np.array([x, y, z]) - start) * k / n), q).q
                for _ in range(20):
                    t += 0.001
                    c.set_target(q, g, t)
                    c.step(t)
        return q, 0.0, t

    timed(stack, grasp, label="mujoco, stack: a cube in the fingers")
    rice = MujocoBackend(robot, scene="rice", seed=5, cache_dir=cache)
    timed(rice, label="mujoco, rice: 32 grains resting")

    def into_rice(c, t):
        """Lower the spoon into the source bowl's grains and hold it there (simulated time)."""
        ik = IkSolver(robot)
        sx, sy = rice.granules.source.position_m[:2]
        q = robot.q_rest.copy()
        rot = robot.fk(q).rotation
        for goal, seconds in (((sx + 0.035, sy, 0.2), 3.0), ((sx + 0.035, sy, 0.112), 2.0),
                              ((sx, sy, 0.112), 1.0)):
            start = robot.fk(q).translation
            n = round(seconds / 0.02)
            for k in range(1, n + 1):
                q = ik.solve(pin.SE3(rot, start + (np.array(goal) - start) * k / n), q).q
                for _ in range(20):
                    t += 0.001
                    c.set_target(q, robot.config.rest_gripper_m, t)
                    c.step(t)
        return q, robot.config.rest_gripper_m, t

    timed(rice, into_rice, label="mujoco, rice: spoon in the grains")
    m, d = stack.model, stack.data
    out = []
    for _ in range(ticks):
        t0 = time.perf_counter()
        mujoco.mj_step(m, d)
        out.append((time.perf_counter() - t0) * 1e6)
    rows.append(("  floor: bare mj_step (cube held)", *_stats(out)))
    return rows


RENDER_FRAMES = 60
RENDER_CASES = (   # (label, geometry, MSAA samples, offscreen buffer = camera size)
    ("before: visual meshes, 4x MSAA, 640x480 buffer", "visual", 4, False),
    ("visual meshes, no MSAA, buffer at size", "visual", 0, True),
    ("now: collision geometry, no MSAA, buffer at size", "collision", 0, True),
)


def render_costs(cache: Path) -> list[tuple[str, float, float, float]]:
    """Per render setting: ms p50/p99 to render both cameras once, and JPEG-encode ms p50 for
    both (the render thread's work per pass)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    from ar_puppeteer.core.config import load_robot
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.follower.mujoco.backend import MujocoBackend
    from ar_puppeteer.follower.mujoco.cameras import scene_option
    from ar_puppeteer.transport.jpeg import JpegEncoder

    enc = JpegEncoder(320, 240)
    out = []
    for label, geometry, samples, at_size in RENDER_CASES:
        b = MujocoBackend(RobotModel(load_robot("panda")), scene="stack", cache_dir=cache)
        b.connect()
        m = b.model
        m.vis.quality.offsamples = samples
        if at_size:
            m.vis.global_.offwidth, m.vis.global_.offheight = 320, 240
        renderer = mujoco.Renderer(m, 240, 320)
        opt = scene_option(geometry)
        r_ms, j_ms = [], []
        for k in range(RENDER_FRAMES + 1):
            t0 = time.perf_counter()
            imgs = []
            for cam in ("front", "wrist"):
                renderer.update_scene(b.data, camera=cam, scene_option=opt)
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False     # as the follower renders
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
                imgs.append(renderer.render())
            t1 = time.perf_counter()
            for img in imgs:
                enc.encode(img)
            if k:                                  # the first pass compiles shaders
                r_ms.append((t1 - t0) * 1e3)
                j_ms.append((time.perf_counter() - t1) * 1e3)
        renderer.close()
        out.append((label, *_stats(r_ms), float(np.median(j_ms))))
    return out


class CameraWatch:
    """A viewer session subscribed to the follower's simulated cameras (they render only for
    subscribers): frames received per camera, and what camera info says was delivered."""

    def __init__(self, endpoint: str, names):
        self.endpoint, self.names = endpoint, tuple(names)
        self.session, self.subs, self.base = None, {}, {}

    def __enter__(self):
        if self.names:
            from ar_puppeteer.transport.camera import CameraSubscriber
            from ar_puppeteer.transport.link import LinkConfig, open_session
            from ar_puppeteer.wire.keys import Keys

            self.session = open_session(LinkConfig(mode="client", connect=(self.endpoint,), role="viewer"))
            self.subs = {n: CameraSubscriber(self.session, Keys(), n, keep=2) for n in self.names}
        return self

    def mark(self) -> None:
        self.base = {n: s.counters.received for n, s in self.subs.items()}

    def rates(self, seconds: float) -> dict[str, float]:
        return {n: (s.counters.received - self.base.get(n, 0)) / seconds for n, s in self.subs.items()}

    def info_fps(self) -> dict[str, float | None]:
        out = {}
        for n, s in self.subs.items():
            info = s.query_info()
            out[n] = None if info is None else info.delivered_fps
        return out

    def __exit__(self, *exc):
        for s in self.subs.values():
            s.close()
        if self.session is not None:
            self.session.close()


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def loop_run(args: list[str], seconds: float, log_dir: Path, env: dict, cameras=()) -> dict:
    from ar_puppeteer.apps.demo import free_port
    from ar_puppeteer.client import FollowerClient
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.wire.keys import Keys

    robot = RobotModel.load("panda")
    pair = "panda_pair" in args     # one process, both Pandas in one world: the left arm streams
    ports = [free_port() for _ in range(2 if pair else 1)]
    endpoints = [f"tls/127.0.0.1:{port}" for port in ports]
    endpoint = endpoints[0]
    keys = Keys("puppeteer/panda_pair/left", "panda") if pair else Keys()
    ready = "pair follower ready" if pair else "follower ready"
    log = log_dir / f"follower-{ports[0]}.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "ar_puppeteer.cli", "follower",
                                 "--listen", *endpoints, *args], stdout=out,
                                stderr=subprocess.STDOUT, env=env)
    try:
        deadline = time.monotonic() + 120
        while ready not in log.read_text(errors="replace"):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"follower did not start:\n{log.read_text(errors='replace')}")
            time.sleep(0.1)
        with FollowerClient(endpoint, keys) as fc, CameraWatch(endpoint, cameras) as watch:
            fc.wait_for_state(10.0)
            time.sleep(3.0 if cameras else 1.0)   # past start-up (the renderer compiles its shaders)
            a, cpu0, t0 = fc.status(), _cpu_s(proc.pid), time.monotonic()
            watch.mark()
            amp = np.array([0.05, 0.05, 0.0, 0.05, 0.0, 0.05, 0.0])
            fc.stream(lambda t: (robot.q_rest + amp * math.sin(2 * math.pi * 0.2 * t), 0.02),
                      rate_hz=50.0, duration_s=seconds)
            b, cpu1, t1 = fc.status(), _cpu_s(proc.pid), time.monotonic()
            camera_hz = watch.rates(t1 - t0)
            info_fps = watch.info_fps()
        ticks = b["ticks"] - a["ticks"]
        return {"ticks": ticks, "overrun_pct": 100.0 * (b["overruns"] - a["overruns"]) / max(ticks, 1),
                "rate_hz": ticks / (t1 - t0), "dropped_s": b["dropped_s"] - a["dropped_s"],
                "cpu_pct": 100.0 * (cpu1 - cpu0) / (t1 - t0),
                "accepted": b["commands_accepted"] - a["commands_accepted"],
                "camera_hz": camera_hz, "info_fps": info_fps}
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _ratio(a: float, b: float, width: int) -> str:
    """a / b, or '-' when b is below the 0.01 % the tables print (a ratio to zero says nothing)."""
    return f"{a / b:{width}.2f}" if b >= 0.005 else f"{'-':>{width}s}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="1 kHz loop run per backend")
    ap.add_argument("--ticks", type=int, default=5000, help="ticks per step-cost case")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")    # before mujoco is imported: offscreen cameras
    from ar_puppeteer.security import pki

    pki.use_temporary_pki()   # the follower's mutual TLS, without the user's own files
    with tempfile.TemporaryDirectory(prefix="bench-mujoco-") as tmp:
        tmp = Path(tmp)
        env = {**os.environ, "XDG_CACHE_HOME": str(tmp), "PYTHONUNBUFFERED": "1"}
        cache = tmp / "ar-puppeteer"
        rows = step_costs(args.ticks, cache)
        base = rows[0][1]
        print(f"\n1) follower control step, {args.ticks} ticks of 1 ms simulated time, this process")
        print(f"{'case':42s} {'p50 us':>8s} {'p99 us':>8s} {'p50 / sim':>10s}")
        for label, p50, p99 in rows:
            print(f"{label:42s} {p50:8.1f} {p99:8.1f} {p50 / base:10.2f}")

        print(f"\n3) simulated cameras, both rendered once (front + wrist), 320x240, stack scene, "
              f"{RENDER_FRAMES} passes each, EGL llvmpipe, this process")
        print(f"{'render setting':50s} {'ms p50':>7s} {'p99':>7s} {'JPEG ms':>8s} {'max Hz':>7s} {'/ before':>9s}")
        costs = render_costs(cache)
        before = costs[0][1] + costs[0][3]
        for label, rp50, rp99, jp50 in costs:
            print(f"{label:50s} {rp50:7.1f} {rp99:7.1f} {jp50:8.2f} {1e3 / (rp50 + jp50):7.1f} "
                  f"{(rp50 + jp50) / before:9.2f}")

        cases = [("sim", ["--backend", "sim"]),
                 ("mujoco --scene stack", ["--backend", "mujoco", "--scene", "stack"]),
                 ("mujoco --scene stack10", ["--backend", "mujoco", "--scene", "stack10"]),
                 ("mujoco stack + 2 cameras", ["--backend", "mujoco", "--scene", "stack",
                                               "--cameras", "front", "wrist"]),
                 ("mujoco --scene rice", ["--backend", "mujoco", "--scene", "rice"]),
                 ("mujoco pair, handover", ["--robot", "panda_pair", "--backend", "mujoco",
                                            "--scene", "handover"])]
        results = [(name, loop_run(a, args.seconds, tmp, env, cameras=("front", "wrist") if "--cameras" in a else ()))
                   for name, a in cases]
        s = results[0][1]
        print(f"\n2) 1 kHz follower process, {args.seconds:.0f} s streaming 50 Hz commands")
        print(f"{'backend':24s} {'rate Hz':>8s} {'overruns %':>11s} {'dropped s':>10s} "
              f"{'CPU %':>7s} {'commands':>9s} {'overruns / sim':>15s} {'CPU / sim':>10s}")
        for name, r in results:
            print(f"{name:24s} {r['rate_hz']:8.1f} {r['overrun_pct']:11.2f} {r['dropped_s']:10.3f} "
                  f"{r['cpu_pct']:7.1f} {r['accepted']:9d} "
                  f"{_ratio(r['overrun_pct'], s['overrun_pct'], 15)} "
                  f"{_ratio(r['cpu_pct'], s['cpu_pct'], 10)}")
        print("(- : the baseline had none at the table's resolution, 0.01 %: no ratio)")
        none, cams = results[1][1], results[3][1]
        for cam in ("front", "wrist"):
            print(f"camera {cam}: {cams['camera_hz'][cam]:.1f} Hz received by a subscriber "
                  f"(target 30, >= 28 wanted); camera info delivered_fps {cams['info_fps'][cam]}")
        print(f"overruns with 2 cameras rendering 30 Hz / without, same scene: "
              f"{cams['overrun_pct']:.2f} % / {none['overrun_pct']:.2f} % = "
              f"{_ratio(cams['overrun_pct'], none['overrun_pct'], 0)}x")
        load = os.getloadavg()
        print(f"\nload average during the run: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} "
              f"on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
