"""What the scorer cannot see in poses: which objects touch the robot, and how fast each moves.

A pose alone cannot tell a cube resting on a tower from one squeezed in the closed fingers 2 mm
above it; MuJoCo's contact list can. Per object, on the control thread after a step:
- `touching`: the object is in contact with any robot geom (fingers, hand, links): it is held or
  pushed, not freestanding;
- `speed_m_s` / `spin_rad_s`: the norm of its free joint's linear / angular velocity, so the
  judge can ask "resting" (speed ~0) without differentiating poses.
Published by follower/scene_publisher.py on `scene/contacts` (docs/protocol.md).
"""

from __future__ import annotations

import mujoco
import numpy as np


class ObjectContacts:
    """Built once per model: which geoms are the robot's and which object each geom belongs to,
    so a read is a handful of array operations (the control thread pays it at the pose rate)."""

    def __init__(self, model: mujoco.MjModel, object_bodies: dict[str, int],
                 object_dof: dict[str, int], robot_bodies=None):
        """`robot_bodies`: the body ids that count as the robot (default: every body but the
        world's and the objects'; one arm's bodies in a shared world, follower/mujoco/world.py)."""
        self.names = tuple(object_bodies)
        of_body = np.full(model.nbody, -1, dtype=np.int64)   # body id -> object index
        for i, name in enumerate(self.names):
            of_body[object_bodies[name]] = i
        if robot_bodies is None:
            robot = np.ones(model.nbody, dtype=bool)   # every body but the world's and the objects'
            robot[0] = False                           # fixed scene geoms live on the world body
            robot[list(object_bodies.values())] = False
        else:
            robot = np.zeros(model.nbody, dtype=bool)
            robot[list(robot_bodies)] = True
        body = np.asarray(model.geom_bodyid)
        self._object_of_geom, self._robot_geom = of_body[body], robot[body]
        self._dof6 = np.array([object_dof[n] + k for n in self.names for k in range(6)],
                              dtype=np.int64)

    def read(self, data: mujoco.MjData) -> tuple[list[str], list[float], list[float]]:
        """(names touching the robot, linear speed m/s per object, angular speed rad/s per
        object), in `names` order for the speeds."""
        touching = self.touching(data)
        v = data.qvel[self._dof6].reshape(-1, 2, 3)
        speed = np.sqrt(np.einsum("ijk,ijk->ij", v, v))      # (objects, linear | angular)
        return touching, speed[:, 0].tolist(), speed[:, 1].tolist()

    def touching(self, data: mujoco.MjData) -> list[str]:
        """The objects in contact with the robot's geoms now, in `names` order."""
        n = data.ncon
        if not n:
            return []
        geoms = data.contact.geom[:n]                     # (n, 2) geom ids
        obj, robot = self._object_of_geom[geoms], self._robot_geom[geoms]
        hit = np.concatenate((obj[robot[:, 1], 0], obj[robot[:, 0], 1]))
        return [self.names[i] for i in sorted(set(hit[hit >= 0].tolist()))]
