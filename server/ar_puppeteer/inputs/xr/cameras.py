"""Camera images for the headset page, on its existing WebSocket.

Each connection gets the newest frame of the one camera its page shows, as a binary message:
a little-endian uint32 header length, a JSON header, then the JPEG as the camera sent it (the
page decodes it with `createImageBitmap`, off its render loop; the leader decodes nothing).
Header: `{"t": "camera", "name", "seq", "age_ms" (capture to send, the leader's clock),
"rate_hz" (arrival rate), "names" (every camera, sorted)}`.

Latest only, at a bounded rate: a connection's sender waits for a new frame, sends it, and
waits for the socket to take it (websockets' `send` returns once the bytes are written or
buffered under its high-water mark) and for the rate bound (`max_hz`) before it takes the
newest frame again: frames that arrive meanwhile are skipped, never queued.

The page picks its camera with `{"t": "camera", "name": "<camera>", "seq", "ms"}` (the right
thumbstick press cycles through `names`); until then it gets the first camera. The leader
subscribes to the cameras only while a headset page is connected (`LiveCameras.acquire`).
"""

from __future__ import annotations

import asyncio
import json
import struct

from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.inputs.events import (BAD_TYPE, BAD_VALUE, NOT_AN_OBJECT, InputEventError, check_keys,
                                        loads_untrusted)
from ar_puppeteer.wire.keys import camera_name

MAX_HZ = 15.0          # images per second per headset connection, at most
_PREFIX = '{"t":"camera"'
_U32 = struct.Struct("<I")


def frame_message(frame, names: tuple[str, ...], now_ns: int | None = None) -> bytes:
    header = json.dumps({"t": "camera", "name": frame.name, "seq": frame.seq,
                         "age_ms": round(frame.age_s(now_ns) * 1e3, 1),
                         "rate_hz": round(frame.rate_hz, 1), "names": list(names)},
                        separators=(",", ":")).encode()
    return b"".join((_U32.pack(len(header)), header, frame.jpeg))


def parse_choice(raw) -> str | None:
    """The camera a page message asks for, None if the message is not a camera choice; a
    malformed choice raises InputEventError (counted by the server like any bad message)."""
    if not isinstance(raw, str) or not raw.startswith(_PREFIX):
        return None
    obj = loads_untrusted(raw)
    if not isinstance(obj, dict):
        raise InputEventError(NOT_AN_OBJECT, "camera choice must be a JSON object")
    check_keys(obj, ("t", "name", "seq", "ms"), "camera choice")
    name = obj.get("name")
    if not isinstance(name, str):
        raise InputEventError(BAD_TYPE, "camera choice: name must be a string")
    try:
        return camera_name(name)
    except ConfigError as exc:
        raise InputEventError(BAD_VALUE, str(exc)) from None


class XrCameras:
    """The headset's camera senders; `cameras` is the leader's `LiveCameras` (None: no images)."""

    def __init__(self, cameras, max_hz: float = MAX_HZ):
        self.cameras, self.max_hz = cameras, float(max_hz)
        self.choice: dict[int, str] = {}       # connection id -> camera its page shows
        self.sent = 0                          # images sent, every connection (tests, bench)

    def on_message(self, conn_id: int, raw) -> bool:
        """True if `raw` was a camera choice (then the caller is done with it)."""
        name = parse_choice(raw)
        if name is None:
            return False
        self.choice[conn_id] = name
        return True

    def pick(self, conn_id: int, frames: dict):
        name = self.choice.get(conn_id)
        if name not in frames:
            name = min(frames) if frames else None
        return frames.get(name)

    async def run(self, ws, conn_id: int) -> None:
        """Send this connection its camera until cancelled (the connection's task)."""
        if self.cameras is None:
            return
        loop = asyncio.get_running_loop()
        new = asyncio.Event()

        def wake() -> None:
            try:
                loop.call_soon_threadsafe(new.set)
            except RuntimeError:      # the loop is closing
                pass
        self.cameras.add_listener(wake)
        self.cameras.acquire()
        last = None
        try:
            while True:
                await new.wait()
                new.clear()
                t0 = loop.time()
                frames = self.cameras.snapshot()
                frame = self.pick(conn_id, frames)
                if frame is not None and (frame.name, frame.seq) != last:
                    await ws.send(frame_message(frame, tuple(sorted(frames))))
                    last = (frame.name, frame.seq)
                    self.sent += 1
                    await asyncio.sleep(max(0.0, 1.0 / self.max_hz - (loop.time() - t0)))
        except asyncio.CancelledError:
            raise
        except Exception:
            return          # the socket is gone; the reader's finally cleans up
        finally:
            self.cameras.remove_listener(wake)
            self.cameras.release()
            self.choice.pop(conn_id, None)
