"""The headset's server: the WebXR page, its assets and its WebSocket on ONE HTTPS port.

One port and one certificate, so the single "proceed" a Quest user clicks for the page also
covers the WebSocket (the Quest browser does not ask again for a second port). The server runs
its own asyncio loop in its own thread, owned and stopped by `XrServer` (a context manager), and
shares the leader only through `Leader.submit()` (enqueue) and `Leader.status()` (a snapshot),
so headset input takes exactly the desktop path. It is one of the three `InputDevice`s.

What travels on the socket: inputs/xr/protocol.py. Files and headers: inputs/xr/http.py. Every
page message is validated; a bad one is counted by reason and ignored, and the connection stays
up. A dropped socket submits `InputEvent(disconnect=True)` so its grasp is released. A wrong or
missing token: HTTP 403 for the page, and the WebSocket is closed with code 4403 and a reason
the page displays.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import secrets
import ssl
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from websockets.exceptions import ConnectionClosed

from ar_puppeteer.core.config import RobotConfig, load_robot
from ar_puppeteer.core.errors import ArPuppeteerError
from ar_puppeteer.inputs.base import InputDevice
from ar_puppeteer.inputs.events import InputEvent, InputEventError
from ar_puppeteer.inputs.palette import palette as get_palette
from ar_puppeteer.inputs.xr import certs, http
from ar_puppeteer.inputs.xr.cameras import XrCameras
from ar_puppeteer.inputs.xr.elbow import HandleRoute
from ar_puppeteer.inputs.xr.protocol import (
    CLOSE_BAD_TOKEN,
    MAX_MESSAGE_BYTES,
    PROTOCOL_VERSION,
    Buttons,
    PageClock,
    XrInput,
    event_from_input,
    objects_xr,
    parse_input,
    scene_key,
    scene_message,
    status_message,
)
from ar_puppeteer.render.assets import load_meshes
from ar_puppeteer.render.link_poses import LinkPoser

WEB_DIST = Path(__file__).resolve().parents[2] / "web_dist"   # ar_puppeteer/web_dist
# Keep-alive: a ping every 10 s, the connection given up after 30 s without its pong. A page
# starved of CPU (a busy headset or laptop) may answer late; closing it would release the
# operator's grasp for nothing. A page that really goes away closes its TCP connection (seen at
# once); only a silent loss (Wi-Fi gone) waits for the timeout, and nothing moves meanwhile: the
# leader faults a grasp whose source was silent when it speaks again.
PING_INTERVAL_S = 10.0
PING_TIMEOUT_S = 30.0
STOP_WAIT_S = 1.0      # how long a stop waits for connections to close
log = logging.getLogger("ar_puppeteer.xr")


def _peer(ws) -> str:
    addr = ws.remote_address
    return f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) and len(addr) >= 2 else str(addr)


def close_cause(rcvd, sent, rcvd_then_sent: bool | None) -> str:
    """Who ended a WebSocket and why, from its close frames (websockets' `Close` or None):
    the page (its close came first), the server (a stop, a restart, a refused token, the
    keep-alive), or neither (the TCP connection dropped without a closing handshake)."""
    def frame(close) -> str:
        return f"{close.code}" + (f" {close.reason!r}" if close.reason else "")

    if sent is not None and sent.code == 1011 and "keepalive" in (sent.reason or ""):
        return (f"the server closed it ({frame(sent)}): no answer to its ping within "
                f"{PING_TIMEOUT_S:.0f} s (page starved or network gone)")
    if rcvd is not None and (rcvd_then_sent or sent is None):
        return f"the page closed it ({frame(rcvd)})"
    if sent is not None:
        return f"the server closed it ({frame(sent)})" + (
            "" if rcvd is not None else ", the page did not answer")
    return "the connection dropped without a closing handshake (1006: TCP reset or lost)"


class XrServerError(ArPuppeteerError):
    """The XR server could not start (port in use, no page build, bad certificate)."""


@dataclass
class _Connection:
    """One page's socket state (the loop thread only)."""

    conn_id: int
    source: str
    clock: PageClock = field(default_factory=PageClock)
    buttons: Buttons = field(default_factory=Buttons)
    route: HandleRoute = field(default_factory=HandleRoute)   # grasp sphere or elbow handle
    echo: tuple[int, float] | None = None      # (seq, ms) of the newest valid message
    scene_key: str | None = None               # the placement whose bodies this page has
    # (None: no world; a page never hears of scenes unless its follower has one)


class XrServer(InputDevice):
    """HTTPS + WSS server for the WebXR page, sharing one `Leader` (see the module docstring).

    `port=0` binds a free port (tests); `.port`, `.url` and `.token` tell where it listens.
    """

    source_prefix = "xr:"

    def __init__(self, leader, host: str = "0.0.0.0", port: int = 8443,
                 cert: str | Path | None = None, key: str | Path | None = None,
                 token: str | None = None, *, robot: RobotConfig | None = None,
                 cert_dir: str | Path | None = None, cache_dir: str | Path | None = None,
                 web_dir: str | Path | None = None, status_hz: float = 60.0,
                 announce: bool = True, out: TextIO | None = None, palette: str = "default"):
        if not 1.0 <= status_hz <= 240.0:
            raise XrServerError(f"status_hz {status_hz} outside [1, 240]")
        self.palette = get_palette(palette)
        super().__init__(leader)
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
        self._lock = threading.Lock()       # guards the counters below
        self.messages_in = 0
        self.connections = 0                # open WebSocket connections
        self.refused = 0                    # page loads and sockets refused for the token
        self.last_input: dict[str, XrInput] = {}   # source -> newest valid message
        self.cert_info: certs.CertInfo | None = None
        self._status_cache: tuple[int, dict] | None = None
        self._sockets: set = set()          # open WebSocket connections (loop thread only)
        self.closes: list[str] = []         # why each connection ended (close_cause), oldest first
        self.cameras = XrCameras(getattr(leader, "cameras", None))   # images (inputs/xr/cameras.py)

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        if self._thread is not None:
            raise XrServerError("XrServer already started")
        if not (self._web_dir / "index.html").is_file():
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
        self.mesh_url = http.digest_path("/robot.glb", meshes.glb)   # cached for good
        self._poser = LinkPoser(config, meshes.links)
        self._files = http.load_assets(self._web_dir, meshes.glb)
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

    def close(self) -> None:
        self.stop()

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
        # "::" or "" listens on every address of both families (asyncio's host=None);
        # "0.0.0.0" on every IPv4 address only.
        bind = None if self.host in ("::", "") else self.host
        # reuse_address: a restart binds the port while the previous run's connections linger
        # in TIME-WAIT (asyncio's default on POSIX, stated because a restart depends on it).
        server = await serve(self._handle, bind, self.port, ssl=self._ssl,
                             process_request=self._process_request,
                             max_size=MAX_MESSAGE_BYTES * 4, compression=None,
                             ping_interval=PING_INTERVAL_S, ping_timeout=PING_TIMEOUT_S,
                             server_header="ar-puppeteer", reuse_address=True)
        self.port = server.sockets[0].getsockname()[1]
        self._ready.set()
        await self._stop.wait()
        server.close(close_connections=True)
        # A connection still in its opening handshake (a browser's idle pre-connection) would
        # hold the stop for the whole open timeout (10 s): it is cut when the loop ends.
        try:
            await asyncio.wait_for(server.wait_closed(), STOP_WAIT_S)
        except asyncio.TimeoutError:
            log.info("headset server: connections still opening at the stop were cut")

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
            ips = certs.lan_ips()
            if self.host == "0.0.0.0":
                ips = [ip for ip in ips if ":" not in ip]
            hosts = [f"[{ip}]" if ":" in ip else ip for ip in ips] + ["localhost"]
        elif self.host.startswith("127.") or self.host in ("localhost", "::1"):
            own = f"[{self.host}]" if ":" in self.host else self.host
            hosts = [own, "localhost"] if self.host != "localhost" else ["localhost"]
        else:
            hosts = [f"[{self.host}]" if ":" in self.host else self.host]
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
    def asset_bytes(self) -> dict[str, int]:
        """Uncompressed bytes per served file (the page budget; a digest-named copy of a file
        is the same bytes under its cacheable name and is not counted twice)."""
        return {name: len(asset.body) for name, asset in self._files.items()
                if asset.cache != http.IMMUTABLE}

    def _process_request(self, connection, request):
        response, refused = http.respond(connection, request, self._files, self.token)
        if refused:
            self._count("refused")
        return response

    def _count(self, name: str, delta: int = 1) -> None:
        with self._lock:
            setattr(self, name, getattr(self, name) + delta)

    # ---------------------------------------------------------------- WebSocket
    async def _handle(self, ws) -> None:
        if not http.token_ok(ws.request.path, self.token):
            self._count("refused")
            await ws.close(CLOSE_BAD_TOKEN, "wrong or missing token: open the URL the leader printed")
            return
        conn_id = next(self._ids)
        conn = _Connection(conn_id, f"{self.source_prefix}{conn_id}")
        self._count("connections")
        self._sockets.add(ws)
        await ws.send(json.dumps(self.hello_message(conn)))
        sender = asyncio.create_task(self._send_status(ws, conn))
        opened = time.monotonic()
        log.info("headset %s connected from %s", conn.source, _peer(ws))
        closed: ConnectionClosed | None = None
        failure: Exception | None = None
        images = asyncio.create_task(self.cameras.run(ws, conn_id))
        try:
            while True:
                raw = await ws.recv()
                self.on_message(conn, raw, time.monotonic())
        except ConnectionClosed as exc:     # its close frames say who ended it and why
            closed = exc
        except Exception as exc:  # a torn connection ends here like a clean close
            failure = exc
        finally:
            sender.cancel()
            images.cancel()
            self._sockets.discard(ws)
            self._count("connections", -1)
            self.last_input.pop(conn.source, None)
            self.emit(InputEvent(source=conn.source, disconnect=True))
            self._log_close(conn, time.monotonic() - opened, closed, failure)

    def hello_message(self, conn: _Connection) -> dict:
        """The first message on a socket: the robot, its meshes and the page's settings."""
        elbow = self.leader.status().elbow      # the elbow handle (arms with an elbow_frame)
        return {
            "t": "hello", "v": PROTOCOL_VERSION, "conn": conn.conn_id, "source": conn.source,
            "robot": self.robot.name, "links": list(self.mesh_links), "mesh": self.mesh_url,
            "sphere_radius_m": self.robot.sphere_radius_m, "status_hz": self.status_hz,
            "elbow_radius_m": None if elbow is None else elbow["radius_m"],   # its grasp radius
            # null: the page keeps its own default colours (tuned for the headset)
            "palette": None if self.palette.name == "default" else self.palette.to_web()}

    def _log_close(self, conn: _Connection, open_s: float, closed, failure) -> None:
        """Every close is logged with its cause: a normal one (1000/1001) as INFO, any other
        (a drop, a keep-alive timeout, a restart) as a WARNING, since it released a grasp."""
        if closed is not None:
            cause = close_cause(closed.rcvd, closed.sent, closed.rcvd_then_sent)
            first = closed.rcvd if closed.rcvd_then_sent else closed.sent
            normal = first is not None and first.code in (1000, 1001)
        elif failure is not None:
            cause, normal = f"handler error {type(failure).__name__}: {failure}", False
        else:
            cause, normal = "the server stopped", True
        log.log(logging.INFO if normal else logging.WARNING,
                "headset %s disconnected after %.1f s (its grasp is released): %s",
                conn.source, open_s, cause)
        self.closes.append(cause)

    def receive(self, conn: _Connection, raw, arrival_s: float):
        """One page message validated and its frame time mapped onto this clock: `(msg, t_s)`,
        or True for a camera-panel message (handled), False for a refused one (counted)."""
        self._count("messages_in")
        try:
            if self.cameras.on_message(conn.conn_id, raw):
                return True
            msg = parse_input(raw)
            t_s = conn.clock.to_server(msg.ms, arrival_s)
        except InputEventError as err:
            self.reject(err)
            return False
        conn.echo = (msg.seq, msg.ms)
        self.last_input[conn.source] = msg
        return msg, t_s

    def on_message(self, conn: _Connection, raw, arrival_s: float) -> bool:
        """One page message: received (above), then submitted as this arm's event, for the
        handle the right controller is on (inputs/xr/elbow.py; the one it left gets a
        pose-less event first, so its sphere stops showing HOVER)."""
        got = self.receive(conn, raw, arrival_s)
        if isinstance(got, bool):
            return got
        msg, t_s = got
        status = self.leader.status()
        handle, clear = conn.route.pick(msg.right, status)
        if clear is not None:
            self.emit(InputEvent(source=conn.source, handle=clear, t_s=t_s))
        return self.emit(event_from_input(conn.source, msg, conn.buttons, t_s,
                                          status.recording, handle))

    def _scene_description(self) -> dict | None:
        get = getattr(self.leader, "scene_description", None)
        return get() if callable(get) else None

    def status_message(self) -> dict:
        """The leader status as the page gets it (cached per leader snapshot)."""
        st = self.leader.status()
        cached = self._status_cache
        if cached is not None and cached[0] == st.seq:
            return cached[1]
        msg = status_message(st, self._poser)
        msg["objects"] = objects_xr(st.to_dict(), self._scene_description())
        self._status_cache = (st.seq, msg)
        return msg

    async def _send_status(self, ws, conn: _Connection) -> None:
        period = 1.0 / self.status_hz
        last = None
        try:
            while True:
                t0 = time.monotonic()
                desc = self._scene_description()
                if scene_key(desc) != conn.scene_key:     # a new placement: its bodies first
                    conn.scene_key = scene_key(desc)
                    await ws.send(json.dumps(scene_message(desc), separators=(",", ":")))
                msg = dict(self.status_message())
                echo = conn.echo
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
