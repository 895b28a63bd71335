"""The headset server of a bimanual pair: each controller drives the arm its hand is set to.

One page, one socket, both hands: every page message becomes one event per arm, built from that
arm's hand (grip pose, A or X to grasp, its trigger for its gripper) and submitted to that
arm's own `Leader`, so each arm has its own grasp, IK, gate and lock. The shared buttons:
right B places the pair (every arm keeps its placement relative to the others, around the
controller's heading), left Y realigns the arms that are locked (only those: an arm that is
streaming is left alone). Recording and scene resets are the desktop panel's in pair mode.

The status message is the first arm's (the fields the page already reads), plus `arms`: per
arm its link poses, ghost, sphere, base and state, in XR coordinates, for the page to draw
every arm and say which one is locked. Meshes: one GLB per distinct robot of the pair.
"""

from __future__ import annotations

import gzip
from dataclasses import dataclass

import pinocchio as pin

from ar_puppeteer.core import frames
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.inputs.xr import http
from ar_puppeteer.inputs.xr.protocol import Hand, XrInput, objects_xr, status_message
from ar_puppeteer.inputs.xr.server import XrServer, _Connection
from ar_puppeteer.render.assets import load_meshes
from ar_puppeteer.render.link_poses import LinkPoser

_ARM_KEYS = ("arm", "ghost", "ghost_ok", "base_xr", "sphere_xr", "sphere", "locked", "streaming",
             "message", "lock_reasons", "fault_reason", "follower_present", "comms_lost",
             "notice", "connection")


@dataclass
class PairButtons:
    """A connection's previous states of the shared buttons, for rising edges."""

    b: bool = False
    y: bool = False


@dataclass(frozen=True)
class ArmRoute:
    name: str
    hand: str            # "left" | "right"
    placement: pin.SE3   # the arm's base in the pair's frame (core/pair.py PairArm.base)


def pair_events(source: str, msg: XrInput, buttons: PairButtons, t_s: float,
                routes: tuple[ArmRoute, ...], locked: dict[str, bool]) -> dict[str, InputEvent]:
    """One event per arm for one page message (see the module docstring)."""
    right, left = msg.right, msg.left
    b, y = bool(right and right.b), bool(left and left.b)
    place, realign = b and not buttons.b, y and not buttons.y
    buttons.b, buttons.y = b, y
    heading = None
    if place and right is not None:
        aim = right.quat_xyzw if right.ray_xyzw is None else right.ray_xyzw
        heading = frames.controller_heading(frames.xr_to_world(right.position, aim))
    out = {}
    for route in routes:
        hand: Hand | None = right if route.hand == "right" else left
        pose = None if hand is None else frames.xr_to_world(hand.position, hand.quat_xyzw)
        if heading is not None:
            pose = heading * route.placement
        out[route.name] = InputEvent(
            source=source, pose=pose, grasp=bool(hand and hand.a), place=heading is not None,
            realign=realign and bool(locked.get(route.name)),
            gripper=None if hand is None else hand.trigger, t_s=t_s)
    return out


class _AllArms:
    """The sink of events meant for every arm (a socket's disconnect releases both grasps)."""

    def __init__(self, leaders):
        self.leaders = leaders

    def submit(self, event: InputEvent) -> bool:
        return all([leader.submit(event) for leader in self.leaders])


class XrPairServer(XrServer):
    """`XrServer` for a pair: `arms` maps arm name -> (PairArm, Leader), in the pair's order."""

    def __init__(self, arms: dict, **kw):
        self.arms = dict(arms)
        first = next(iter(self.arms.values()))
        super().__init__(first[1], robot=first[0].robot, **kw)
        self.sink = _AllArms([leader for _, leader in self.arms.values()])
        self.routes = tuple(ArmRoute(name, arm.hand, arm.base) for name, (arm, _) in self.arms.items())
        self._pair_buttons: dict[int, PairButtons] = {}
        self._pair_cache: tuple | None = None

    def start(self) -> None:
        super().start()
        self._arm_views = {}
        by_robot: dict[str, tuple] = {}
        for name, (arm, _) in self.arms.items():
            robot = arm.robot
            if robot.toml_path not in by_robot:
                meshes = load_meshes(robot, self._cache_dir)
                url = http.digest_path(f"/robot-{robot.name}.glb", meshes.glb)
                self._files[url] = http.Asset(meshes.glb, gzip.compress(meshes.glb, 6),
                                              "model/gltf-binary", http.IMMUTABLE)
                by_robot[robot.toml_path] = (url, list(meshes.links),
                                             LinkPoser(robot, meshes.links))
            self._arm_views[name] = by_robot[robot.toml_path]

    def hello_message(self, conn: _Connection) -> dict:
        msg = super().hello_message(conn)
        msg["arms"] = [{"name": name, "hand": arm.hand, "robot": arm.robot.name,
                        "mesh": self._arm_views[name][0], "links": self._arm_views[name][1],
                        "sphere_radius_m": arm.robot.sphere_radius_m}
                       for name, (arm, _) in self.arms.items()]
        return msg

    def on_message(self, conn: _Connection, raw, arrival_s: float) -> bool:
        got = self.receive(conn, raw, arrival_s)
        if isinstance(got, bool):
            return got
        msg, t_s = got
        buttons = self._pair_buttons.setdefault(conn.conn_id, PairButtons())
        locked = {name: leader.status().locked for name, (_, leader) in self.arms.items()}
        ok = True
        for name, event in pair_events(conn.source, msg, buttons, t_s, self.routes,
                                       locked).items():
            accepted = self.arms[name][1].submit(event)
            with self._count_lock:
                if accepted:
                    self.events_submitted += 1
                else:
                    self.events_refused += 1
            ok &= accepted
        return ok

    def status_message(self) -> dict:
        statuses = [(name, arm, leader.status()) for name, (arm, leader) in self.arms.items()]
        key = tuple(st.seq for _, _, st in statuses)
        cached = self._pair_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        ones = [status_message(st, self._arm_views[name][2]) for name, _, st in statuses]
        arms = [{"name": name, "hand": arm.hand, **{k: one.get(k) for k in _ARM_KEYS}}
                for (name, arm, _), one in zip(statuses, ones)]
        msg = dict(ones[0])
        msg["objects"] = objects_xr(statuses[0][2].to_dict(), self._scene_description())
        msg["arms"] = arms
        self._pair_cache = (key, msg)
        return msg
