"""Camera images in the desktop panel: every camera on `camera/*/image`, at the rate it arrives,
with its rate and age; a dropdown picks one camera or all.

The JPEG goes to the browser as it came from the camera: viser's image element takes only
arrays (it would decode nothing but re-encode every frame), so each camera is an HTML element
holding an `<img>` with the JPEG as a data URI, and the browser decodes it. The leader decodes
no image. One thread of this view (not the leader's owner loop, not zenoh's callback thread)
takes the newest frame of each camera when one arrived and sets the element; viser keeps only
the newest update of an element per client, so a slow browser skips frames instead of
queueing them.

A frame older than `stale_after_s` is dimmed and its caption says STALE with its age (the age
keeps counting while a camera is silent). The view subscribes to the cameras only while a
browser is connected (`LiveCameras.acquire`).
"""

from __future__ import annotations

import base64
import html
import logging
import threading
import time

from ar_puppeteer.inputs.camera_frames import LiveCameras, LiveFrame

log = logging.getLogger("ar_puppeteer.leader")

ALL = "all cameras"
STALE_AFTER_S = 0.5        # a frame older than this is not shown as live
CAPTION_HZ = 4.0           # a silent camera's age is refreshed this often
_CLEARED = -2              # `_Shown.seq` of a camera whose element was emptied (not chosen)


def caption(frame: LiveFrame, now_ns: int, stale_after_s: float = STALE_AFTER_S) -> str:
    """`front · 29.9 Hz · 41 ms` (live) or `front · STALE 3.2 s` (older than the bound)."""
    age = frame.age_s(now_ns)
    if age > stale_after_s:
        return f"{frame.name} · STALE {age:.1f} s"
    return f"{frame.name} · {frame.rate_hz:.1f} Hz · {age * 1e3:.0f} ms"


def image_html(frame: LiveFrame, text: str, stale: bool) -> str:
    """One camera's element: the JPEG as a data URI (no re-encoding) and its caption. The name
    is a checked camera name (letters, digits, '_', '-'); it is escaped all the same."""
    name = html.escape(frame.name)
    data = base64.b64encode(frame.jpeg).decode("ascii")
    style = "width:100%;display:block;border-radius:4px" + (";opacity:0.35" if stale else "")
    return (f'<figure style="margin:0 0 6px 0"><img alt="camera {name}" data-camera="{name}" '
            f'data-seq="{frame.seq}" data-stale="{int(stale)}" style="{style}" '
            f'src="data:image/jpeg;base64,{data}"/>'
            f'<figcaption style="font-size:0.8em;opacity:0.8">{html.escape(text)}</figcaption></figure>')


class _Shown:
    """What one camera's element currently shows (the view thread only)."""

    def __init__(self, handle):
        self.handle = handle
        self.seq = -1
        self.text = ""
        self.caption_t = 0.0       # monotonic time of the last caption-only refresh
        self.pushed = 0            # elements sent (test and bench read it)


class ViserCameras:
    """The panel's camera view. Build it inside a GUI folder; `close()` stops its thread."""

    def __init__(self, server, cameras: LiveCameras, stale_after_s: float = STALE_AFTER_S):
        self.server, self.cameras, self.stale_after_s = server, cameras, stale_after_s
        gui = server.gui
        self.md = gui.add_markdown("no camera yet (cameras publish on `camera/<name>/image`)")
        self.choice = gui.add_dropdown("Show", options=(ALL,), initial_value=ALL)
        self._gui = gui
        self._folder = gui.add_folder("Images", expand_by_default=True)
        self._shown: dict[str, _Shown] = {}
        self._clients: set[int] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()

        @server.on_client_connect
        async def _(client) -> None:
            with self._lock:
                new = client.client_id not in self._clients
                self._clients.add(client.client_id)
            if new:
                self.cameras.acquire()

        @server.on_client_disconnect
        async def _(client) -> None:
            with self._lock:
                gone = client.client_id in self._clients
                self._clients.discard(client.client_id)
            if gone:
                self.cameras.release()

        self._thread = threading.Thread(target=self._run, name="viser-cameras", daemon=True)
        self._thread.start()

    @property
    def pushed(self) -> dict[str, int]:
        """Images sent per camera so far."""
        return {name: s.pushed for name, s in list(self._shown.items())}

    def _run(self) -> None:
        version = -1
        while not self._stop.is_set():
            version = self.cameras.wait(version, 1.0 / CAPTION_HZ)
            try:
                self._refresh()
            except Exception:   # a UI hiccup must not end the view
                log.exception("camera view refresh failed")

    def _refresh(self) -> None:
        frames = self.cameras.snapshot()
        if not frames:
            return
        new = [name for name in sorted(frames) if name not in self._shown]
        if new:
            with self._folder:
                for name in new:
                    self._shown[name] = _Shown(self._gui.add_html(""))
            self.choice.options = (ALL, *sorted(self._shown))
            self.md.content = f"{len(self._shown)} camera(s): " + ", ".join(sorted(self._shown))
        pick = self.choice.value
        now = time.time_ns()
        for name, frame in frames.items():
            shown = self._shown[name]
            if pick not in (ALL, name):          # not chosen: its image leaves the page
                if shown.seq != _CLEARED:
                    shown.handle.content = ""
                    shown.seq, shown.text = _CLEARED, ""
                continue
            text = caption(frame, now, self.stale_after_s)
            if frame.seq == shown.seq:      # a silent camera: its age, at CAPTION_HZ
                if text == shown.text or time.monotonic() - shown.caption_t < 1.0 / CAPTION_HZ:
                    continue
                shown.caption_t = time.monotonic()
            shown.handle.content = image_html(frame, text, frame.age_s(now) > self.stale_after_s)
            shown.seq, shown.text = frame.seq, text
            shown.pushed += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        with self._lock:
            clients, self._clients = len(self._clients), set()
        for _ in range(clients):
            self.cameras.release()
