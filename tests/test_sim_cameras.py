"""Simulated cameras of the MuJoCo follower: rendered off the control thread, published on the
camera keys like a real camera; the wrist camera sees the cube under the gripper."""

from __future__ import annotations

import os
import threading
import time

os.environ.setdefault("MUJOCO_GL", "egl")      # before mujoco is imported (offscreen, Mesa llvmpipe)

import numpy as np
import pytest
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.transport.camera import CameraSubscriber
from ar_puppeteer.transport.jpeg import JpegDecoder
from ar_puppeteer.transport.link import open_session
from ar_puppeteer.wire.keys import Keys
from conftest import router_link
from mujoco_support import mesh_cache_dir
from waiting import wait_until

mujoco = pytest.importorskip("mujoco")


def _red(rgb: np.ndarray) -> int:
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    return int(((r > 100) & (r > g + 60) & (r > b + 60)).sum())     # red-dominant pixels


def test_wrist_camera_sees_the_cube_under_the_gripper():
    from ar_puppeteer.follower.mujoco.backend import MujocoBackend

    backend = MujocoBackend(RobotModel(load_robot("panda")), scene="stack", seed=0, cache_dir=mesh_cache_dir(),
                            cameras=("front", "wrist"), camera_size=(160, 120), camera_fps=15.0)
    state = backend.connect()
    tcp = backend.data.site("ee").xpos.copy()
    red_at = backend._obj_at[backend.object_names.index("cube_red")]
    place = {"pose": (tcp[0], tcp[1], 0.025, 1.0, 0.0, 0.0, 0.0)}   # the red cube right under the TCP
    stop = threading.Event()

    def control():      # stands in for the follower's control thread: the only one stepping MjData
        while not stop.is_set():
            pose = place.pop("pose", None)
            if pose is not None:
                backend.data.qpos[red_at:red_at + 7] = pose
                backend.data.qvel[:] = 0.0
            backend.apply_command([0.0] * 7, state.q, 0.04, 0.001)
            time.sleep(0.001)

    keys = Keys()
    with open_session(router_link(keys, acl=False)[0]) as s:
        thread = threading.Thread(target=control, daemon=True)
        thread.start()
        cams = backend.start_cameras(s, keys)
        try:
            # nobody subscribed: nothing is rendered
            wait_until(lambda: cams.skipped_unsubscribed >= 5, 30, "idle render passes")
            assert cams.frames == 0 and cams.published == {"front": 0, "wrist": 0}
            wrist, front = CameraSubscriber(s, keys, "wrist"), CameraSubscriber(s, keys, "front")
            info = wrist.query_info()
            assert (info.width, info.height, info.source) == (160, 120, "mujoco")
            # MuJoCo fuses the fixed hand links into link 7: the pose is given in that link
            assert info.pose.parent == "panda_link7" and info.intrinsics[2:] == (80.0, 60.0)
            assert front.query_info().pose.parent == "base"
            dec = JpegDecoder()
            wait_until(lambda: wrist.latest() is not None and wrist.latest().seq >= 3, 60, "wrist frames")
            under = _red(dec.rgb(wrist.latest().jpeg))
            assert _red(dec.rgb(front.latest().jpeg)) > 10            # the front camera sees it too
            seq = wrist.latest().seq
            place["pose"] = (-0.6, 0.6, 0.025, 1.0, 0.0, 0.0, 0.0)    # behind the robot, out of view
            wait_until(lambda: wrist.latest().seq >= seq + 3, 60, "wrist frames after moving the cube")
            away = _red(dec.rgb(wrist.latest().jpeg))
            # the stamp is the control thread's instant of the state shown; info says the real rate
            assert abs(wrist.latest().stamp_ns - time.time_ns()) < 30e9
            wait_until(lambda: (wrist.query_info().delivered_fps or 0) > 0, 10, "a delivered rate")
            delivered = wrist.query_info().delivered_fps
            assert 0 < delivered <= 15.0 * 1.5 and cams.last_sim_time_s > 0, delivered
        finally:
            cams.undeclare()
            stop.set()
            thread.join(5)
            wrist.close()
            front.close()
    assert under >= 15 and away < 3, (under, away)      # ~30 vs 0 pixels at 160x120
    assert cams.frames >= 6 and cams.render_ms_per_frame > 0
    assert min(cams.published.values()) >= 6
