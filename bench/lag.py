"""Hand-to-follower lag, end to end with real processes, split by stage, per smoothing and gains.

    python bench/lag.py [--configs lowpass:paper:noff,oneeuro_ruckig:derived:ff,...] [--drag-s 2.5]

For every configuration (follower `--smoothing S --gain-set G`, leader virtual arm with `ff` or
without `noff` the IK target's velocity as feed-forward; the first one, the paper's low pass and
gains without feed-forward, is the baseline) this starts a sim follower process and a leader
process (the real `Leader`, headless, client of the follower's router), and plays the operator
from this process: JSON input events on `leader/input` at 60 Hz, each stamped with its send time
(the leader dates it by that), as a headset would send them. The hand
grasps the sphere at the end-effector's own pose (grasp offset = identity) and then:

- steps: the hand moves as joint 1 alone would move it by 0.08 rad (a turn about the base's
  vertical axis), then as joint 7 alone would (a turn about the tool axis), each after 0.2 s of
  silence (the leader's speed check then reads 0.8 rad/s, under its 1 rad/s): t63 / t90 of each
  stage from the event;
- drags at 0.2 rad/s, one per joint, in order: the hand's pose is the forward kinematics of that
  joint alone turning (away from its nearer limit), so every joint is measured while it moves.
  Lag of each stage behind the hand for that joint, p50 and p90 over the steady part (every
  sample's time minus the time the hand was at that angle). The hand's angle is the project's
  IK of the sent poses, as the leader solves them: a redundant arm may share a drag with other
  joints (the Panda's IK moves joint 1 and 3 about half as fast as the hand's path), which
  changes the joint's speed, not how far behind it runs;
- stationary jitter: the hand still, with 0.5 mm rms position and 1 mrad rms rotation noise:
  rms motion of each stage / rms of the hand's own joint-space noise.

Stages, all on this machine's wall clock (source stamps): hand (the event's send time; its joint
angles by the project's IK from the same start, the virtual arm's target), virtual arm
(`leader/status` q, ~30 Hz), command sent (`command` stamps), follower target (smoothed and
limited, `follower/target`, published with `--publish-target`), measured joints (`state`).
Peak target jerk and torque rate come from the follower's own 1 kHz peaks (`follower/status`
limits), over the whole run, against the Franka limits.

Goal (#24): drag lag hand -> follower measured joints p50 <= 60 ms and p90 <= 80 ms at 0.2 rad/s
on every joint with the default, jitter no worse than the paper's filter, peak jerk and torque rate within the
Franka limits. The load average is printed with every table (numbers from a busy machine are
not comparable).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

EVENT_HZ = 60.0
STEP_RAD = 0.08
DRAG_RAD_S = 0.2
STAGES = ("virtual arm", "command", "follower target", "measured")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------ leader child process
def leader_child(endpoint: str, feedforward: bool) -> int:
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.leader.loop import Leader, LeaderConfig
    from ar_puppeteer.transport.link import LinkConfig
    from ar_puppeteer.wire.keys import Keys

    robot = RobotModel.load("panda")
    link = LinkConfig(mode="client", connect=(endpoint,))
    with Leader(robot, link, Keys(robot=robot.config.name),
                LeaderConfig(rate_hz=50.0, auto_realign_after_s=0.3, feedforward=feedforward)):
        print("leader up", flush=True)
        sys.stdin.read()   # until the parent closes our stdin
    return 0


# ------------------------------------------------------------------ processes
def start(cmd: list[str], log: Path, ready: str, stdin=None) -> subprocess.Popen:
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=stdin,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if ready in log.read_text(errors="replace"):
            return proc
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError(f"{cmd[:4]} did not start:\n{log.read_text(errors='replace')}")


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


# ------------------------------------------------------------------ observation
class Observer:
    """Every stage's samples as (source time s, q[7]) on the wall clock."""

    def __init__(self, session, keys, n: int = 7):
        from ar_puppeteer.wire import joint_state
        from ar_puppeteer.wire.attachment import Attachment

        self.lock = threading.Lock()
        self.samples = {s: [] for s in STAGES}
        self.status = None
        self.watch_locks = False
        self.locks: dict[str, int] = {}   # lock reason / fault -> status samples showing it

        def js(stage):
            def cb(sample):
                try:
                    msg = joint_state.decode(sample.payload.to_bytes())
                    stamp = Attachment.decode(sample.attachment.to_bytes()).stamp_ns
                except Exception:
                    return
                with self.lock:
                    self.samples[stage].append((stamp * 1e-9, msg.position[:n].copy()))
            return cb

        def on_status(sample):
            st = json.loads(sample.payload.to_bytes())
            self.status = st
            if self.watch_locks:
                why = [*(st.get("lock_reasons") or [])] if st.get("locked") else []
                if st.get("sphere") == "FAULT":
                    why.append(f"sphere FAULT: {st.get('fault_reason')}")
                for reason in why:
                    self.locks[reason] = self.locks.get(reason, 0) + 1
            if st.get("q") is not None:
                with self.lock:
                    self.samples["virtual arm"].append((st["t_ns"] * 1e-9, np.array(st["q"])))

        self.subs = [session.declare_subscriber(keys.command, js("command")),
                     session.declare_subscriber(keys.follower_target, js("follower target")),
                     session.declare_subscriber(keys.state, js("measured")),
                     session.declare_subscriber(keys.leader_status, on_status)]

    def take(self, stage: str, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        with self.lock:
            rows = [r for r in self.samples[stage] if t0 <= r[0] <= t1]
        if not rows:
            return np.zeros(0), np.zeros((0, 7))
        return np.array([r[0] for r in rows]), np.array([r[1] for r in rows])

    def close(self):
        for s in self.subs:
            s.undeclare()


class Operator:
    """Sends input events and remembers (send time, pose in the base frame) for each."""

    def __init__(self, session, keys, base: pin.SE3):
        self.session = session
        self.pub = session.declare_publisher(keys.leader_input)
        self.base = base
        self.sent: list[tuple[float, pin.SE3]] = []

    def send(self, pose_base: pin.SE3, grasp: bool = True) -> None:
        world = self.base * pose_base
        q = pin.Quaternion(world.rotation)
        q.normalize()
        ev = {"v": 1, "source": "lag", "grasp": grasp,
              "pose": {"position": [float(x) for x in world.translation],
                       "wxyz": [float(q.w), float(q.x), float(q.y), float(q.z)]}}
        t = time.time_ns() * 1e-9
        self.pub.put(json.dumps(ev), timestamp=self.session.new_timestamp())
        self.sent.append((t, pose_base))

    def play(self, pose_of_t, seconds: float) -> None:
        period, start = 1.0 / EVENT_HZ, time.monotonic()
        k = 0
        while True:
            t = k * period
            if t > seconds:
                return
            time.sleep(max(0.0, start + t - time.monotonic()))
            self.send(pose_of_t(t))
            k += 1

    def close(self):
        self.pub.undeclare()


def away_from_limit(model, q: np.ndarray, joint: int) -> float:
    """+1 or -1: the direction in which `joint` has more room before its limit."""
    return 1.0 if model.q_max[joint] - q[joint] >= q[joint] - model.q_min[joint] else -1.0


def along(model, q: np.ndarray, joint: int, angle: float) -> pin.SE3:
    """The EE pose (base frame) with `joint` alone turned by `angle` from `q`."""
    return model.fk(q + angle * np.eye(len(q))[joint])


# ------------------------------------------------------------------ metrics
def step_times(t, y, t_step, y0, amplitude) -> tuple[float, float]:
    """ms from the step event to 63 % / 90 % of `amplitude` (nan if never in the window)."""
    out = []
    for frac in (0.632, 0.9):
        hit = np.nonzero((y - y0) / amplitude >= frac)[0]
        out.append((t[hit[0]] - t_step) * 1e3 if len(hit) else math.nan)
    return out[0], out[1]


def drag_lag_ms(t, y, t_ref, y_ref, q: float = 50.0) -> float:
    """Percentile `q` of (sample time - time the hand was at the sample's angle), monotone
    reference."""
    if len(t) == 0:
        return math.nan
    order = np.argsort(y_ref)
    when = np.interp(y, y_ref[order], t_ref[order], left=math.nan, right=math.nan)
    lag = (t - when) * 1e3
    return float(np.nanpercentile(lag, q)) if np.isfinite(lag).any() else math.nan


def detrended_rms(t, y) -> float:
    """rms over all joints of y minus its straight-line fit per joint (a joint still settling
    slowly, like the paper's joint 7, is not jitter)."""
    if len(t) < 3:
        return math.nan
    a = np.vstack([t - t[0], np.ones_like(t)]).T
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return float(np.sqrt(((y - a @ coef) ** 2).mean(axis=0).sum()))


def hand_joints(model, poses: list[pin.SE3], q0: np.ndarray) -> np.ndarray:
    """The hand's joint angles: the project's IK, warm-started along the path from q0."""
    from ar_puppeteer.core.ik import IkSolver

    ik = IkSolver(model)
    q, out = q0.copy(), []
    for p in poses:
        r = ik.solve(p, q)
        q = r.q.copy()
        out.append(q)
    return np.array(out)


# ------------------------------------------------------------------ one configuration
def run_config(model, smoothing: str, gains: str, ff: bool, drag_s: float, tmp: Path) -> dict:
    import zenoh  # noqa: F401  (the session below)
    from ar_puppeteer.transport.link import LinkConfig, open_session
    from ar_puppeteer.wire.keys import Keys

    keys = Keys(robot=model.config.name)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    follower = start([sys.executable, "-m", "ar_puppeteer.cli", "follower", "--listen", endpoint,
                      "--smoothing", smoothing, "--gain-set", gains, "--publish-target",
                      "--state-rate-hz", "200"], tmp / f"follower-{port}.log", "follower ready")
    leader = None
    try:
        leader = start([sys.executable, __file__, "--leader-child", endpoint,
                        "--leader-ff", "ff" if ff else "noff"],
                       tmp / f"leader-{port}.log", "leader up", stdin=subprocess.PIPE)
        with open_session(LinkConfig(mode="client", connect=(endpoint,))) as session:
            obs = Observer(session, keys)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                st = obs.status
                if st and st.get("connection") == "connected" and not st.get("locked") \
                        and st.get("follower_q") is not None:
                    break
                time.sleep(0.05)
            else:
                raise RuntimeError(f"leader never became ready: {obs.status}")
            base = pin.XYZQUATToSE3(np.array([*st["base"]["position"], *st["base"]["wxyz"][1:],
                                              st["base"]["wxyz"][0]]))
            ee_w = pin.XYZQUATToSE3(np.array([*st["ee"]["position"], *st["ee"]["wxyz"][1:],
                                              st["ee"]["wxyz"][0]]))
            ee = base.inverse() * ee_w
            q0 = np.array(st["q"])
            n = len(q0)
            op = Operator(session, keys, base)
            op.play(lambda t: ee, 0.3)                        # grasp and hold
            obs.watch_locks = True
            phases = {}
            rng = np.random.default_rng(7)
            t0 = time.time_ns() * 1e-9                         # jitter first: all joints at rest
            op.play(lambda t, p=ee: p * pin.SE3(pin.exp3(rng.normal(0, 1e-3, 3)),
                                                 rng.normal(0, 5e-4, 3)), 3.0)
            phases["jitter"] = (t0, time.time_ns() * 1e-9)
            op.play(lambda t: ee, 0.5)
            # The hand's path in joint space, from the follower's joints (poses by FK; the
            # grasp offset is the identity, so the hand's pose is the EE's).
            q_path = q0.copy()
            pose = ee
            for joint, seconds in ((0, 1.5), (n - 1, 2.5)):
                time.sleep(0.2)
                t0 = time.time_ns() * 1e-9
                angle = away_from_limit(model, q_path, joint) * STEP_RAD
                pose = along(model, q_path, joint, angle)
                q_path = q_path + angle * np.eye(n)[joint]
                op.play(lambda t, p=pose: p, seconds)
                phases[f"step j{joint + 1}"] = (t0, time.time_ns() * 1e-9)
            for joint in range(n):
                t0 = time.time_ns() * 1e-9
                speed = away_from_limit(model, q_path, joint) * DRAG_RAD_S
                op.play(lambda t, q=q_path, j=joint, v=speed: along(model, q, j, v * t), drag_s)
                pose = along(model, q_path, joint, speed * drag_s)
                q_path = q_path + speed * drag_s * np.eye(n)[joint]
                phases[f"drag j{joint + 1}"] = (t0, time.time_ns() * 1e-9)
                op.play(lambda t, p=pose: p, 0.5)
            obs.watch_locks = False
            op.send(pose, grasp=False)
            time.sleep(0.3)
            f_status = json.loads(bytes(session.get(keys.follower_status).__iter__().__next__()
                                        .ok.payload.to_bytes()))
            leader_status = obs.status
            obs.close()
            op.close()
    finally:
        if leader is not None:
            if leader.stdin:
                leader.stdin.close()
            stop(leader)
        stop(follower)

    sent_t = np.array([t for t, _ in op.sent])
    q_hand = hand_joints(model, [p for _, p in op.sent], q0)
    res = {"config": f"{smoothing} + {gains} + {'ff' if ff else 'no ff'}", "status": f_status,
           "leader": leader_status, "n": n,
           "locks": dict(obs.locks)}
    for name, (t0, t1) in phases.items():
        joint = int(name.rsplit(" j", 1)[1]) - 1 if name.startswith(("step", "drag")) else 0
        sel = (sent_t >= t0 - 1e-3) & (sent_t <= t1 + 1e-3)
        tr, yr = sent_t[sel], q_hand[sel, joint]
        for stage in ("hand", *STAGES):
            if stage == "hand":
                t, y = tr, q_hand[sel]
            else:
                t, y = obs.take(stage, t0 - 0.5, t1)
            if len(t) == 0:
                res[(name, stage)] = (math.nan, math.nan) if name.startswith("step") else math.nan
                continue
            if name.startswith("step"):
                before = y[t < t0]
                y0 = before[-1, joint] if len(before) else y[0, joint]
                res[(name, stage)] = ((0.0, 0.0) if stage == "hand" else
                                      step_times(t[t >= t0], y[t >= t0, joint], t0, y0, yr[-1] - y0))
            elif name.startswith("drag"):
                w = (t >= t0 + 0.7) & (t <= t1)
                res[(name, stage)] = drag_lag_ms(t[w], y[w, joint], tr, yr) if stage != "hand" else 0.0
                res[(name, stage, "p90")] = (drag_lag_ms(t[w], y[w, joint], tr, yr, 90.0)
                                             if stage != "hand" else 0.0)
            else:
                w = t >= t0 + 0.5
                hw = sent_t[sel] >= t0 + 0.5
                hand_rms = detrended_rms(sent_t[sel][hw], q_hand[sel][hw])
                res[(name, stage)] = detrended_rms(t[w], y[w]) / hand_rms
    return res


def drags(r: dict, stage: str = "measured", q: str | None = None) -> np.ndarray:
    """The drag lag of `stage` per joint (p50, or the percentile named by `q`), ms."""
    return np.array([r[(f"drag j{j + 1}", stage, *((q,) if q else ()))] for j in range(r["n"])])


def worst(lags: np.ndarray) -> tuple[float, int]:
    """The largest lag and its joint (1-based); nan when no joint was measured."""
    if not np.isfinite(lags).any():
        return math.nan, 0
    j = int(np.nanargmax(lags))
    return float(lags[j]), j + 1


def span(x: np.ndarray, w: int = 9) -> str:
    """`lo..hi` over the joints (one number when they agree to the digit)."""
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return f"{'-':>{w}}"
    lo, hi = f"{x.min():.0f}", f"{x.max():.0f}"
    return f"{lo if lo == hi else lo + '..' + hi:>{w}}"


def fmt(x, w=6, d=0) -> str:
    return f"{'-':>{w}}" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:>{w}.{d}f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--configs", default="lowpass:paper:noff,oneeuro_ruckig:derived:noff,"
                                         "oneeuro_ruckig:derived:ff",
                    help="smoothing:gain_set:ff|noff triples (leader feed-forward on or off); "
                         "the first is the baseline (the paper's), each is split by stage")
    ap.add_argument("--drag-s", type=float, default=2.5)
    ap.add_argument("--leader-child", help=argparse.SUPPRESS)
    ap.add_argument("--leader-ff", default="ff", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.leader_child:
        return leader_child(args.leader_child, args.leader_ff == "ff")
    from ar_puppeteer.security import pki

    pki.use_temporary_pki()   # the follower's mutual TLS, without the user's own files
    from ar_puppeteer.core.robot_model import RobotModel

    model = RobotModel.load("panda")
    lim = model.config.limits
    tmp = Path(tempfile.mkdtemp(prefix="bench-lag-"))
    results = []
    load_start = os.getloadavg()[0]
    for triple in args.configs.split(","):
        smoothing, gains, *ff = triple.split(":")
        ff_on = (ff or ["ff"])[0] == "ff"
        print(f"running {smoothing} + {gains} + {'ff' if ff_on else 'no ff'} ...", flush=True)
        results.append(run_config(model, smoothing, gains, ff_on, args.drag_s, tmp))
    base = results[0]
    n = base["n"]
    print(f"\nlag bench: hand -> follower measured joints, real processes, {os.cpu_count()} CPUs, "
          f"events {EVENT_HZ:.0f} Hz, drag {DRAG_RAD_S} rad/s on each joint in turn, step "
          f"{STEP_RAD} rad; baseline = {base['config']}; load average {load_start:.1f} at the "
          f"start, {os.getloadavg()[0]:.1f} now")
    print(f"{'config':<32} {'j1 t63':>6} {'t90':>5} {f'j{n} t63':>6} {'t90':>5} {'drag p50':>8} "
          f"{'p90':>5} {'ratio':>5} {'jitter':>6} {'ratio':>5} "
          f"{'jerk/lim':>8} {'dtau max':>8} {'clamped':>7}")
    for r in results:
        st = r["status"]["limits"]
        jerk = max(j / lm for j, lm in zip(st["peak_target_jerk_rad_s3"], lim.jerk_max_rad_s3))
        s1, sn = r[("step j1", "measured")], r[(f"step j{n}", "measured")]
        (d, dj), p = worst(drags(r)), worst(drags(r, q="p90"))[0]
        jit = r[("jitter", "measured")]
        print(f"{r['config']:<32} {fmt(s1[0])} {fmt(s1[1], 5)} {fmt(sn[0])} {fmt(sn[1], 5)} "
              f"{fmt(d, 5)} j{dj} {fmt(p, 5)} {fmt(d / worst(drags(base))[0], 5, 2)} "
              f"{fmt(jit, 6, 3)} {fmt(jit / base[('jitter', 'measured')], 5, 2)} "
              f"{fmt(jerk, 8, 2)} {fmt(max(st['peak_torque_rate_nm_s']), 8)} "
              f"{st['torque_clamped_steps']:>7}")
    print("(ms; drag p50 = the worst joint's median lag behind the hand (that joint named), "
          "p90 = the highest 90th percentile of any joint, ratio = p50 against the baseline's "
          "worst joint; jitter = rms passed of "
          "the hand's noise; jerk/lim = peak target jerk / Franka jerk limit, worst joint; "
          "dtau max = peak torque rate N m/s "
          f"(limit {max(lim.torque_rate_max_nm_s):.0f}); clamped = 1 kHz steps the torque limiter "
          "clamped)")
    print(f"\ndrag lag per joint, hand -> measured joints, p50 / p90 ms "
          f"(load average {os.getloadavg()[0]:.1f})")
    print(f"{'config':<32} " + " ".join(f"{f'j{j + 1}':>9}" for j in range(n)))
    for r in results:
        p50, p90 = drags(r), drags(r, q="p90")
        print(f"{r['config']:<32} " + " ".join(f"{fmt(a, 4)}/{fmt(b, 4)}"
                                               for a, b in zip(p50, p90)))
    today = results[1] if len(results) > 2 else base
    order = ("hand", *STAGES)

    def share(r, stage) -> np.ndarray:
        """This stage's own part of the drag lag per joint: its lag minus the previous stage's."""
        prev = order[order.index(stage) - 1] if stage != "hand" else None
        return drags(r, stage) - (drags(r, prev) if prev else 0.0)

    for r in results:
        print(f"\nsplit by stage: {r['config']} (load average {os.getloadavg()[0]:.1f}); drag "
              f"p50 per joint behind the hand; own = this stage's share of it, lowest..highest "
              f"over the joints; vs paper / vs today = that share minus the same stage's in "
              f"{base['config']} / {today['config']}, per joint, lowest..highest")
        print(f"{'stage':<16} {'j1 t63':>6} {'t90':>5} {f'j{n} t63':>6} {'t90':>5} "
              + " ".join(f"{f'j{j + 1}':>5}" for j in range(n))
              + f" {'own':>9} {'vs paper':>9} {'vs today':>9} {'jitter':>6}")
        for stage in order:
            s1, sn = r[("step j1", stage)], r[(f"step j{n}", stage)]
            own = share(r, stage)
            print(f"{stage:<16} {fmt(s1[0])} {fmt(s1[1], 5)} {fmt(sn[0])} {fmt(sn[1], 5)} "
                  + " ".join(fmt(x, 5) for x in drags(r, stage))
                  + f" {span(own)} {span(own - share(base, stage))} "
                  f"{span(own - share(today, stage))} {fmt(r[('jitter', stage)], 6, 3)}")
    print()
    for r in results:
        st = r["leader"] or {}
        print(f"leader input, {r['config']}: {st.get('input_events')}, refused by reason "
              f"{st.get('rejected')}, applied lag {st.get('input_lag_ms')} ms, its own stage "
              f"estimate {st.get('stage_lag_ms')} ms, stalls {st.get('leader_stalls')}")
        if (st.get("rejected") or {}).get("stale"):
            print(f"WARNING {r['config']}: poses refused stale (older than 0.5 s when applied): "
                  "the leader or the machine was starved; the numbers are not the pipeline's")
    for r in results:
        if r["locks"]:
            print(f"WARNING {r['config']}: the leader locked or faulted during the run (its numbers "
                  f"after that are missing or wrong): {r['locks']} (status samples)")
    print(f"logs in {tmp}; load average {os.getloadavg()[0]:.1f} at the end")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
