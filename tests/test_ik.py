"""IK solver and velocity gate on the real Panda model (no mocks)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.ik import IkConfig, IkResult, IkSolver
from ar_puppeteer.core.robot_model import RobotModel

# In-limit seeds: the SRDF rest pose and two others spread over the workspace.
SEEDS = [
    None,  # q_rest
    np.array([0.5, 0.2, -0.3, -1.8, 0.4, 2.0, -0.5]),
    np.array([-1.0, -0.4, 0.8, -2.6, -0.6, 1.2, 1.5]),
]


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load("panda")


@pytest.fixture(scope="module")
def solver(robot) -> IkSolver:
    return IkSolver(robot)


def pose_error(robot: RobotModel, q: np.ndarray, target: pin.SE3) -> tuple[float, float]:
    pose = robot.fk(q, robot.new_data())
    pos = float(np.linalg.norm(pose.translation - target.translation))
    rot = float(np.linalg.norm(pin.log3(pose.rotation.T @ target.rotation)))
    return pos, rot


def in_limits(robot: RobotModel, q: np.ndarray) -> bool:
    return bool(np.all(q >= robot.q_min) and np.all(q <= robot.q_max))


def test_random_reachable_targets_all_converge(robot, solver):
    rng = np.random.default_rng(20240611)
    failures = []
    count = 0
    for seed in SEEDS:
        q_seed = robot.q_rest.copy() if seed is None else seed
        assert in_limits(robot, q_seed)
        for _ in range(200):
            q_goal = np.clip(q_seed + rng.uniform(-0.3, 0.3, robot.nq), robot.q_min, robot.q_max)
            target = robot.fk(q_goal)
            result = solver.solve(target, q_seed)
            count += 1
            pos, rot = pose_error(robot, result.q, target)
            if not (result.converged and pos <= 1e-3 and rot <= math.radians(0.5)
                    and in_limits(robot, result.q) and result.reason is None):
                failures.append((q_goal.round(3).tolist(), result.reason, pos, rot))
            # The reported errors are the real ones.
            assert result.position_error_m == pytest.approx(pos, abs=1e-9)
            assert result.rotation_error_rad == pytest.approx(rot, abs=1e-9)
    assert count >= 500
    assert failures == []


def test_converged_result_meets_the_configured_tolerance(robot, solver):
    q_goal = robot.q_rest + np.array([0.1, -0.1, 0.1, 0.2, -0.1, 0.1, 0.2])
    target = robot.fk(q_goal)
    result = solver.solve(target, robot.q_rest)
    assert result.converged and 1 <= result.iterations <= solver.config.max_iterations
    pos, rot = pose_error(robot, result.q, target)
    assert pos <= 1e-4 and rot <= 1e-3


def test_converged_result_carries_its_ee_position(robot, solver):
    """The FK the solver already did at the solution, so the velocity gate can skip one."""
    for q_goal, start in ((robot.q_rest + 0.05, robot.q_rest), (robot.q_rest, robot.q_rest)):
        result = solver.solve(robot.fk(q_goal), start)
        assert result.converged
        fk = robot.fk(result.q)
        np.testing.assert_allclose(result.ee_xyzquat, pin.SE3ToXYZQUAT(fk), atol=1e-12)
    failed = solver.solve(pin.SE3(np.eye(3), np.array([5.0, 0.0, 0.0])), robot.q_rest)
    assert not failed.converged and failed.ee_xyzquat is None


def test_already_at_target_takes_no_step(robot, solver):
    result = solver.solve(robot.fk(robot.q_rest), robot.q_rest)
    assert result.converged and result.iterations == 0
    np.testing.assert_array_equal(result.q, robot.q_rest)


def test_result_is_a_new_array(robot, solver):
    q_start = robot.q_rest.copy()
    result = solver.solve(robot.fk(robot.q_rest + 0.05), q_start)
    np.testing.assert_array_equal(q_start, robot.q_rest)   # input untouched
    result.q[0] = 99.0
    np.testing.assert_array_equal(q_start, robot.q_rest)


def test_start_array_is_never_handed_back(robot, solver):
    """The solver reads q_start without copying it: every way out must still return a new
    array (converged at once, unreachable at once, no iterations allowed, clipped start)."""
    zero_it = IkSolver(robot, IkConfig(max_iterations=0))
    outside = robot.q_rest.copy()
    outside[3] = robot.q_max[3] + 0.2
    cases = [(solver, robot.fk(robot.q_rest), robot.q_rest.copy()),
             (solver, pin.SE3(np.eye(3), np.array([3.0, 0.0, 0.5])), robot.q_rest.copy()),
             (zero_it, robot.fk(robot.q_rest + 0.1), robot.q_rest.copy()),
             (solver, robot.fk(robot.q_rest), outside)]
    for ik, target, q_start in cases:
        before = q_start.copy()
        result = ik.solve(target, q_start)
        assert result.q is not q_start and not np.shares_memory(result.q, q_start)
        np.testing.assert_array_equal(q_start, before)
    # A strided view and a plain list are accepted as well, with the same answer.
    wide = np.zeros(2 * robot.nq)
    wide[::2] = robot.q_rest
    target = robot.fk(robot.q_rest + 0.05)
    a = solver.solve(target, wide[::2])
    b = solver.solve(target, robot.q_rest.tolist())
    c = solver.solve(target, robot.q_rest)
    assert a.converged and b.converged and c.converged
    np.testing.assert_array_equal(a.q, c.q)
    np.testing.assert_array_equal(b.q, c.q)
    np.testing.assert_array_equal(wide[::2], robot.q_rest)


def test_solver_does_not_disturb_model_data(robot, solver):
    pin.framesForwardKinematics(robot.model, robot.data, robot.q_rest)
    before = robot.data.oMf[robot.ee_frame_id].copy()
    solver.solve(robot.fk(robot.q_rest + 0.2, robot.new_data()), robot.q_rest - 0.1)
    assert robot.data.oMf[robot.ee_frame_id].isApprox(before)


def _fd_jacobian(robot: RobotModel, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """World-aligned Jacobian by central differences of FK (linear; angular via log3)."""
    data = robot.new_data()
    jac = np.zeros((6, robot.nq))
    for i in range(robot.nq):
        dq = np.zeros(robot.nq)
        dq[i] = h
        plus, minus = robot.fk(q + dq, data), robot.fk(q - dq, data)
        jac[:3, i] = (plus.translation - minus.translation) / (2 * h)
        jac[3:, i] = pin.log3(plus.rotation @ minus.rotation.T) / (2 * h)
    return jac


def test_jacobians_match_finite_differences(robot):
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(robot.q_min, robot.q_max)
        fd = _fd_jacobian(robot, q)
        world = robot.jacobian(q, robot.new_data())
        np.testing.assert_allclose(world, fd, atol=1e-6)
        # The solver's two paths, on a Data left at another q: FK then joint Jacobians, or
        # both in one computeJointJacobians(q); then explicit frame placement, LOCAL frame.
        for together in (False, True):
            data = robot.new_data()
            pin.forwardKinematics(robot.model, data, robot.q_rest)
            pin.computeJointJacobians(robot.model, data)
            if together:
                pin.computeJointJacobians(robot.model, data, q)
            else:
                pin.forwardKinematics(robot.model, data, q)
            rotation = pin.updateFramePlacement(robot.model, data, robot.ee_frame_id).rotation
            if not together:
                pin.computeJointJacobians(robot.model, data)
            local = pin.getFrameJacobian(robot.model, data, robot.ee_frame_id, pin.LOCAL)
            np.testing.assert_allclose(np.vstack([rotation @ local[:3], rotation @ local[3:]]),
                                       fd, atol=1e-6)
            np.testing.assert_allclose(rotation, robot.fk(q, robot.new_data()).rotation,
                                       atol=1e-12)


def test_lie_group_difference_is_the_log6_error(robot):
    """The solver's error is SE(3) `difference` on (xyz, quaternion) vectors; it must be the
    twist log6(oMf^-1 target) in the EE frame, including for large rotations (up to ~pi)."""
    rng = np.random.default_rng(9)
    difference = pin.liegroups.SE3().difference
    for k in range(20):
        a = robot.fk(rng.uniform(robot.q_min, robot.q_max), robot.new_data())
        angle = 0.01 if k < 5 else rng.uniform(0.0, 3.1)
        axis = rng.normal(size=3)
        b = pin.SE3(a.rotation @ pin.exp3(angle * axis / np.linalg.norm(axis)),
                    a.translation + rng.uniform(-0.3, 0.3, 3))
        twist = difference(pin.SE3ToXYZQUAT(a), pin.SE3ToXYZQUAT(b))
        np.testing.assert_allclose(twist, pin.log6(a.actInv(b)).vector, atol=1e-9)
        assert np.linalg.norm(twist[3:]) == pytest.approx(angle, abs=1e-9)


def test_drag_along_a_path_stays_continuous(robot, solver):
    """A 20 cm circle in 1 cm steps with a slow wrist roll, each solve warm-started from the
    last result, as the leader does: every step converges and no joint jumps."""
    start = robot.fk(robot.q_rest)
    q = robot.q_rest.copy()
    steps = 126                         # ~1 cm per step on a 0.1 m radius circle
    for k in range(1, steps + 1):
        a = 2 * math.pi * k / steps
        offset = np.array([0.1 * (math.cos(a) - 1.0), 0.1 * math.sin(a), 0.03 * math.sin(2 * a)])
        target = pin.SE3(start.rotation @ pin.exp3(np.array([0.0, 0.0, 0.3 * math.sin(a)])),
                         start.translation + offset)
        result = solver.solve(target, q)
        assert result.converged, (k, result.reason)
        assert np.max(np.abs(result.q - q)) < 0.1, k
        assert in_limits(robot, result.q)
        q = result.q
    pos, rot = pose_error(robot, q, start)
    assert pos < 1e-4 and rot < 1e-3


def test_unreachable_target_fails_with_reason_and_stays_in_limits(robot, solver):
    target = pin.SE3(np.eye(3), np.array([3.0, 0.0, 0.5]))
    result = solver.solve(target, robot.q_rest)
    assert not result.converged
    assert result.reason is not None and "unreachable" in result.reason
    assert in_limits(robot, result.q)
    assert result.iterations <= solver.config.max_iterations
    assert result.position_error_m > 1.5


def test_unconverged_reason_reports_iterations_and_residual(robot):
    tight = IkSolver(robot, IkConfig(max_iterations=1))
    target = robot.fk(robot.q_rest + np.array([0.3, 0.3, -0.3, 0.3, 0.3, -0.3, 0.3]))
    result = tight.solve(target, robot.q_rest)
    assert not result.converged and result.iterations == 1
    assert result.reason.startswith("no convergence after 1 iterations: residual ")
    assert "mm" in result.reason and "deg" in result.reason
    assert in_limits(robot, result.q)


@pytest.mark.parametrize("joint, side", [(0, "max"), (3, "max"), (5, "min"), (1, "min")])
def test_target_with_a_joint_at_its_limit(robot, solver, joint, side):
    q_goal = robot.q_rest.copy()
    q_goal[joint] = robot.q_max[joint] if side == "max" else robot.q_min[joint]
    target = robot.fk(q_goal)
    q_start = q_goal.copy()
    q_start[joint] += -0.4 if side == "max" else 0.4     # the full step overshoots the limit
    q_start = np.clip(q_start, robot.q_min, robot.q_max)
    result = solver.solve(target, q_start)
    assert in_limits(robot, result.q)
    if result.converged:
        pos, rot = pose_error(robot, result.q, target)
        assert pos <= 1e-4 and rot <= 1e-3
    else:
        assert result.reason


@pytest.mark.parametrize("joint, side", [(2, "max"), (2, "min"), (6, "min"), (1, "min")])
def test_active_set_reaches_targets_that_clipping_stalls_on(robot, solver, joint, side):
    """Goals with one joint within 0.05 rad of a limit; the others moved up to 0.4 rad.

    Here a solver that merely clips each step stalls on 25-60 % of the goals (measured while
    writing this test), because the clipped joint keeps absorbing the step.
    """
    rng = np.random.default_rng(100 + joint)
    limit = robot.q_max[joint] if side == "max" else robot.q_min[joint]
    inward = -1.0 if side == "max" else 1.0
    for _ in range(40):
        q_goal = robot.q_rest.copy()
        q_goal[joint] = limit + inward * rng.uniform(0.0, 0.05)
        others = [j for j in range(robot.nq) if j != joint]
        q_goal[others] += rng.uniform(-0.4, 0.4, len(others))
        q_goal = np.clip(q_goal, robot.q_min, robot.q_max)
        result = solver.solve(robot.fk(q_goal), robot.q_rest)
        assert in_limits(robot, result.q)
        assert result.converged, result.reason


def test_starts_a_hair_from_a_limit_stay_inside(robot, solver):
    """Starts 1e-9..1e-2 rad from a limit, goals a drag step away and inside the limits: the
    step-size shortcut of the limit test must never let a joint out, and all converge."""
    rng = np.random.default_rng(17)
    for joint in range(robot.nq):
        for side in ("min", "max"):
            for gap in (1e-9, 1e-6, 1e-4, 1e-2):
                q_start = robot.q_rest.copy()
                q_start[joint] = robot.q_min[joint] + gap if side == "min" \
                    else robot.q_max[joint] - gap
                q_goal = np.clip(q_start + rng.uniform(-0.05, 0.05, robot.nq),
                                 robot.q_min, robot.q_max)
                result = solver.solve(robot.fk(q_goal), q_start)
                assert in_limits(robot, result.q), (joint, side, gap)
                assert result.converged, (joint, side, gap, result.reason)


def test_goals_on_a_limit_from_nearby_starts_stay_inside(robot, solver):
    """1000 solves from 0.02-0.3 rad short of a limit to goals with that joint on the limit
    and the others moved up to 0.4 rad: several steps head for the limit, so the solver's
    running lower bound on the distance to it must shrink with every step (with a bound that
    did not, ~0.4 % of these ended outside the limits)."""
    rng = np.random.default_rng(1)
    for _ in range(1000):
        joint, at_min = int(rng.integers(robot.nq)), bool(rng.integers(2))
        q_start = rng.uniform(robot.q_min + 0.3, robot.q_max - 0.3)
        gap = rng.uniform(0.02, 0.3)
        q_start[joint] = robot.q_min[joint] + gap if at_min else robot.q_max[joint] - gap
        q_goal = np.clip(q_start + rng.uniform(-0.4, 0.4, robot.nq), robot.q_min, robot.q_max)
        q_goal[joint] = robot.q_min[joint] if at_min else robot.q_max[joint]
        result = solver.solve(robot.fk(q_goal), q_start)
        assert in_limits(robot, result.q), (q_start.tolist(), q_goal.tolist())


def test_pinned_joint_is_named_when_the_solve_stalls(robot, solver):
    """From this start the elbow (joint 4) runs into its upper limit and the rest cannot finish.

    The goal is reachable (it is the FK of q_goal), just not by this descent; the solver must
    stop early, stay within limits and say which joint is pinned.
    """
    q_start = np.array([1.71, -0.47, 2.52, -0.36, -2.07, 1.0, -2.44])
    q_goal = np.array([1.79, 0.04, 2.56, -0.97, -2.36, 1.19, -2.29])
    result = solver.solve(robot.fk(q_goal), q_start)
    assert in_limits(robot, result.q)
    if result.converged:     # a better solver may get there: then it must be right
        pos, rot = pose_error(robot, result.q, robot.fk(q_goal))
        assert pos <= 1e-4 and rot <= 1e-3
    else:
        assert "panda_joint4" in result.reason
        assert result.q[3] == pytest.approx(robot.q_max[3])
        assert result.iterations < solver.config.max_iterations


def test_start_outside_limits_is_clipped(robot, solver):
    q_start = robot.q_rest.copy()
    q_start[3] = robot.q_max[3] + 0.3
    result = solver.solve(robot.fk(robot.q_rest), q_start)
    assert in_limits(robot, result.q)
    assert result.converged


def test_bad_inputs_are_refused_with_reasons(robot, solver):
    target = robot.fk(robot.q_rest)
    for joint in range(robot.nq):       # NaN or inf in any joint, even the wrist roll
        for bad in (np.nan, np.inf):
            bad_start = robot.q_rest.copy()
            bad_start[joint] = bad
            r = solver.solve(target, bad_start)
            assert not r.converged and r.reason == "q_start is not finite", (joint, bad)
            assert in_limits(robot, r.q)
    r = solver.solve(target, np.zeros(6))
    assert not r.converged and "shape" in r.reason and in_limits(robot, r.q)
    bad_target = pin.SE3(np.eye(3), np.array([np.nan, 0.0, 0.5]))
    r = solver.solve(bad_target, robot.q_rest)
    assert not r.converged and r.reason == "target pose is not finite"
    np.testing.assert_array_equal(r.q, robot.q_rest)


def test_nullspace_pull_keeps_convergence_and_moves_toward_rest(robot):
    plain = IkSolver(robot)
    pulled = IkSolver(robot, IkConfig(nullspace_gain=0.5))
    rng = np.random.default_rng(5)
    q_seed = SEEDS[1]
    closer = 0
    for _ in range(40):
        target = robot.fk(np.clip(q_seed + rng.uniform(-0.3, 0.3, 7), robot.q_min, robot.q_max))
        a, b = plain.solve(target, q_seed), pulled.solve(target, q_seed)
        assert a.converged and b.converged, b.reason
        assert in_limits(robot, b.q)
        closer += np.linalg.norm(b.q - robot.q_rest) < np.linalg.norm(a.q - robot.q_rest)
    assert closer >= 30


def test_invalid_config_is_refused(robot):
    with pytest.raises(ValueError):
        IkSolver(robot, IkConfig(tol_position_m=0.0))
    with pytest.raises(ValueError):
        IkSolver(robot, IkConfig(max_step_rad=-1.0))


def test_result_types(robot, solver):
    result = solver.solve(robot.fk(robot.q_rest), robot.q_rest)
    assert isinstance(result, IkResult)
    with pytest.raises(AttributeError):
        result.converged = False  # frozen
    assert result.q.dtype == np.float64 and result.q.shape == (7,)
