"""The desktop UI of a bimanual setup: one viser server, one arm view (`ViserUi`) per arm.

Each arm view is the single-arm UI on a shared server: its own nodes (arm, ghost, sphere,
gizmo under `/<arm>/`), its own panel folder (state, Realign, gripper, base, recording) and its
own refresh thread, and it submits only to its own arm's `Leader`. So either sphere can be
dragged, by one browser or by two at once, and a lock or a realign concerns that arm alone.
This owner draws the shared parts: the grid, a one-line summary of every arm, the camera.
"""

from __future__ import annotations

import threading

import numpy as np

from ar_puppeteer.inputs.viser_ui import ViserUi

SUMMARY_HZ = 5.0


def arm_line(name: str, status) -> str:
    """One arm's state in a few words (the summary line; the headset shows the same)."""
    state = "LOCKED" if status.locked else ("streaming" if status.streaming else "idle")
    return f"{name} **{state}** · sphere {status.sphere}"


class PairUi:
    """Owns the viser server and one `ViserUi` per arm (`arms`: name -> Leader, in order)."""

    def __init__(self, arms: dict, host: str = "127.0.0.1", port: int = 8080,
                 palette: str = "default", cache_dir=None,
                 camera_offset=(0.75, -0.85, 0.5)):
        """`camera_offset` (m, from the middle of the end effectors) is for arms 40 cm apart;
        it grows with the distance between the bases, so every arm is in view."""
        import viser

        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.host, self.port = host, self.server.get_port()
        scene = self.server.scene
        scene.set_up_direction("+z")
        scene.add_grid("/grid", width=4.0, height=4.0, cell_size=0.1, section_size=0.5,
                       position=(0.0, 0.0, 0.0))
        self.summary = self.server.gui.add_markdown("")
        self.leaders = dict(arms)
        self.views: dict[str, ViserUi] = {}
        try:
            for name, leader in self.leaders.items():
                self.views[name] = ViserUi(leader, host=host, port=self.port, palette=palette,
                                           cache_dir=cache_dir, server=self.server, name=name)
        except BaseException:
            self.close()
            raise
        bases = [np.asarray(l.status().base.position, dtype=float) for l in self.leaders.values()]
        spread = max((float(np.linalg.norm(a - b)) for a in bases for b in bases), default=0.0)
        offset = np.asarray(camera_offset, dtype=float) * max(1.0, spread / 0.4)
        self.camera_offset = offset

        @self.server.on_client_connect
        async def _(client) -> None:
            centre = self._centre()
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = tuple(centre + offset)
            client.camera.look_at = tuple(centre)

        self.stop_event = threading.Event()
        self._thread = threading.Thread(target=self._summary_loop, name="viser-pair-summary",
                                        daemon=True)
        self._thread.start()

    def _centre(self) -> np.ndarray:
        points = [np.asarray(l.status().ee.position, dtype=float) for l in self.leaders.values()]
        return np.mean(points, axis=0)

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::", "") else self.host
        return f"http://{host}:{self.port}"

    def summary_text(self) -> str:
        return "  \n".join(arm_line(n, l.status()) for n, l in self.leaders.items())

    def _summary_loop(self) -> None:
        last = None
        while not self.stop_event.wait(1.0 / SUMMARY_HZ):
            text = self.summary_text()
            if text != last:
                self.summary.content = text
                last = text

    def close(self) -> None:
        stop = getattr(self, "stop_event", None)
        if stop is not None:
            stop.set()
            self._thread.join(timeout=5.0)
        for view in self.views.values():
            view.close()
        self.server.stop()

    def __enter__(self) -> "PairUi":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
