"""Operator input events: the one shape every input path (viser drag, WebXR page, zenoh) becomes.

Input is untrusted: a browser tab, a headset or any zenoh client can send it. Everything is
validated here, before it reaches the owner loop, and a bad event is refused with a short
reason code (counted in the leader status) instead of being half-applied.

JSON form (on `<prefix>/<robot>/leader/input`, see docs/protocol.md), every key optional:

    {"source": "alice", "pose": {"position": [x, y, z], "wxyz": [w, x, y, z]} | null,
     "grasp": false, "place": false, "realign": false, "gripper": 0.0..1.0 | null,
     "record": "start" | "stop" | null, "task": "text" | null, "disconnect": false}

The pose is the controller (or drag point) in the leader WORLD frame (+Z up, metres, wxyz).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ar_puppeteer.core.errors import ArPuppeteerError

QUAT_NORM_TOL = 1e-3        # |1 - |q|| above this is "not a unit quaternion"
POSITION_LIMIT_M = 100.0    # a controller this far from the world origin is a bug, not a pose
MAX_TASK_CHARS = 500
MAX_EVENT_BYTES = 4096
_SOURCE = re.compile(r"^[A-Za-z0-9_.:\-]{1,64}$")
_RECORD = ("start", "stop")
_BOOL_KEYS = ("grasp", "place", "realign", "disconnect")
KEYS = ("v", "source", "pose", "grasp", "place", "realign", "gripper", "record", "task", "disconnect")
_POSE_KEYS = ("position", "wxyz")

# Reason codes (status `rejected` counters use these names).
MALFORMED_JSON = "malformed_json"
NOT_AN_OBJECT = "not_an_object"
UNKNOWN_KEY = "unknown_key"
BAD_TYPE = "bad_type"
NOT_FINITE = "not_finite"
NON_UNIT_QUATERNION = "non_unit_quaternion"
OUT_OF_RANGE = "out_of_range"
BAD_VALUE = "bad_value"
TOO_LARGE = "too_large"
QUEUE_FULL = "queue_full"
REASONS = (MALFORMED_JSON, NOT_AN_OBJECT, UNKNOWN_KEY, BAD_TYPE, NOT_FINITE, NON_UNIT_QUATERNION,
           OUT_OF_RANGE, BAD_VALUE, TOO_LARGE, QUEUE_FULL)


class InputEventError(ArPuppeteerError):
    """An input event that was refused; `code` is one of `REASONS`."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class InputEvent:
    source: str                     # "viser:<client id>", "xr:<connection id>", "zenoh:<name>"
    pose: pin.SE3 | None = None     # controller (or drag point) pose in the leader WORLD frame
    grasp: bool = False             # A held / mouse dragging
    place: bool = False             # B: place/re-place the robot base at pose (upright), rising edge
    realign: bool = False           # X: leader := follower, rising edge
    gripper: float | None = None    # 0 open .. 1 closed (trigger); None = unchanged
    record: str | None = None       # "start" | "stop"
    task: str | None = None         # task text for "start"
    disconnect: bool = False        # the source is gone: release its grasp


def check_event(event: object, pose_checked: bool = False) -> InputEventError | None:
    """Why `event` must be refused, or None. Used for events built in-process (viser, XR);
    `pose_checked` skips the rotation-matrix test for a pose `pose_from_json` just built."""
    if not isinstance(event, InputEvent):
        return InputEventError(BAD_TYPE, f"expected an InputEvent, got {type(event).__name__}")
    if not isinstance(event.source, str) or not _SOURCE.match(event.source):
        return InputEventError(BAD_VALUE, f"source {event.source!r} must be 1-64 chars of "
                               "letters, digits, '_', '-', '.', ':'")
    for key in _BOOL_KEYS:
        if not isinstance(getattr(event, key), bool):
            return InputEventError(BAD_TYPE, f"'{key}' must be true or false")
    if event.pose is not None and not pose_checked:
        if not isinstance(event.pose, pin.SE3):
            return InputEventError(BAD_TYPE, "pose must be a pinocchio.SE3 or None")
        m = event.pose.homogeneous
        if not np.all(np.isfinite(m)):
            return InputEventError(NOT_FINITE, "pose contains NaN or inf")
        if np.max(np.abs(m[:3, 3])) > POSITION_LIMIT_M:
            return InputEventError(OUT_OF_RANGE, f"pose position beyond {POSITION_LIMIT_M} m")
        r = m[:3, :3]
        if np.max(np.abs(r.T @ r - np.eye(3))) > 1e-6 or np.linalg.det(r) < 0:
            return InputEventError(NON_UNIT_QUATERNION, "pose rotation is not a rotation matrix")
    if event.gripper is not None:
        g = event.gripper
        if isinstance(g, bool) or not isinstance(g, (int, float)):
            return InputEventError(BAD_TYPE, "gripper must be a number in [0, 1] or null")
        if not math.isfinite(g):
            return InputEventError(NOT_FINITE, "gripper is NaN or inf")
        if not 0.0 <= g <= 1.0:
            return InputEventError(OUT_OF_RANGE, f"gripper {g} outside [0, 1] (0 open, 1 closed)")
    if event.record is not None and event.record not in _RECORD:
        return InputEventError(BAD_VALUE, f"record {event.record!r}; valid: {list(_RECORD)} or null")
    if event.task is not None:
        if not isinstance(event.task, str):
            return InputEventError(BAD_TYPE, "task must be a string or null")
        if len(event.task) > MAX_TASK_CHARS:
            return InputEventError(OUT_OF_RANGE, f"task longer than {MAX_TASK_CHARS} characters")
    return None


def _numbers(value, n: int, what: str) -> list[float]:
    if not isinstance(value, list) or len(value) != n:
        raise InputEventError(BAD_TYPE, f"{what} must be a list of {n} numbers")
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
        raise InputEventError(BAD_TYPE, f"{what} must contain only numbers")
    out = [float(v) for v in value]
    if not all(math.isfinite(v) for v in out):
        raise InputEventError(NOT_FINITE, f"{what} contains NaN or inf")
    return out


def pose_from_json(value) -> pin.SE3:
    """{"position": [3], "wxyz": [4]} -> SE3; the quaternion must already be unit length."""
    if not isinstance(value, dict):
        raise InputEventError(BAD_TYPE, "pose must be an object {position, wxyz} or null")
    extra = sorted(set(value) - set(_POSE_KEYS))
    if extra:
        raise InputEventError(UNKNOWN_KEY, f"unknown pose keys {extra}; valid: {list(_POSE_KEYS)}")
    missing = [k for k in _POSE_KEYS if k not in value]
    if missing:
        raise InputEventError(BAD_TYPE, f"pose is missing {missing}")
    p = _numbers(value["position"], 3, "pose.position")
    q = _numbers(value["wxyz"], 4, "pose.wxyz")
    if max(abs(v) for v in p) > POSITION_LIMIT_M:
        raise InputEventError(OUT_OF_RANGE, f"pose.position beyond {POSITION_LIMIT_M} m")
    norm = math.sqrt(sum(v * v for v in q))
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        raise InputEventError(NON_UNIT_QUATERNION, f"pose.wxyz has norm {norm:.6f}, expected 1")
    w, x, y, z = (v / norm for v in q)
    return pin.SE3(pin.Quaternion(w, x, y, z).toRotationMatrix(), np.array(p))


def pose_to_json(pose: pin.SE3) -> dict:
    quat = pin.Quaternion(pose.rotation)
    return {"position": [float(v) for v in pose.translation],
            "wxyz": [float(quat.w), float(quat.x), float(quat.y), float(quat.z)]}


def parse_event(raw: bytes | str, source_prefix: str = "zenoh:") -> InputEvent:
    """Decode and validate one JSON input event; raises InputEventError with a reason code."""
    if len(raw) > MAX_EVENT_BYTES:
        raise InputEventError(TOO_LARGE, f"event is {len(raw)} bytes, limit {MAX_EVENT_BYTES}")
    try:
        obj = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputEventError(MALFORMED_JSON, f"not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise InputEventError(NOT_AN_OBJECT, f"event must be a JSON object, got {type(obj).__name__}")
    extra = sorted(set(obj) - set(KEYS))
    if extra:
        raise InputEventError(UNKNOWN_KEY, f"unknown keys {extra}; valid: {list(KEYS)}")
    if "v" in obj and obj["v"] != 1:
        raise InputEventError(BAD_VALUE, f"version {obj['v']!r}; this leader speaks v=1")
    name = obj.get("source", "anon")
    if not isinstance(name, str):
        raise InputEventError(BAD_TYPE, "source must be a string")
    if not _SOURCE.match(name):
        raise InputEventError(BAD_VALUE, f"source {name!r} must be 1-64 chars of letters, "
                              "digits, '_', '-', '.', ':'")
    for key in _BOOL_KEYS:
        if key in obj and not isinstance(obj[key], bool):
            raise InputEventError(BAD_TYPE, f"'{key}' must be true or false")
    for key in ("record", "task"):
        if obj.get(key) is not None and not isinstance(obj[key], str):
            raise InputEventError(BAD_TYPE, f"'{key}' must be a string or null")
    gripper = obj.get("gripper")
    if gripper is not None and (isinstance(gripper, bool) or not isinstance(gripper, (int, float))):
        raise InputEventError(BAD_TYPE, "gripper must be a number in [0, 1] or null")
    pose = None if obj.get("pose") is None else pose_from_json(obj["pose"])
    event = InputEvent(source=f"{source_prefix}{name}", pose=pose,
                       grasp=obj.get("grasp", False), place=obj.get("place", False),
                       realign=obj.get("realign", False),
                       gripper=None if gripper is None else float(gripper),
                       record=obj.get("record"), task=obj.get("task"),
                       disconnect=obj.get("disconnect", False))
    err = check_event(event, pose_checked=True)
    if err is not None:
        raise err
    return event


def event_to_json(event: InputEvent, name: str | None = None) -> str:
    """The JSON a zenoh client sends for `event` (tests, bench, `client.py`)."""
    obj: dict = {"v": 1, "source": name if name is not None else event.source,
                 "grasp": event.grasp}
    if event.pose is not None:
        obj["pose"] = pose_to_json(event.pose)
    for key in ("place", "realign", "disconnect"):
        if getattr(event, key):
            obj[key] = True
    for key in ("gripper", "record", "task"):
        if getattr(event, key) is not None:
            obj[key] = getattr(event, key)
    return json.dumps(obj)
