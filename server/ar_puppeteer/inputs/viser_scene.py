"""The follower's world in the desktop viser view: the table and the cubes, where they are.

Fed by the viser refresh thread (the only writer of scene nodes) from the leader's snapshot:
`Leader.scene_description()` says what the bodies are (built once per placement), and
`LeaderStatus.scene["poses"]` where the free ones are now. Every node hangs under the UI's
`/base` frame, the leader's T_world_base, because the follower reports poses in its base frame
(`panda_link0`): objects sit where they are relative to the follower's base, and move with the
base when the operator re-places it. Infinite planes (a floor) are not drawn: the grid is.
Grains (a rice scene) are one point cloud, from the status's `scene.granules` positions.
No description (sim, franky): nothing is drawn.
"""

from __future__ import annotations

import math

from ar_puppeteer.leader.trial import format_clock

ROOT = "/base/scene"


def _rgb(rgba) -> tuple[int, int, int]:
    return tuple(int(round(255 * min(max(float(c), 0.0), 1.0))) for c in rgba[:3])


def _wxyz_from_xyzw(q) -> tuple[float, float, float, float]:
    return (float(q[3]), float(q[0]), float(q[1]), float(q[2]))


class ViserScene:
    """Scene nodes for one scene description; `apply(description, scene_status)` per refresh."""

    MOVED = 1e-5     # m or quaternion units: smaller changes are not sent

    def __init__(self, scene_api, root: str = ROOT):
        self.api = scene_api
        self.root = root
        self.nodes: dict = {}           # body name -> viser handle
        self._key = None
        self._sent: dict[str, tuple] = {}
        self.updates = 0                # pose properties sent (tests read it)
        self._grains = None             # point cloud of a granular scene's grains
        self._grain_rgb = (245, 240, 215)
        self._grains_sent = None

    def apply(self, description: dict | None, scene_status: dict | None) -> None:
        key = None if description is None else (description.get("boot"),
                                                 description.get("generation"),
                                                 description.get("seed"),
                                                 description.get("scene"))
        if key != self._key:
            self._build(description)
            self._key = key
        if not scene_status or not self.nodes:
            return
        self._apply_grains(scene_status.get("granules"))
        for name, pose in (scene_status.get("poses") or {}).items():
            node = self.nodes.get(name)
            if node is None or len(pose) != 7:
                continue
            sent = self._sent.get(name)
            if sent is not None and max(abs(a - b) for a, b in zip(sent, pose)) < self.MOVED:
                continue
            node.position = tuple(float(v) for v in pose[:3])
            node.wxyz = _wxyz_from_xyzw(pose[3:])
            self._sent[name] = tuple(pose)
            self.updates += 1

    def _apply_grains(self, granules: dict | None) -> None:
        pos = None if not granules else granules.get("positions_mm")
        if not pos or pos == self._grains_sent:
            return
        import numpy as np

        points = np.asarray(pos, dtype=np.float32).reshape(-1, 3) / 1000.0
        if self._grains is None:
            self._grains = self.api.add_point_cloud(
                f"{ROOT}/grains", points=points, colors=self._grain_rgb,
                point_size=float(granules.get("diameter_m", 0.01)), point_shape="circle")
        else:
            self._grains.points = points
        self._grains_sent = pos

    def _build(self, description: dict | None) -> None:
        for node in self.nodes.values():
            node.remove()
        self.nodes, self._sent = {}, {}
        if self._grains is not None:
            self._grains.remove()
            self._grains, self._grains_sent = None, None
        if description is None:
            return
        grains = description.get("granules")
        if isinstance(grains, dict) and isinstance(grains.get("rgba"), list):
            try:
                self._grain_rgb = _rgb(grains["rgba"])
            except (TypeError, ValueError):
                pass
        for body in description.get("bodies", ()):
            try:
                node = self._add(body)
            except (KeyError, TypeError, ValueError, IndexError):
                continue     # an untrusted description: skip what cannot be drawn
            if node is not None:
                self.nodes[str(body["name"])] = node

    def _add(self, body: dict):
        name, shape = str(body["name"]), body["shape"]
        size = [float(v) for v in body["size_m"]]
        if not all(math.isfinite(v) for v in size):
            return None
        pose = body.get("pose") or {}
        # No shadow maps: a large receiving table costs software-rendered browsers (and slow
        # laptops) a shadow lookup per pixel of it, every frame.
        kw = {"color": _rgb(body["rgba"]), "cast_shadow": False, "receive_shadow": False,
              "position": tuple(float(v) for v in pose.get("position", (0.0, 0.0, 0.0))),
              "wxyz": tuple(float(v) for v in pose.get("wxyz", (1.0, 0.0, 0.0, 0.0)))}
        alpha = float(body["rgba"][3]) if len(body["rgba"]) > 3 else 1.0
        if alpha < 1.0:
            kw["opacity"] = alpha
        path = f"{self.root}/{name}"
        if shape == "box":
            return self.api.add_box(path, dimensions=tuple(size), **kw)
        if shape == "sphere":
            return self.api.add_icosphere(path, radius=size[0] / 2, subdivisions=2, **kw)
        if shape == "cylinder":
            return self.api.add_cylinder(path, radius=size[0] / 2, height=size[1], **kw)
        if shape == "plane" and size[0] > 0 and size[1] > 0:
            return self.api.add_box(path, dimensions=(size[0], size[1], 0.001), **kw)
        return None


def trial_markdown(trial: dict | None, scene: dict | None) -> str:
    """The Task panel: the trial timer and verdict, or why there is none."""
    if trial is None:
        if scene is None:
            return "no scene (this follower simulates no objects)"
        return f"scene `{scene.get('scene')}` · seed {scene.get('seed')} · not a scored task"
    state = trial["state"]
    head = {"running": f"**{format_clock(trial['remaining_s'])}** left",
            "success": f"**SUCCESS** in {trial['elapsed_s']:.1f} s",
            "timeout": "**TIME UP**"}.get(state, state)
    if state == "running" and trial.get("started") is False:
        head = f"**{format_clock(trial['remaining_s'])}** (starts at the first grasp)"
    if "score" in trial:
        unit = trial.get("unit", "")
        head += f" · score **{trial['score']}{unit}** / {trial.get('max_score')}{unit}"
    out = f"{head} · seed {trial.get('seed')}  \n{trial.get('detail', '')}"
    reset = (scene or {}).get("reset")
    if reset and not reset.get("ok"):
        out += f"  \nreset failed: {reset.get('detail')}"
    return out
