"""`mujoco` backend: the arm and a scene (table, cubes) simulated by MuJoCo, with contact.

The controller is the same as for every backend (filter, PD law, limits, watchdog, validation
upstream in the node); this backend only turns its torques into MuJoCo motor controls, its
gripper target into the finger actuator's setpoint, and lets MuJoCo integrate one step of the
controller's measured `dt_s`.

The gripper behaves like the Franka Hand: once it closes on something it keeps squeezing until
told to open. So a target within `GRASP_BAND_M` of the measured opening while the fingers are
squeezing (what the controller sends when it starts holding: "stay where you are") keeps the
squeeze instead of relaxing it to zero force, which would drop a carried cube.

Only the control thread touches `MjData`: other threads ask for a scene reset (`request_reset`,
a reference swap) and read the description, an immutable snapshot.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np

from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError, UnstableGainsError
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.backend import Backend, BackendState
from ar_puppeteer.follower.mujoco.contacts import ObjectContacts
from ar_puppeteer.follower.mujoco.granules import Granules, load_extras
from ar_puppeteer.follower.mujoco.model import build_model
from ar_puppeteer.follower.mujoco.objects import SceneObjects
from ar_puppeteer.follower.mujoco.scene import load_scene
from ar_puppeteer.follower.mujoco.scene_fit import fit_to_robot

log = logging.getLogger("ar_puppeteer.follower.mujoco")
# MuJoCo's warnings (e.g. an unstable state) go to the follower's log, not to a MUJOCO_LOG.TXT
# file in whatever directory the process runs in.
mujoco.set_mju_user_warning(lambda message: log.warning("MuJoCo: %s", message))

_mj_step = mujoco.mj_step
MAX_STEP_S = 0.005   # longest single MuJoCo step; the controller's sub-steps are 1.5 ms at most
GRASP_BAND_M = 0.002  # a gripper target this close to the opening, while squeezing, keeps the grasp


class SimulationError(ArPuppeteerError):
    """MuJoCo found the simulation numerically unstable; the follower stops instead of jumping."""


def stability_margin(model: mujoco.MjModel, q_at, arm_dof, q0, kd_nms_per_rad, dt_s: float,
                     limit: float = 1.0) -> float:
    """dt * max eig(M^-1 Kd) of one arm at `q0`, on MuJoCo's own mass matrix; raises
    UnstableGainsError at or above `limit`."""
    d = mujoco.MjData(model)
    d.qpos[q_at] = q0
    mujoco.mj_forward(model, d)
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, d, full)
    dof = np.asarray(arm_dof)
    minv = np.linalg.inv(full)[np.ix_(dof, dof)]
    margin = float(dt_s * np.max(np.linalg.eigvals(minv @ np.diag(kd_nms_per_rad)).real))
    if margin >= limit:
        raise UnstableGainsError(
            f"mujoco follower: dt * max eig(M^-1 Kd) = {margin:.2f} at dt={dt_s * 1e3:.2f} ms "
            f"must be < {limit}: lower kd_nms_per_rad or add armature_kgm2")
    return margin


def unstable_error(data: mujoco.MjData, sim_time_s: float) -> "SimulationError":
    """The error for a state MuJoCo reset (its answer to a blow-up), naming its warnings."""
    names = ("BADQACC", "BADQPOS", "BADQVEL", "BADCTRL")
    seen = [n for n in names if data.warning[int(getattr(mujoco.mjtWarning, f"mjWARN_{n}"))].number]
    return SimulationError(
        f"MuJoCo found the simulation unstable ({', '.join(seen) or 'state reset'}) at "
        f"t={sim_time_s:.3f} s and reset it; stopping rather than let the arm jump. "
        "Check the [follower] gains (armature_kgm2, kd_nms_per_rad) and the scene's [contact]")


class GripperHold:
    """The gripper's setpoint like the Franka Hand: a target within GRASP_BAND_M of the opening
    while the fingers squeeze (the controller's "stay where you are" when it starts holding)
    keeps the squeeze; any clearly different target is taken as is."""

    def __init__(self, config):
        self.lo = min(config.gripper_closed_m, config.gripper_open_m)
        self.hi = max(config.gripper_closed_m, config.gripper_open_m)
        # +1 when closing lowers the gripper value (the Panda's fingers, the SO-101's jaw)
        self.close_sign = 1.0 if config.gripper_closed_m <= config.gripper_open_m else -1.0
        self.ctrl, self.squeezing = 0.0, False

    def reset(self, ctrl: float) -> None:
        self.ctrl, self.squeezing = ctrl, False

    def setpoint(self, target_m: float, opening_m: float) -> float:
        target = min(max(target_m, self.lo), self.hi)
        if self.squeezing and abs(target - opening_m) < GRASP_BAND_M:
            return self.ctrl               # "hold here" while grasping: keep the grasp force
        self.squeezing = (opening_m - target) * self.close_sign > GRASP_BAND_M
        self.ctrl = target
        return target


def _span(addresses: tuple[int, ...]):
    """A slice when the addresses are contiguous (cheaper to read than an index array)."""
    lo = addresses[0]
    if addresses == tuple(range(lo, lo + len(addresses))):
        return slice(lo, lo + len(addresses))
    return np.asarray(addresses)


class MujocoBackend(SceneObjects, Backend):
    name = "mujoco"
    mode = "torque"

    def __init__(self, robot: RobotModel, scene: str | Path | None = None, seed: int = 0,
                 q0: np.ndarray | None = None, cache_dir: Path | None = None,
                 trial_time_s: float | None = None,
                 cameras: tuple[str, ...] = (), camera_size: tuple[int, int] = (320, 240),
                 camera_fps: float = 30.0):
        super().__init__(robot)
        # sized for this arm ([fit] of the scene, [mujoco.workspace] of the robot)
        self.scene = fit_to_robot(load_scene(scene or "empty"), robot.config)
        if trial_time_s is not None:     # a shorter (or longer) scored trial than the scene's
            if self.scene.trial is None or not trial_time_s > 0:
                raise ConfigError(f"--trial-time-s {trial_time_s}: needs a scene with a [trial] "
                                  "and a time > 0")
            self.scene = replace(self.scene, trial=replace(self.scene.trial,
                                                           time_limit_s=float(trial_time_s)))
        self.built = build_model(robot.config, self.scene, cache_dir)
        self.model = self.built.model
        self.data = mujoco.MjData(self.model)
        b = self.built
        self._q_at, self._v_at = _span(b.arm_qpos), _span(b.arm_dof)
        self._u_at = _span(b.arm_actuators)
        self._finger_qpos = list(b.finger_qpos)
        self._q0 = robot.q_rest.copy() if q0 is None else np.asarray(q0, dtype=float).copy()
        self._grip = GripperHold(robot.config)
        free = tuple(o.name for o in self.scene.objects)
        self.extras = load_extras(self.scene)
        # Tool parts (a spoon fixed to the hand) are published as poses after the free objects;
        # their contact flags and speeds are not (they are the robot's).
        self._tool = [(p.body.name, self.model.geom(p.body.name).id) for p in self.extras.tool]
        self.object_names = free + tuple(n for n, _ in self._tool)
        self.granules = None if self.extras.granules is None else Granules(
            self.model, self.scene, self.extras.granules)
        self._contacts = ObjectContacts(
            self.model, {n: self.model.body(n).id for n in free}, b.object_dof)
        self._quat = np.zeros(4)
        self._tau = [0.0] * robot.nq
        self.sim_time_s = 0.0
        self.connected = False
        self._state: BackendState | None = None
        # Views of MjData's arrays, taken once: every `data.qpos` access builds a new one (~1 us).
        self._qpos, self._qvel, self._ctrl = self.data.qpos, self.data.qvel, self.data.ctrl
        self._grip_at, self._gq_at = b.gripper_actuator, b.gripper_qpos
        self._dt = float(self.model.opt.timestep)
        self._last_time_s = 0.0
        self._qpos_wanted = False        # a render thread asked for a copy of qpos (request_qpos)
        self._qpos_copy: np.ndarray | None = None
        self.qpos_stamp = (0, 0.0)       # (wall ns, physics s) of the last copy (request_qpos)
        self._qpos_ready = threading.Event()
        self.camera_options = (tuple(cameras), tuple(camera_size), float(camera_fps))
        self._init_objects(seed, [b.object_qpos[n] for n in free], [b.object_dof[n] for n in free])

    # the Backend interface
    def check_stable(self, kd_nms_per_rad, dt_s: float, limit: float = 1.0) -> float:
        """dt * max eig(M^-1 Kd) on MuJoCo's own inertia at the start pose (explicit damping of
        the PD's D term is stable below 2; keep < 1), as the sim backend checks it."""
        return stability_margin(self.model, self._q_at, self.built.arm_dof, self._q0,
                                kd_nms_per_rad, dt_s, limit)

    def connect(self) -> BackendState:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self._q_at] = self._q0
        g = min(max(self.config.rest_gripper_m, self._grip.lo), self._grip.hi)
        d.qpos[self._finger_qpos] = g
        if self._grip_at is not None:
            d.ctrl[self._grip_at] = g
        self._grip.reset(g)
        self._place_objects(self.seed)
        mujoco.mj_forward(m, d)
        self._last_time_s = float(d.time)
        self._tau = [0.0] * self.robot.nq
        self.sim_time_s = 0.0
        self._snapshot()
        self.connected = True
        return self._state

    def read_state(self) -> BackendState:
        return self._state

    def apply_command(self, tau_nm, q_target_rad, gripper_target_m, dt_s) -> None:
        if self._pending_reset is not None:
            self._apply_pending_reset()
        if dt_s <= 0.0:
            return
        ctrl = self._ctrl
        ctrl[self._u_at] = tau_nm
        if self._grip_at is not None:
            ctrl[self._grip_at] = self._grip.setpoint(gripper_target_m, self._state.gripper_m)
        dt = dt_s if dt_s < MAX_STEP_S else MAX_STEP_S
        if dt != self._dt:                 # a pybind property write: only when it changes
            self.model.opt.timestep = self._dt = dt
        _mj_step(self.model, self.data)
        t = self.data.time
        if t < self._last_time_s + 0.5 * dt:   # MuJoCo reset the state (its answer to a blow-up)
            raise unstable_error(self.data, self.sim_time_s)
        self._last_time_s = t
        self.sim_time_s += dt
        self._tau = tau_nm
        self._snapshot()
        if self._qpos_wanted:            # a render thread waits: copy, never render, here
            self._qpos_copy = self._qpos.copy()
            self.qpos_stamp = (time.time_ns(), self.sim_time_s)   # the instant that state shows
            self._qpos_wanted = False
            self._qpos_ready.set()

    def request_qpos(self, timeout_s: float) -> np.ndarray | None:
        """Any thread: a copy of `qpos` taken by the control thread after its next step (None if
        no step came within `timeout_s`); `qpos_stamp` then says when, in wall and physics time."""
        self._qpos_ready.clear()
        self._qpos_wanted = True
        return self._qpos_copy if self._qpos_ready.wait(timeout_s) else None

    def start_cameras(self, session, keys):
        """The follower node's hook: start the simulated cameras asked for (`--backend-cameras`);
        returns their owner (with `undeclare()`), or None."""
        if not self.camera_options[0]:
            return None
        from ar_puppeteer.follower.mujoco.cameras import SimCameras

        names, (w, h), fps = self.camera_options
        return SimCameras(self, session, keys, names, w, h, fps)

    def disconnect(self) -> None:
        self.connected = False

    def status(self) -> dict:
        """`backend_status` of follower/status: which scene, seed and generation."""
        return {"scene": self.scene.name, "seed": self.seed, "generation": self.generation,
                "sim_time_s": round(self.sim_time_s, 3)}

    def _snapshot(self) -> None:
        qpos = self._qpos
        self._state = BackendState(qpos[self._q_at].tolist(), self._qvel[self._v_at].tolist(),
                                   self._tau,
                                   0.0 if self._gq_at is None else float(qpos[self._gq_at]))

    # the world: objects, description, reset
    def object_poses(self) -> list[tuple[float, ...]]:
        """(x, y, z, qx, qy, qz, qw) per object, in `object_names` order; control thread only."""
        qpos = self._qpos
        out = []
        for at in self._obj_at:
            x, y, z, w, qx, qy, qz = qpos[at:at + 7].tolist()
            out.append((x, y, z, qx, qy, qz, w))
        d, quat = self.data, self._quat
        for _, gid in self._tool:
            mujoco.mju_mat2Quat(quat, d.geom_xmat[gid])
            w, qx, qy, qz = quat.tolist()
            out.append((*d.geom_xpos[gid].tolist(), qx, qy, qz, w))
        return out

    def granules_status(self) -> dict | None:
        """Grams in the target and source bowls and the grains' positions (granules.py), or
        None without grains; control thread only (the scene publisher adds it to contacts)."""
        return None if self.granules is None else self.granules.read(self.data)

    def object_contacts(self) -> tuple[list[str], list[float], list[float]]:
        """Objects touching the robot, and each object's linear (m/s) and angular (rad/s)
        speed, in `object_names` order (follower/mujoco/contacts.py); control thread only."""
        return self._contacts.read(self.data)

    def _low_tcps(self) -> list:
        return [self.data.site_xpos[self.built.ee_site]]

    def reset_objects(self, seed: int, tries: int = 50) -> dict:
        if self.scene.spawn is None and self.granules is None:
            return {"ok": False, "detail": f"scene '{self.scene.name}' has no objects to reset"}
        return super().reset_objects(seed, tries)

    def _placed(self, seed: int, poses: dict) -> dict:
        """The grains go back to the source bowl; the description is in the robot base frame."""
        if self.granules is not None:
            self.granules.place(self.data, seed)
        fixed = [_describe(b, b.position_m, (math.cos(b.yaw_rad / 2), 0.0, 0.0,
                                             math.sin(b.yaw_rad / 2)), True)
                 for b in self.scene.fixed]
        objects = [_describe(b, *poses[b.name], False) for b in self.scene.objects]
        objects += [_describe(p.body, p.body.position_m, (1.0, 0.0, 0.0, 0.0), False) | {"tool": True}
                    for p in self.extras.tool]   # drawn where object_poses puts them
        g = self.extras.granules
        grains = None if g is None else {
            "count": g.count, "diameter_m": g.diameter_m, "mass_kg": g.mass_kg,
            "rgba": list(g.rgba), "total_g": self.granules.total_g,
            "source": g.source, "target": g.target}
        return {"scene": self.scene.name, "description": self.scene.description,
                "seed": seed, "generation": self.generation,
                "frame_id": self.config.base_frame, "bodies": fixed + objects,
                "trial": None if self.scene.trial is None else self.scene.trial.to_dict(),
                "surface_z_m": None if self.scene.spawn is None else self.scene.spawn.surface_z_m,
                **({} if grains is None else {"granules": grains})}


def _describe(body, position, wxyz, fixed: bool) -> dict:
    out = {"name": body.name, "shape": body.shape, "size_m": list(body.size_m),
           "rgba": list(body.rgba), "fixed": fixed,
           "pose": {"position": [round(v, 6) for v in position], "wxyz": [round(v, 9) for v in wxyz]}}
    if not fixed:
        out["mass_kg"] = body.mass_kg
    return out
