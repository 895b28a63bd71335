"""The headset protocol without sockets: parsing with the one validator, the page clock, events."""

from __future__ import annotations

import json

import numpy as np
import pytest
from ar_puppeteer.core import frames
from ar_puppeteer.inputs import events as ev
from ar_puppeteer.inputs.events import InputEventError
from ar_puppeteer.inputs.xr.protocol import (
    HEADSET_TASK,
    Buttons,
    PageClock,
    event_from_input,
    parse_input,
)


def hand(p, q=(0.0, 0.0, 0.0, 1.0), **buttons) -> dict:
    return {"p": list(p), "q": list(q), **buttons}


def input_msg(seq: int, right=None, left=None, ms: float = 1.0) -> str:
    return json.dumps({"t": "input", "seq": seq, "ms": ms, "right": right, "left": left})


def test_parse_input_rules():
    ok = parse_input(input_msg(1, right=hand([0, 1, 0], q=(0, 0, 0, 1.001), trigger=0.5, a=True)))
    assert ok.right.a and ok.right.trigger == 0.5 and abs(ok.right.quat_xyzw[3] - 1) < 1e-9
    for raw, code in [('[1,2]', ev.NOT_AN_OBJECT), ('{"t":"other"}', ev.BAD_VALUE),
                      (input_msg(1) + " " * 5000, ev.TOO_LARGE),
                      (json.dumps({"t": "input", "seq": 1.5}), ev.BAD_TYPE),
                      (json.dumps({"t": "input", "ms": -1}), ev.OUT_OF_RANGE),
                      (json.dumps({"t": "input", "extra": 1}), ev.UNKNOWN_KEY),
                      (input_msg(1, left=hand([0, 1, 0], a=True)), ev.UNKNOWN_KEY),
                      (input_msg(1, right=hand([0, 200, 0])), ev.OUT_OF_RANGE),
                      ('{"t": "input", "seq": 1}'.encode("utf-16"), ev.BINARY)]:
        with pytest.raises(InputEventError) as err:
            parse_input(raw)
        assert err.value.code == code, raw



def test_page_clock_keeps_frame_spacing_through_a_burst():
    """Frames 14 ms apart that arrive together after a 0.3 s stall keep their 14 ms spacing,
    and no frame time is mapped later than its arrival."""
    clock = PageClock()
    arrivals = [10.000, 10.014 + 0.002, 10.028 + 0.001]            # small network jitter
    arrivals += [10.35] * 5                                         # a stall, then a burst
    ms = [5000.0 + 14.0 * k for k in range(len(arrivals))]
    times = [clock.to_server(m, a) for m, a in zip(ms, arrivals)]
    assert np.allclose(np.diff(times), 0.014, atol=1e-9)
    assert all(t <= a + 1e-12 for t, a in zip(times, arrivals))
    assert times[0] == pytest.approx(10.0)


def test_page_clock_refuses_frame_times_that_go_back():
    clock = PageClock()
    clock.to_server(100.0, 1.0)
    clock.to_server(100.0, 1.01)                                    # the same frame again: fine
    with pytest.raises(InputEventError) as err:
        clock.to_server(99.0, 1.02)
    assert err.value.code == ev.OUT_OF_ORDER


def test_event_from_input_edges_pose_and_record_toggle():
    buttons = Buttons()
    right = hand([0.1, 1.0, -0.3], trigger=0.4, a=True, b=True)
    e1 = event_from_input("xr:1", parse_input(input_msg(1, right=right)), buttons, 5.0, None)
    assert e1.grasp and e1.place and e1.gripper == pytest.approx(0.4) and e1.t_s == 5.0
    np.testing.assert_allclose(e1.pose.translation,
                               frames.xr_to_world([0.1, 1.0, -0.3], [0, 0, 0, 1]).translation)
    e2 = event_from_input("xr:1", parse_input(input_msg(2, right=right)), buttons, 5.01, None)
    assert not e2.place, "B held: no second rising edge"
    left = hand([-0.2, 1.0, -0.3], x=True, y=True)
    e3 = event_from_input("xr:1", parse_input(input_msg(3, left=left)), buttons, 5.02, None)
    assert e3.realign and e3.record == "start" and e3.task == HEADSET_TASK and e3.pose is None
    left_up = hand([-0.2, 1.0, -0.3])
    event_from_input("xr:1", parse_input(input_msg(4, left=left_up)), buttons, 5.03, None)
    e5 = event_from_input("xr:1", parse_input(input_msg(5, left=left)), buttons, 5.04,
                          {"active": True, "task": "stack"})
    assert e5.record == "stop"


def _heading_deg(event) -> float:
    x = event.pose.rotation[:, 0]
    return float(np.degrees(np.arctan2(x[1], x[0])))


def test_b_aims_along_the_target_ray_and_falls_back_to_the_grip():
    """The grip pitched 115 degrees up (its -Z tipped over backwards) but the ray pointing 70
    degrees up ahead: B faces the robot along the ray. Without a ray: the grip's forward."""
    import pinocchio as pin

    def quat(yaw_deg, pitch_deg):
        r = pin.utils.rpyToMatrix(0.0, np.radians(yaw_deg), 0.0) @ \
            pin.utils.rpyToMatrix(np.radians(pitch_deg), 0.0, 0.0)
        q = pin.Quaternion(r)
        return [q.x, q.y, q.z, q.w]

    grip, ray = quat(0.0, 115.0), quat(0.0, 70.0)
    aimed = event_from_input("xr:1", parse_input(input_msg(1, right=hand(
        [0, 1, 0], grip, r=ray, b=True))), Buttons(), 1.0, None)
    gripped = event_from_input("xr:1", parse_input(input_msg(1, right=hand(
        [0, 1, 0], grip, b=True))), Buttons(), 1.0, None)
    ahead = _heading_deg(event_from_input("xr:1", parse_input(input_msg(1, right=hand(
        [0, 1, 0], quat(0.0, 0.0), b=True))), Buttons(), 1.0, None))
    assert abs(_heading_deg(aimed) - ahead) < 1e-6
    assert abs(abs(_heading_deg(gripped) - ahead) - 180.0) < 1e-6   # the grip tips over
    with pytest.raises(InputEventError) as err:
        parse_input(input_msg(1, right=hand([0, 1, 0], r=[0, 0, 0, 2])))
    assert err.value.code == ev.NON_UNIT_QUATERNION
