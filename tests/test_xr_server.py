"""XR server over real TLS with a Python WebSocket client: token, assets, validation, disconnect.

Real parts: a sim follower subprocess, a real `Leader` connected to it over zenoh, the real
`XrServer` on a free port; the client trusts the generated certificate (its IP SAN is checked).
"""

from __future__ import annotations

import json
import ssl
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from ar_puppeteer.core import frames
from ar_puppeteer.core.config import load_robot, robots_dir
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs import events as ev
from ar_puppeteer.inputs.events import InputEvent, InputEventError
from ar_puppeteer.inputs.xr.protocol import CLOSE_BAD_TOKEN, parse_input
from ar_puppeteer.inputs.xr.server import XrServer
from ar_puppeteer.leader.loop import Leader
from ar_puppeteer.transport.link import LinkConfig, open_session
from waiting import wait_until as wait_for
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

ROOT = Path(__file__).resolve().parent.parent


def ensure_page_built() -> None:
    """Rebuild web_dist when web/ changed since the install (needs npm); fail clearly otherwise."""
    sys.path.insert(0, str(ROOT))
    try:
        import hatch_build

        hatch_build.build_web(ROOT)
    finally:
        sys.path.remove(str(ROOT))


def tolerant_model(tmp: Path) -> RobotModel:
    """The Panda with 1 s (not 0.25 s) of follower silence allowed before the leader locks.

    Chromium's software WebGL and the follower's 1 kHz loop share 2 busy cores here: a
    scheduling stall must not latch a comms-loss lock in the middle of a test.
    """
    toml = (robots_dir() / "panda.toml").read_text()
    assert "follower_timeout_s = 0.25" in toml
    (tmp / "panda.toml").write_text(toml.replace("follower_timeout_s = 0.25",
                                                 "follower_timeout_s = 1.0"))
    return RobotModel(load_robot(tmp / "panda.toml"))


def wait_aligned(leader: Leader, timeout_s: float = 20.0) -> None:
    """Until the leader streams to a present follower; realigns if a stall latched a lock."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        st = leader.status()
        if st.follower_present and not st.locked:
            return
        if st.follower_present and st.comms_lost:
            leader.submit(InputEvent(source="test:setup", realign=True))
            time.sleep(0.1)
            leader.submit(InputEvent(source="test:setup", realign=False))
        time.sleep(0.1)
    raise AssertionError(f"leader never aligned: {leader.status().lock_reasons}")


@pytest.fixture(scope="module")
def rig(follower_proc_module, tmp_path_factory):
    ensure_page_built()
    tmp = tmp_path_factory.mktemp("xr")
    f = follower_proc_module()
    leader = Leader(tolerant_model(tmp), LinkConfig(mode="client", connect=(f.endpoint,)))
    leader.start()
    xr = XrServer(leader, host="127.0.0.1", port=0, cert_dir=tmp / "cfg", cache_dir=tmp / "cache",
                  announce=False)
    try:
        xr.start()
        wait_aligned(leader)
        yield leader, xr
    finally:
        xr.stop()
        leader.stop()


def tls(xr: XrServer) -> ssl.SSLContext:
    ctx = ssl.create_default_context(cafile=str(xr.cert_info.cert_path))
    # websockets' *sync* client over TLS 1.3 hung in about 1 of 150 opening handshakes here (the
    # request never left the client); its asyncio client (0 of 1000) and TLS 1.2 (0 of 600)
    # never did, so the server is not at fault. The browser path is covered by test_xr_page.
    ctx.maximum_version = ssl.TLSVersion.TLSv1_2
    return ctx  # hostname 127.0.0.1 must match an IP SAN of the generated certificate


def ws_url(xr: XrServer, token: str | None = None) -> str:
    return f"wss://127.0.0.1:{xr.port}/ws?token={xr.token if token is None else token}"


def hand(p, q=(0.0, 0.0, 0.0, 1.0), **buttons) -> dict:
    return {"p": list(p), "q": list(q), **buttons}


def input_msg(seq: int, right=None, left=None) -> str:
    return json.dumps({"t": "input", "seq": seq, "ms": 1.0, "right": right, "left": left})


def test_page_and_assets_served_with_budget(rig):
    _, xr = rig
    ctx = tls(xr)
    with urllib.request.urlopen(xr.url, context=ctx, timeout=5) as r:
        assert r.status == 200
        html = r.read().decode()
    assert "Enter AR" in html and 'src="app.js"' in html
    sizes = xr.asset_bytes()
    assert sizes["/app.js"] > 100_000 and sizes["/robot.glb"] > 50_000
    assert sum(sizes.values()) <= 5 * 1024 * 1024
    req = urllib.request.Request(f"https://127.0.0.1:{xr.port}/app.js",
                                 headers={"Accept-Encoding": "gzip"})
    with urllib.request.urlopen(req, context=ctx, timeout=5) as r:
        assert r.headers["Content-Encoding"] == "gzip"
        assert r.headers["Content-Type"].startswith("text/javascript")
    assert "iwer" not in (xr._web_dir / "app.js").read_text().lower()  # the emulator is test-only


def test_page_without_or_with_wrong_token_is_refused(rig):
    _, xr = rig
    ctx = tls(xr)
    for suffix in ("/", "/?token=wrong", "/index.html"):
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"https://127.0.0.1:{xr.port}{suffix}", context=ctx, timeout=5)
        assert err.value.code == 403
        assert "token" in err.value.read().decode()


def test_websocket_wrong_token_closed_with_reason(rig):
    _, xr = rig
    for token in ("wrong", ""):
        with connect(ws_url(xr, token), ssl=tls(xr), open_timeout=30) as ws:
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=20)
        assert closed.value.rcvd.code == CLOSE_BAD_TOKEN
        assert "token" in closed.value.rcvd.reason


def test_hello_then_status_in_xr_coordinates(rig):
    leader, xr = rig
    with connect(ws_url(xr), ssl=tls(xr), open_timeout=30) as ws:
        hello = json.loads(ws.recv(timeout=20))
        assert hello["t"] == "hello" and hello["robot"] == "panda"
        assert hello["links"][0] == "panda_link0" and "panda_hand" in hello["links"]
        assert hello["sphere_radius_m"] == pytest.approx(0.08)
        status = json.loads(ws.recv(timeout=20))
    assert status["t"] == "status" and status["follower_present"] is True
    assert len(status["arm"]) == 7 * len(hello["links"])
    assert status["ghost"] is not None and status["ghost_ok"] is True
    ee = leader.status().ee
    p_xr, _ = frames.world_to_xr(frames.se3_from_pos_wxyz(ee.position, ee.wxyz))
    assert np.allclose(status["sphere_xr"]["p"], p_xr, atol=0.01)
    assert status["sphere_xr"]["p"][1] > 0.3  # Y up in XR: the EE is above the floor


def test_bad_messages_counted_and_ignored(rig):
    _, xr = rig
    nan = '{"t":"input","seq":1,"ms":1,"right":{"p":[NaN,0,0],"q":[0,0,0,1]},"left":null}'
    bad = [
        (ev.MALFORMED_JSON, "{not json"),
        (ev.NOT_FINITE, nan),
        (ev.BAD_TYPE, input_msg(2, right=hand([0, 1, 0], a="yes"))),
        (ev.BAD_TYPE, input_msg(3, right=hand([0, 1]))),
        (ev.NON_UNIT_QUATERNION, input_msg(4, right=hand([0, 1, 0], q=(0, 0, 0, 3)))),
        (ev.OUT_OF_RANGE, input_msg(5, right=hand([0, 1, 0], trigger=1.5))),
        (ev.BAD_ENCODING, "\ufeff" + input_msg(6)),
        (ev.TOO_DEEP, '{"t": "input", "right": ' + "[" * 50 + "]" * 50 + "}"),
        (ev.OUT_OF_RANGE, '{"t": "input", "seq": ' + "9" * 400 + "}"),
        (ev.BINARY, b"\x00binary"),
    ]
    before = dict(xr.rejected)
    with connect(ws_url(xr), ssl=tls(xr), open_timeout=30) as ws:
        ws.recv(timeout=20)
        for _, raw in bad:
            ws.send(raw)
        ws.send(input_msg(9, right=hand([0.1, 1.0, -0.3])))
        source = wait_for(lambda: next(iter(xr.last_input), None), 5, "the valid message")
        assert xr.last_input[source].seq == 9
    for code in {c for c, _ in bad}:
        want = before.get(code, 0) + sum(1 for c, _ in bad if c == code)
        assert xr.rejected.get(code, 0) == want, code


def test_parse_input_rules():
    ok = parse_input(input_msg(1, right=hand([0, 1, 0], q=(0, 0, 0, 1.001), trigger=0.5, a=True)))
    assert ok.right.a and ok.right.trigger == 0.5 and abs(ok.right.quat_xyzw[3] - 1) < 1e-9
    for raw, code in [('[1,2]', ev.NOT_AN_OBJECT), ('{"t":"other"}', ev.BAD_VALUE),
                      (input_msg(1) + " " * 5000, ev.TOO_LARGE),
                      (json.dumps({"t": "input", "seq": 1.5}), ev.BAD_TYPE),
                      (json.dumps({"t": "input", "ms": -1}), ev.OUT_OF_RANGE),
                      (json.dumps({"t": "input", "extra": 1}), ev.UNKNOWN_KEY),
                      (input_msg(1, left=hand([0, 1, 0], a=True)), ev.UNKNOWN_KEY),
                      (input_msg(1, right=hand([0, 200, 0])), ev.OUT_OF_RANGE),
                      ('{"t": "input", "seq": 1}'.encode("utf-16"), ev.BINARY)]:
        with pytest.raises(InputEventError) as err:
            parse_input(raw)
        assert err.value.code == code, raw


def test_socket_drop_releases_grasp(rig):
    leader, xr = rig
    ee = leader.status().ee
    p_xr, q_xr = frames.world_to_xr(frames.se3_from_pos_wxyz(ee.position, ee.wxyz))
    inside = hand(p_xr + np.array([0.01, 0.0, 0.0]), q_xr)
    ws = connect(ws_url(xr), ssl=tls(xr), open_timeout=30)
    try:
        hello = json.loads(ws.recv(timeout=20))
        ws.send(input_msg(1, right={**inside, "a": False}))
        wait_for(lambda: leader.status().sphere == "HOVER", 5, "HOVER")
        ws.send(input_msg(2, right={**inside, "a": True}))
        wait_for(lambda: leader.status().sphere == "GRASPED", 5, "GRASPED")
        assert leader.status().operator == hello["source"]
    finally:
        ws.close()
    wait_for(lambda: leader.status().operator is None, 5, "the grasp released on disconnect")
    assert leader.status().sphere != "GRASPED"


def test_server_drop_closes_pages(rig):
    _, xr = rig
    with connect(ws_url(xr), ssl=tls(xr), open_timeout=30) as ws:
        ws.recv(timeout=20)
        wait_for(lambda: xr.connections >= 1, 5, "connection counted")
        xr.drop_connections(1012, "test restart")
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                ws.recv(timeout=20)
    assert closed.value.rcvd.code == 1012
    wait_for(lambda: xr.connections == 0, 5, "connection gone")


def test_banner_prints_url_with_token_and_qr(rig, tmp_path):
    import io

    leader, xr = rig
    out = io.StringIO()
    xr._out = out
    xr.print_banner()
    text = out.getvalue()
    assert f"https://127.0.0.1:{xr.port}/?token={xr.token}" in text
    assert "\u2588" in text or "\u2580" in text  # the QR code's block characters


def test_batched_link_transform_matches_single():
    import pinocchio as pin

    rng = np.random.default_rng(3)
    poses = [pin.SE3.Random() for _ in range(50)]
    for _ in range(20):  # 180-degree turns about random axes: the quaternion sign-sensitive case
        axis = rng.normal(size=3)
        poses.append(pin.SE3(pin.exp3(axis / np.linalg.norm(axis) * np.pi), rng.normal(size=3)))
    batch = frames.world_to_xr_objects(np.stack([p.homogeneous for p in poses]))
    for pose, row in zip(poses, batch):
        p, q = frames.world_to_xr_object(pose)
        assert np.allclose(row[:3], p, atol=1e-12)
        assert np.allclose(row[3:], q if np.dot(q, row[3:]) >= 0 else -q, atol=1e-12)
        # Drawn in its own axes: the object's +Z (up in the world) is +Y (up) in XR.
    up = frames.world_to_xr_objects(np.eye(4)[None])[0]
    r = pin.Quaternion(up[6], up[3], up[4], up[5]).toRotationMatrix()
    assert np.allclose(r @ [0, 0, 1], [0, 1, 0], atol=1e-12)


def test_left_y_toggles_recording_through_recorder_control(rig):
    """Y (left) starts an episode on its rising edge only; holding it sends nothing more."""
    leader, xr = rig
    got: list[dict] = []
    session = open_session(leader.link_config)
    sub = session.declare_subscriber(leader.keys.recorder_control,
                                     lambda s: got.append(json.loads(s.payload.to_bytes())))
    try:
        time.sleep(0.3)
        left = hand([-0.2, 1.0, -0.3])
        with connect(ws_url(xr), ssl=tls(xr), open_timeout=30) as ws:
            ws.recv(timeout=20)
            ws.send(input_msg(1, left={**left, "y": False}))
            ws.send(input_msg(2, left={**left, "y": True}))
            ws.send(input_msg(3, left={**left, "y": True}))
            wait_for(lambda: got, 5, "a recorder/control message")
            time.sleep(0.3)
    finally:
        sub.undeclare()
        session.close()
    assert got == [{"cmd": "start", "task": "headset demonstration"}]
