"""Operator input events, and THE validator every input path (viser, headset, zenoh) goes through.

Input is untrusted: a browser tab, a headset or any zenoh client can send it. Everything is
validated here, before it reaches the owner loop, with one set of limits and one set of reason
codes; a bad event is refused whole with a short reason code (counted in the leader status), never
half-applied, and no parser here raises anything but `InputEventError`.

JSON form (on `<prefix>/<robot>/leader/input`, see docs/protocol.md), every key optional:

    {"v": 1, "source": "alice", "pose": {"position": [x, y, z], "wxyz": [w, x, y, z]} | null,
     "grasp": false, "place": false, "realign": false, "gripper": 0.0..1.0 | null,
     "record": "start" | "stop" | null, "task": "text" | null, "disconnect": false,
     "reset_scene": false, "seed": 0..2^31-1 | null, "handle": "ee" | "elbow"}

`handle` says what the pose drags: the end-effector's grasp sphere ("ee", the default) or, on
an arm with an elbow handle (`[model].elbow_frame`), the elbow ("elbow").

`reset_scene: true` asks a simulated follower for a new placement of its objects (a new trial);
with `seed` the placement of that seed (a study's fixed layouts), else a fresh one.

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
from ar_puppeteer.core.frames import se3_from_pos_wxyz, se3_to_pos_wxyz

QUAT_NORM_TOL = 1e-3        # |1 - |q|| above this is "not a unit quaternion"
POSITION_LIMIT_M = 100.0    # a controller this far from the world origin is a bug, not a pose
MAX_TASK_CHARS = 500
MAX_EVENT_BYTES = 4096      # one JSON event or headset message
MAX_JSON_DEPTH = 8          # valid messages nest 3 deep; deeper ones are refused before parsing
MAX_INT_DIGITS = 16         # integers beyond 10^16 are no counter, coordinate or flag of ours
_SOURCE = re.compile(r"[A-Za-z0-9_.:\-]{1,64}")    # always used with fullmatch
_RECORD = ("start", "stop")
_CONTROL = re.compile("[\x00-\x1f\x7f-\x9f]")   # Unicode category Cc
_BOOL_KEYS = ("grasp", "place", "realign", "disconnect", "reset_scene")
KEYS = ("v", "source", "pose", "grasp", "place", "realign", "gripper", "record", "task", "disconnect",
        "reset_scene", "seed", "handle")
HANDLES = ("ee", "elbow")   # what a pose drags: the grasp sphere, or the elbow handle
MAX_SEED = 2**31 - 1
_POSE_KEYS = ("position", "wxyz")

# Reason codes (the status `rejected` counters use these names), for every input path.
MALFORMED_JSON = "malformed_json"
BAD_ENCODING = "bad_encoding"      # not UTF-8, a byte-order mark, a NUL; a control char in a task
TOO_DEEP = "too_deep"
NOT_AN_OBJECT = "not_an_object"
UNKNOWN_KEY = "unknown_key"
BAD_TYPE = "bad_type"
NOT_FINITE = "not_finite"
NON_UNIT_QUATERNION = "non_unit_quaternion"
OUT_OF_RANGE = "out_of_range"
BAD_VALUE = "bad_value"
TOO_LARGE = "too_large"
BINARY = "binary"                  # a binary WebSocket frame
OUT_OF_ORDER = "out_of_order"      # a headset frame time older than the previous one
QUEUE_FULL = "queue_full"
STALE = "stale"                    # a pose older than LeaderConfig.max_input_age_s at its turn
REASONS = (MALFORMED_JSON, BAD_ENCODING, TOO_DEEP, NOT_AN_OBJECT, UNKNOWN_KEY, BAD_TYPE,
           NOT_FINITE, NON_UNIT_QUATERNION, OUT_OF_RANGE, BAD_VALUE, TOO_LARGE, BINARY,
           OUT_OF_ORDER, QUEUE_FULL, STALE)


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
    reset_scene: bool = False       # new object placement (trial) from a simulated follower
    seed: int | None = None         # with reset_scene: the placement's seed (None: a fresh one)
    t_s: float | None = None        # when the pose was sampled, time.monotonic() s (the leader's
    # clock); None = at submission. The speed check measures over these times.
    gap_s: float | None = None      # the source's longest silence before this event, over every
    # event the leader received (leader/input_queue.py sets it; coalescing keeps the longest);
    # None = the step measures it from the events it applies
    handle: str = "ee"              # what the pose and grasp act on: one of HANDLES
    trail: tuple = ()               # (t_s, pose) of the poses this one replaced while queued
    # (coalescing), oldest first: the step still checks their speed, in order, but moves to
    # this event's pose only


# --- untrusted JSON ---------------------------------------------------------------------------

class _BigInt(Exception):
    pass


def _parse_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise _BigInt(text[:24])
    return int(text)


def _depth_ok(text: str) -> bool:
    """Is the bracket nesting of `text` (outside strings) at most MAX_JSON_DEPTH?"""
    if text.count("[") + text.count("{") <= MAX_JSON_DEPTH:
        return True        # the usual message: too few brackets to nest deeper
    depth, in_string, escaped = 0, False, False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > MAX_JSON_DEPTH:
                return False
        elif ch in "]}":
            depth -= 1
    return True


def loads_untrusted(raw: bytes | str, max_bytes: int = MAX_EVENT_BYTES) -> object:
    """`json.loads` for input from the network: UTF-8 only, bounded size, depth and integers.

    `json.loads` alone accepts UTF-16/32 and a byte-order mark, raises RecursionError on deep
    nesting and builds integers that overflow `float()`; each of those is refused here with a
    reason code instead. NaN and Infinity parse (they are refused later as `not_finite`).
    """
    if len(raw) > max_bytes:
        raise InputEventError(TOO_LARGE, f"message is {len(raw)} bytes, limit {max_bytes}")
    if isinstance(raw, (bytes, bytearray, memoryview)):
        try:
            text = bytes(raw).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise InputEventError(BAD_ENCODING, f"not UTF-8: {exc.reason} at byte {exc.start}") \
                from None
    elif isinstance(raw, str):
        text = raw
    else:
        raise InputEventError(BAD_TYPE, f"expected text, got {type(raw).__name__}")
    if text.startswith("\ufeff"):
        raise InputEventError(BAD_ENCODING, "starts with a byte-order mark: send plain UTF-8")
    if "\x00" in text:
        raise InputEventError(BAD_ENCODING, "contains NUL characters (UTF-16/32?): send UTF-8")
    if not _depth_ok(text):
        raise InputEventError(TOO_DEEP, f"nested deeper than {MAX_JSON_DEPTH} levels")
    try:
        return json.loads(text, parse_int=_parse_int)
    except _BigInt as exc:
        raise InputEventError(OUT_OF_RANGE, f"integer {exc.args[0]}... has more than "
                              f"{MAX_INT_DIGITS} digits") from None
    except (ValueError, RecursionError) as exc:
        raise InputEventError(MALFORMED_JSON, f"not JSON: {exc}") from None


# --- field checks (shared by the zenoh and headset parsers) ------------------------------------

def check_keys(obj: dict, allowed, what: str) -> None:
    extra = sorted(str(k) for k in set(obj) - set(allowed))
    if extra:
        raise InputEventError(UNKNOWN_KEY, f"unknown {what} keys {extra}; valid: {list(allowed)}")


def numbers(value, n: int, what: str) -> list[float]:
    """`value` as n finite floats (booleans are not numbers here)."""
    if not isinstance(value, list) or len(value) != n:
        raise InputEventError(BAD_TYPE, f"{what} must be a list of {n} numbers")
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
        raise InputEventError(BAD_TYPE, f"{what} must contain only numbers")
    out = [float(v) for v in value]
    if not all(math.isfinite(v) for v in out):
        raise InputEventError(NOT_FINITE, f"{what} contains NaN or inf")
    return out


def position(value, what: str) -> list[float]:
    p = numbers(value, 3, what)
    if max(abs(v) for v in p) > POSITION_LIMIT_M:
        raise InputEventError(OUT_OF_RANGE, f"{what} beyond {POSITION_LIMIT_M} m")
    return p


def unit_quaternion(value, what: str) -> list[float]:
    """Four numbers of unit norm within QUAT_NORM_TOL, returned normalised (order kept)."""
    q = numbers(value, 4, what)
    norm = math.sqrt(sum(v * v for v in q))
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        raise InputEventError(NON_UNIT_QUATERNION, f"{what} has norm {norm:.6f}, expected 1")
    return [v / norm for v in q]


def unit_interval(value, what: str) -> float:
    """A number in [0, 1] (trigger, gripper closure)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputEventError(BAD_TYPE, f"{what} must be a number in [0, 1]")
    v = float(value)
    if not math.isfinite(v):
        raise InputEventError(NOT_FINITE, f"{what} is NaN or inf")
    if not 0.0 <= v <= 1.0:
        raise InputEventError(OUT_OF_RANGE, f"{what} {v} outside [0, 1] (0 open, 1 closed)")
    return v


def flag(obj: dict, key: str, what: str | None = None) -> bool:
    value = obj.get(key, False)
    if not isinstance(value, bool):
        raise InputEventError(BAD_TYPE, f"'{what or key}' must be true or false")
    return value


def source_name(name) -> str:
    if not isinstance(name, str):
        raise InputEventError(BAD_TYPE, "source must be a string")
    if not _SOURCE.fullmatch(name):
        raise InputEventError(BAD_VALUE, f"source {name!r} must be 1-64 chars of letters, "
                              "digits, '_', '-', '.', ':'")
    return name


def check_task_text(text) -> InputEventError | None:
    """Why a recording's task text must be refused, or None: the one rule for every path that
    takes a task (leader input events, the recorder's own control). A string of at most
    MAX_TASK_CHARS characters, encodable as UTF-8 (no unpaired surrogates) and without control
    characters (C0, DEL, C1: a NUL, a newline or an escape sequence has no place in a dataset's
    task column or a log line). JSON's escapes decode before this check, so `"a\\u0000b"` is
    refused like a raw 0x00 byte."""
    if not isinstance(text, str):
        return InputEventError(BAD_TYPE, "task must be a string or null")
    if len(text) > MAX_TASK_CHARS:
        return InputEventError(OUT_OF_RANGE, f"task longer than {MAX_TASK_CHARS} characters")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return InputEventError(BAD_ENCODING, "task contains unpaired surrogates")
    bad = _CONTROL.search(text)
    if bad is not None:
        return InputEventError(BAD_ENCODING, f"task contains the control character "
                               f"U+{ord(bad.group()):04X} at {bad.start()}: plain text only")
    return None


# --- events -----------------------------------------------------------------------------------

def one_shot(event: InputEvent) -> bool:
    """Does `event` carry an action that happens once (never coalesced, never refused as
    stale: the next event would not repeat it)?"""
    return (event.record is not None or event.task is not None or event.disconnect
            or event.reset_scene)


def check_event(event: object, pose_checked: bool = False) -> InputEventError | None:
    """Why `event` must be refused, or None. Used for events built in-process (viser, headset);
    `pose_checked` skips the rotation-matrix test for a pose `pose_from_json` just built."""
    if not isinstance(event, InputEvent):
        return InputEventError(BAD_TYPE, f"expected an InputEvent, got {type(event).__name__}")
    try:
        source_name(event.source)
    except InputEventError as err:
        return err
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
    if event.handle not in HANDLES:
        return InputEventError(BAD_VALUE, f"handle {event.handle!r}; valid: {list(HANDLES)}")
    if event.gripper is not None:
        try:
            unit_interval(event.gripper, "gripper")
        except InputEventError as err:
            return err
    if event.seed is not None and (type(event.seed) is not int or not 0 <= event.seed <= MAX_SEED):
        return InputEventError(BAD_VALUE, f"seed {event.seed!r}: an integer in 0..{MAX_SEED} or null")
    if event.seed is not None and not event.reset_scene:
        return InputEventError(BAD_VALUE, "seed is only valid with reset_scene: true")
    if event.record is not None and event.record not in _RECORD:
        return InputEventError(BAD_VALUE, f"record {event.record!r}; valid: {list(_RECORD)} or null")
    if event.task is not None:
        err = check_task_text(event.task)
        if err is not None:
            return err
    t = event.t_s
    if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float))
                          or not math.isfinite(t)):
        return InputEventError(BAD_TYPE, f"sample time t_s must be a finite number, got {t!r}")
    return None


def pose_from_json(value) -> pin.SE3:
    """{"position": [3], "wxyz": [4]} -> SE3; the quaternion must already be unit length."""
    if not isinstance(value, dict):
        raise InputEventError(BAD_TYPE, "pose must be an object {position, wxyz} or null")
    check_keys(value, _POSE_KEYS, "pose")
    missing = [k for k in _POSE_KEYS if k not in value]
    if missing:
        raise InputEventError(BAD_TYPE, f"pose is missing {missing}")
    p = position(value["position"], "pose.position")
    q = unit_quaternion(value["wxyz"], "pose.wxyz")
    return se3_from_pos_wxyz(p, q)


def pose_to_json(pose: pin.SE3) -> dict:
    p, wxyz = se3_to_pos_wxyz(pose)
    return {"position": p.tolist(), "wxyz": wxyz.tolist()}


def parse_event(raw: bytes | str, source_prefix: str = "zenoh:",
                t_s: float | None = None) -> InputEvent:
    """Decode and validate one JSON input event; raises InputEventError with a reason code.

    `t_s` is the event's sample time (its arrival, for zenoh)."""
    obj = loads_untrusted(raw, MAX_EVENT_BYTES)
    if not isinstance(obj, dict):
        raise InputEventError(NOT_AN_OBJECT, f"event must be a JSON object, got {type(obj).__name__}")
    check_keys(obj, KEYS, "event")
    if "v" in obj and not (type(obj["v"]) is int and obj["v"] == 1):
        raise InputEventError(BAD_VALUE, f"version {obj['v']!r}; this leader speaks v=1 (an "
                              "integer)")
    name = source_name(obj.get("source", "anon"))
    for key in _BOOL_KEYS:
        flag(obj, key)
    for key in ("record", "task"):
        if obj.get(key) is not None and not isinstance(obj[key], str):
            raise InputEventError(BAD_TYPE, f"'{key}' must be a string or null")
    gripper = obj.get("gripper")
    if gripper is not None:
        gripper = unit_interval(gripper, "gripper")
    handle = obj.get("handle", "ee")
    if not isinstance(handle, str):
        raise InputEventError(BAD_TYPE, f"'handle' must be one of {list(HANDLES)}")
    pose = None if obj.get("pose") is None else pose_from_json(obj["pose"])
    event = InputEvent(source=f"{source_prefix}{name}", pose=pose,
                       grasp=obj.get("grasp", False), place=obj.get("place", False),
                       realign=obj.get("realign", False), gripper=gripper,
                       record=obj.get("record"), task=obj.get("task"),
                       disconnect=obj.get("disconnect", False),
                       reset_scene=obj.get("reset_scene", False), seed=obj.get("seed"), handle=handle,
                       t_s=t_s)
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
    for key in ("place", "realign", "disconnect", "reset_scene"):
        if getattr(event, key):
            obj[key] = True
    for key in ("gripper", "record", "task", "seed"):
        if getattr(event, key) is not None:
            obj[key] = getattr(event, key)
    if event.handle != "ee":
        obj["handle"] = event.handle
    return json.dumps(obj)
