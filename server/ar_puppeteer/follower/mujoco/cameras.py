"""Simulated cameras of the MuJoCo follower: a fixed `front` camera and a `wrist` camera on the
hand, rendered offscreen on the CPU and published like a real camera (transport/camera.py).

Rendering never runs on the 1 kHz control thread. A render thread of its own, at the camera
rate, asks the control thread for a copy of `qpos` (`MujocoBackend.request_qpos`: the control
thread copies ~30 floats after its next step, a few microseconds, no lock held while it steps),
runs the kinematics on its own `MjData`, renders each camera with its own OpenGL context
(`MUJOCO_GL=egl`: Mesa's llvmpipe on a machine without a GPU) and JPEG-encodes and publishes
the frames. The frame stamp is the wall-clock time of that qpos copy: the instant the image shows.

The cameras are MuJoCo cameras of the model (model.py adds them): `front` in the world (the
robot base frame), `wrist` on the hand looking along the fingers. Their pose and pinhole
intrinsics are answered on `camera/<name>/info`, as ROS optical frames (x right, y down, z
forward).
"""

from __future__ import annotations

import logging
import math
import threading
import time

import mujoco
import numpy as np

from ar_puppeteer.core.errors import ConfigError

log = logging.getLogger("ar_puppeteer.follower.mujoco")

CAMERAS = ("front", "wrist")
DEFAULT_SIZE = (320, 240)
DEFAULT_FPS = 30.0
# Shadows and reflections are off: on llvmpipe they cost ~6x the rest of a frame (measured here:
# ~1.3 s vs ~0.2 s per 320x240 front frame on a loaded 2-core VM).
_SHADOW, _REFLECTION = mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION


def optical_wxyz(mj_quat) -> tuple[float, ...]:
    """MuJoCo's camera frame (x right, y up, looking along -z) -> ROS optical (y down, z forward):
    a half turn about the camera's x axis."""
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(mj_quat, dtype=float), np.array([0.0, 1.0, 0.0, 0.0]))
    return tuple(float(v) for v in out)


class SimCameras:
    """The render thread and its publishers; `undeclare()` stops both (the node owns it)."""

    def __init__(self, backend, session, keys, names: tuple[str, ...], width: int, height: int, fps: float):
        from ar_puppeteer.transport.camera import CameraInfo, CameraPose, CameraPublisher

        unknown = sorted(set(names) - set(CAMERAS))
        if unknown:
            raise ConfigError(f"simulated cameras {unknown} do not exist; choose from {', '.join(CAMERAS)}")
        if not fps > 0:
            raise ConfigError(f"camera rate must be > 0 Hz, got {fps}")
        self.backend, self.names = backend, tuple(names)
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        m = backend.model
        self.publishers = []
        for name in self.names:
            cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
            fy = (self.height / 2) / math.tan(math.radians(float(m.cam_fovy[cid])) / 2)
            parent = "base" if m.cam_bodyid[cid] == 0 else mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY,
                                                                              int(m.cam_bodyid[cid]))
            pose = CameraPose(parent, tuple(float(v) for v in m.cam_pos[cid]), optical_wxyz(m.cam_quat[cid]))
            info = CameraInfo(name, self.width, self.height, self.fps,
                              intrinsics=(fy, fy, self.width / 2, self.height / 2), pose=pose, source="mujoco")
            self.publishers.append(CameraPublisher(session, keys, info))
        self.frames = 0
        self.render_s = 0.0              # render + encode + publish, all cameras (bench)
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="follower-cameras", daemon=True)
        self._thread.start()
        if not self._ready.wait(30.0) and self.error is None:
            log.warning("simulated cameras: the renderer did not start within 30 s")
        if self.error is not None:
            self.undeclare()
            raise ConfigError(f"simulated cameras cannot render ({self.error!r}); they need OpenGL "
                              "offscreen: MUJOCO_GL=egl with Mesa (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri)")

    @property
    def render_ms_per_frame(self) -> float:
        return self.render_s / self.frames * 1e3 if self.frames else 0.0

    def _run(self) -> None:
        m = self.backend.model
        try:
            renderer = mujoco.Renderer(m, self.height, self.width)
        except Exception as exc:         # no OpenGL: reported by the constructor
            self.error = exc
            self._ready.set()
            return
        data = mujoco.MjData(m)
        self._ready.set()
        period = 1.0 / self.fps
        t0 = time.monotonic()
        k = 0
        try:
            while not self._stop.is_set():
                qpos = self.backend.request_qpos(timeout_s=0.2)
                if qpos is not None:
                    stamp = time.time_ns()
                    c0 = time.perf_counter()
                    data.qpos[:] = qpos
                    mujoco.mj_kinematics(m, data)
                    mujoco.mj_camlight(m, data)
                    for name, pub in zip(self.names, self.publishers):
                        renderer.update_scene(data, camera=name)
                        renderer.scene.flags[_SHADOW] = renderer.scene.flags[_REFLECTION] = False
                        pub.publish_image(renderer.render(), stamp)
                    self.render_s += time.perf_counter() - c0
                    self.frames += 1
                k += 1
                now = time.monotonic()
                if now - (t0 + k * period) > period:        # fell behind (a stall): do not catch up
                    k = int((now - t0) / period) + 1
                self._stop.wait(max(0.0, t0 + k * period - time.monotonic()))
        except Exception:
            log.exception("simulated cameras stopped")
        finally:
            renderer.close()

    def undeclare(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        for pub in self.publishers:
            try:
                pub.close()
            except Exception:   # already gone with a closing session
                pass
        self.publishers = []
