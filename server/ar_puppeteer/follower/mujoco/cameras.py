"""Simulated cameras of the MuJoCo follower: a fixed `front` camera and a `wrist` camera on the
hand, rendered offscreen on the CPU and published like a real camera (transport/camera.py).

Rendering never runs on the 1 kHz control thread. A render thread of its own, at the camera
rate, asks the control thread for a copy of `qpos` (`MujocoBackend.request_qpos`: the control
thread copies ~30 floats after its next step, a few microseconds, no lock held while it steps),
runs the kinematics on its own `MjData`, renders every camera in one OpenGL context
(`MUJOCO_GL=egl`: Mesa's llvmpipe on a machine without a GPU) and JPEG-encodes and publishes
the frames. A frame is stamped with the wall-clock instant of the physics step whose state it
shows (`qpos_stamp`, taken by the control thread at the copy); its physics time goes to the log
of the bench (`last_sim_time_s`).

What the render costs is what a camera needs, no more (bench/mujoco_follower.py measures it):
- the robot's collision geometry (`geometry="collision"`, the default) instead of the
  converted visual meshes (`"visual"`), and no sites or decorations;
- no multisampling and an offscreen buffer of the camera's own size (MuJoCo's defaults, 4x MSAA
  at 640x480, cost llvmpipe more than the scene itself), shadows and reflections off;
- a camera renders only while someone subscribes to it (a viewer, the recorder: zenoh's
  matching status), so an unwatched simulation costs no render at all.

Camera info answers the rate each camera actually delivered over the last seconds
(`delivered_fps`), beside the rate asked for (`fps`).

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
GEOMETRY = {"collision": (0, 3), "visual": (0, 2)}   # geom groups drawn: the scene's, the robot's
RATE_EVERY_S = 1.0      # camera info's delivered rate is refreshed this often
# Shadows and reflections are off: on llvmpipe they cost ~6x the rest of a frame (measured here:
# ~1.3 s vs ~0.2 s per 320x240 front frame on a loaded 2-core VM).
_SHADOW, _REFLECTION = mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION


def scene_option(geometry: str) -> mujoco.MjvOption:
    """Only the geom groups a camera needs; no sites, joints or other decorations."""
    if geometry not in GEOMETRY:
        raise ConfigError(f"camera geometry {geometry!r}: choose from {', '.join(GEOMETRY)}")
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = 0
    for g in GEOMETRY[geometry]:
        opt.geomgroup[g] = 1
    opt.sitegroup[:] = 0
    return opt


def optical_wxyz(mj_quat) -> tuple[float, ...]:
    """MuJoCo's camera frame (x right, y up, looking along -z) -> ROS optical (y down, z forward):
    a half turn about the camera's x axis."""
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(mj_quat, dtype=float), np.array([0.0, 1.0, 0.0, 0.0]))
    return tuple(float(v) for v in out)


class SimCameras:
    """The render thread and its publishers; `undeclare()` stops both (the node owns it)."""

    def __init__(self, backend, session, keys, names: tuple[str, ...], width: int, height: int, fps: float,
                 geometry: str = "collision", only_when_subscribed: bool = True):
        from ar_puppeteer.transport.camera import CameraInfo, CameraPose, CameraPublisher

        unknown = sorted(set(names) - set(CAMERAS))
        if unknown:
            raise ConfigError(f"simulated cameras {unknown} do not exist; choose from {', '.join(CAMERAS)}")
        if not fps > 0:
            raise ConfigError(f"camera rate must be > 0 Hz, got {fps}")
        self.backend, self.names = backend, tuple(names)
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.option = scene_option(geometry)
        self.only_when_subscribed = only_when_subscribed
        m = backend.model
        # Rendering settings only (physics never reads them): no MSAA, a buffer of the camera's size.
        m.vis.quality.offsamples = 0
        m.vis.global_.offwidth, m.vis.global_.offheight = self.width, self.height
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
        self.frames = 0                  # render passes (each renders the subscribed cameras)
        self.published = {name: 0 for name in self.names}
        self.skipped_unsubscribed = 0    # passes with nobody subscribed: nothing rendered
        self.last_sim_time_s = 0.0       # physics time of the newest frame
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
        rate = _RateMeter(self.names)
        try:
            while not self._stop.is_set():
                wanted = [(name, pub) for name, pub in zip(self.names, self.publishers)
                          if not self.only_when_subscribed or pub.has_subscribers]
                qpos = self.backend.request_qpos(timeout_s=0.2) if wanted else None
                if not wanted:
                    self.skipped_unsubscribed += 1
                if qpos is not None:
                    stamp_ns, sim_s = self.backend.qpos_stamp
                    c0 = time.perf_counter()
                    data.qpos[:] = qpos
                    mujoco.mj_kinematics(m, data)
                    mujoco.mj_camlight(m, data)
                    for name, pub in wanted:
                        renderer.update_scene(data, camera=name, scene_option=self.option)
                        renderer.scene.flags[_SHADOW] = renderer.scene.flags[_REFLECTION] = False
                        pub.publish_image(renderer.render(), stamp_ns)
                        self.published[name] += 1
                        rate.tick(name)
                    self.render_s += time.perf_counter() - c0
                    self.frames += 1
                    self.last_sim_time_s = sim_s
                rate.report(self.publishers)
                k += 1
                now = time.monotonic()
                if now - (t0 + k * period) > period:        # fell behind (a stall): do not catch up
                    k = int((now - t0) / period) + 1
                self._stop.wait(max(0.0, t0 + k * period - time.monotonic()))
        except Exception:
            log.exception("simulated cameras stopped")
        finally:
            renderer.close()

    def delivered_fps(self) -> dict[str, float | None]:
        """Per camera, the rate its info answers now."""
        return {pub.info.name: pub.info.delivered_fps for pub in self.publishers}

    def undeclare(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        for pub in self.publishers:
            try:
                pub.close()
            except Exception:   # already gone with a closing session
                pass
        self.publishers = []


class _RateMeter:
    """Frames published per camera over the last RATE_EVERY_S, written into camera info."""

    def __init__(self, names):
        self.counts = {name: 0 for name in names}
        self.since = time.monotonic()

    def tick(self, name: str) -> None:
        self.counts[name] += 1

    def report(self, publishers) -> None:
        now = time.monotonic()
        if now - self.since < RATE_EVERY_S:
            return
        for pub in publishers:
            pub.set_delivered_fps(self.counts[pub.info.name] / (now - self.since))
        self.counts = dict.fromkeys(self.counts, 0)
        self.since = now
