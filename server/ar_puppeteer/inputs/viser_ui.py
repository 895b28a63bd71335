"""The desktop UI in viser: the virtual arm, the follower ghost, the grasp sphere and a panel.

Callbacks never touch leader state: each one turns a mouse gesture or a GUI widget into an
`InputEvent` (stamped with its arrival time) and submits it; this is one of the three
`InputDevice`s. A separate refresh thread reads `Leader.status()` and moves the scene; it is the
only writer of scene nodes after start-up. Scene and GUI are global, so every connected browser
sees the same arm; each browser is its own input source (`viser:<client id>`), and the leader
lets only one of them hold the grasp at a time.

The arms are drawn with viser's public scene API only: one scene frame per URDF link under
frames this UI owns, one mesh per single-colour part of that link (render/assets.py, the meshes
the headset gets too), posed from render/link_poses.py. A refresh sets two properties per link
that moved; the ghost is one set of meshes recoloured by state.

Mouse grasping: dragging the sphere is a grasp (drag start = press, drag end = release). Drag
points lie on a camera-facing plane, so the controller pose is the sphere centre plus the
pointer's displacement since the drag started, with a fixed orientation: the EE translates and
keeps its orientation. "Rotate gizmo" shows transform controls at the EE for orientation.
viser reports no pointer-hover events, so the sphere shows HOVER only for XR/zenoh sources.

Colours say one thing each: the leader (virtual) arm keeps the robot's own materials, solid;
the ghost (the real arm) is a shell a few mm outside it: while aligned only a teal outline
(the shell's back faces), so the arm's own materials read through; while LOCKED a violet
translucent cover. The sphere is a saturated, half-opaque ball (amber idle, blue hover, green
grasped) with a dark rim, so it stands out against the light floor and sky; only a FAULT is red. The panel's Recording controls are
disabled, with the command to run, while no recorder answers; the live plots are
inputs/viser_plots.py.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import pinocchio as pin

from ar_puppeteer.core import frames
from ar_puppeteer.inputs.base import InputDevice
from ar_puppeteer.inputs.drag_clock import DragAnchor, DragClock
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.inputs.viser_cameras import ViserCameras
from ar_puppeteer.inputs.viser_elbow import ViserElbow
from ar_puppeteer.inputs.viser_plots import LivePlots
from ar_puppeteer.inputs.viser_scene import ViserScene, trial_markdown
from ar_puppeteer.leader.status import LeaderStatus
from ar_puppeteer.render.assets import load_meshes, mesh_parts
from ar_puppeteer.inputs.palette import PALETTES, palette as get_palette
from ar_puppeteer.render.link_poses import LinkPoser

log = logging.getLogger("ar_puppeteer.leader")

SPHERE_RGB = PALETTES["default"].sphere     # --palette picks another (inputs/palette.py)
SPHERE_OPACITY = {"IDLE": 0.6, "HOVER": 0.65, "GRASPED": 0.65, "FAULT": 0.8, "PARTIAL": 0.65}
GHOST_RGB = PALETTES["default"].ghost
GHOST_OPACITY = {"aligned": 0.85, "locked": 0.5}
# Aligned, the ghost is an outline: only its shell's back faces are drawn, which the arm hides
# everywhere but at its silhouette (and wherever the real arm is elsewhere), so the leader
# arm's own materials read through. Locked, its front faces cover the arm in violet.
GHOST_SIDE = {"aligned": "back", "locked": "front"}
SPHERE_OUTLINE_RGB = (40, 40, 40)
SPHERE_OUTLINE_SCALE = 1.08     # a dark rim around the sphere: it shows on a white floor too
RECORD_HINT = "ar-puppeteer record --robot {robot} --connect {endpoint}"
GHOST_SHELL_M = 0.004      # the ghost is drawn this far outside the arm's surface
HOLD_RESEND_S = 0.25       # a held drag re-sends its pose this often while the mouse rests: the
# leader faults a grasp whose source is silent for LeaderConfig.max_input_gap_s, because a pose
# after silence may be anywhere; a resting mouse is not silence


def _quantised(values, step: float = 1e-4) -> tuple:
    """Change detection that ignores sub-0.1 mrad jitter (a resting sim arm still creeps)."""
    return tuple(round(float(v) / step) for v in values)


class _Arm:
    """One drawn arm: a scene frame per URDF link, nested like the URDF (each posed in its
    parent link's frame), holding that link's meshes. A revolute joint that moves changes one
    frame's rotation, so a refresh sends one property per moving joint."""

    MOVED = 1e-7    # relative pose change (m, or quaternion units) worth sending

    def __init__(self, scene, root: str, parts: dict, poser: LinkPoser, *, ghost: bool,
                 ghost_rgb: tuple[int, int, int] = GHOST_RGB["locked"]):
        self.poser = poser
        self.root = scene.add_frame(root, show_axes=False)
        names: list[str] = []
        for link, parent in zip(poser.links, poser.parents):
            names.append(f"{root if parent is None else names[parent]}/{link}")
        self.frames = [scene.add_frame(name, show_axes=False) for name in names]
        self.meshes = []
        for link, name in zip(poser.links, names):
            for i, part in enumerate(parts.get(link, ())):
                if ghost:
                    mesh = scene.add_mesh_simple(
                        f"{name}/mesh{i}", part.inflated(GHOST_SHELL_M), part.faces,
                        color=ghost_rgb, opacity=GHOST_OPACITY["locked"],
                        side=GHOST_SIDE["locked"], cast_shadow=False, receive_shadow=False)
                else:
                    mesh = scene.add_mesh_simple(f"{name}/mesh{i}", part.vertices, part.faces,
                                                 color=part.rgba[:3])
                self.meshes.append(mesh)
        n = len(self.frames)
        self._sent = (np.full((n, 3), np.inf), np.full((n, 4), np.inf))

    def pose(self, q, gripper_m: float) -> None:
        positions, wxyzs = frames.transforms_to_pos_wxyz(self.poser.relative(q, gripper_m))
        last_p, last_w = self._sent
        moved_p = np.flatnonzero(np.abs(positions - last_p).max(axis=1) > self.MOVED).tolist()
        moved_w = np.flatnonzero(np.abs(wxyzs - last_w).max(axis=1) > self.MOVED).tolist()
        for i in moved_p:
            self.frames[i].position = positions[i]
        for i in moved_w:
            self.frames[i].wxyz = wxyzs[i]
        self._sent = (positions, wxyzs)

    def tint(self, rgb: tuple[int, int, int], opacity: float, side: str = "front") -> None:
        for mesh in self.meshes:
            mesh.color = rgb
            mesh.opacity = opacity
            mesh.side = side


class ViserUi(InputDevice):
    """Owns the viser server, the scene, the GUI and the refresh thread (`close()` stops all)."""

    source_prefix = "viser:"

    def __init__(self, leader, host: str = "127.0.0.1", port: int = 8080,
                 refresh_hz: float = 30.0, camera_offset=(1.1, -1.0, 0.45),
                 cache_dir=None, palette: str = "default", *, server=None,
                 name: str | None = None, task_panel: bool = True):
        """`server` and `name`: one arm of several on a viser server someone else owns
        (inputs/viser_pair.py): its nodes live under `/<name>/`, its panel in a folder of its
        own, and the owner places the camera and stops the server. `task_panel=False`: no Task
        folder (the owner shows the shared world's task once)."""
        import viser

        self.palette = get_palette(palette)

        super().__init__(leader)
        self.leader = leader
        self.refresh_hz = refresh_hz
        self.camera_offset = np.asarray(camera_offset, dtype=float)
        self.stop_event = threading.Event()
        self._owns_server = server is None
        self.name = name
        self.task_panel = task_panel
        self.record_hint: str | None = None   # the recorder command, when not this arm's alone
        self.server = (viser.ViserServer(host=host, port=port, verbose=False)
                       if server is None else server)
        self.host, self.port = host, self.server.get_port()
        cfg = leader.robot.config
        scene = self.server.scene
        root = "" if name is None else f"/{name}"
        if self._owns_server:
            scene.set_up_direction("+z")
            scene.add_grid("/grid", width=4.0, height=4.0, cell_size=0.1, section_size=0.5,
                           position=(0.0, 0.0, 0.0))
        self.base_frame = scene.add_frame(f"{root}/base", show_axes=False)
        # the follower's table and cubes (inputs/viser_scene.py)
        self.world = ViserScene(scene, root=f"{root}/base/scene")
        meshes = load_meshes(cfg, cache_dir)
        parts = mesh_parts(meshes)
        poser = LinkPoser(cfg, meshes.links)
        self.robot_arm = _Arm(scene, f"{root}/base/robot", parts, poser, ghost=False)
        self.ghost = _Arm(scene, f"{root}/base/ghost", parts, poser, ghost=True,
                          ghost_rgb=self.palette.ghost["locked"])
        self.ghost.root.visible = False     # no ghost before a follower state has been seen
        self.ghost_state = "locked"
        status = leader.status()
        self.robot_arm.pose(status.q, status.gripper_m)
        self.sphere = scene.add_icosphere(f"{root}/sphere", radius=status.sphere_radius_m,
                                          color=self.palette.sphere["IDLE"],
                                          opacity=SPHERE_OPACITY["IDLE"],
                                          subdivisions=3, position=status.ee.position,
                                          cast_shadow=False, receive_shadow=False)
        scene.add_icosphere(f"{root}/sphere/outline", radius=status.sphere_radius_m * SPHERE_OUTLINE_SCALE,
                            color=SPHERE_OUTLINE_RGB, subdivisions=3, side="back",
                            cast_shadow=False, receive_shadow=False)
        self.gizmo = scene.add_transform_controls(f"{root}/gizmo", scale=0.18, depth_test=False,
                                                  disable_sliders=True, visible=False,
                                                  position=status.ee.position, wxyz=status.ee.wxyz)
        self.drag_anchor = DragAnchor()   # where each client's drag is measured from
        self._gizmo_active = False
        self._held_lock = threading.Lock()
        self._held: dict[int, tuple[pin.SE3, float, str]] = {}   # client -> (pose, last sent, handle)
        self.drag_events = 0
        # Drag updates dated by viser's client throttle, not their arrival (drag_clock.py).
        self.drag_clock, self.gizmo_clock = DragClock(), DragClock()
        # redundant arms only: the elbow handle (inputs/viser_elbow.py)
        self.elbow = None if status.elbow is None else ViserElbow(scene, self, status.elbow,
                                                                  self.palette)
        self._build_gui()
        self._wire_scene()
        self._last: dict[str, object] = {}
        self._thread = threading.Thread(target=self._refresh_loop, name="viser-refresh",
                                        daemon=True)
        self._thread.start()

    def start(self) -> None:
        """The server and its callbacks are live from construction (viser starts serving at
        once); nothing more to do."""

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::", "") else self.host
        return f"http://{host}:{self.port}"

    # --- input: only builds events -----------------------------------------------------------
    def _submit(self, client_id: int, t_s: float | None = None, **kw) -> None:
        now = time.monotonic()
        event = InputEvent(source=f"{self.source_prefix}{client_id}",
                           t_s=now if t_s is None else t_s, **kw)
        with self._held_lock:
            if event.grasp and event.pose is not None:
                self._held[client_id] = (event.pose, now, event.handle)
            elif "grasp" in kw or event.disconnect:
                self._held.pop(client_id, None)
        self.emit(event)

    def _resend_held(self) -> None:
        """Re-send the pose of every drag held still for HOLD_RESEND_S (refresh thread). Under
        the lock, so a release submitted meanwhile is never followed by a stale press."""
        now = time.monotonic()
        with self._held_lock:
            for cid, (pose, t, handle) in list(self._held.items()):
                if now - t >= HOLD_RESEND_S:
                    self._held[cid] = (pose, now, handle)
                    self.drag_clock.hold(cid, now)
                    self.gizmo_clock.hold(cid, now)
                    if self.elbow is not None:
                        self.elbow.clock.hold(cid, now)
                    self.emit(InputEvent(source=f"{self.source_prefix}{cid}", pose=pose,
                                         grasp=True, t_s=now, handle=handle))

    def _wire_scene(self) -> None:
        server = self.server

        @self.sphere.on_drag
        async def _(event) -> None:
            cid = event.client_id
            arrival = time.monotonic()
            if event.phase == "start":
                centre = self.drag_anchor.start(cid, self.leader.status().ee.position)
                self.drag_events += 1
                self._submit(cid, t_s=self.drag_clock.start(cid, arrival),
                             pose=pin.SE3(np.eye(3), centre), grasp=True)
                return
            if not self.drag_anchor.active(cid):
                return
            self.drag_events += 1
            if event.phase == "end":
                # No pose on release: viser reports no hover, so the sphere goes back to IDLE.
                self.drag_anchor.end(cid)
                self.drag_clock.end(cid)
                self._submit(cid, pose=None, grasp=False)
            else:
                position = self.drag_anchor.update(cid, event.end_position)
                self._submit(cid, t_s=self.drag_clock.time(cid, arrival),
                             pose=pin.SE3(np.eye(3), position), grasp=True)

        @self.gizmo.on_update
        async def _(event) -> None:
            cid = event.client_id if event.client_id is not None else 0
            arrival = time.monotonic()
            pose = frames.se3_from_pos_wxyz(event.target.position, event.target.wxyz)
            was, self._gizmo_active = self._gizmo_active, event.phase != "end"
            if not self._gizmo_active:
                self.gizmo_clock.end(cid)
                self._submit(cid, pose=pose, grasp=False)
                return
            t = (self.gizmo_clock.time(cid, arrival) if was
                 else self.gizmo_clock.start(cid, arrival))
            self._submit(cid, t_s=t, pose=pose, grasp=True)

        if self._owns_server:
            @server.on_client_connect
            async def _(client) -> None:
                ee = np.asarray(self.leader.status().ee.position, dtype=float)
                client.camera.up_direction = (0.0, 0.0, 1.0)
                client.camera.position = tuple(ee + self.camera_offset)
                client.camera.look_at = tuple(ee)

        @server.on_client_disconnect
        async def _(client) -> None:
            self.drag_anchor.end(client.client_id)
            if self.elbow is not None:
                self.elbow.forget(client.client_id)
            self._submit(client.client_id, disconnect=True)

    def _build_gui(self) -> None:
        if self.name is None:
            self._build_panel()
            return
        with self.server.gui.add_folder(f"{self.name} arm"):
            self._build_panel()

    def _build_panel(self) -> None:
        gui = self.server.gui
        cfg = self.leader.robot.config
        with gui.add_folder("Connection"):
            self.md_connection = gui.add_markdown("")
        with gui.add_folder("Streaming"):
            self.md_stream = gui.add_markdown("")
            realign = gui.add_button("Realign (leader := follower)")
            self.gripper = gui.add_slider("Gripper closure", min=0.0, max=1.0, step=0.01,
                                          initial_value=0.0, disabled=not cfg.has_gripper)
            if not cfg.has_gripper:
                gui.add_markdown(f"{cfg.name} has no gripper: the slider and the trigger do nothing")
            self.rotate = gui.add_checkbox("Rotate gizmo", initial_value=False)
        with gui.add_folder("Robot base", expand_by_default=False):
            self.base_xy = gui.add_vector2("Base x, y (m)", initial_value=(0.0, 0.0), step=0.01)
            self.base_yaw = gui.add_slider("Base yaw (deg)", min=-180, max=180, step=1,
                                           initial_value=0)
            place = gui.add_button("Place base")
        self.md_trial = reset = None
        if self.task_panel:
            with gui.add_folder("Task"):
                self.md_trial = gui.add_markdown("no scene")
                reset = gui.add_button("Reset scene (new seed)")
        with gui.add_folder("Recording", expand_by_default=False):
            self.task = gui.add_text("Task", initial_value="")
            rec_start = gui.add_button("Start episode", disabled=True)
            rec_stop = gui.add_button("Stop episode", disabled=True)
            self.rec_buttons = (rec_start, rec_stop)
            self.md_record = gui.add_markdown("")
        with gui.add_folder("Cameras", expand_by_default=True):
            self.camera_view = ViserCameras(self.server, self.leader.cameras)
        with gui.add_folder("Live plots", expand_by_default=True):
            self.plots = LivePlots(gui, cfg.arm_joints)
        with gui.add_folder("Live numbers", expand_by_default=False):
            self.md_numbers = gui.add_markdown("")
        self._robot_line = f"robot `{cfg.name}`"

        if reset is not None:
            @reset.on_click
            async def _(event) -> None:
                self.request_scene_reset(event.client.client_id)

        @realign.on_click
        async def _(event) -> None:
            cid = event.client.client_id
            self._submit(cid, realign=True)
            self._submit(cid, realign=False)

        @self.gripper.on_update
        async def _(event) -> None:
            cid = event.client.client_id if event.client is not None else 0
            self._submit(cid, gripper=float(self.gripper.value))

        @self.rotate.on_update
        async def _(event) -> None:
            self.gizmo.visible = bool(self.rotate.value)

        @place.on_click
        async def _(event) -> None:
            x, y = self.base_xy.value
            yaw = math.radians(float(self.base_yaw.value))
            pose = pin.SE3(pin.utils.rpyToMatrix(0.0, 0.0, yaw), np.array([x, y, 0.0]))
            cid = event.client.client_id
            self._submit(cid, pose=pose, place=True)
            self._submit(cid, place=False)

        @rec_start.on_click
        async def _(event) -> None:
            self._submit(event.client.client_id, record="start", task=self.task.value[:500])

        @rec_stop.on_click
        async def _(event) -> None:
            self._submit(event.client.client_id, record="stop")

    def request_scene_reset(self, client_id: int) -> None:
        """Queue a reset of this arm's follower scene (a new seed), like the Task panel's button."""
        self._submit(client_id, reset_scene=True)

    # --- output: status -> scene ---------------------------------------------------------------
    def _changed(self, key: str, value) -> bool:
        if self._last.get(key) == value:
            return False
        self._last[key] = value
        return True

    def apply_status(self, s: LeaderStatus, numbers: bool = True) -> None:
        if self._changed("base", (s.base.position, s.base.wxyz)):
            self.base_frame.position = s.base.position
            self.base_frame.wxyz = s.base.wxyz
        if self._changed("q", _quantised((*s.q, s.gripper_m))):
            self.robot_arm.pose(s.q, s.gripper_m)
        ghost_state = "locked" if s.locked and s.follower_q is not None else "aligned"
        if self._changed("ghost", ghost_state):
            self.ghost.tint(self.palette.ghost[ghost_state], GHOST_OPACITY[ghost_state],
                            GHOST_SIDE[ghost_state])
            self.ghost_state = ghost_state
        if s.follower_q is not None and self._changed(
                "fq", _quantised((*s.follower_q, s.follower_gripper_m or 0.0))):
            self.ghost.pose(s.follower_q, s.follower_gripper_m or 0.0)
        if self._changed("ghost_shown", s.follower_q is not None):
            self.ghost.root.visible = s.follower_q is not None
        if self._changed("ee", s.ee.position):
            self.sphere.position = s.ee.position
        if self.elbow is not None:
            self.elbow.apply(s.elbow)
        if self._changed("sphere", s.sphere):
            sphere_rgb = self.palette.sphere
            self.sphere.color = sphere_rgb.get(s.sphere, sphere_rgb["IDLE"])
            self.sphere.opacity = SPHERE_OPACITY.get(s.sphere, SPHERE_OPACITY["IDLE"])
        if not self._gizmo_active and self._changed("gizmo", (s.ee.position, s.ee.wxyz)):
            self.gizmo.position = s.ee.position
            self.gizmo.wxyz = s.ee.wxyz
        self._status_lines(s)
        self.world.apply(self.leader.scene_description(), s.scene)
        trial_md = trial_markdown(s.trial, s.scene)
        if self.md_trial is not None and self._changed("trial", trial_md):
            self.md_trial.content = trial_md
        if numbers:
            div = ("n/a" if s.divergence_rad is None else
                   " ".join(f"{abs(v):.3f}" for v in s.divergence_rad))
            lat = "n/a" if s.follower_latency_ms is None else f"{s.follower_latency_ms:.1f} ms"
            e2e = "n/a" if s.latency_ms is None else f"{s.latency_ms:.1f} ms"
            lag = "n/a" if s.lag_ms is None else f"{s.lag_ms:.0f} ms"
            age = "n/a" if s.follower_age_ms is None else f"{s.follower_age_ms:.0f} ms"
            net = ("n/a" if s.network_rtt_ms is None else
                   f"{s.network_rtt_ms:.0f} ms (one way ~{s.network_rtt_ms / 2:.0f})")
            il, ie = s.input_lag_ms, s.input_events
            in_lag = "n/a" if not il else f"{il['p50']:.0f} / {il['p99']:.0f} ms"
            counts = "n/a" if not ie else (f"{ie['received']} = {ie['applied']} + "
                                           f"{ie['coalesced']} + {ie['refused']} + "
                                           f"{ie['pending']}")
            md = (f"| | |\n|---|---|\n| command rate | {s.command_rate_hz:.1f} Hz |\n"
                  f"| IK | {s.ik_us:.0f} us |\n| tick | {s.tick_us:.0f} us |\n"
                  f"| input lag p50 / p99 (event time -> command) | {in_lag} |\n"
                  f"| input received = applied + coalesced + refused + pending | {counts} |\n"
                  f"| latency (input -> command + link) | {e2e} |\n| lag | {lag} |\n"
                  f"| follower state age | {age} |\n| network round trip | {net} |\n"
                  f"| follower latency | {lat} |\n| divergence (rad) | {div} |\n"
                  f"| leader stalls | {s.leader_stalls} |\n"
                  f"| commands sent | {s.commands_sent} |\n"
                  f"| rejected events | {sum(s.rejected.values())} |\n"
                  f"| ignored (other operator) | {s.ignored_other_operator} |")
            if self._changed("numbers", md):
                self.md_numbers.content = md

    def _status_lines(self, s: LeaderStatus) -> None:
        """The panel's words, each from the snapshot being drawn (never an older one)."""
        stall = (f"  \nleader itself stalled {s.leader_stall_ms / 1e3:.2f} s (machine busy)"
                 if s.leader_stall_ms else "")
        conn = (f"{self._robot_line} · follower `{s.follower_endpoint}`  \n"
                f"**{s.connection_line or s.connection}**{stall}")
        if self._changed("conn", conn):
            self.md_connection.content = conn
        state = "LOCKED" if s.locked else ("streaming" if s.streaming else "idle")
        stream = (f"**{state}** · sphere **{s.sphere}**"
                  + (f" · operator `{s.operator}`" if s.operator else "")
                  + f"  \n{s.message}" + (f"  \n*{s.notice}*" if s.notice else ""))
        if self._changed("stream", stream):
            self.md_stream.content = stream
        rec = s.recording
        if not s.recorder_present:
            rec_md = ("**no recorder answers**: start one in another terminal:  \n`"
                      + (self.record_hint or RECORD_HINT.format(
                          robot=self.leader.robot.config.name,
                          endpoint=s.follower_endpoint or "tcp/HOST:7447")) + "`")
        else:
            rec = rec or {}
            rec_md = (f"recorder: **{'recording' if rec.get('active') else 'idle'}**"
                      f" · episode {rec.get('episode')} · task {rec.get('task')!r}")
            if rec.get("pending_episodes"):   # episodes the disk refused so far
                rec_md += (f"  \n**{rec['pending_episodes']} episode(s) not saved yet**, "
                           f"retrying: {rec.get('write_error')}")
        if self._changed("rec", rec_md):
            self.md_record.content = rec_md
        if self._changed("rec_on", s.recorder_present):
            for button in self.rec_buttons:
                button.disabled = not s.recorder_present

    def _refresh_loop(self) -> None:
        period = 1.0 / self.refresh_hz
        ticks = 0
        while not self.stop_event.wait(period):
            ticks += 1
            self._resend_held()
            try:
                status = self.leader.status()
                with self.server.atomic():
                    self.apply_status(status, numbers=ticks % 6 == 0)
                self.plots.sample(status)
            except Exception:  # a UI hiccup must not stop the refresh thread
                log.exception("viser refresh failed")

    def close(self) -> None:
        if self.stop_event.is_set() and self._thread is None:
            return
        self.stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.camera_view.close()
        if self._owns_server:
            self.server.stop()
