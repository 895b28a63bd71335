"""The desktop UI in viser: the virtual arm, the follower ghost, the grasp sphere and a panel.

Callbacks never touch leader state: each one turns a mouse gesture or a GUI widget into an
`InputEvent` and calls `Leader.submit`. A separate refresh thread reads `Leader.status()` and
moves the scene; it is the only writer of scene nodes after start-up. Scene and GUI are global,
so every connected browser sees the same arm; each browser is its own input source
(`viser:<client id>`), and the leader lets only one of them hold the grasp at a time.

Mouse grasping: dragging the sphere is a grasp (drag start = press, drag end = release). Drag
points lie on a camera-facing plane, so the controller pose is the sphere centre plus the
pointer's displacement since the drag started, with a fixed orientation: the EE translates and
keeps its orientation. "Rotate gizmo" shows transform controls at the EE for orientation.
viser reports no pointer-hover events, so the sphere shows HOVER only for XR/zenoh sources.
"""

from __future__ import annotations

import copy
import logging
import math
import threading
from pathlib import Path

import numpy as np
import pinocchio as pin

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.leader.loop import Leader
from ar_puppeteer.leader.status import LeaderStatus

log = logging.getLogger("ar_puppeteer.leader")

SPHERE_RGB = {"IDLE": (255, 255, 255), "HOVER": (40, 90, 255), "GRASPED": (40, 200, 60),
              "FAULT": (230, 30, 30)}
GHOST_ALIGNED_RGBA = (0.15, 0.85, 0.25, 0.3)
GHOST_LOCKED_RGBA = (0.95, 0.1, 0.1, 0.45)
MAX_FACES_PER_MESH = 1500   # the Panda's COLLADA visuals total ~135k faces; browsers want far fewer


def _resolver(config: RobotConfig):
    """yourdfpy filename handler: `package://` URIs against the config's package roots."""
    def handle(fname: str) -> str:
        filename = fname
        if filename.startswith("package://"):
            rel = filename[len("package://"):]
            for root in config.package_dirs:
                if (Path(root) / rel).is_file():
                    return str(Path(root) / rel)
            raise FileNotFoundError(f"{filename} not under {[str(p) for p in config.package_dirs]}")
        path = Path(filename.removeprefix("file://"))
        return str(path if path.is_absolute() else config.urdf_path.parent / path)
    return handle


def _main_color(visual) -> np.ndarray:
    """One RGBA for a mesh: COLLADA meshes come as TextureVisuals with a material colour."""
    for get in (lambda v: v.main_color, lambda v: v.material.main_color,
                lambda v: v.material.baseColorFactor):
        try:
            c = get(visual)
        except AttributeError:
            continue
        if c is not None:
            return np.asarray(c, dtype=np.uint8)
    return np.array([180, 180, 180, 255], dtype=np.uint8)


def load_urdf(config: RobotConfig, max_faces: int = MAX_FACES_PER_MESH):
    """The robot's yourdfpy URDF with visual meshes decimated to `max_faces` each, keeping colour."""
    import trimesh
    import yourdfpy

    urdf = yourdfpy.URDF.load(str(config.urdf_path), filename_handler=_resolver(config),
                              build_scene_graph=True, load_meshes=True)
    for name, mesh in list(urdf.scene.geometry.items()):
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) <= max_faces:
            continue
        try:
            color = _main_color(mesh.visual)
            welded = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
            welded.merge_vertices()  # COLLADA triangles share no vertices: decimation needs them
            small = welded.simplify_quadric_decimation(face_count=min(max_faces, len(welded.faces) - 1))
        except Exception as exc:  # decimation is cosmetic: keep the full mesh
            log.warning("could not decimate %s: %s", name, exc)
            continue
        small.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(
            baseColorFactor=[int(c) for c in color], metallicFactor=0.1, roughnessFactor=0.6,
            doubleSided=True))
        urdf.scene.geometry[name] = small
    return urdf


def inflated(urdf, offset_m: float = 0.004):
    """A copy whose meshes are pushed out along their normals: the ghost is a shell around the
    arm instead of z-fighting with it where the two coincide (the aligned case)."""
    import trimesh

    out = copy.deepcopy(urdf)
    for name, mesh in list(out.scene.geometry.items()):
        if isinstance(mesh, trimesh.Trimesh) and len(mesh.faces):
            shell = trimesh.Trimesh(mesh.vertices + offset_m * mesh.vertex_normals, mesh.faces,
                                    process=False)
            out.scene.geometry[name] = shell
    return out


class FastPoser:
    """Poses a ViserUrdf's joint frames from joint values without yourdfpy's scene graph.

    `ViserUrdf.update_cfg` costs ~8 ms per call here (yourdfpy transforms for every frame), which
    at 30 Hz for two arms holds the GIL long enough to starve the owner loop. Only revolute and
    prismatic joints move, and each moving frame's pose is origin * joint motion: a few
    microseconds. Frames are taken from the ViserUrdf in its own joint order.
    """

    def __init__(self, viser_urdf, joint_names: tuple[str, ...]):
        import yourdfpy

        urdf = viser_urdf._urdf
        frames = viser_urdf._joint_frames
        # One slow pass poses every frame, fixed joints included; later passes touch only
        # the moving ones.
        viser_urdf.update_cfg(np.zeros(len(viser_urdf.get_actuated_joint_names())))
        joints = list(urdf.joint_map.values())
        index = {name: i for i, name in enumerate(joint_names)}
        self._moving = []   # (frame, kind, origin 4x4, axis, cfg index, multiplier, offset)
        for frame, joint in zip(frames, joints):
            assert isinstance(joint, yourdfpy.Joint)
            if joint.type not in ("revolute", "continuous", "prismatic"):
                continue
            src, mult, off = joint.name, 1.0, 0.0
            if joint.mimic is not None:
                src = joint.mimic.joint
                mult = float(joint.mimic.multiplier if joint.mimic.multiplier is not None else 1.0)
                off = float(joint.mimic.offset if joint.mimic.offset is not None else 0.0)
            if src not in index:
                continue
            origin = np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=float)
            axis = np.asarray(joint.axis if joint.axis is not None else (1.0, 0.0, 0.0), float)
            self._moving.append((frame, joint.type, origin, axis / np.linalg.norm(axis),
                                 index[src], mult, off))

    def apply(self, values: np.ndarray) -> None:
        for frame, kind, origin, axis, i, mult, off in self._moving:
            v = mult * float(values[i]) + off
            if kind == "prismatic":
                frame.position = origin[:3, 3] + origin[:3, :3] @ (axis * v)
            else:
                rot = origin[:3, :3] @ pin.AngleAxis(v, axis).matrix()
                quat = pin.Quaternion(rot)
                frame.wxyz = (quat.w, quat.x, quat.y, quat.z)


def _quantised(values, step: float = 1e-4) -> tuple:
    """Change detection that ignores sub-0.1 mrad jitter (a resting sim arm still creeps)."""
    return tuple(round(float(v) / step) for v in values)


def _cfg(status_q, gripper_m: float | None, n_actuated: int) -> np.ndarray:
    q = list(status_q)
    q += [0.0 if gripper_m is None else float(gripper_m)] * (n_actuated - len(q))
    return np.asarray(q[:n_actuated], dtype=float)


def _se3(position, wxyz) -> pin.SE3:
    w, x, y, z = wxyz
    return pin.SE3(pin.Quaternion(w, x, y, z).normalized().toRotationMatrix(),
                   np.asarray(position, dtype=float))


class ViserUi:
    """Owns the viser server, the scene, the GUI and the refresh thread (`close()` stops all)."""

    def __init__(self, leader: Leader, host: str = "127.0.0.1", port: int = 8080,
                 refresh_hz: float = 30.0, camera_offset=(1.1, -1.0, 0.45)):
        import viser
        from viser.extras import ViserUrdf

        self.leader = leader
        self.refresh_hz = refresh_hz
        self.camera_offset = np.asarray(camera_offset, dtype=float)
        self.stop_event = threading.Event()
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.host, self.port = host, self.server.get_port()
        cfg = leader.robot.config
        scene = self.server.scene
        scene.set_up_direction("+z")
        scene.add_grid("/grid", width=4.0, height=4.0, cell_size=0.1, section_size=0.5,
                       position=(0.0, 0.0, 0.0))
        self.base_frame = scene.add_frame("/base", show_axes=False)
        urdf = load_urdf(cfg)
        self.robot_urdf = ViserUrdf(self.server, urdf, root_node_name="/base/robot")
        # Two ghosts, one per colour, toggled: ViserUrdf fixes a mesh colour at creation.
        self.ghosts = {
            "aligned": ViserUrdf(self.server, inflated(urdf), root_node_name="/base/ghost_ok",
                                 mesh_color_override=GHOST_ALIGNED_RGBA),
            "locked": ViserUrdf(self.server, inflated(urdf),
                                root_node_name="/base/ghost_locked",
                                mesh_color_override=GHOST_LOCKED_RGBA),
        }
        self.ghosts["locked"].show_visual = False
        self._act_names = tuple(self.robot_urdf.get_actuated_joint_names())
        self._n_act = len(self._act_names)
        try:
            self._posers = {"robot": FastPoser(self.robot_urdf, self._act_names),
                            **{k: FastPoser(g, self._act_names) for k, g in self.ghosts.items()}}
        except (AttributeError, AssertionError) as exc:  # another viser layout: slow but correct
            log.warning("fast URDF posing unavailable (%s); using ViserUrdf.update_cfg", exc)
            self._posers = None
        status = leader.status()
        self.sphere = scene.add_icosphere("/sphere", radius=status.sphere_radius_m,
                                          color=SPHERE_RGB["IDLE"], opacity=0.35,
                                          subdivisions=3, position=status.ee.position,
                                          cast_shadow=False, receive_shadow=False)
        self.gizmo = scene.add_transform_controls("/gizmo", scale=0.18, depth_test=False,
                                                  disable_sliders=True, visible=False,
                                                  position=status.ee.position, wxyz=status.ee.wxyz)
        self._drag: dict[int, tuple[np.ndarray, np.ndarray]] = {}   # client -> (p0, centre0)
        self._gizmo_active = False
        self.drag_events = 0
        self._build_gui()
        self._wire_scene()
        self._last: dict[str, object] = {}
        self._thread = threading.Thread(target=self._refresh_loop, name="viser-refresh",
                                        daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::", "") else self.host
        return f"http://{host}:{self.port}"

    # --- input: only builds events -----------------------------------------------------------
    def _submit(self, client_id: int, **kw) -> None:
        self.leader.submit(InputEvent(source=f"viser:{client_id}", **kw))

    def _wire_scene(self) -> None:
        server = self.server

        @self.sphere.on_drag
        async def _(event) -> None:
            cid = event.client_id
            p = np.asarray(event.end_position, dtype=float)
            if event.phase == "start":
                centre = np.asarray(self.leader.status().ee.position, dtype=float)
                self._drag[cid] = (p, centre)
            start = self._drag.get(cid)
            if start is None:
                return
            self.drag_events += 1
            pose = pin.SE3(np.eye(3), start[1] + (p - start[0]))
            if event.phase == "end":
                # No pose on release: viser reports no hover, so the sphere goes back to IDLE.
                self._drag.pop(cid, None)
                self._submit(cid, pose=None, grasp=False)
            else:
                self._submit(cid, pose=pose, grasp=True)

        @self.gizmo.on_update
        async def _(event) -> None:
            cid = event.client_id if event.client_id is not None else 0
            pose = _se3(event.target.position, event.target.wxyz)
            self._gizmo_active = event.phase != "end"
            self._submit(cid, pose=pose, grasp=event.phase != "end")

        @server.on_client_connect
        async def _(client) -> None:
            ee = np.asarray(self.leader.status().ee.position, dtype=float)
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = tuple(ee + self.camera_offset)
            client.camera.look_at = tuple(ee)

        @server.on_client_disconnect
        async def _(client) -> None:
            self._drag.pop(client.client_id, None)
            self._submit(client.client_id, disconnect=True)

    def _build_gui(self) -> None:
        gui = self.server.gui
        cfg = self.leader.robot.config
        with gui.add_folder("Connection"):
            self.md_connection = gui.add_markdown("")
        with gui.add_folder("Streaming"):
            self.md_stream = gui.add_markdown("")
            realign = gui.add_button("Realign (leader := follower)")
            self.gripper = gui.add_slider("Gripper closure", min=0.0, max=1.0, step=0.01,
                                          initial_value=0.0)
            self.rotate = gui.add_checkbox("Rotate gizmo", initial_value=False)
        with gui.add_folder("Robot base", expand_by_default=False):
            self.base_xy = gui.add_vector2("Base x, y (m)", initial_value=(0.0, 0.0), step=0.01)
            self.base_yaw = gui.add_slider("Base yaw (deg)", min=-180, max=180, step=1,
                                           initial_value=0)
            place = gui.add_button("Place base")
        with gui.add_folder("Recording", expand_by_default=False):
            self.task = gui.add_text("Task", initial_value="")
            rec_start = gui.add_button("Start episode")
            rec_stop = gui.add_button("Stop episode")
            self.md_record = gui.add_markdown("recorder: no status")
        with gui.add_folder("Live numbers", expand_by_default=False):
            self.md_numbers = gui.add_markdown("")
        self._robot_line = f"robot `{cfg.name}`"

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

    # --- output: status -> scene ---------------------------------------------------------------
    def _changed(self, key: str, value) -> bool:
        if self._last.get(key) == value:
            return False
        self._last[key] = value
        return True

    def _pose(self, key: str, viser_urdf, q, gripper_m) -> None:
        cfg = _cfg(q, gripper_m, self._n_act)
        if self._posers is None:
            viser_urdf.update_cfg(cfg)
        else:
            self._posers[key].apply(cfg)

    def apply_status(self, s: LeaderStatus, numbers: bool = True) -> None:
        if self._changed("base", (s.base.position, s.base.wxyz)):
            self.base_frame.position = s.base.position
            self.base_frame.wxyz = s.base.wxyz
        if self._changed("q", _quantised((*s.q, s.gripper_m))):
            self._pose("robot", self.robot_urdf, s.q, s.gripper_m)
        ghost_key = "locked" if s.locked else "aligned"
        if self._changed("ghost", ghost_key):
            self.ghosts[ghost_key].show_visual = True
            self.ghosts["aligned" if s.locked else "locked"].show_visual = False
        if s.follower_q is not None and self._changed(
                "fq", (ghost_key, _quantised((*s.follower_q, s.follower_gripper_m or 0.0)))):
            self._pose(ghost_key, self.ghosts[ghost_key], s.follower_q, s.follower_gripper_m)
        if self._changed("ee", s.ee.position):
            self.sphere.position = s.ee.position
        if self._changed("sphere", s.sphere):
            self.sphere.color = SPHERE_RGB.get(s.sphere, SPHERE_RGB["IDLE"])
        if not self._gizmo_active and self._changed("gizmo", (s.ee.position, s.ee.wxyz)):
            self.gizmo.position = s.ee.position
            self.gizmo.wxyz = s.ee.wxyz
        conn = (f"{self._robot_line} · follower `{s.follower_endpoint}`  \n"
                f"**{s.connection}**")
        if self._changed("conn", conn):
            self.md_connection.content = conn
        state = "LOCKED" if s.locked else ("streaming" if s.streaming else "idle")
        reasons = "".join(f"\n- {r}" for r in s.lock_reasons)
        stream = (f"**{state}** · sphere **{s.sphere}**"
                  + (f" · operator `{s.operator}`" if s.operator else "")
                  + f"  \n{s.message}{reasons}")
        if self._changed("stream", stream):
            self.md_stream.content = stream
        rec = s.recording
        rec_md = ("recorder: no status" if rec is None else
                  f"recorder: **{'recording' if rec.get('active') else 'idle'}**"
                  f" · episode {rec.get('episode')} · task {rec.get('task')!r}")
        if self._changed("rec", rec_md):
            self.md_record.content = rec_md
        if numbers:
            div = ("n/a" if s.divergence_rad is None else
                   " ".join(f"{abs(v):.3f}" for v in s.divergence_rad))
            lat = "n/a" if s.follower_latency_ms is None else f"{s.follower_latency_ms:.1f} ms"
            md = (f"| | |\n|---|---|\n| command rate | {s.command_rate_hz:.1f} Hz |\n"
                  f"| IK | {s.ik_us:.0f} us |\n| tick | {s.tick_us:.0f} us |\n"
                  f"| follower latency | {lat} |\n| divergence (rad) | {div} |\n"
                  f"| commands sent | {s.commands_sent} |\n"
                  f"| rejected events | {sum(s.rejected.values())} |\n"
                  f"| ignored (other operator) | {s.ignored_other_operator} |")
            if self._changed("numbers", md):
                self.md_numbers.content = md

    def _refresh_loop(self) -> None:
        period = 1.0 / self.refresh_hz
        ticks = 0
        while not self.stop_event.wait(period):
            ticks += 1
            try:
                with self.server.atomic():
                    self.apply_status(self.leader.status(), numbers=ticks % 6 == 0)
            except Exception:  # a UI hiccup must not stop the refresh thread
                log.exception("viser refresh failed")

    def close(self) -> None:
        self.stop_event.set()
        self._thread.join(timeout=5.0)
        self.server.stop()

    def __enter__(self) -> "ViserUi":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
