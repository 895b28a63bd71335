"""One MuJoCo world holding every arm of a pair (core/pair.py) and a scene: a handover needs
both grippers on the same cube.

Each arm is its robot's own model (model.py: the URDF, its actuators, its gripper), attached
at the pair's base placement with its arm name as a prefix (`left_panda_joint1`), so N arms of
any robots that have a `[mujoco]` section share one MjModel/MjData. The scene TOML is written
in the pair's world frame (+X forward, +Y the operator's left) and sized, like a single-arm
scene, by `[fit]` for the first arm's workspace.

Each arm is driven through its own `ArmView` (arm_view.py), a Backend the arm's own
FollowerNode and Controller use as for a single arm; only `step` advances the physics, called
by the one control thread of follower/pair_host.py once every arm has applied its torques for
the sub-step. Each arm's geoms collide with the scene, the objects and the other arms, not
with its own links (as for one arm: its controller keeps them apart): one collision bit per arm.

The first arm's view carries the world (objects, contacts, description, reset), so the scene is
published once for the pair, on that arm's keys, in that arm's base frame: every view that
draws an arm's scene under its base (desktop and headset) thus draws it once, where it is.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np

from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.pair import PairConfig
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.mujoco.backend import MAX_STEP_S, _describe, unstable_error
from ar_puppeteer.follower.mujoco.contacts import ObjectContacts
from ar_puppeteer.follower.mujoco.granules import load_extras
from ar_puppeteer.follower.mujoco.model import (
    ROBOT_CONAFFINITY,
    ROBOT_CONTYPE,
    _quat_yaw,
    add_scene_bodies,
    arm_indices,
    build_spec,
    load_mujoco_config,
    set_options,
)
from ar_puppeteer.follower.mujoco.objects import SceneObjects
from ar_puppeteer.follower.mujoco.scene import load_scene
from ar_puppeteer.follower.mujoco.scene_fit import fit_to_robot

_mj_step = mujoco.mj_step


class SharedWorld(SceneObjects):
    """The model, the data and the objects of a pair's world; `arms` are the per-arm views.
    Only the pair host's control thread calls `connect`, `step` and the object readers."""

    def __init__(self, pair: PairConfig, scene: str | Path | None = None, seed: int = 0,
                 trial_time_s: float | None = None, cache_dir: Path | None = None):
        from ar_puppeteer.follower.mujoco.arm_view import ArmView, SceneArmView

        self.pair = pair
        first = pair.arms[0]
        self.scene = fit_to_robot(load_scene(scene or "empty"), first.robot)
        if trial_time_s is not None:
            if self.scene.trial is None or not trial_time_s > 0:
                raise ConfigError(f"--trial-time-s {trial_time_s}: needs a scene with a [trial] "
                                  "and a time > 0")
            self.scene = replace(self.scene, trial=replace(self.scene.trial,
                                                           time_limit_s=float(trial_time_s)))
        extras = load_extras(self.scene)
        if extras.granules is not None or extras.tool:
            raise ConfigError(f"scene '{self.scene.name}' has grains or a hand tool, which a "
                              "world of several arms does not support; use a single arm")
        self.model, built = self._build(cache_dir)
        self.data = mujoco.MjData(self.model)
        self.object_names = tuple(o.name for o in self.scene.objects)
        b0 = built[0]
        bodies = {n: self.model.body(n).id for n in self.object_names}
        self._contacts = ObjectContacts(self.model, bodies, b0.object_dof)
        roots = [self.model.body(f"{a.name}_{root}").id for a, root in zip(pair.arms, self._roots)]
        rootid = np.asarray(self.model.body_rootid)
        self._per_arm = {a.name: ObjectContacts(self.model, bodies, b0.object_dof,
                                                np.flatnonzero(rootid == r).tolist())
                         for a, r in zip(pair.arms, roots)}
        # T_world_base0: the published poses are in the first arm's base frame
        self._yaw0, self._xyz0 = first.base_yaw_rad, np.asarray(first.base_xyz_m, dtype=float)
        self._dt = float(self.model.opt.timestep)
        self._last_time_s = 0.0
        self.sim_time_s = 0.0
        self.steps = 0
        self.connected = False
        self._qpos = self.data.qpos
        self._quat = np.zeros(4)
        views = []
        for i, (arm, b) in enumerate(zip(pair.arms, built)):
            cls = SceneArmView if i == 0 else ArmView
            views.append(cls(RobotModel(arm.robot), self, arm.name, b))
        self.arms = tuple(views)
        self._init_objects(seed, [b0.object_qpos[n] for n in self.object_names],
                           [b0.object_dof[n] for n in self.object_names])

    # building
    def _build(self, cache_dir):
        scene = self.scene
        rates = [a.robot.follower.control_rate_hz for a in self.pair.arms]
        spec = mujoco.MjSpec()
        spec.modelname = f"{self.pair.name}-{scene.name}"
        spec.strippath = False
        set_options(spec, scene, max(rates))
        bare = replace(scene, fixed=(), objects=(), spawn=None)   # the arm, its finger contacts
        self._roots = []
        n = len(self.pair.arms)
        if n > 29:
            raise ConfigError(f"pair {self.pair.name}: {n} arms, a shared world holds at most 29")
        bits = [1 << (2 + i) for i in range(n)]    # one collision bit per arm (1, 2: scene, robot)
        for i, arm in enumerate(self.pair.arms):
            child = build_spec(arm.robot, bare, cache_dir)
            child.option.timestep = spec.option.timestep
            others = sum(bits) - bits[i]
            for geom in child.geoms:     # collide with the scene and the other arms, not itself
                if geom.contype == ROBOT_CONTYPE:
                    geom.contype = ROBOT_CONTYPE | bits[i]
                    geom.conaffinity = ROBOT_CONAFFINITY | others
            # The URDF's root link, the frame Pinocchio's (and the leader's) kinematics start
            # from: placed at the arm's base, as the leader draws it.
            root = child.worldbody.first_body()
            if root is None:
                raise ConfigError(f"{arm.robot.toml_path.name}: the URDF has no link")
            self._roots.append(root.name)
            frame = spec.worldbody.add_frame(pos=list(arm.base_xyz_m),
                                             quat=_quat_yaw(arm.base_yaw_rad))
            frame.attach_body(root, f"{arm.name}_", "")
        add_scene_bodies(spec, scene)
        try:
            m = spec.compile()
        except ValueError as exc:
            raise ConfigError(f"MuJoCo cannot compile pair {self.pair.name} with scene "
                              f"{scene.name}: {exc}") from None
        built = [arm_indices(m, a.robot, load_mujoco_config(a.robot), scene, f"{a.name}_")
                 for a in self.pair.arms]
        for a, b in zip(self.pair.arms, built):
            if min(b.arm_qpos, default=-1) < 0 or b.ee_site < 0:
                raise ConfigError(f"pair {self.pair.name}: arm '{a.name}' not found in the model")
        return m, built

    # the control thread
    def connect(self) -> None:
        """Reset the world once (the first arm's node to start calls it through its view)."""
        if self.connected:
            return
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for view in self.arms:
            view.reset_pose(d)
        self._place_objects(self.seed)
        mujoco.mj_forward(m, d)
        self._last_time_s = float(d.time)
        self.sim_time_s = 0.0
        for view in self.arms:
            view.snapshot()
        self.connected = True

    def step(self, dt_s: float) -> None:
        """Advance the world by `dt_s` with the controls every arm's view has written."""
        if self._pending_reset is not None:
            self._apply_pending_reset()
        if dt_s <= 0.0:
            return
        dt = dt_s if dt_s < MAX_STEP_S else MAX_STEP_S
        if dt != self._dt:
            self.model.opt.timestep = self._dt = dt
        _mj_step(self.model, self.data)
        t = self.data.time
        if t < self._last_time_s + 0.5 * dt:   # MuJoCo reset the state (its answer to a blow-up)
            raise unstable_error(self.data, self.sim_time_s)
        self._last_time_s = t
        self.sim_time_s += dt
        self.steps += 1
        for view in self.arms:
            view.snapshot()

    # frames: simulated in the pair's world, published in the first arm's base frame
    def to_base0(self, xyz, wxyz) -> tuple[tuple[float, ...], tuple[float, ...]]:
        c, s = math.cos(self._yaw0), math.sin(self._yaw0)
        dx, dy, dz = (np.asarray(xyz, dtype=float) - self._xyz0).tolist()
        h = self._yaw0 / 2          # q_base0^-1 * q: a yaw of -yaw0 first
        qw, qz = math.cos(h), -math.sin(h)
        w, x, y, z = wxyz
        out_q = (qw * w - qz * z, qw * x - qz * y, qw * y + qz * x, qw * z + qz * w)
        return (c * dx + s * dy, -s * dx + c * dy, dz), out_q

    # the world's readers (control thread)
    def object_poses(self) -> list[tuple[float, ...]]:
        qpos = self._qpos
        out = []
        for at in self._obj_at:
            x, y, z, w, qx, qy, qz = qpos[at:at + 7].tolist()
            (bx, by, bz), (bw, bqx, bqy, bqz) = self.to_base0((x, y, z), (w, qx, qy, qz))
            out.append((bx, by, bz, bqx, bqy, bqz, bw))
        return out

    def object_contacts(self):
        return self._contacts.read(self.data)

    def contacts_by_arm(self) -> dict[str, list[str]]:
        return {name: c.touching(self.data) for name, c in self._per_arm.items()}

    def _low_tcps(self) -> list:
        return [self.data.site_xpos[v.built.ee_site] for v in self.arms]

    def reset_objects(self, seed: int, tries: int = 50) -> dict:
        """As MujocoBackend.reset_objects, keeping the objects clear of every arm's gripper."""
        if self.scene.spawn is None:
            return {"ok": False, "detail": f"scene '{self.scene.name}' has no objects to reset"}
        return super().reset_objects(seed, tries)

    def _placed(self, seed: int, poses: dict) -> dict:
        """The description is in the first arm's base frame, with every arm's placement."""
        fixed = [_describe(b, *self.to_base0(b.position_m, (math.cos(b.yaw_rad / 2), 0.0, 0.0,
                                                            math.sin(b.yaw_rad / 2))), True)
                 for b in self.scene.fixed]
        objects = [_describe(b, *self.to_base0(*poses[b.name]), False) for b in self.scene.objects]
        first = self.pair.arms[0]
        trial = None if self.scene.trial is None else self.scene.trial.to_dict() | self._roles()
        return {"scene": self.scene.name, "description": self.scene.description,
                "seed": seed, "generation": self.generation,
                "frame_id": f"{first.name}_{first.robot.base_frame}", "bodies": fixed + objects,
                "trial": trial, "pair": self.pair.name,
                "arms": [{"name": a.name, "robot": a.robot.name,
                          "base_xyz_m": list(a.base_xyz_m),
                          "base_yaw_deg": round(math.degrees(a.base_yaw_rad), 6)}
                         for a in self.pair.arms],
                "surface_z_m": None if self.scene.spawn is None
                else self.scene.spawn.surface_z_m - float(self._xyz0[2])}

    def _roles(self) -> dict:
        """A handover's `giver` (the arm whose base is nearest the spawn area) and `receiver`
        (the arm whose base is nearest the target area), named for the judge."""
        tr, sp = self.scene.trial, self.scene.spawn
        if tr.kind != "handover" or sp is None:
            return {}
        area = next(b for b in self.scene.fixed if b.name == tr.area)
        spawn_xy = (sum(sp.x_m) / 2, sum(sp.y_m) / 2)

        def nearest(xy) -> str:
            return min(self.pair.arms, key=lambda a: math.dist(a.base_xyz_m[:2], xy)).name
        giver, receiver = nearest(spawn_xy), nearest(area.position_m[:2])
        if giver == receiver:
            raise ConfigError(f"scene '{self.scene.name}': the spawn area and '{tr.area}' are "
                              f"both nearest arm '{giver}' of pair {self.pair.name}; a handover "
                              "needs them on different arms' sides")
        return {"giver": giver, "receiver": receiver}

