"""The scene channel (recorder/scene_channel.py) on the robot timeline, over a real zenoh router
with a real Recorder: states that reach the recorder 200 ms after the robot measured them (so
frames are built ~230 ms behind the robot), object poses and leader statuses that arrive at
once. A frame is the robot's instant T: its object poses must be those stamped at or before T,
not the newest arrival (~230 ms younger), and the trial's flags those of the leader status the
arm feed holds for T."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.recorder.layout import read_episode, read_episodes
from ar_puppeteer.recorder.recorder import Recorder, RecorderConfig
from ar_puppeteer.recorder.scene_channel import DONE, ENV, SUCCESS, SceneChannel
from ar_puppeteer.transport.link import JointStatePublisher, LinkConfig, open_session
from ar_puppeteer.wire import joint_state, tf_message
from ar_puppeteer.wire.attachment import Attachment
from ar_puppeteer.wire.keys import Keys
from conftest import router_link
from waiting import wait_until

KEYS = Keys("puppeteer", "panda")
MS = 1_000_000
STATE_LAG_NS = 200 * MS


class RobotSite:
    """What a far follower with a world sends, from one thread: states at 100 Hz stamped
    STATE_LAG_NS before they go out, the cube's pose at 50 Hz stamped when it goes out (its x is
    its stamp, s since `t0_ns`), a leader status at 20 Hz whose trial succeeds from
    `success_ns` on; it answers the recorder's clock probe on follower/status."""

    def __init__(self, router, robot):
        self.router, self.t0_ns, self.success_ns = router, time.time_ns(), None
        self.states = JointStatePublisher(router, KEYS.state, robot.joint_names)
        self.n = robot.n_joints
        self._query = router.declare_queryable(
            KEYS.follower_status, lambda q: q.reply(q.key_expr, json.dumps({"t_ns": time.time_ns()})))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        k = 0
        while not self._stop.wait(0.01):
            now = time.time_ns()
            stamp = now - STATE_LAG_NS
            payload = joint_state.encode_fields(self.states.names, [0.0] * (self.n + 1),
                                                [0.0] * (self.n + 1), [0.0] * (self.n + 1), stamp)
            self.states.put_raw(payload, Attachment(k + 1, stamp, self.states.sender).encode())
            if k % 2 == 0:
                pose = ((now - self.t0_ns) / 1e9, 0.0, 0.02, 0.0, 0.0, 0.0, 1.0)
                self.router.put(KEYS.scene_poses, tf_message.encode_poses("base", ("cube",), (pose,), now))
            if k % 5 == 0:
                won = self.success_ns is not None and now >= self.success_ns
                self.router.put(KEYS.leader_status, json.dumps(
                    {"t_ns": now, "trial": {"success": won, "done": won, "seed": 7, "elapsed_s": 1.0}}))
            if k % 50 == 0:                               # a follower that lists no receipts
                self.router.put(KEYS.follower_status, json.dumps({"t_ns": now}))
            k += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._query.undeclare()


def test_robot_timeline_frames_hold_the_poses_stamped_by_their_instant_and_its_trial(tmp_path):
    link, endpoint = router_link(KEYS, acl=False)
    robot = load_robot("panda")
    root = tmp_path / "ds"
    with open_session(link) as router, \
            open_session(LinkConfig(mode="client", connect=(endpoint,), role="recorder")) as s:
        site = RobotSite(router, robot)
        rec = Recorder(s, KEYS, robot, RecorderConfig(root=root, fps=30, spill_dir=tmp_path / "spill",
                                                      timeline="robot"),
                       channels=[SceneChannel(("cube",))])
        try:
            rec.start()
            assert rec.wait_follower(5.0)
            wait_until(lambda: rec.feeds[0].clock.state_lag_s() is not None
                       and rec.feeds[0].clock.state_lag_s() > 0.15, 5.0, "the states' lag measured")
            wait_until(lambda: rec.channels[0].start_refusal() is None, 5.0, "the first pose")
            rec.request("start", "stack")
            wait_until(lambda: rec.status().get("recording"), 5.0, "the episode to start")
            delay_ms = rec.status()["frame_delay_ms"]
            site.success_ns = time.time_ns() + 600 * MS
            time.sleep(1.3)
            rec.request("stop")
            wait_until(lambda: rec.status().get("total_episodes") == 1, 10.0, "the episode saved")
        finally:
            rec.close()
            site.close()
    assert delay_ms > 150                                 # frames built behind the robot
    ep, meta = read_episode(root, 0), read_episodes(root)[0]
    # each frame's instant on the robot's clock (= ours here), s since the site's t0
    instant = (meta["health/start_unix_s"] * 1e9 - site.t0_ns) / 1e9 + \
        ep["sample.time_s"] - ep["sample.time_s"][0]
    stamped = ep[ENV][:, 0]
    assert len(instant) > 25
    # the pose stamped at or before the instant, 20 ms apart: never a later one (the newest
    # arrival was ~230 ms later than the instant when the frame was built)
    assert np.all(stamped <= instant + 1e-3), (stamped - instant).max()
    assert np.median(instant - stamped) < 0.025, np.round(instant - stamped, 3)   # not an older one
    # the trial's flags: those the robot site had at the instant, not 230 ms ahead of it
    won_at = (site.success_ns - site.t0_ns) / 1e9
    success = ep[SUCCESS].ravel().astype(bool)
    assert success.any() and not success.all()
    assert not success[instant < won_at - 0.01].any()
    assert success[instant > won_at + 0.2].all()          # statuses go out every 50 ms
    done = ep[DONE].ravel().astype(bool)
    np.testing.assert_array_equal(done[:-1], success[:-1])
    assert done[-1] and meta["success"] and meta["seed"] == 7
    assert meta["duration_s"] == pytest.approx(1.0)
