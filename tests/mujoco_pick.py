"""A scripted operator that picks a cube top-down with any arm, on the follower's own Controller
and the MuJoCo backend on simulated time (1 ms ticks): what tests/test_robots.py runs per robot.

It does what a person would do: over a cube (the arm's approach axis down, its jaws closing
across two faces: `[mujoco.workspace]` of the robot TOML), down, close, lift. MuJoCo decides:
the cube must rise with the hand. An arm without a gripper cannot pick: its flange comes down
onto the cube instead and MuJoCo must report the contact.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from ar_puppeteer.core.ik import IkSolver
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.controller import Controller
from ar_puppeteer.follower.mujoco.backend import MujocoBackend
from ar_puppeteer.follower.mujoco.scene_fit import load_workspace

TICK_S = 0.001


class Operator:
    """The follower's Controller on the MuJoCo backend, driven by IK targets every 20 ms."""

    def __init__(self, robot: RobotModel, backend: MujocoBackend):
        self.robot, self.backend = robot, backend
        self.controller = Controller(backend, robot.config.follower)
        self.t = 0.0
        self.controller.start(backend.connect(), self.t)
        self.q = robot.q_rest.copy()
        self.ik = IkSolver(robot)
        self.gripper = robot.config.gripper_open_m

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / TICK_S)):
            self.t += TICK_S
            self.controller.set_target(self.q, self.gripper, self.t)
            self.controller.step(self.t)

    def move(self, rotation: np.ndarray, xyz, seconds: float) -> None:
        """Straight line and a uniform turn of the EE target, like a leader's commands."""
        start = self.robot.fk(self.q)
        turn = pin.log3(start.rotation.T @ rotation)
        n = round(seconds / 0.02)
        for k in range(1, n + 1):
            s = k / n
            target = pin.SE3(start.rotation @ pin.exp3(turn * s),
                             start.translation + (np.asarray(xyz) - start.translation) * s)
            res = self.ik.solve(target, self.q)
            assert res.converged, (k, res.reason)
            self.q = res.q
            self.run(0.02)

    def cube(self, name: str) -> np.ndarray:
        return np.array(dict(zip(self.backend.object_names, self.backend.object_poses()))[name])


def _top_down(ws, yaw: float, reference: np.ndarray) -> np.ndarray:
    """The EE rotation with the approach axis pointing down and the jaws closing across two of
    the cube's faces (yaw + k 90 deg), the k nearest to `reference`."""
    a = np.asarray(ws.approach_axis)
    c = np.asarray(ws.closing_axis) if ws.closing_axis is not None else \
        np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    c = c / np.linalg.norm(c)
    ee = np.column_stack([a, c, np.cross(a, c)])
    down = np.array([0.0, 0.0, -1.0])
    best, best_angle = None, math.inf
    for k in range(4):
        th = yaw + k * math.pi / 2
        d = np.array([math.cos(th), math.sin(th), 0.0])
        rot = np.column_stack([down, d, np.cross(down, d)]) @ ee.T
        angle = float(np.linalg.norm(pin.log3(reference.T @ rot)))
        if angle < best_angle:
            best, best_angle = rot, angle
    return best


def pick_or_touch(robot: RobotModel, backend: MujocoBackend) -> None:
    """Pick the cube nearest the middle of the arm's area and lift it (or, without a gripper,
    touch it with the flange); asserts on what MuJoCo reports."""
    cfg = robot.config
    ws = load_workspace(cfg)
    op = Operator(robot, backend)
    s = ws.object_m
    cubes = {n: op.cube(n) for n in backend.object_names}
    # the cube nearest to the middle of the arm's area
    target = min(cubes, key=lambda n: abs(math.hypot(*cubes[n][:2]) - ws.reach_m))
    c = cubes[target]
    yaw = 2 * math.atan2(c[5], c[6])      # the pose is (x, y, z, qx, qy, qz, qw), a yaw only
    rot = _top_down(ws, yaw, robot.fk(robot.q_rest).rotation)
    above = s + max(0.05, 1.5 * s)
    grip = rot @ np.asarray(ws.grasp_point_m)     # EE -> held cube centre, world axes

    def at(z: float) -> np.ndarray:               # the EE position that puts that point here
        return np.array([c[0], c[1], z]) - grip

    op.move(rot, at(above), 2.0)
    op.run(0.3)
    if cfg.has_gripper:
        op.move(rot, at(0.5 * s), 1.5)
        op.run(0.3)
        op.gripper = cfg.gripper_closed_m
        op.run(0.6)
        op.move(rot, at(above + 0.05), 1.5)
        op.run(0.3)
        lifted = op.cube(target)
        assert lifted[2] > 0.5 * s + 0.04, f"{cfg.name}: the cube only rose to z={lifted[2]:.3f} m"
        others = [op.cube(n) for n in backend.object_names if n != target]
        assert all(abs(p[2] - 0.5 * s) < 2e-3 for p in others), "other cubes were disturbed"
    else:
        op.move(rot, at(s - 0.002), 1.5)   # 2 mm into the cube's top: it must touch
        op.run(0.3)
        touching, _, _ = backend.object_contacts()
        assert target in touching, f"{cfg.name}: the flange never touched {target} ({touching})"
