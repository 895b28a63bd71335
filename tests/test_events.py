"""Input event parsing and validation: every refusal has its reason code; good events round-trip."""

from __future__ import annotations

import json
import math

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.inputs import events as ev
from ar_puppeteer.inputs.events import (
    InputEvent,
    InputEventError,
    check_event,
    parse_event,
)


def _pose(position=(0.3, 0.0, 0.5), wxyz=(1.0, 0.0, 0.0, 0.0)) -> dict:
    return {"position": list(position), "wxyz": list(wxyz)}


def test_full_event_parses_with_source_prefix_and_normalised_quaternion():
    h = math.sqrt(0.5) * (1 + 5e-4)  # slightly off unit length, within tolerance
    raw = json.dumps({"v": 1, "source": "alice", "pose": _pose(wxyz=(h, 0, 0, h)), "grasp": True,
                      "place": False, "realign": True, "gripper": 0.25, "record": "start",
                      "task": "stack", "disconnect": False})
    e = parse_event(raw)
    assert e.source == "zenoh:alice" and e.grasp and e.realign and not e.place
    assert e.gripper == 0.25 and e.record == "start" and e.task == "stack"
    assert np.allclose(e.pose.translation, [0.3, 0.0, 0.5])
    r = e.pose.rotation
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.allclose(r, pin.utils.rpyToMatrix(0, 0, math.pi / 2), atol=1e-9)


def test_defaults_and_round_trip():
    e = parse_event("{}", source_prefix="zenoh:")
    assert e == InputEvent(source="zenoh:anon")
    original = InputEvent(source="bob", pose=pin.SE3(pin.utils.rpyToMatrix(0.1, 0.2, 0.3),
                                                      np.array([0.1, -0.2, 0.3])),
                          grasp=True, gripper=1.0, record="stop", disconnect=True)
    back = parse_event(ev.event_to_json(original), source_prefix="")
    assert back.source == "bob" and back.grasp and back.disconnect and back.record == "stop"
    assert back.gripper == 1.0
    assert np.allclose(back.pose.homogeneous, original.pose.homogeneous, atol=1e-12)


@pytest.mark.parametrize("raw, code", [
    ("{not json", ev.MALFORMED_JSON),
    (b"\xff\xfe\x00", ev.BAD_ENCODING),
    ("[]", ev.NOT_AN_OBJECT),
    ("null", ev.NOT_AN_OBJECT),
    ('"grasp"', ev.NOT_AN_OBJECT),
    ('{"grasp": true, "jump": 1}', ev.UNKNOWN_KEY),
    ('{"pose": {"position": [0, 0, 0], "wxyz": [1, 0, 0, 0], "scale": 2}}', ev.UNKNOWN_KEY),
    ('{"grasp": 1}', ev.BAD_TYPE),
    ('{"place": "true"}', ev.BAD_TYPE),
    ('{"realign": null}', ev.BAD_TYPE),
    ('{"gripper": true}', ev.BAD_TYPE),
    ('{"gripper": "0.5"}', ev.BAD_TYPE),
    ('{"source": 7}', ev.BAD_TYPE),
    ('{"task": 7}', ev.BAD_TYPE),
    ('{"pose": [0, 0, 0]}', ev.BAD_TYPE),
    ('{"pose": {"position": [0, 0, 0]}}', ev.BAD_TYPE),
    ('{"pose": {"position": [0, 0], "wxyz": [1, 0, 0, 0]}}', ev.BAD_TYPE),
    ('{"pose": {"position": [0, 0, true], "wxyz": [1, 0, 0, 0]}}', ev.BAD_TYPE),
    ('{"pose": {"position": [NaN, 0, 0], "wxyz": [1, 0, 0, 0]}}', ev.NOT_FINITE),
    ('{"pose": {"position": [0, 0, 0], "wxyz": [1, 0, -Infinity, 0]}}', ev.NOT_FINITE),
    ('{"gripper": NaN}', ev.NOT_FINITE),
    ('{"pose": {"position": [0, 0, 0], "wxyz": [1, 1, 0, 0]}}', ev.NON_UNIT_QUATERNION),
    ('{"pose": {"position": [0, 0, 0], "wxyz": [0, 0, 0, 0]}}', ev.NON_UNIT_QUATERNION),
    ('{"pose": {"position": [0, 0, 0], "wxyz": [0.99, 0, 0, 0]}}', ev.NON_UNIT_QUATERNION),
    ('{"pose": {"position": [0, 0, 101], "wxyz": [1, 0, 0, 0]}}', ev.OUT_OF_RANGE),
    ('{"gripper": -0.01}', ev.OUT_OF_RANGE),
    ('{"gripper": 1.01}', ev.OUT_OF_RANGE),
    ('{"task": "' + "t" * 501 + '"}', ev.OUT_OF_RANGE),
    ('{"record": "pause"}', ev.BAD_VALUE),
    ('{"source": "two words"}', ev.BAD_VALUE),
    ('{"source": ""}', ev.BAD_VALUE),
    ('{"v": 2}', ev.BAD_VALUE),
    ("{" + '"task": "' + "x" * 5000 + '"}', ev.TOO_LARGE),
])
def test_bad_events_are_refused_with_their_reason(raw, code):
    with pytest.raises(InputEventError) as info:
        parse_event(raw)
    assert info.value.code == code, str(info.value)
    assert str(info.value)  # a human-readable reason too


def test_check_event_validates_in_process_events():
    ok = InputEvent(source="xr:3", pose=pin.SE3.Identity(), grasp=True, gripper=0.5)
    assert check_event(ok) is None
    bad_rot = pin.SE3(np.diag([1.0, 1.0, -1.0]), np.zeros(3))  # a reflection, not a rotation
    cases = [
        (InputEvent(source="xr:3", gripper=float("inf")), ev.NOT_FINITE),
        (InputEvent(source="xr:3", gripper=2.0), ev.OUT_OF_RANGE),
        (InputEvent(source="xr:3", grasp=1), ev.BAD_TYPE),
        (InputEvent(source="xr:3", pose=bad_rot), ev.NON_UNIT_QUATERNION),
        (InputEvent(source="xr:3", pose=pin.SE3(np.eye(3), np.array([np.nan, 0, 0]))),
         ev.NOT_FINITE),
        (InputEvent(source="xr:3", pose=(0, 0, 0)), ev.BAD_TYPE),
        (InputEvent(source="x" * 65), ev.BAD_VALUE),
        (InputEvent(source="xr:3", record="go"), ev.BAD_VALUE),
        ("an event", ev.BAD_TYPE),
    ]
    for event, code in cases:
        err = check_event(event)
        assert err is not None and err.code == code, (event, err)


@pytest.mark.parametrize("raw", [
    '{"record": "start", "task": "a\\u0000b"}',     # an escaped NUL decodes to one (#20)
    '{"record": "start", "task": "pick\\nplace"}',
    '{"record": "start", "task": "\\u001b[31mred"}',
    '{"record": "start", "task": "del\\u007f"}',
    '{"record": "start", "task": "c1\\u0085"}',
    '{"record": "start", "task": "tab\\there"}',
])
def test_control_characters_in_a_task_are_refused_like_a_raw_nul(raw):
    with pytest.raises(InputEventError) as info:
        parse_event(raw)
    assert info.value.code == ev.BAD_ENCODING and "control character" in str(info.value)
    with pytest.raises(InputEventError) as raw_nul:
        parse_event(b'{"record": "start", "task": "a\x00b"}')
    assert raw_nul.value.code == info.value.code


def test_check_task_text_is_the_one_task_rule():
    """The recorder's own control input calls the same function."""
    assert ev.check_task_text("Stack the three cubes, red on top (ü, 日本)") is None
    assert ev.check_task_text("t" * ev.MAX_TASK_CHARS) is None
    assert ev.check_task_text("t" * (ev.MAX_TASK_CHARS + 1)).code == ev.OUT_OF_RANGE
    assert ev.check_task_text(7).code == ev.BAD_TYPE
    assert ev.check_task_text("a\ud800b").code == ev.BAD_ENCODING
    assert ev.check_task_text("a\x00b").code == ev.BAD_ENCODING
    assert check_event(InputEvent(source="s", task="a\x00b")).code == ev.BAD_ENCODING
