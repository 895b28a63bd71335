"""One arm of a shared MuJoCo world (world.py) as a Backend: what that arm's FollowerNode and
Controller drive, exactly as they drive a single-arm MujocoBackend.

A view writes only its own arm's actuators (the motor torques, the gripper setpoint with the
Franka-Hand-like grasp hold of backend.py) and reads only its own arm's joints. It never steps
the physics: the pair host's control thread calls `SharedWorld.step` once all arms have
written their controls for a sub-step. So one arm's bad input, hold or watchdog never moves or
stops another arm; only a physics blow-up (shared by nature) stops them all.

The first arm's view (`SceneArmView`) also offers the world's objects, so the follower node of
that arm publishes the scene (follower/scene_publisher.py) and serves its reset, once per pair.
"""

from __future__ import annotations

from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.backend import Backend, BackendState
from ar_puppeteer.follower.mujoco.backend import GripperHold, _span, stability_margin
from ar_puppeteer.follower.mujoco.model import BuiltModel


class ArmView(Backend):
    name = "mujoco"
    mode = "torque"

    def __init__(self, robot: RobotModel, world, arm: str, built: BuiltModel):
        super().__init__(robot)
        self.world, self.arm, self.built = world, arm, built
        self._q_at, self._v_at = _span(built.arm_qpos), _span(built.arm_dof)
        self._u_at = _span(built.arm_actuators)
        self._grip_at, self._gq_at = built.gripper_actuator, built.gripper_qpos
        self._finger_qpos = list(built.finger_qpos)
        self._grip = GripperHold(robot.config)
        self._q0 = robot.q_rest.copy()
        self._tau = [0.0] * robot.nq
        self._state: BackendState | None = None
        self.connected = False

    @property
    def scene(self):
        return self.world.scene

    def check_stable(self, kd_nms_per_rad, dt_s: float, limit: float = 1.0) -> float:
        """dt * max eig(M^-1 Kd) of this arm on the shared world's mass matrix."""
        return stability_margin(self.world.model, self._q_at, self.built.arm_dof, self._q0,
                                kd_nms_per_rad, dt_s, limit)

    def reset_pose(self, data) -> None:
        """The world's reset: this arm at its rest pose, gripper at rest (world.connect)."""
        data.qpos[self._q_at] = self._q0
        g = min(max(self.config.rest_gripper_m, self._grip.lo), self._grip.hi)
        data.qpos[self._finger_qpos] = g
        if self._grip_at is not None:
            data.ctrl[self._grip_at] = g
        self._grip.reset(g)
        self._tau = [0.0] * self.robot.nq

    def snapshot(self) -> None:
        d = self.world.data
        qpos = d.qpos
        self._state = BackendState(qpos[self._q_at].tolist(), d.qvel[self._v_at].tolist(),
                                   self._tau,
                                   0.0 if self._gq_at is None else float(qpos[self._gq_at]))

    # the Backend interface
    def connect(self) -> BackendState:
        self.world.connect()
        self.connected = True
        return self._state

    def read_state(self) -> BackendState:
        return self._state

    def apply_command(self, tau_nm, q_target_rad, gripper_target_m, dt_s) -> None:
        """Write this arm's controls for the world's next step (the pair host steps it)."""
        ctrl = self.world.data.ctrl
        ctrl[self._u_at] = tau_nm
        if self._grip_at is not None:
            ctrl[self._grip_at] = self._grip.setpoint(gripper_target_m, self._state.gripper_m)
        self._tau = tau_nm

    def disconnect(self) -> None:
        self.connected = False

    def status(self) -> dict:
        w = self.world
        return {"scene": w.scene.name, "seed": w.seed, "generation": w.generation,
                "sim_time_s": round(w.sim_time_s, 3), "pair": w.pair.name, "arm": self.arm,
                "shared_world": True}


class SceneArmView(ArmView):
    """The first arm's view: also the world's objects (published once for the pair)."""

    @property
    def object_names(self):
        return self.world.object_names

    @property
    def generation(self) -> int:
        return self.world.generation

    @property
    def scene_frame_id(self) -> str:
        return self.world.description()["frame_id"]

    def object_poses(self):
        return self.world.object_poses()

    def object_contacts(self):
        return self.world.object_contacts()

    def contacts_by_arm(self):
        return self.world.contacts_by_arm()

    def description(self) -> dict:
        return self.world.description()

    def request_reset(self, seed: int) -> None:
        self.world.request_reset(seed)

    def reset_objects(self, seed: int, tries: int = 50) -> dict:
        return self.world.reset_objects(seed, tries)
