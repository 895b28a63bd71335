"""The MuJoCo follower as a process: object poses and the scene description on zenoh."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from ar_puppeteer.transport.link import LinkConfig, open_session
from ar_puppeteer.wire import tf_message
from ar_puppeteer.wire.attachment import Attachment
from mujoco_support import cache_home
from waiting import wait_until


@pytest.fixture(scope="module", autouse=True)
def _mesh_cache():
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("XDG_CACHE_HOME", str(cache_home()))
        yield


def test_follower_publishes_object_poses_and_answers_the_scene_description(follower_proc):
    fp = follower_proc("--backend", "mujoco", "--scene", "stack", "--seed", "4",
                       ready_timeout_s=120.0)
    samples: list[tuple[float, Attachment, tuple]] = []
    lock = threading.Lock()

    def on_poses(sample) -> None:
        att = Attachment.decode(sample.attachment.to_bytes())
        msg = tf_message.decode(sample.payload.to_bytes())
        with lock:
            samples.append((time.monotonic(), att, msg))

    contacts: list[tuple[Attachment, dict]] = []

    def on_contacts(sample) -> None:
        att = Attachment.decode(sample.attachment.to_bytes())
        with lock:
            contacts.append((att, json.loads(sample.payload.to_bytes())))

    with open_session(LinkConfig(mode="client", connect=(fp.endpoint,))) as s:
        sub = s.declare_subscriber(fp.keys.scene_poses, on_poses)
        sub_contacts = s.declare_subscriber(fp.keys.scene_contacts, on_contacts)
        replies = [r.ok for r in s.get(fp.keys.scene_description, timeout=5.0) if r.ok is not None]
        assert len(replies) == 1
        desc = json.loads(replies[0].payload.to_bytes())
        wait_until(lambda: len(samples) >= 5, 10.0, "scene/poses samples")
        time.sleep(2.0)
        status = [json.loads(r.ok.payload.to_bytes()) for r in
                  s.get(fp.keys.follower_status, timeout=5.0) if r.ok is not None][0]
        sub.undeclare()
        sub_contacts.undeclare()

    assert desc["v"] == 1 and desc["scene"] == "stack" and desc["seed"] == 4
    assert desc["frame_id"] == "panda_link0" and desc["poses_key"] == fp.keys.scene_poses
    bodies = {b["name"]: b for b in desc["bodies"]}
    assert bodies["table"]["fixed"] and bodies["table"]["shape"] == "box"
    cubes = [b for b in desc["bodies"] if not b["fixed"]]
    assert [c["name"] for c in cubes] == ["cube_red", "cube_green", "cube_blue"]
    assert all(c["size_m"] == [0.05, 0.05, 0.05] and len(c["rgba"]) == 4 for c in cubes)

    with lock:
        got = list(samples)
    t = np.array([g[0] for g in got])
    window = t > t[-1] - 2.0
    rate = (window.sum() - 1) / (t[window][-1] - t[window][0])
    assert rate >= 30.0, f"scene/poses at {rate:.1f} Hz"
    seqs = [g[1].seq for g in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    last = got[-1][2]
    assert [tr.child_frame_id for tr in last] == ["cube_red", "cube_green", "cube_blue"]
    for tr, cube in zip(last, cubes):
        assert tr.frame_id == "panda_link0"
        assert np.allclose(tr.translation_m, cube["pose"]["position"], atol=1e-3)   # at rest
        w, x, y, z = cube["pose"]["wxyz"]
        assert np.allclose(tr.rotation_xyzw, (x, y, z, w), atol=1e-3)
    assert abs(got[-1][1].stamp_ns - time.time_ns()) < 10e9
    # scene/contacts rides with the poses (same sequence numbers): resting cubes, nothing held
    with lock:
        flags = list(contacts)
    assert all(a.seq == c["seq"] for a, c in flags)
    assert len({a.seq for a, _ in flags} & set(seqs)) >= 5
    c = flags[-1][1]
    assert c["generation"] == 0 and c["touching"] == []
    assert set(c["speed_m_s"]) == set(c["spin_rad_s"]) == {"cube_red", "cube_green", "cube_blue"}
    assert max(c["speed_m_s"].values()) < 0.01 and max(c["spin_rad_s"].values()) < 0.1
    assert status["backend"] == "mujoco"
    assert status["backend_status"]["scene"] == "stack" and status["backend_status"]["seed"] == 4


def test_scene_options_belong_to_the_mujoco_backend():
    """`--scene` is an option of `--backend mujoco` only (its `--help` lists it); a bad scene
    name stops the follower at start with the valid ones."""
    def follower(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "ar_puppeteer.cli", "follower", *args,
                               "--listen", "tls/127.0.0.1:1"], capture_output=True, text=True,
                              timeout=60)
    out = follower("--backend", "sim", "--scene", "stack")
    assert out.returncode == 2 and "--scene" in out.stdout + out.stderr
    out = follower("--backend", "mujoco", "--help")
    assert out.returncode == 0 and "--scene" in out.stdout and "--seed" in out.stdout
    out = follower("--backend", "mujoco", "--scene", "kitchen")
    assert out.returncode == 2 and \
        "unknown scene 'kitchen'; available: ['empty', 'handover', 'rice', 'stack', 'stack10']" in out.stdout + out.stderr


def test_demo_supervisor_runs_a_mujoco_follower_with_its_scene(tmp_path):
    """`ar-puppeteer demo --backend mujoco --scene stack --seed 2` hands these to its follower."""
    from ar_puppeteer.apps.demo import FollowerSupervisor, free_port
    from ar_puppeteer.wire.keys import Keys

    sup = FollowerSupervisor("panda", "puppeteer", free_port(), tmp_path, backend="mujoco",
                             backend_args=("--scene", "stack", "--seed", "2"))
    try:
        wait_until(lambda: "follower ready" in sup.log_path.read_text(), 120.0, "follower ready")
        assert "backend=mujoco" in sup.log_path.read_text()
        with open_session(LinkConfig(mode="client", connect=(sup.endpoint,))) as s:
            replies = [r.ok for r in s.get(Keys().scene_description, timeout=5.0) if r.ok]
        desc = json.loads(replies[0].payload.to_bytes())
        assert desc["scene"] == "stack" and desc["seed"] == 2
    finally:
        sup.close()
    assert sup.proc.poll() is not None, "the supervisor left its follower running"
