"""Live plots in the desktop GUI (viser's uPlot charts): the last 10 s of what the operator feels.

- tracking error: |leader - follower| per joint, in mrad (the status' `divergence_rad`; in
  rad, uPlot's integer-spaced ticks all read "0");
- command rate (Hz) actually streamed (0 while locked);
- lag by stage (ms), the stages of hand -> follower: input (the event's own time -> the command
  it produced, p50), virtual arm (how far in time the simulated arm trails the IK target),
  follower (how far the follower's measured joints trail the commands; it includes the
  state's trip back), and the state link one way, each when defined (leader/metrics.py).

`LivePlots.sample(status)` is called by the UI's refresh thread for every snapshot it draws;
the charts are re-sent at `send_hz` (a chart update carries the whole window, so 30 Hz would
be wasted on the wire). x is seconds relative to now (-10 .. 0).
"""

from __future__ import annotations

import collections
import math
import os
import time

import numpy as np

WINDOW_S = 10.0
# (label, colour) and the LeaderStatus.stage_lag_ms key of each stage, hand to follower
STAGES = (("input", "#f58231"), ("virtual arm", "#3cb44b"), ("follower", "#911eb4"),
          ("state link", "#7d8590"))
STAGE_KEYS = ("input", "virtual_arm", "follower", "state_link")
JOINT_COLOURS = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6")


def _nan(x) -> float:
    return math.nan if x is None else float(x)


class LivePlots:
    def __init__(self, gui, joint_names, send_hz: float = 5.0, clock=time.monotonic):
        self.clock = clock
        self.send_period = 1.0 / send_hz
        self._last_send = -math.inf
        self._last_seq = None
        self.n = len(joint_names)
        self._rows: collections.deque = collections.deque()   # (t, err[n], rate, *STAGES)
        self.updates = 0
        x_time = {"x": {"time": False}}
        empty = np.zeros(1)
        # Legend labels without the prefix every joint name shares ("panda_", "j2s6s200_").
        prefix = os.path.commonprefix(list(joint_names)) if len(joint_names) > 1 else ""
        prefix = prefix[:prefix.rfind("_") + 1]
        short = [name[len(prefix):] or name for name in joint_names]

        def axes(y_label: str):
            return ({"label": "time (s, 0 = now)"}, {"label": y_label, "size": 56})

        self.error = gui.add_uplot(
            (empty,) + (empty,) * self.n,
            ({"label": "s"},) + tuple({"label": s, "stroke": JOINT_COLOURS[i % 7], "width": 1.5}
                                      for i, s in enumerate(short)),
            title="Tracking error |leader - follower| per joint (mrad)", scales=x_time,
            axes=axes("error (mrad)"), aspect=1.6)
        self.rate = gui.add_uplot(
            (empty, empty), ({"label": "s"}, {"label": "Hz", "stroke": "#2f7de1", "width": 1.5}),
            title="Command rate streamed (Hz)", scales=x_time, axes=axes("rate (Hz)"),
            aspect=2.2)
        self.timing = gui.add_uplot(
            (empty,) * (1 + len(STAGES)),
            ({"label": "s"},) + tuple({"label": f"{name} ms", "stroke": colour, "width": 1.5}
                                      for name, colour in STAGES),
            title="Lag by stage, hand -> follower (ms)", scales=x_time,
            axes=axes("lag (ms)"), aspect=1.8)

    def sample(self, s) -> bool:
        """Record one status snapshot; re-send the charts when due. True if they were sent."""
        now = self.clock()
        if s.seq != self._last_seq:
            self._last_seq = s.seq
            err = (tuple(abs(v) * 1e3 for v in s.divergence_rad)
                   if s.divergence_rad is not None else (math.nan,) * self.n)
            stages = s.stage_lag_ms or {}
            self._rows.append((now, err, float(s.command_rate_hz) if s.streaming else 0.0,
                               *(_nan(stages.get(key)) for key in STAGE_KEYS)))
        while self._rows and self._rows[0][0] < now - WINDOW_S:
            self._rows.popleft()
        if now - self._last_send < self.send_period or len(self._rows) < 2:
            return False
        self._last_send = now
        t = np.array([r[0] - now for r in self._rows])
        err = np.array([r[1] for r in self._rows], dtype=float).reshape(len(t), self.n)
        cols = np.array([r[2:] for r in self._rows], dtype=float)
        self.error.data = (t,) + tuple(err[:, j] for j in range(self.n))
        self.rate.data = (t, cols[:, 0])
        self.timing.data = (t,) + tuple(cols[:, 1 + k] for k in range(len(STAGES)))
        self.updates += 1
        return True
