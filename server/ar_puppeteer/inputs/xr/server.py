"""The headset's server: the WebXR page, its assets and its WebSocket on ONE HTTPS port.

One port and one certificate, so the single "proceed" a Quest user clicks for the page also
covers the WebSocket (the Quest browser does not ask again for a second port). The server runs
its own asyncio loop in its own thread, owned and stopped by `XrServer` (a context manager), and
shares the leader only through `Leader.submit()` (enqueue) and `Leader.status()` (a snapshot),
so headset input takes exactly the desktop path.

Protocol (JSON text frames, v1), page -> server, once per XR frame:

    {"t": "input", "seq": 17, "ms": 12345.6,
     "right": {"p": [x, y, z], "q": [x, y, z, w], "trigger": 0.8, "a": true, "b": false} | null,
     "left":  {"p": [x, y, z], "q": [x, y, z, w], "x": false} | null}

Poses are the controllers' grip poses in the page's XR reference space (`local-floor`: +Y up,
metres, xyzw). The server converts them with `frames.xr_to_world` (the one conversion place) and
submits `InputEvent(source="xr:<conn>", pose, grasp=right.a, place=<B rising edge>,
realign=<left X rising edge>, gripper=right.trigger)`. A dropped socket submits
`InputEvent(disconnect=True)` so its grasp is released. Every message is validated; a bad one is
counted by reason and ignored, and the connection stays up.

Server -> page: `{"t": "hello", ...}` once (robot, link names, mesh URL, sphere radius), then
`{"t": "status", ...}` at `status_hz`: the leader status fields the page shows, plus the arm's and
the ghost's link poses and the sphere and base already in XR coordinates, so the page does no
kinematics and no frame conversion. A wrong or missing token: HTTP 403 for the page, and the
WebSocket is closed with code 4403 and a reason the page displays.
"""

from __future__ import annotations

import asyncio
import gzip
import hmac
import itertools
import json
import math
import mimetypes
import secrets
import ssl
import sys
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np
import pinocchio as pin

from ar_puppeteer.core import frames
from ar_puppeteer.core.config import RobotConfig, load_robot
from ar_puppeteer.core.errors import ArPuppeteerError
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.inputs.xr import certs
from ar_puppeteer.render.assets import load_meshes

WEB_DIST = Path(__file__).resolve().parents[2] / "web_dist"   # ar_puppeteer/web_dist
PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 4096
POSITION_LIMIT_M = 100.0
QUAT_NORM_TOL = 1e-2
CLOSE_BAD_TOKEN = 4403
WS_PATH = "/ws"

# Reason codes for ignored page messages (counted per server, shown on the page).
BINARY = "binary"
TOO_LARGE = "too_large"
MALFORMED_JSON = "malformed_json"
BAD_SHAPE = "bad_shape"
BAD_TYPE = "bad_type"
NOT_FINITE = "not_finite"
OUT_OF_RANGE = "out_of_range"
NON_UNIT_QUATERNION = "non_unit_quaternion"
SUBMIT_FAILED = "submit_failed"


HEADSET_TASK = "headset demonstration"  # task text when Y starts the first episode

class XrServerError(ArPuppeteerError):
    """The XR server could not start (port in use, no page build, bad certificate)."""


class XrMessageError(ArPuppeteerError):
    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class Hand:
    position: tuple[float, float, float]   # XR reference space, m
    quat_xyzw: tuple[float, float, float, float]
    trigger: float = 0.0                    # 0..1
    a: bool = False                         # right A / left X (buttons[4])
    b: bool = False                         # right B / left Y (buttons[5])


@dataclass(frozen=True)
class XrInput:
    seq: int
    ms: float
    right: Hand | None
    left: Hand | None


def _finite_list(value, n: int, what: str) -> list[float]:
    if not isinstance(value, list) or len(value) != n:
        raise XrMessageError(BAD_SHAPE, f"{what} must be a list of {n} numbers")
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
        raise XrMessageError(BAD_TYPE, f"{what} must contain only numbers")
    if not all(math.isfinite(v) for v in value):
        raise XrMessageError(NOT_FINITE, f"{what} contains NaN or inf")
    return [float(v) for v in value]


_HAND_KEYS = {"right": ("p", "q", "trigger", "a", "b"), "left": ("p", "q", "trigger", "x", "y")}


def _hand(obj, side: str) -> Hand | None:
    if obj is None:
        return None
    if not isinstance(obj, dict):
        raise XrMessageError(BAD_TYPE, f"{side} must be an object or null")
    extra = sorted(set(obj) - set(_HAND_KEYS[side]))
    if extra:
        raise XrMessageError(BAD_SHAPE, f"unknown {side} keys {extra}; valid: {list(_HAND_KEYS[side])}")
    p = _finite_list(obj.get("p"), 3, f"{side}.p")
    q = _finite_list(obj.get("q"), 4, f"{side}.q")
    if max(abs(v) for v in p) > POSITION_LIMIT_M:
        raise XrMessageError(OUT_OF_RANGE, f"{side}.p is beyond {POSITION_LIMIT_M} m")
    norm = math.sqrt(sum(v * v for v in q))
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        raise XrMessageError(NON_UNIT_QUATERNION, f"{side}.q has norm {norm:.4f}, expected 1")
    trigger = obj.get("trigger", 0.0)
    if isinstance(trigger, bool) or not isinstance(trigger, (int, float)):
        raise XrMessageError(BAD_TYPE, f"{side}.trigger must be a number")
    if not math.isfinite(trigger):
        raise XrMessageError(NOT_FINITE, f"{side}.trigger is NaN or inf")
    if not 0.0 <= trigger <= 1.0:
        raise XrMessageError(OUT_OF_RANGE, f"{side}.trigger {trigger} outside [0, 1]")
    first, second = ("a", "b") if side == "right" else ("x", "y")
    buttons = []
    for name in (first, second):
        value = obj.get(name, False)
        if not isinstance(value, bool):
            raise XrMessageError(BAD_TYPE, f"{side}.{name} must be true or false")
        buttons.append(value)
    return Hand(tuple(p), tuple(v / norm for v in q), float(trigger), buttons[0], buttons[1])


def parse_input(raw: str | bytes) -> XrInput:
    """Validate one page message; raises XrMessageError with a reason code."""
    if isinstance(raw, (bytes, bytearray)):
        raise XrMessageError(BINARY, "binary frames are not part of the protocol")
    if len(raw) > MAX_MESSAGE_BYTES:
        raise XrMessageError(TOO_LARGE, f"message is {len(raw)} chars, limit {MAX_MESSAGE_BYTES}")
    try:
        obj = json.loads(raw)
    except ValueError as exc:
        raise XrMessageError(MALFORMED_JSON, f"not JSON: {exc}") from None
    if not isinstance(obj, dict) or obj.get("t") != "input":
        raise XrMessageError(BAD_SHAPE, 'expected an object with "t": "input"')
    extra = sorted(set(obj) - {"t", "seq", "ms", "right", "left"})
    if extra:
        raise XrMessageError(BAD_SHAPE, f"unknown keys {extra}; valid: t, seq, ms, right, left")
    seq, ms = obj.get("seq", 0), obj.get("ms", 0.0)
    if isinstance(seq, bool) or not isinstance(seq, int):
        raise XrMessageError(BAD_TYPE, "seq must be an integer")
    if isinstance(ms, bool) or not isinstance(ms, (int, float)) or not math.isfinite(ms):
        raise XrMessageError(BAD_TYPE, "ms must be a finite number")
    return XrInput(seq, float(ms), _hand(obj.get("right"), "right"), _hand(obj.get("left"), "left"))


class LinkPoser:
    """Link poses of the full URDF model (fingers included) in XR coordinates, for the page."""

    def __init__(self, config: RobotConfig, links: tuple[str, ...]):
        self.model = pin.buildModelFromUrdf(str(config.urdf_path))
        self.data = self.model.createData()
        self.links = links
        self.frame_ids = []
        for name in links:
            if not self.model.existFrame(name):
                raise XrServerError(f"mesh link '{name}' is not a frame of {config.urdf_path.name}")
            self.frame_ids.append(self.model.getFrameId(name))
        self.arm_idx = [self.model.joints[self.model.getJointId(j)].idx_q for j in config.arm_joints]
        # Every other 1-DoF joint (the fingers, mimic or not) shows the gripper opening.
        arm = set(config.arm_joints)
        self.finger = [(self.model.joints[i].idx_q, self.model.lowerPositionLimit[self.model.joints[i].idx_q],
                        self.model.upperPositionLimit[self.model.joints[i].idx_q])
                       for i in range(1, self.model.njoints)
                       if self.model.names[i] not in arm and self.model.joints[i].nq == 1]
        self.q = pin.neutral(self.model)
        self._cache: dict[bytes, list[float]] = {}

    def poses(self, q_arm, gripper_m: float, base: pin.SE3) -> list[float]:
        """Flat [px, py, pz, qx, qy, qz, qw] per link, XR reference space, rounded to 0.01 mm.

        Vectorised and cached on its inputs: it runs in the leader's process at the status rate,
        and time spent here is taken from the owner loop (the GIL).
        """
        q = self.q.copy()
        q[self.arm_idx] = np.asarray(q_arm, dtype=float)
        for idx, lo, hi in self.finger:
            q[idx] = min(max(float(gripper_m), lo), hi)
        key = q.tobytes() + base.homogeneous.tobytes()
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        pin.framesForwardKinematics(self.model, self.data, q)
        local = np.stack([self.data.oMf[fid].homogeneous for fid in self.frame_ids])
        out = np.round(frames.world_to_xr_objects(base.homogeneous @ local), 5).ravel().tolist()
        if len(self._cache) >= 8:
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = out
        return out


def _pose_xr(pose_j: dict) -> dict:
    """A status pose (world, wxyz) as the XR transform of a Z-up object placed there."""
    p, quat = frames.world_to_xr_object(frames.se3_from_pos_wxyz(pose_j["position"], pose_j["wxyz"]))
    return {"p": [round(float(v), 5) for v in p], "q": [round(float(v), 6) for v in quat]}


_STATUS_KEYS = ("seq", "t_ns", "connection", "message", "sphere", "sphere_radius_m",
                "fault_reason", "grasped", "streaming", "locked", "lock_reasons", "diverged",
                "comms_lost", "follower_present", "operator", "gripper_m", "command_gripper_m",
                "commands_sent", "follower_latency_ms", "recording")


class XrServer:
    """HTTPS + WSS server for the WebXR page, sharing one `Leader` (see the module docstring).

    `port=0` binds a free port (tests); `.port`, `.url` and `.token` tell where it listens.
    """

    def __init__(self, leader, host: str = "0.0.0.0", port: int = 8443,
                 cert: str | Path | None = None, key: str | Path | None = None,
                 token: str | None = None, *, robot: RobotConfig | None = None,
                 cert_dir: str | Path | None = None, cache_dir: str | Path | None = None,
                 web_dir: str | Path | None = None, status_hz: float = 60.0,
                 announce: bool = True, out: TextIO | None = None):
        if not 1.0 <= status_hz <= 240.0:
            raise XrServerError(f"status_hz {status_hz} outside [1, 240]")
        self.leader = leader
        self.host = host
        self.port = int(port)
        self.token = token or secrets.token_urlsafe(18)
        self.status_hz = float(status_hz)
        self.announce = announce
        self._out = out
        self._cert_args = (cert, key, cert_dir)
        self._cache_dir = cache_dir
        self._web_dir = Path(web_dir) if web_dir is not None else WEB_DIST
        self._robot = robot
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self.rejected: dict[str, int] = {}
        self.last_rejection: str | None = None
        self.messages_in = 0
        self.events_submitted = 0
        self.connections = 0          # open WebSocket connections
        self.refused = 0              # connections refused for the token
        self.last_input: dict[str, XrInput] = {}   # source -> newest valid message
        self.cert_info: certs.CertInfo | None = None
        self._status_cache: tuple[int, dict] | None = None
        self._sockets: set = set()   # open WebSocket connections (loop thread only)

    # ---------------------------------------------------------------- lifecycle
    def __enter__(self) -> "XrServer":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        if self._thread is not None:
            raise XrServerError("XrServer already started")
        index = self._web_dir / "index.html"
        if not index.is_file():
            raise XrServerError(f"no page build at {self._web_dir}: reinstall the package "
                                "(`pip install -e .` runs `npm ci && npm run build` in web/)")
        cert, key, cert_dir = self._cert_args
        self.cert_info = certs.ensure_cert(cert, key, directory=cert_dir)
        self._ssl = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        self._ssl.load_cert_chain(self.cert_info.cert_path, self.cert_info.key_path)
        config = self._robot or getattr(getattr(self.leader, "robot", None), "config", None)
        if not isinstance(config, RobotConfig):
            config = load_robot(self.leader.status().robot)
        self.robot = config
        meshes = load_meshes(config, self._cache_dir)
        self.mesh_links = meshes.links
        self._poser = LinkPoser(config, meshes.links)
        self._files = self._load_files(meshes.glb, meshes.path.stem)
        self._thread = threading.Thread(target=self._run, name="xr-server", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None or not self._ready.is_set():
            self.stop()
            raise XrServerError(f"XR server could not listen on {self.host}:{self.port}: "
                                f"{self._error or 'timed out'}")
        if self.announce:
            self.print_banner()

    def stop(self) -> None:
        """Close every connection (their grasps are released) and end the thread."""
        thread, loop = self._thread, self._loop
        if thread is None:
            return
        if loop is not None and self._stop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:
                pass  # loop already finished
        thread.join(10.0)
        self._thread = None

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # reported to start(); the thread must not die silently
            self._error = exc
            self._ready.set()

    async def _main(self) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with serve(self._handle, self.host, self.port, ssl=self._ssl,
                         process_request=self._process_request, max_size=MAX_MESSAGE_BYTES * 4,
                         compression=None, ping_interval=5, ping_timeout=10,
                         server_header="ar-puppeteer") as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()
            server.close(close_connections=True)
            await server.wait_closed()

    def drop_connections(self, code: int = 1012, reason: str = "leader restarting") -> None:
        """Close every page's socket (the pages reconnect; their grasps are released)."""
        loop = self._loop
        if loop is None or loop.is_closed():
            return

        async def close_all():
            await asyncio.gather(*(ws.close(code, reason) for ws in list(self._sockets)),
                                 return_exceptions=True)

        asyncio.run_coroutine_threadsafe(close_all(), loop).result(5.0)

    # ---------------------------------------------------------------- addresses
    @property
    def urls(self) -> list[str]:
        """Page URLs with the token: LAN addresses first, then localhost (adb reverse)."""
        if self.host in ("0.0.0.0", "", "::"):
            hosts = certs.lan_ips() + ["localhost"]
        elif self.host.startswith("127.") or self.host in ("localhost", "::1"):
            hosts = [self.host, "localhost"] if self.host != "localhost" else ["localhost"]
        else:
            hosts = [self.host]
        return [f"https://{h}:{self.port}/?token={self.token}" for h in hosts]

    @property
    def url(self) -> str:
        return self.urls[0]

    def print_banner(self) -> None:
        import qrcode

        out = self._out or sys.stdout
        lines = ["", "Headset (Meta Quest browser): open", *[f"  {u}" for u in self.urls]]
        if self.host.startswith("127.") or self.host in ("localhost", "::1"):
            lines.append(f"  (loopback only: over USB run `adb reverse tcp:{self.port} "
                         f"tcp:{self.port}`; for Wi-Fi start with --xr-host 0.0.0.0)")
        if self.cert_info is not None and self.cert_info.generated:
            lines.append(f"  (new self-signed certificate {self.cert_info.cert_path}: accept it once "
                         "on the headset, see docs/headset.md)")
        out.write("\n".join(lines) + "\n")
        qr = qrcode.QRCode(border=1)
        qr.add_data(self.url)
        qr.make(fit=True)
        qr.print_ascii(out=out, invert=True)
        out.flush()

    # ---------------------------------------------------------------- HTTP
    def _load_files(self, glb: bytes, glb_name: str) -> dict[str, tuple[bytes, bytes | None, str]]:
        files: dict[str, tuple[bytes, bytes | None, str]] = {}
        for path in sorted(self._web_dir.rglob("*")):
            if path.is_file():
                rel = "/" + path.relative_to(self._web_dir).as_posix()
                ctype = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
                if path.suffix == ".js":
                    ctype = "text/javascript"
                body = path.read_bytes()
                files[rel] = (body, gzip.compress(body, 6) if len(body) > 1024 else None, ctype)
        self.mesh_url = f"/robot.glb?v={glb_name}"
        files["/robot.glb"] = (glb, gzip.compress(glb, 6), "model/gltf-binary")
        return files

    def asset_bytes(self) -> dict[str, int]:
        """Uncompressed bytes per served file (the page budget)."""
        return {name: len(body) for name, (body, _, _) in self._files.items()}

    def _token_ok(self, path: str) -> bool:
        query = urllib.parse.parse_qs(urllib.parse.urlsplit(path).query)
        given = query.get("token", [""])[0]
        return bool(given) and hmac.compare_digest(given.encode(), self.token.encode())

    def _process_request(self, connection, request):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        path = urllib.parse.urlsplit(request.path).path
        if path == WS_PATH:
            return None  # the WebSocket handshake; the token is checked in _handle
        if path in ("/", "/index.html"):
            if not self._token_ok(request.path):
                self.refused += 1
                return connection.respond(403, (
                    "403 Forbidden: this page needs the leader's token. Open the URL the leader "
                    "printed at start (https://<host>:<port>/?token=...).\n"))
            path = "/index.html"
        entry = self._files.get(path)
        if entry is None:
            return connection.respond(404, f"404 Not Found: {path}\n")
        body, gz, ctype = entry
        headers = Headers([("Content-Type", ctype), ("Connection", "close"),
                           ("Cache-Control", "no-cache"),
                           ("Cross-Origin-Opener-Policy", "same-origin")])
        if gz is not None and "gzip" in request.headers.get("Accept-Encoding", ""):
            body = gz
            headers["Content-Encoding"] = "gzip"
        headers["Content-Length"] = str(len(body))
        return Response(200, "OK", headers, body)

    # ---------------------------------------------------------------- WebSocket
    def _reject(self, code: str, message: str) -> None:
        with self._lock:
            self.rejected[code] = self.rejected.get(code, 0) + 1
            self.last_rejection = f"{code}: {message}"

    async def _handle(self, ws) -> None:
        if not self._token_ok(ws.request.path):
            self.refused += 1
            await ws.close(CLOSE_BAD_TOKEN, "wrong or missing token: open the URL the leader printed")
            return
        conn = next(self._ids)
        source = f"xr:{conn}"
        self.connections += 1
        self._sockets.add(ws)
        state = {"b": False, "x": False, "y": False, "echo": None}
        await ws.send(json.dumps({
            "t": "hello", "v": PROTOCOL_VERSION, "conn": conn, "source": source,
            "robot": self.robot.name, "links": list(self.mesh_links), "mesh": self.mesh_url,
            "sphere_radius_m": self.robot.sphere_radius_m, "status_hz": self.status_hz}))
        sender = asyncio.create_task(self._send_status(ws, state))
        try:
            async for raw in ws:
                self.messages_in += 1
                try:
                    msg = parse_input(raw)
                except XrMessageError as exc:
                    self._reject(exc.code, str(exc))
                    continue
                state["echo"] = (msg.seq, msg.ms)
                self.last_input[source] = msg
                self._submit(self._event(source, msg, state))
        except Exception:  # a torn connection ends here like a clean close
            pass
        finally:
            sender.cancel()
            self._sockets.discard(ws)
            self.connections -= 1
            self.last_input.pop(source, None)
            self._submit(InputEvent(source=source, disconnect=True))

    def _event(self, source: str, msg: XrInput, state: dict) -> InputEvent:
        right, left = msg.right, msg.left
        b = bool(right and right.b)
        x = bool(left and left.a)
        y = bool(left and left.b)
        place, realign, record = b and not state["b"], x and not state["x"], y and not state["y"]
        state["b"], state["x"], state["y"] = b, x, y
        pose = frames.xr_to_world(right.position, right.quat_xyzw) if right is not None else None
        return InputEvent(source=source, pose=pose, grasp=bool(right and right.a),
                          place=place and pose is not None, realign=realign,
                          gripper=right.trigger if right is not None else None,
                          **(self._record_toggle() if record else {}))

    def _record_toggle(self) -> dict:
        """Left Y starts an episode (task: the last one recorded, or HEADSET_TASK) or stops it."""
        rec = self.leader.status().recording or {}
        if rec.get("active"):
            return {"record": "stop"}
        return {"record": "start", "task": rec.get("task") or HEADSET_TASK}

    def _submit(self, event: InputEvent) -> None:
        try:
            result = self.leader.submit(event)
        except Exception as exc:  # the leader refused it (validation, queue): count, go on
            self._reject(SUBMIT_FAILED, str(exc))
            return
        if result is False:
            self._reject(SUBMIT_FAILED, "leader queue refused the event")
            return
        self.events_submitted += 1

    def status_message(self) -> dict:
        """The leader status as the page gets it (cached per leader snapshot)."""
        st = self.leader.status()
        cached = self._status_cache
        if cached is not None and cached[0] == st.seq:
            return cached[1]
        d = st.to_dict()
        base = frames.se3_from_pos_wxyz(d["base"]["position"], d["base"]["wxyz"])
        msg = {k: d.get(k) for k in _STATUS_KEYS}
        msg["t"] = "status"
        msg["arm"] = self._poser.poses(d["q"], d["gripper_m"], base)
        fq = d.get("follower_q")
        fg = d.get("follower_gripper_m")
        msg["ghost"] = (None if fq is None else
                        self._poser.poses(fq, d["gripper_m"] if fg is None else fg, base))
        msg["ghost_ok"] = bool(fq is not None and not d.get("diverged") and not d.get("comms_lost"))
        msg["base_xr"] = _pose_xr(d["base"])
        msg["sphere_xr"] = _pose_xr(d["ee"])
        self._status_cache = (st.seq, msg)
        return msg

    async def _send_status(self, ws, state: dict) -> None:
        period = 1.0 / self.status_hz
        last = None
        try:
            while True:
                t0 = time.monotonic()
                msg = dict(self.status_message())
                echo = state["echo"]
                key = (msg["seq"], echo)
                if key != last:
                    if echo is not None:
                        msg["echo"] = {"seq": echo[0], "ms": echo[1]}
                    msg["ignored"] = sum(self.rejected.values())
                    await ws.send(json.dumps(msg, separators=(",", ":")))
                    last = key
                await asyncio.sleep(max(0.0, period - (time.monotonic() - t0)))
        except asyncio.CancelledError:
            raise
        except Exception:
            return  # the socket is gone; the reader's finally releases the grasp
