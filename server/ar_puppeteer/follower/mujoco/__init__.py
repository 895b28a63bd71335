"""The `mujoco` follower backend: the robot's URDF and a scene (urdf/scenes/) simulated by MuJoCo,
with contact. `scene.py` reads scenes (no MuJoCo import), `meshes.py` converts and caches the
visual meshes, `model.py` builds the MuJoCo model, `backend.py` is the Backend. docs/simulation.md.

Importing this package registers the backend without importing MuJoCo (the follower's registry
imports every built-in backend to list them); `backend.py` is imported when `mujoco` is chosen.
"""

from __future__ import annotations

from dataclasses import dataclass

from ar_puppeteer.follower.backend import Backend, register_backend


@dataclass(frozen=True)
class MujocoOptions:
    """Options of `--backend mujoco`."""

    scene: str = "empty"
    """world around the arm: a scene in urdf/scenes/ (`empty`: a table; `stack`: three cubes to
    stack) or a path to a scene TOML"""
    seed: int = 0
    """seed of the scene objects' random start poses (the same seed, the same poses)"""
    trial_time_s: float | None = None
    """time limit of the scene's scored trial, s (default: the scene's [trial] time_limit_s)"""
    cameras: tuple[str, ...] = ()
    """simulated cameras to render and publish on camera/<name>/image: front, wrist (none by
    default: rendering costs CPU; needs OpenGL offscreen, MUJOCO_GL=egl with Mesa)"""
    camera_size: str = "320x240"
    """WIDTHxHEIGHT of the simulated cameras"""
    camera_fps: float = 30.0
    """frame rate of the simulated cameras (rendered on a thread of their own, off the control loop)"""


def _make(robot, options: MujocoOptions) -> Backend:
    import os

    if options.cameras:
        os.environ.setdefault("MUJOCO_GL", "egl")     # read when mujoco is first imported
    from ar_puppeteer.follower.mujoco.backend import MujocoBackend
    from ar_puppeteer.transport.camera import parse_size

    return MujocoBackend(robot, scene=options.scene, seed=options.seed,
                         trial_time_s=options.trial_time_s, cameras=tuple(options.cameras),
                         camera_size=parse_size(options.camera_size), camera_fps=options.camera_fps)


register_backend("mujoco", _make, MujocoOptions,
                 summary="the robot's arm and a scene with contact (table, cubes) in MuJoCo")
