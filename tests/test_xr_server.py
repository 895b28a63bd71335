"""XR server over real TLS with a Python WebSocket client: token, assets, validation, disconnect.

Real parts: a sim follower subprocess, a real `Leader` connected to it over zenoh, the real
`XrServer` on a free port; the client trusts the generated certificate (its IP SAN is checked).
"""

from __future__ import annotations

import json
import re
import socket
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
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.inputs.xr.protocol import CLOSE_BAD_TOKEN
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


def input_msg(seq: int, right=None, left=None, ms: float = 1.0) -> str:
    return json.dumps({"t": "input", "seq": seq, "ms": ms, "right": right, "left": left})


def test_page_and_assets_served_with_budget(rig):
    _, xr = rig
    ctx = tls(xr)
    with urllib.request.urlopen(xr.url, context=ctx, timeout=5) as r:
        assert r.status == 200
        html = r.read().decode()
    assert "Enter AR" in html
    sizes = xr.asset_bytes()
    assert sizes["/app.js"] > 100_000 and sizes["/robot.glb"] > 50_000
    assert sum(sizes.values()) <= 5 * 1024 * 1024
    script = re.search(r'src="(app\.[0-9a-f]{16}\.js)"', html).group(1)
    req = urllib.request.Request(f"https://127.0.0.1:{xr.port}/{script}",
                                 headers={"Accept-Encoding": "gzip"})
    with urllib.request.urlopen(req, context=ctx, timeout=5) as r:
        assert r.headers["Content-Encoding"] == "gzip"
        assert r.headers["Content-Type"].startswith("text/javascript")
    assert "iwer" not in (xr._web_dir / "app.js").read_text().lower()  # the emulator is test-only


def test_page_is_revalidated_and_digest_named_assets_are_cached_for_good(rig):
    """A reload costs the small page only: the script and the GLB carry their content's digest
    in their names and are served immutable; the page (which names them) is no-cache."""
    import gzip
    import hashlib

    _, xr = rig
    ctx = tls(xr)
    with urllib.request.urlopen(xr.url, context=ctx, timeout=5) as r:
        assert r.headers["Cache-Control"] == "no-cache"
        html = r.read().decode()
    script = re.search(r'src="(app\.([0-9a-f]{16})\.js)"', html)
    with urllib.request.urlopen(f"https://127.0.0.1:{xr.port}/{script.group(1)}", context=ctx,
                                timeout=5) as r:
        assert r.headers["Cache-Control"] == "public, max-age=31536000, immutable"
        body = r.read()
    assert body == (xr._web_dir / "app.js").read_bytes()
    assert hashlib.sha256(body).hexdigest()[:16] == script.group(2)
    with connect(ws_url(xr), ssl=tls(xr), open_timeout=30) as ws:
        mesh = json.loads(ws.recv(timeout=20))["mesh"]
    req = urllib.request.Request(f"https://127.0.0.1:{xr.port}{mesh}",
                                 headers={"Accept-Encoding": "gzip"})
    with urllib.request.urlopen(req, context=ctx, timeout=5) as r:
        assert r.headers["Cache-Control"] == "public, max-age=31536000, immutable"
        glb = gzip.decompress(r.read())
    assert mesh == f"/robot.{hashlib.sha256(glb).hexdigest()[:16]}.glb"
    with urllib.request.urlopen(f"https://127.0.0.1:{xr.port}/app.js", context=ctx,
                                timeout=5) as r:
        assert r.headers["Cache-Control"] == "no-cache"     # the plain name may change content


def test_page_without_or_with_wrong_token_is_refused(rig):
    _, xr = rig
    ctx = tls(xr)
    for suffix in ("/", "/?token=wrong", "/index.html"):
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"https://127.0.0.1:{xr.port}{suffix}", context=ctx, timeout=5)
        assert err.value.code == 403
        assert "token" in err.value.read().decode()


def test_every_answer_carries_the_security_headers(rig):
    _, xr = rig
    ctx = tls(xr)
    answers = []
    with urllib.request.urlopen(xr.url, context=ctx, timeout=5) as r:
        answers.append(r.headers)
    with urllib.request.urlopen(f"https://127.0.0.1:{xr.port}/app.js", context=ctx,
                                timeout=5) as r:
        answers.append(r.headers)
    for path in ("/", "/missing.js"):
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"https://127.0.0.1:{xr.port}{path}", context=ctx, timeout=5)
        answers.append(err.value.headers)
    for h in answers:
        csp = h["Content-Security-Policy"]
        assert "frame-ancestors 'none'" in csp and "script-src 'self';" in csp
        assert "default-src 'none'" in csp and f"wss://127.0.0.1:{xr.port}" in csp
        assert "'unsafe-inline'" not in csp and "'sha256-" in csp   # the page's style by hash
        assert h["X-Content-Type-Options"] == "nosniff"
        assert h["X-Frame-Options"] == "DENY" and h["Referrer-Policy"] == "no-referrer"


def test_websocket_from_a_foreign_origin_is_refused(rig):
    leader, xr = rig
    from websockets.exceptions import InvalidStatus

    refused = xr.refused
    with pytest.raises(InvalidStatus) as err:
        with connect(ws_url(xr), ssl=tls(xr), open_timeout=30,
                     origin="https://evil.example"):
            pass
    assert err.value.response.status_code == 403
    assert xr.refused == refused + 1
    # The page's own origin is accepted (a browser on the leader's page sends exactly this).
    with connect(ws_url(xr), ssl=tls(xr), open_timeout=30,
                 origin=f"https://127.0.0.1:{xr.port}") as ws:
        assert json.loads(ws.recv(timeout=10))["t"] == "hello"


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
        assert hello["palette"] is None        # default: the page keeps its own colours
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


def test_headset_frame_times_drive_the_speed_check(rig):
    """Frames held back by a stall and delivered in one burst are judged on the page's frame
    times: a 0.2 m/s move at 5 Hz with a 0.6 s gap stays grasped, a 2.5 m/s move at 72 Hz
    faults "too fast". (Judged on arrival, both bursts would read as one fast jump.)"""
    leader, xr = rig
    ee = leader.status().ee
    p0, q = frames.world_to_xr(frames.se3_from_pos_wxyz(ee.position, ee.wxyz))
    t0 = time.monotonic()

    def page_ms() -> float:            # the page's performance.now(), on its own clock
        return (time.monotonic() - t0) * 1000.0 + 5000.0

    with connect(ws_url(xr), ssl=tls(xr), open_timeout=30) as ws:
        ws.recv(timeout=20)
        ws.send(input_msg(1, right=hand(p0, q, a=False), ms=page_ms()))
        ws.send(input_msg(2, right=hand(p0, q, a=True), ms=page_ms()))
        wait_for(lambda: leader.status().sphere == "GRASPED", 5, "GRASPED")
        def handled() -> int:   # applied, or replaced by a newer pose, or refused stale
            c = leader.input_counts()
            return c["applied"] + c["coalesced"] + c["refused"] if c["pending"] == 0 else -1

        before = handled()
        start = page_ms()
        time.sleep(1.8)                                # the frames below happen meanwhile...
        ms = start
        for k in range(1, 6):                          # 4 cm per 0.2 s, a 0.6 s gap after 2
            ms += 200.0 + (600.0 if k == 3 else 0.0)
            ws.send(input_msg(2 + k, right=hand(p0 + [0.04 * k, 0, 0], q, a=True), ms=ms))
        wait_for(lambda: handled() >= before + 5, 5, "the slow burst")
        st = leader.status()
        assert st.sphere == "GRASPED", st.fault_reason
        p1, start = p0 + [0.2, 0, 0], page_ms()
        time.sleep(0.3)                                # ... and are delivered together
        for k in range(1, 15):                         # 2.5 m/s, 72 frames per second
            ms = start + k * 1000.0 / 72
            ws.send(input_msg(10 + k, right=hand(p1 + [2.5 * k / 72, 0, 0], q, a=True), ms=ms))
        st = wait_for(lambda: leader.status() if leader.status().sphere == "FAULT" else None, 5,
                      "FAULT")
        assert st.fault_reason.startswith("too fast") and st.velocity_fault, st.fault_reason
        ws.send(input_msg(30, right=hand(p1, q, a=False), ms=page_ms()))
        wait_for(lambda: leader.status().operator is None, 5, "released")
    leader.submit(InputEvent(source="test:setup", realign=True))   # back where the follower is
    leader.submit(InputEvent(source="test:setup"))
    wait_aligned(leader)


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
    assert xr.closes[-1] == "the server closed it (1012 'test restart')"


def test_every_close_is_logged_with_its_cause(rig, caplog):
    """A page that says goodbye, and one whose TCP connection just ends (no close frame): both
    release the grasp, and the log says which happened; only the second is a warning."""
    _, xr = rig
    caplog.set_level("INFO", logger="ar_puppeteer.xr")
    with connect(ws_url(xr), ssl=tls(xr), open_timeout=30) as ws:
        ws.recv(timeout=20)
        n = len(xr.closes)
    wait_for(lambda: len(xr.closes) > n, 5, "the close recorded")
    assert xr.closes[-1] == "the page closed it (1000)"
    ws = connect(ws_url(xr), ssl=tls(xr), open_timeout=30)
    ws.recv(timeout=20)
    n = len(xr.closes)
    ws.socket.shutdown(socket.SHUT_RDWR)      # gone without a closing handshake
    ws.socket.close()
    wait_for(lambda: len(xr.closes) > n, 10, "the drop recorded")
    assert xr.closes[-1].startswith("the connection dropped without a closing handshake (1006")
    lines = [(r.levelname, r.getMessage()) for r in caplog.records if "disconnected" in r.getMessage()]
    assert lines[-2][0] == "INFO" and lines[-2][1].endswith("the page closed it (1000)")
    assert lines[-1][0] == "WARNING" and "(its grasp is released)" in lines[-1][1]
    assert "without a closing handshake" in lines[-1][1]


def test_banner_prints_url_with_token_and_qr(rig, tmp_path):
    import io

    leader, xr = rig
    out = io.StringIO()
    xr._out = out
    xr.print_banner()
    text = out.getvalue()
    assert f"https://127.0.0.1:{xr.port}/?token={xr.token}" in text
    assert "\u2588" in text or "\u2580" in text  # the QR code's block characters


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


def test_20000_malformed_inputs_over_zenoh_and_websocket_are_counted(rig, capfd, caplog):
    """10,000 malformed `leader/input` samples and 10,000 malformed headset messages (huge
    integers, nesting 1000 deep, UTF-16 and BOMs, `v` not the integer 1, `"ho\\n"` sources,
    and every other reason): each one counted, no traceback, and the leader still works."""
    import logging

    import zenoh
    from malformed import headset_messages, leader_inputs

    leader, xr = rig
    caplog.set_level(logging.WARNING)
    zenoh_bad, ws_bad = leader_inputs(10_000), headset_messages(10_000)
    before_leader = sum(leader.status().rejected.values())
    before_xr = sum(xr.rejected.values())
    session = open_session(leader.link_config)
    pub = session.declare_publisher(leader.keys.leader_input,
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        # max_queue=None: the statuses this client does not read while it floods are buffered,
        # so its reader keeps answering the server's keep-alive pings however long it takes.
        with connect(ws_url(xr), ssl=tls(xr), open_timeout=30, max_queue=None) as ws:
            ws.recv(timeout=20)
            for a, b in zip(zenoh_bad, ws_bad):
                pub.put(a)
                ws.send(b)
            wait_for(lambda: sum(xr.rejected.values()) - before_xr >= len(ws_bad), 60,
                     "every headset message counted")
        wait_for(lambda: sum(leader.status().rejected.values()) - before_leader
                 >= len(zenoh_bad), 60, "every leader/input sample counted")
        assert sum(xr.rejected.values()) - before_xr == len(ws_bad)
        assert sum(leader.status().rejected.values()) - before_leader == len(zenoh_bad)
        # Still alive: a valid event is applied and the status keeps being rebuilt.
        applied, seq = leader.status().events_applied, leader.status().seq
        pub.put('{"v": 1, "source": "after", "gripper": 0.5}')
        wait_for(lambda: leader.status().events_applied > applied, 10, "a valid event applied")
        assert leader.status().seq > seq and leader._thread.is_alive()
    finally:
        pub.undeclare()
        session.close()
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err
    assert not [r for r in caplog.records if r.exc_info], [r.getMessage() for r in caplog.records]


def test_close_cause_names_who_closed_and_the_keepalive():
    from ar_puppeteer.inputs.xr.server import PING_TIMEOUT_S, close_cause
    from websockets.frames import Close

    ping = close_cause(None, Close(1011, "keepalive ping timeout"), False)
    assert ping.startswith("the server closed it (1011 'keepalive ping timeout'): no answer to "
                           f"its ping within {PING_TIMEOUT_S:.0f} s")
    assert close_cause(Close(1001, ""), Close(1001, ""), True) == "the page closed it (1001)"
    assert close_cause(Close(1000, ""), Close(1001, "bye"), False) == \
        "the server closed it (1001 'bye')"
    assert PING_TIMEOUT_S >= 20.0      # a page starved for seconds is not dropped
