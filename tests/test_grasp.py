"""Grasp sphere state machine: transitions, rising-edge rule, FAULT latch, rigid-link offset."""

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.grasp import Grasp, GraspOutput, SphereState

R = 0.08
IDLE, HOVER, GRASPED, FAULT = (SphereState.IDLE, SphereState.HOVER, SphereState.GRASPED,
                               SphereState.FAULT)
EE = pin.SE3(pin.utils.rpyToMatrix(0.3, -0.2, 1.1), np.array([0.0, 0.0, 0.5]))
POSES = {
    "in": pin.SE3(pin.utils.rpyToMatrix(0.0, 0.4, 0.0), np.array([0.03, -0.02, 0.51])),
    "in2": pin.SE3(pin.utils.rpyToMatrix(1.0, 0.0, 0.2), np.array([-0.05, 0.0, 0.45])),
    "edge": pin.SE3(np.eye(3), np.array([R, 0.0, 0.5])),           # exactly on the surface
    "out": pin.SE3(np.eye(3), np.array([0.3, 0.0, 0.5])),
    "just_out": pin.SE3(np.eye(3), np.array([R + 1e-6, 0.0, 0.5])),
    None: None,
}


def run(steps):
    """Apply (pose, pressed) updates and 'fault' / 'release' calls; return the states seen."""
    g = Grasp(R)
    seen = []
    for step in steps:
        if step == "fault":
            g.fault("IK did not converge")
            seen.append(g.state)
        elif step == "release":
            g.release()
            seen.append(g.state)
        else:
            pose, pressed = step
            out = g.update(POSES[pose], pressed, EE)
            assert isinstance(out, GraspOutput)
            assert out.state is g.state
            assert (out.target is not None) == (out.state is GRASPED)
            assert (out.fault_reason is not None) == (out.state is FAULT)
            seen.append(out.state)
    return seen


T, F = True, False
CASES = {
    "outside idle": ([("out", F)], [IDLE]),
    "inside hover": ([("in", F)], [HOVER]),
    "on the surface counts as inside": ([("edge", F)], [HOVER]),
    "just outside idle": ([("just_out", F)], [IDLE]),
    "tracking lost idle": ([(None, F), (None, T)], [IDLE, IDLE]),
    "press inside grasps": ([("in", F), ("in", T)], [HOVER, GRASPED]),
    "first sample pressed inside grasps": ([("in", T)], [GRASPED]),
    "press on the surface grasps": ([("edge", T)], [GRASPED]),
    "press just outside does not grasp": ([("just_out", T)], [IDLE]),
    "pressed outside then moved in does not grasp":
        ([("out", T), ("in", T), ("in", T)], [IDLE, IDLE, IDLE]),
    "...until released and pressed again":
        ([("out", T), ("in", T), ("in", F), ("in", T)], [IDLE, IDLE, HOVER, GRASPED]),
    "held grasp survives leaving the sphere": ([("in", T), ("out", T)], [GRASPED, GRASPED]),
    "release inside -> hover": ([("in", T), ("in", F)], [GRASPED, HOVER]),
    "release outside -> idle": ([("in", T), ("out", T), ("out", F)], [GRASPED, GRASPED, IDLE]),
    "fault while grasped": ([("in", T), "fault", ("in", T)], [GRASPED, FAULT, FAULT]),
    "fault cleared only by release then regrasp":
        ([("in", T), "fault", ("in", T), ("in", F), ("in", T)],
         [GRASPED, FAULT, FAULT, HOVER, GRASPED]),
    "held press through fault stays FAULT even back inside":
        ([("in", T), "fault", ("out", T), ("in", T), ("in2", T), (None, T), ("in", T)],
         [GRASPED, FAULT, FAULT, FAULT, FAULT, FAULT, FAULT]),
    "fault released outside -> idle": ([("in", T), "fault", ("out", F)], [GRASPED, FAULT, IDLE]),
    "fault ignored unless grasped": ([("in", F), "fault", ("out", F), "fault"],
                                     [HOVER, HOVER, IDLE, IDLE]),
    "tracking lost while grasped releases":
        ([("in", T), (None, T), ("in", T), ("in", F), ("in", T)],
         [GRASPED, IDLE, IDLE, HOVER, GRASPED]),
    "forced release needs a fresh press":
        ([("in", T), "release", ("in", T), ("in", F), ("in", T)],
         [GRASPED, IDLE, IDLE, HOVER, GRASPED]),
    "forced release from fault": ([("in", T), "fault", "release", ("in", T), ("in", F)],
                                  [GRASPED, FAULT, IDLE, IDLE, HOVER]),
    "forced release while hovering stays hover": ([("in", F), "release", ("in", F)],
                                                  [HOVER, HOVER, HOVER]),
}


@pytest.mark.parametrize("steps, expected", CASES.values(), ids=CASES.keys())
def test_transitions(steps, expected):
    assert run(steps) == expected


def test_state_names_are_the_wire_values():
    assert [s.value for s in SphereState] == ["IDLE", "HOVER", "GRASPED", "FAULT", "PARTIAL"]


def test_partial_is_shown_only_while_grasped_and_cleared_by_any_end_of_the_hold():
    ee = pin.SE3.Identity()
    g = Grasp(0.08)
    g.update(ee, True, ee)
    assert g.state is SphereState.GRASPED and g.shown is SphereState.GRASPED
    g.partial = True                          # the leader: IK reached the position only
    assert g.shown is SphereState.PARTIAL and g.state is SphereState.GRASPED
    g.update(ee, True, ee)                    # still held: still shown partial
    assert g.shown is SphereState.PARTIAL
    g.update(ee, False, ee)                   # let go
    assert not g.partial and g.shown is SphereState.HOVER
    g.update(ee, True, ee)
    g.partial = True
    g.fault("IK: no convergence")
    assert g.shown is SphereState.FAULT and not g.partial
    g.update(ee, False, ee)
    g.update(ee, True, ee)
    g.partial = True
    g.release()
    assert not g.partial and g.shown is not SphereState.PARTIAL


def assert_se3_close(a: pin.SE3, b: pin.SE3, tol=1e-12):
    np.testing.assert_allclose(a.translation, b.translation, atol=tol)
    np.testing.assert_allclose(a.rotation, b.rotation, atol=tol)


def test_grasp_takes_offset_and_target_follows_rigidly():
    g = Grasp(R)
    c0 = POSES["in"]
    out = g.update(c0, True, EE)
    assert out.state is GRASPED
    assert_se3_close(out.target, EE)                    # no jump at the moment of grasping
    assert_se3_close(g.offset, c0.inverse() * EE)
    # Move the hand by a world-frame rigid motion W: rotate 90 deg about z and tilt, translate.
    w = pin.SE3(pin.utils.rpyToMatrix(0.2, 0.0, np.pi / 2), np.array([0.1, -0.25, 0.05]))
    c1 = w * c0
    out = g.update(c1, True, EE)  # the arm has not moved yet: EE argument unchanged
    assert out.state is GRASPED
    expected_position = w.rotation @ EE.translation + w.translation
    np.testing.assert_allclose(out.target.translation, expected_position, atol=1e-12)
    np.testing.assert_allclose(out.target.rotation, w.rotation @ EE.rotation, atol=1e-12)
    # Rigid body: the controller-to-target relation is what it was at the grasp.
    assert_se3_close(c1.inverse() * out.target, c0.inverse() * EE)
    assert np.linalg.norm(out.target.translation - c1.translation) == pytest.approx(
        np.linalg.norm(EE.translation - c0.translation), abs=1e-12)
    # A pure rotation of the hand about itself swings the EE around the hand.
    spin = pin.SE3(c1.rotation @ pin.utils.rpyToMatrix(0.0, 0.0, np.pi), c1.translation)
    out = g.update(spin, True, EE)
    lever = c1.rotation.T @ (out.target.translation - c1.translation)
    lever0 = c0.rotation.T @ (EE.translation - c0.translation)
    np.testing.assert_allclose(lever, pin.utils.rpyToMatrix(0.0, 0.0, np.pi) @ lever0, atol=1e-12)


def test_regrasp_takes_a_new_offset():
    g = Grasp(R)
    g.update(POSES["in"], True, EE)
    first = g.offset
    g.update(POSES["out"], True, EE)
    out = g.update(POSES["out"], False, EE)
    assert out.state is IDLE and g.offset is None
    ee2 = pin.SE3(pin.utils.rpyToMatrix(0.0, 0.5, -0.3), np.array([0.2, 0.1, 0.4]))
    c2 = pin.SE3(pin.utils.rpyToMatrix(-0.4, 0.1, 0.0), ee2.translation + [0.0, 0.04, -0.02])
    assert g.update(c2, False, ee2).state is HOVER
    out = g.update(c2, True, ee2)
    assert out.state is GRASPED
    assert_se3_close(g.offset, c2.inverse() * ee2)
    assert_se3_close(out.target, ee2)
    assert not np.allclose(g.offset.homogeneous, first.homogeneous)


def test_regrasp_after_fault_takes_the_offset_at_that_moment():
    g = Grasp(R)
    g.update(POSES["in"], True, EE)
    g.fault("joint speed 1.4 rad/s > 1.0 rad/s")
    out = g.update(POSES["in2"], True, EE)
    assert out.state is FAULT and out.target is None
    assert out.fault_reason == g.fault_reason == "joint speed 1.4 rad/s > 1.0 rad/s"
    g.fault("a later failure")  # the first reason is kept: it is what went wrong
    assert g.fault_reason == "joint speed 1.4 rad/s > 1.0 rad/s"
    assert g.offset is None
    assert g.update(POSES["in2"], False, EE).fault_reason is None
    out = g.update(POSES["in2"], True, EE)
    assert out.state is GRASPED
    assert_se3_close(g.offset, POSES["in2"].inverse() * EE)
    assert_se3_close(out.target, EE)


def test_non_finite_controller_pose_is_tracking_lost():
    g = Grasp(R)
    g.update(POSES["in"], True, EE)
    bad = pin.SE3(np.eye(3), np.array([np.nan, 0.0, 0.5]))
    out = g.update(bad, True, EE)
    assert out.state is IDLE and out.target is None
    assert g.rejected_poses == 1


def test_offset_is_a_copy():
    g = Grasp(R)
    g.update(POSES["in"], True, EE)
    g.offset.translation = np.array([9.0, 9.0, 9.0])
    assert_se3_close(g.update(POSES["in"], True, EE).target, EE)


@pytest.mark.parametrize("radius", [0.0, -0.1, float("nan"), float("inf"), "0.08"])
def test_bad_radius_rejected(radius):
    with pytest.raises(ValueError, match="radius_m"):
        Grasp(radius)
