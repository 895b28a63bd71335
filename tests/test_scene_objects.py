"""The scene's way to the views, piece by piece: the desktop nodes (a real viser server), the
headset messages (scene bodies, object poses in XR coordinates, the left-trigger reset), and the
leader's zenoh side (real sessions: good payloads kept, bad ones dropped, a reset with nobody to
answer reported)."""

from __future__ import annotations

import json
import time

import numpy as np
from ar_puppeteer.core import frames
from ar_puppeteer.follower.mujoco.backend import _describe
from ar_puppeteer.follower.mujoco.scene import load_scene
from ar_puppeteer.follower.scene_publisher import contacts_payload
from ar_puppeteer.inputs.viser_scene import ViserScene, trial_markdown
from ar_puppeteer.inputs.xr.protocol import (
    RESET_TRIGGER,
    Buttons,
    XrInput,
    event_from_input,
    objects_xr,
    scene_message,
)
from ar_puppeteer.inputs.xr.protocol import Hand as XrHand
from ar_puppeteer.transport.link import LinkConfig, open_session
from ar_puppeteer.transport.scene_link import SceneLink
from ar_puppeteer.wire import tf_message
from ar_puppeteer.wire.keys import Keys
from conftest import free_port
from waiting import wait_until

DESC = {"scene": "stack", "seed": 4, "generation": 0, "boot": 1, "frame_id": "panda_link0",
        "bodies": [
            {"name": "table", "shape": "box", "size_m": [0.6, 0.8, 0.04], "rgba": [0.6, 0.5, 0.4, 1],
             "fixed": True, "pose": {"position": [0.5, 0.0, -0.02], "wxyz": [1, 0, 0, 0]}},
            {"name": "floor", "shape": "plane", "size_m": [0, 0], "rgba": [0.3, 0.3, 0.3, 1],
             "fixed": True, "pose": {"position": [0, 0, -0.75], "wxyz": [1, 0, 0, 0]}},
            {"name": "cube_red", "shape": "box", "size_m": [0.05] * 3, "rgba": [0.85, 0.15, 0.15, 1],
             "fixed": False, "pose": {"position": [0.4, 0.1, 0.025], "wxyz": [1, 0, 0, 0]}},
            {"name": "ball", "shape": "sphere", "size_m": [0.04], "rgba": [1, 1, 0, 0.5],
             "fixed": False, "pose": {"position": [0.45, -0.1, 0.02], "wxyz": [1, 0, 0, 0]}},
            {"name": "bad", "shape": "box", "size_m": "huge", "rgba": [1, 1, 1, 1], "fixed": False}]}


def test_viser_nodes_follow_the_description_and_the_poses():
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        world = ViserScene(server.scene)
        world.apply(None, None)
        assert world.nodes == {}
        world.apply(DESC, {"poses": {"cube_red": [0.5, 0.05, 0.025, 0.0, 0.0, 0.7071068, 0.7071068]}})
        assert set(world.nodes) == {"table", "cube_red", "ball"}     # no infinite plane, no junk
        red = world.nodes["cube_red"]
        np.testing.assert_allclose(red.position, [0.5, 0.05, 0.025])
        np.testing.assert_allclose(red.wxyz, [0.7071068, 0, 0, 0.7071068], atol=1e-6)
        n = world.updates
        world.apply(DESC, {"poses": {"cube_red": [0.5, 0.05, 0.025, 0.0, 0.0, 0.7071068, 0.7071068]}})
        assert world.updates == n                                     # unchanged: nothing sent
        world.apply(DESC | {"generation": 1}, {"poses": {}})           # a new placement: rebuilt
        assert world.nodes["cube_red"] is not red
        world.apply(None, None)                                       # the world went away
        assert world.nodes == {}
    finally:
        server.stop()


def test_both_views_draw_the_stack10_square():
    """The white square is a fixed (visual-only) box of the description: the desktop makes a
    node for it, the headset's scene message carries it."""
    import viser

    scene = load_scene("stack10")
    bodies = [_describe(b, b.position_m, (1.0, 0.0, 0.0, 0.0), True) for b in scene.fixed]
    desc = DESC | {"scene": "stack10", "bodies": bodies}
    square = next(b for b in scene_message(desc)["bodies"] if b["name"] == "target_square")
    assert square["fixed"] and square["shape"] == "box" and square["size_m"] == [0.12, 0.12, 0.001]
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        world = ViserScene(server.scene)
        world.apply(desc, {"poses": {}})
        assert {"table", "target_square"} <= set(world.nodes)
        np.testing.assert_allclose(world.nodes["target_square"].position, [0.5, 0.0, 0.0005])
    finally:
        server.stop()


def test_trial_panel_text():
    assert "no scene" in trial_markdown(None, None)
    running = {"state": "running", "remaining_s": 61.2, "elapsed_s": 58.8, "seed": 3,
               "detail": "cube_green is not on cube_red"}
    assert trial_markdown(running, {}).startswith("**1:02** left · seed 3")
    assert "SUCCESS" in trial_markdown(running | {"state": "success"}, {})
    failed = trial_markdown(running, {"reset": {"ok": False, "detail": "no follower answered"}})
    assert "reset failed: no follower answered" in failed
    waiting = running | {"started": False, "remaining_s": 120.0, "elapsed_s": 0.0}
    assert trial_markdown(waiting, {}).startswith("**2:00** (starts at the first grasp)")
    scored = running | {"score": 3, "max_score": 10, "started": True}
    assert trial_markdown(scored, {}).startswith("**1:02** left · score **3** / 10 · seed 3")


def test_headset_scene_message_and_objects_in_xr_coordinates():
    msg = scene_message(DESC)
    assert msg["t"] == "scene" and msg["key"] == "1:stack:0:4"
    assert [b["name"] for b in msg["bodies"]][:3] == ["table", "floor", "cube_red"]
    assert scene_message(None)["bodies"] is None
    base = {"position": [1.0, 2.0, 0.0], "wxyz": [0.7071068, 0, 0, 0.7071068]}   # yaw 90 deg
    status = {"base": base, "scene": {"poses": {"cube_red": [0.5, 0.0, 0.025, 0, 0, 0, 1]}}}
    rows = {r[0]: r[1:] for r in objects_xr(status, DESC)}
    assert "bad" not in rows and set(rows) == {"table", "floor", "cube_red", "ball"}
    world = frames.se3_from_pos_wxyz(base["position"], base["wxyz"]) * \
        frames.se3_from_pos_wxyz([0.5, 0.0, 0.025], [1, 0, 0, 0])
    np.testing.assert_allclose(world.translation, [1.0, 2.5, 0.025], atol=1e-6)
    p, q = frames.world_to_xr_object(world)
    np.testing.assert_allclose(rows["cube_red"][:3], p, atol=1e-5)
    np.testing.assert_allclose(rows["cube_red"][3:], q, atol=1e-5)
    assert objects_xr(status, None) is None


def test_left_trigger_resets_on_its_rising_edge_only():
    buttons = Buttons()

    def msg(trigger):
        return XrInput(1, 0.0, None, XrHand((0, 1, 0), (0, 0, 0, 1), trigger=trigger))

    flags = [event_from_input("xr:1", msg(v), buttons, 0.0, None).reset_scene
             for v in (0.0, 0.5, RESET_TRIGGER, 1.0, 1.0, 0.2, 0.95)]
    assert flags == [False, False, True, False, False, False, True]


def test_scene_link_keeps_good_payloads_drops_bad_ones_and_reports_an_unanswered_reset():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("scenetest", "panda")
    router = open_session(LinkConfig(mode="router", listen=(endpoint,)))
    client = open_session(LinkConfig(mode="client", connect=(endpoint,)))
    link = SceneLink(client, keys)
    try:
        time.sleep(0.3)
        router.put(keys.scene_description, json.dumps(DESC | {"boot": 99}))
        snap = wait_until(lambda: link.snapshot().description and link.snapshot(), 5.0, "description")
        assert snap.description["seed"] == 4 and snap.description["boot"] == 0   # the link's boot
        router.put(keys.scene_poses, tf_message.encode_poses(
            "panda_link0", ["cube_red"], [(0.4, 0.1, 0.03, 0, 0, 0, 1)], 1))
        wait_until(lambda: "cube_red" in link.snapshot().poses, 5.0, "poses")
        for junk in (b"\x00\x01\x00\x00garbage", b"", b"\xff" * 50):
            router.put(keys.scene_poses, junk)
        for junk in (b"not json", b"[1, 2]", json.dumps({"bodies": "no"}).encode(),
                     b"{" * 70000):
            router.put(keys.scene_description, junk)
        router.put(keys.scene_contacts, contacts_payload(
            1, 1, 0, ["cube_red"], ["cube_red"], [0.02], [0.3]))
        wait_until(lambda: link.snapshot().contacts, 5.0, "contact flags")
        for junk in (b"nope", json.dumps({"touching": "cube_red"}).encode(),
                     json.dumps({"touching": [], "speed_m_s": {"cube_red": -1},
                                 "spin_rad_s": {}}).encode(),
                     b'{"touching": [], "speed_m_s": {"cube_red": NaN}, "spin_rad_s": {}}'):
            router.put(keys.scene_contacts, junk)
        wait_until(lambda: link.dropped >= 11, 5.0, "bad payloads counted")
        c = link.snapshot().contacts
        assert c["touching"] == {"cube_red"} and c["speed_m_s"] == {"cube_red": 0.02}
        assert c["spin_rad_s"] == {"cube_red": 0.3} and c["generation"] == 0
        assert link.snapshot().poses["cube_red"][:3] == (0.4, 0.1, 0.03)
        assert link.snapshot().description["seed"] == 4
        # a new placement: the old poses are not its poses
        router.put(keys.scene_description, json.dumps(DESC | {"generation": 1, "seed": 5}))
        wait_until(lambda: link.snapshot().description["seed"] == 5, 5.0, "new placement")
        assert link.snapshot().poses == {}
        # nobody serves reset_scene (a follower without a world): the reply says so
        assert link.request_reset(None)
        reset = wait_until(lambda: link.snapshot().reset, 15.0, "the reset outcome")
        assert reset["ok"] is False and "no follower answered" in reset["detail"]
    finally:
        link.close()
        client.close()
        router.close()
