"""Recording a robot in another building: how far an operator-site dataset is from what the robot had.

    python bench/remote_record.py [--rtts 20,80,150] [--jitter-ms 10] [--drag-s 20] [--fps 30]

Per round trip: a sim follower process (the robot site), the relay behind a shaped tls/ link
(tools/two_sites.py, RTT/2 +- jitter each way), a real Leader behind the relay dragging the
end-effector back and forth (6 cm, 0.25 Hz, hand events at 60 Hz, leader at 50 Hz), and three
recorders recording the same episode at once: at the robot site (the local recording), at the
operator site on the robot timeline (`--timeline auto` picks it), and at the operator site dated
by arrival (`--timeline arrival`: what an operator-site recording was before; the baseline).
Each dataset is checked against a robot-site log of every state (by stamp), every command (by
the follower's own receipts, and by its arrival at the log) frame by frame at the frame's
instant (recorder/robot_site_log.py): the share of frames holding exactly the robot's state and
command, and the largest joint differences.
Everything runs on this machine: compare rows of one run, with the load average beside them.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

sys.path.insert(0, str(Path(__file__).parent))
from remote import fmt, start_follower  # noqa: E402  (bench/remote.py: the follower process)

EVENT_HZ = 60.0
RATE_HZ = 50.0
RECORDERS = (("robot site", "auto", False), ("operator, robot timeline", "auto", True),
             ("operator, by arrival", "arrival", True))


def run_cell(robot, shape, drag_s: float, fps: int, tmp: Path) -> list[tuple[str, object, dict]]:
    from ar_puppeteer.inputs import events as ev
    from ar_puppeteer.leader.loop import Leader, LeaderConfig
    from ar_puppeteer.recorder.recorder import Recorder, RecorderConfig
    from ar_puppeteer.recorder.robot_site_log import RobotSiteLog
    from ar_puppeteer.tools.two_sites import TwoSites, free_port
    from ar_puppeteer.transport.link import LinkConfig, open_session
    from ar_puppeteer.wire.keys import Keys

    keys = Keys("puppeteer", robot.config.name)
    port = free_port()
    cell = tmp / f"rtt{shape.rtt_ms:g}"
    cell.mkdir()
    follower = start_follower(port, cell / "follower.log")
    direct = f"tls/127.0.0.1:{port}"
    sessions, recs = [], []
    try:
        with TwoSites(port, shape) as sites:
            def session(endpoint, role):
                s = open_session(LinkConfig(mode="client", connect=(endpoint,), role=role))
                sessions.append(s)
                return s

            truth = RobotSiteLog(session(direct, "viewer"), keys, robot.config.n_joints)
            for i, (_, timeline, far) in enumerate(RECORDERS):
                rec = Recorder(session(sites.endpoint if far else direct, "recorder"), keys,
                               robot.config, RecorderConfig(root=cell / f"ds{i}", fps=fps,
                                                            spill_dir=cell / "spill",
                                                            timeline=timeline))
                rec.start()
                recs.append(rec)
            leader = Leader(robot, LinkConfig(mode="client", connect=(sites.endpoint,)), keys,
                            LeaderConfig(rate_hz=RATE_HZ))
            op = session(sites.endpoint, "leader")
            pub = op.declare_publisher(keys.leader_input)
            leader.start()
            try:
                end = time.monotonic() + 30
                while time.monotonic() < end and (leader.status().locked or not leader.status().streaming
                                                  or not all(r.status()["follower_present"] for r in recs)):
                    time.sleep(0.05)
                time.sleep(2.0)                      # a few round trips measured
                start = pin.SE3(np.eye(3), np.array(leader.status().ee.position))

                def send(pose):
                    pub.put(ev.event_to_json(ev.InputEvent(source="bench", pose=pose, grasp=True)),
                            timestamp=op.new_timestamp())

                send(start)
                time.sleep(0.3)
                op.put(keys.recorder_control, '{"cmd": "start", "task": "bench drag"}')
                t0, k = time.monotonic(), 0
                while time.monotonic() - t0 < drag_s:
                    s = 0.5 - 0.5 * np.cos(2 * np.pi * 0.25 * (k / EVENT_HZ))
                    send(pin.SE3(np.eye(3), start.translation + np.array([0.0, 0.06 * s, 0.0])))
                    k += 1
                    time.sleep(max(0.0, t0 + k / EVENT_HZ - time.monotonic()))
                op.put(keys.recorder_control, '{"cmd": "stop"}')
                end = time.monotonic() + 30
                while time.monotonic() < end and not all(r.status()["total_episodes"] == 1 for r in recs):
                    time.sleep(0.1)
                clock = recs[1].status()["robot_clock"][0]
            finally:
                leader.stop()
                while recs:
                    recs.pop().close()
            return [(name, truth.compare(cell / f"ds{i}", by_follower=True),
                     truth.compare(cell / f"ds{i}"), clock)
                    for i, (name, _, _) in enumerate(RECORDERS)]
    finally:
        while recs:
            recs.pop().close()
        for s in sessions:
            s.close()
        follower.terminate()
        follower.wait(10)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rtts", default="20,80,150", help="round trips to emulate, ms")
    ap.add_argument("--jitter-ms", type=float, default=10.0, help="+- per direction")
    ap.add_argument("--drag-s", type=float, default=20.0, help="seconds of dragging per cell")
    ap.add_argument("--fps", type=int, default=30)
    args = ap.parse_args()

    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.security import pki
    from ar_puppeteer.tools.delay_proxy import LinkShape

    pki.use_temporary_pki("ar-puppeteer-bench-remote-record-")
    robot = RobotModel.load("panda")
    tmp = Path(tempfile.mkdtemp(prefix="bench-remote-record-"))
    print(f"bench/remote_record.py: drag {args.drag_s:g} s per round trip, {args.fps} fps, hand at "
          f"{EVENT_HZ:g} Hz, leader {RATE_HZ:g} Hz, tls/, jitter +-{args.jitter_ms:g} ms each way; "
          "frames against the robot site's log at each frame's instant")
    print(f"{'rtt':>4} {'recorder':>25} {'frames':>6} {'state =':>7} {'action =':>8} {'(log)':>6} "
          f"{'state err':>9} {'x arr':>6} {'action err':>10} {'x arr':>6} {'cmd step':>8} "
          f"{'rtt est':>7} {'lag est':>7}  load")
    for rtt in (float(r) for r in args.rtts.split(",")):
        rows = run_cell(robot, LinkShape(delay_ms=rtt / 2, jitter_ms=args.jitter_ms), args.drag_s,
                        args.fps, tmp)
        base = rows[-1][1]
        load = os.getloadavg()[0]
        for name, a, logged, clock in rows:
            print(f"{rtt:>4g} {name:>25} {a.frames:>6} {a.states_equal:>7.0%} {a.actions_equal:>8.0%} "
                  f"{logged.actions_equal:>6.0%} "
                  f"{fmt(a.state_err_rad * 1e3, 2, 9)} {fmt(a.state_err_rad / base.state_err_rad, 2, 6)} "
                  f"{fmt(a.action_err_rad * 1e3, 2, 10)} "
                  f"{fmt(a.action_err_rad / base.action_err_rad, 2, 6)} "
                  f"{fmt(a.command_step_rad * 1e3, 2, 8)} {fmt(clock['rtt_ms'], 1)} "
                  f"{fmt(clock['state_lag_ms'], 1)}  {load:.2f}", flush=True)
    print("state =: frames holding the state the robot measured nearest before the frame's instant; "
          "action =: the command the follower says it had received by then (its receipts); (log): "
          "the command that had reached the robot-site log by then; state/action err: largest "
          "|recorded - robot's| over the arm joints, mrad; 'x arr': ratio to the operator-site "
          "recording dated by arrival (the baseline, same run)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
