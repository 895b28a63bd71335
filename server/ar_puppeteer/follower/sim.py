"""`sim` backend: the robot's arm simulated with the shared `ArmDynamics`, gravity-compensated
like a torque-controlled arm's own controller, integrated on whatever `dt_s` the controller
measured. The gripper is a first-order lag toward its target, in the gripper joint's unit (and
stays at 0 on an arm without a gripper, whose range is 0 .. 0)."""

from __future__ import annotations

import numpy as np

from ar_puppeteer.core.dynamics import ArmDynamics
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.backend import Backend, BackendState, register_backend


class SimBackend(Backend):
    name = "sim"
    mode = "torque"

    def __init__(self, robot: RobotModel, q0: np.ndarray | None = None,
                 gripper_time_constant_s: float = 0.05):
        super().__init__(robot)
        gains = robot.config.follower.gains
        armature = gains.armature_kgm2 if any(gains.armature_kgm2) else None
        self.dynamics = ArmDynamics(robot, armature_kgm2=armature, gravity_compensated=True)
        self._q0 = robot.q_rest.copy() if q0 is None else np.asarray(q0, dtype=float).copy()
        self._gripper_tc_s = gripper_time_constant_s
        self._g_lo = min(robot.config.gripper_closed_m, robot.config.gripper_open_m)
        self._g_hi = max(robot.config.gripper_closed_m, robot.config.gripper_open_m)
        self.gripper_m = float(np.clip(robot.config.rest_gripper_m, self._g_lo, self._g_hi))
        self._tau = [0.0] * robot.nq
        self.connected = False

    def check_stable(self, kd_nms_per_rad, dt_s: float) -> float:
        """Raises UnstableGainsError if these gains would blow up at sub-steps of `dt_s`."""
        return self.dynamics.check_stable(kd_nms_per_rad, dt_s, who="sim follower")

    def connect(self) -> BackendState:
        self.dynamics.reset(self._q0)
        self.connected = True
        return self.read_state()

    def read_state(self) -> BackendState:
        d = self.dynamics
        return BackendState(d.q_list, d.qdot_list, self._tau, self.gripper_m)

    def apply_command(self, tau_nm, q_target_rad, gripper_target_m, dt_s) -> None:
        self._tau = tau_nm
        self.dynamics.step(tau_nm, dt_s)
        target = min(max(gripper_target_m, self._g_lo), self._g_hi)
        k = dt_s / self._gripper_tc_s
        self.gripper_m += (target - self.gripper_m) * (k if k < 1.0 else 1.0)

    def disconnect(self) -> None:
        self.connected = False


register_backend("sim", SimBackend, summary="the robot's arm simulated in-process (no robot needed)")
