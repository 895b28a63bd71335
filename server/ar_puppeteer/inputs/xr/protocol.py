"""The headset WebSocket protocol (JSON text frames, v1): page messages in, status messages out.

Page -> server, once per XR frame:

    {"t": "input", "seq": 17, "ms": 12345.6,
     "right": {"p": [x, y, z], "q": [x, y, z, w], "r": [x, y, z, w], "trigger": 0.8,
               "a": true, "b": false} | null,
     "left":  {"p": [x, y, z], "q": [x, y, z, w], "r": [x, y, z, w], "x": false, "y": false} | null}

Poses are the controllers' grip poses in the page's XR reference space (`local-floor`: +Y up,
metres, xyzw); `r` (optional) is the target ray's orientation, where the controller points;
`ms` is the page's frame time (`performance.now()`). Parsing uses the one input
validator (inputs/events.py): the same limits, the same reason codes, never another exception.
`event_from_input` turns a message into the `InputEvent` the desktop path would make: pose via
`frames.xr_to_world` (the one conversion place), grasp = right A, place = B rising edge (its
pose is `frames.controller_heading`: robot +X along the controller's forward),
realign = left X rising edge, record toggle = left Y rising edge, gripper = right trigger. B aims
along the target ray `r` when the page sent one (else the grip): its forward (-Z) projected
on the floor; a ray within ~12 deg of vertical has no such heading, and its top (+Y) gives it.

Server -> page: `{"t": "hello", ...}` once, then `{"t": "status", ...}` (`status_message`): the
leader status fields the page shows, plus the arm's and the ghost's link poses and the sphere
and base already in XR coordinates, so the page does no kinematics and no frame conversion; on
an arm with an elbow handle also `elbow_xr` (its centre, state and fault), else null.
A simulated follower's world: `{"t": "scene", ...}` (`scene_message`, the bodies' shapes) on
connect and on every new placement, and each status's `objects` (`objects_xr`, their poses).

The left trigger pulled past `RESET_TRIGGER` (rising edge) asks for a scene reset (a new trial):
every other button is taken (docs/headset.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ar_puppeteer.core import frames
from ar_puppeteer.inputs.events import (
    BAD_TYPE,
    BAD_VALUE,
    BINARY,
    NOT_AN_OBJECT,
    OUT_OF_ORDER,
    OUT_OF_RANGE,
    InputEvent,
    InputEventError,
    check_keys,
    flag,
    loads_untrusted,
    position,
    unit_interval,
    unit_quaternion,
)
from ar_puppeteer.render.link_poses import LinkPoser

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 4096
CLOSE_BAD_TOKEN = 4403
WS_PATH = "/ws"
RESET_TRIGGER = 0.9     # left trigger past this (rising edge): reset the scene
HEADSET_TASK = "headset demonstration"  # task text when Y starts the first episode
_HAND_KEYS = {"right": ("p", "q", "r", "trigger", "a", "b"),
              "left": ("p", "q", "r", "trigger", "x", "y")}
_KEYS = ("t", "seq", "ms", "right", "left")
_STATUS_KEYS = ("seq", "t_ns", "connection", "message", "sphere", "sphere_radius_m",
                "fault_reason", "grasped", "streaming", "locked", "lock_reasons", "diverged",
                "comms_lost", "follower_present", "operator", "gripper_m", "command_gripper_m",
                "commands_sent", "follower_latency_ms", "recording", "connection_line",
                "notice", "follower_age_ms", "recorder_present", "latency_ms", "lag_ms",
                "input_latency_ms", "input_lag_ms", "trial", "network_rtt_ms")


@dataclass(frozen=True)
class Hand:
    position: tuple[float, float, float]   # XR reference space, m
    quat_xyzw: tuple[float, float, float, float]
    trigger: float = 0.0                    # 0..1
    a: bool = False                         # right A / left X (buttons[4])
    b: bool = False                         # right B / left Y (buttons[5])
    ray_xyzw: tuple[float, float, float, float] | None = None   # target-ray orientation
    # (where the controller points), XR reference space; None when the page sent none


@dataclass(frozen=True)
class XrInput:
    seq: int
    ms: float                               # the page's frame time, ms
    right: Hand | None
    left: Hand | None


def _hand(obj, side: str) -> Hand | None:
    if obj is None:
        return None
    if not isinstance(obj, dict):
        raise InputEventError(BAD_TYPE, f"{side} must be an object or null")
    check_keys(obj, _HAND_KEYS[side], side)
    p = position(obj.get("p"), f"{side}.p")
    q = unit_quaternion(obj.get("q"), f"{side}.q")
    ray = None if obj.get("r") is None else tuple(unit_quaternion(obj["r"], f"{side}.r"))
    trigger = unit_interval(obj.get("trigger", 0.0), f"{side}.trigger")
    first, second = ("a", "b") if side == "right" else ("x", "y")
    return Hand(tuple(p), tuple(q), trigger, flag(obj, first, f"{side}.{first}"),
                flag(obj, second, f"{side}.{second}"), ray)


def parse_input(raw: str | bytes) -> XrInput:
    """Validate one page message; raises InputEventError with a reason code (only that)."""
    if isinstance(raw, (bytes, bytearray, memoryview)):
        raise InputEventError(BINARY, "binary frames are not part of the protocol")
    obj = loads_untrusted(raw, MAX_MESSAGE_BYTES)
    if not isinstance(obj, dict):
        raise InputEventError(NOT_AN_OBJECT, f"message must be a JSON object, got "
                              f"{type(obj).__name__}")
    if obj.get("t") != "input":
        raise InputEventError(BAD_VALUE, 'expected "t": "input"')
    check_keys(obj, _KEYS, "message")
    seq, ms = obj.get("seq", 0), obj.get("ms", 0.0)
    if isinstance(seq, bool) or not isinstance(seq, int):
        raise InputEventError(BAD_TYPE, "seq must be an integer")
    if isinstance(ms, bool) or not isinstance(ms, (int, float)) or not math.isfinite(ms):
        raise InputEventError(BAD_TYPE, "ms must be a finite number")
    if ms < 0:
        raise InputEventError(OUT_OF_RANGE, f"ms {ms} is negative")
    return XrInput(seq, float(ms), _hand(obj.get("right"), "right"), _hand(obj.get("left"), "left"))


class PageClock:
    """Maps a page's frame times (`ms`) onto the server's `time.monotonic()` clock.

    offset = min over messages of (arrival - frame time): the least-delayed message so far
    defines it, so network and scheduling delays never make a frame time look later than it
    was, and frames that arrive together after a stall keep their real spacing. Frame times
    must not go backwards on one connection (`out_of_order`).
    """

    def __init__(self):
        self._offset_s: float | None = None
        self._last_ms = -math.inf

    def to_server(self, ms: float, arrival_s: float) -> float:
        if ms < self._last_ms:
            raise InputEventError(OUT_OF_ORDER, f"frame time {ms:.1f} ms is before the previous "
                                  f"{self._last_ms:.1f} ms")
        self._last_ms = ms
        offset = arrival_s - ms / 1000.0
        if self._offset_s is None or offset < self._offset_s:
            self._offset_s = offset
        return ms / 1000.0 + self._offset_s


@dataclass
class Buttons:
    """A connection's previous button states, for rising edges."""

    b: bool = False
    x: bool = False
    y: bool = False
    reset: bool = False


def event_from_input(source: str, msg: XrInput, buttons: Buttons, t_s: float,
                     recording: dict | None, handle: str = "ee") -> InputEvent:
    """The InputEvent for one page message; `recording` is the leader status' `recording`
    (left Y starts an episode, with the last task or HEADSET_TASK, or stops the running one);
    `handle` is what the right controller's pose and A act on (inputs/xr/elbow.py picks it)."""
    right, left = msg.right, msg.left
    b, x, y = bool(right and right.b), bool(left and left.a), bool(left and left.b)
    reset = bool(left and left.trigger >= RESET_TRIGGER)
    place, realign, record = b and not buttons.b, x and not buttons.x, y and not buttons.y
    reset_scene = reset and not buttons.reset
    buttons.b, buttons.x, buttons.y, buttons.reset = b, x, y, reset
    pose = frames.xr_to_world(right.position, right.quat_xyzw) if right is not None else None
    if place and pose is not None:
        # B places the robot facing where the controller points (the one event that does), so
        # the pose it carries is that heading; the leader keeps it upright. Pointing is the
        # target ray (on a Quest ~45 deg off the grip's -Z); a page without one: the grip.
        aim = right.quat_xyzw if right.ray_xyzw is None else right.ray_xyzw
        pose = frames.controller_heading(frames.xr_to_world(right.position, aim))
    toggle = {}
    if record:
        rec = recording or {}
        toggle = ({"record": "stop"} if rec.get("active") else
                  {"record": "start", "task": rec.get("task") or HEADSET_TASK})
    return InputEvent(source=source, pose=pose, grasp=bool(right and right.a),
                      place=place and pose is not None, realign=realign,
                      gripper=right.trigger if right is not None else None, t_s=t_s,
                      reset_scene=reset_scene, handle=handle, **toggle)


def _pose_xr(pose_j: dict) -> dict:
    """A status pose (world, wxyz) as the XR transform of a Z-up object placed there."""
    p, quat = frames.world_to_xr_object(frames.se3_from_pos_wxyz(pose_j["position"], pose_j["wxyz"]))
    return {"p": [round(float(v), 5) for v in p], "q": [round(float(v), 6) for v in quat]}


def _links_xr(poser: LinkPoser, q, gripper_m: float, base: np.ndarray) -> list[float]:
    """Flat [px, py, pz, qx, qy, qz, qw] per link, XR reference space, rounded to 0.01 mm."""
    world = base @ poser.transforms(q, gripper_m)
    return np.round(frames.world_to_xr_objects(world), 5).ravel().tolist()


def status_message(status, poser: LinkPoser) -> dict:
    """The leader status (a LeaderStatus) as the page gets it."""
    d = status.to_dict()
    base = frames.se3_from_pos_wxyz(d["base"]["position"], d["base"]["wxyz"]).homogeneous
    msg = {k: d.get(k) for k in _STATUS_KEYS}
    msg["t"] = "status"
    msg["arm"] = _links_xr(poser, d["q"], d["gripper_m"], base)
    fq, fg = d.get("follower_q"), d.get("follower_gripper_m")
    msg["ghost"] = (None if fq is None else
                    _links_xr(poser, fq, d["gripper_m"] if fg is None else fg, base))
    msg["ghost_ok"] = bool(fq is not None and not d.get("locked"))   # teal aligned, violet locked
    msg["base_xr"] = _pose_xr(d["base"])
    msg["sphere_xr"] = _pose_xr(d["ee"])
    elbow = d.get("elbow")
    msg["elbow_xr"] = None if elbow is None else {
        **_pose_xr({"position": elbow["position"], "wxyz": (1.0, 0.0, 0.0, 0.0)}),
        "state": elbow["state"], "fault_reason": elbow["fault_reason"]}
    return msg


def scene_message(description: dict | None) -> dict:
    """`{"t": "scene", ...}`: what the follower's bodies are, sent when a connection opens and
    whenever the placement changes. `bodies`: name, shape, size_m (Z-up object frame, like the
    scene TOML), rgba; `null` bodies = no world (nothing drawn)."""
    if description is None:
        return {"t": "scene", "key": None, "bodies": None, "trial": None}
    bodies = [{k: b.get(k) for k in ("name", "shape", "size_m", "rgba", "fixed")}
              for b in description.get("bodies", ()) if isinstance(b, dict)]
    return {"t": "scene", "key": scene_key(description), "scene": description.get("scene"),
            "seed": description.get("seed"), "bodies": bodies,
            "trial": description.get("trial")}


def scene_key(description: dict | None) -> str | None:
    if description is None:
        return None
    return ":".join(str(description.get(k)) for k in ("boot", "scene", "generation", "seed"))


def objects_xr(status_d: dict, description: dict | None) -> list | None:
    """[[name, px, py, pz, qx, qy, qz, qw], ...] of every body in XR coordinates: the base frame
    pose (the newest `scene/poses` for free bodies, the description's for fixed ones) composed
    with the leader's T_world_base, converted once here like the arm's links."""
    if description is None:
        return None
    live = (status_d.get("scene") or {}).get("poses") or {}
    base = frames.se3_from_pos_wxyz(status_d["base"]["position"], status_d["base"]["wxyz"])
    names, mats = [], []
    for b in description.get("bodies", ()):
        try:
            name = str(b["name"])
            if name in live:
                x, y, z, qx, qy, qz, qw = live[name]
                pose = frames.se3_from_pos_wxyz((x, y, z), (qw, qx, qy, qz))
            else:
                pose = frames.se3_from_pos_wxyz(b["pose"]["position"], b["pose"]["wxyz"])
        except (KeyError, TypeError, ValueError):
            continue
        names.append(name)
        mats.append((base * pose).homogeneous)
    if not names:
        return []
    xr = np.round(frames.world_to_xr_objects(np.stack(mats)), 5).tolist()
    return [[n, *row] for n, row in zip(names, xr)]
