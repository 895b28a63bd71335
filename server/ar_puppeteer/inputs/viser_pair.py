"""The desktop UI of a bimanual setup: one viser server, one arm view (`ViserUi`) per arm.

Each arm view is the single-arm UI on a shared server: its own nodes (arm, ghost, sphere,
gizmo under `/<arm>/`), its own panel folder (state, Realign, gripper, base, recording) and its
own refresh thread, and it submits only to its own arm's `Leader`. So either sphere can be
dragged, by one browser or by two at once, and a lock or a realign concerns that arm alone.
This owner draws the shared parts: the grid, a one-line summary of every arm, the camera, and
the Task panel. The arms share one world: when one MuJoCo process hosts them all, the scene
(its description, poses and trial) comes from one arm's follower only, so the page shows its
task once, from the first arm whose status has a scene, and Reset asks that arm's follower
alone, which resets the shared world once; the arm views carry no Task panel of their own.
"""

from __future__ import annotations

import threading

import numpy as np

from ar_puppeteer.inputs.viser_scene import trial_markdown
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
        gui = self.server.gui
        self.summary = gui.add_markdown("")
        with gui.add_folder("Task"):
            self.md_task = gui.add_markdown(trial_markdown(None, None))
            reset = gui.add_button("Reset scene (new seed)")
        self.leaders = dict(arms)
        self.views: dict[str, ViserUi] = {}

        @reset.on_click
        async def _(event) -> None:
            self.request_scene_reset(event.client.client_id)

        try:
            for name, leader in self.leaders.items():
                self.views[name] = ViserUi(leader, host=host, port=self.port, palette=palette,
                                           cache_dir=cache_dir, server=self.server, name=name,
                                           task_panel=False)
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

    def scene_owner(self) -> str | None:
        """The arm whose follower publishes the world's scene (the first with one), or None."""
        for name, leader in self.leaders.items():
            s = leader.status()
            if s.scene is not None or s.trial is not None:
                return name
        return None

    def task_text(self) -> str:
        owner = self.scene_owner()
        if owner is None:
            return trial_markdown(None, None)
        s = self.leaders[owner].status()
        return trial_markdown(s.trial, s.scene)

    def request_scene_reset(self, client_id: int) -> str | None:
        """Queue one reset of the shared world, through the arm that hosts its scene (viser
        callback: enqueues only). Returns that arm, or None when no arm has a scene."""
        owner = self.scene_owner()
        if owner is not None:
            self.views[owner].request_scene_reset(client_id)
        return owner

    def _summary_loop(self) -> None:
        last = None
        while not self.stop_event.wait(1.0 / SUMMARY_HZ):
            text = (self.summary_text(), self.task_text())
            if text != last:
                self.summary.content, self.md_task.content = text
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
