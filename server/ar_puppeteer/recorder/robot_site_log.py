"""What the robot site had, to check a recording against: every state with its stamp and every
command with the time it reached the robot site's router, logged by a session there.

`RobotSiteLog.compare(root)` reads episode 0 of a dataset and, for each frame, looks up the state
the robot had measured by the frame's instant (its robot-clock time: `health/start_unix_s` plus
`sample.time_s`) and the command the robot site had received by then: how many frames hold
exactly those, and by how much the others differ. With `by_follower` the command is the one
the follower itself says it had received by then (its published receipts): the log, a
subscriber one router hop from the follower, hears each command a little after the follower
does (0.1-0.9 ms on a quiet machine, up to tens of ms on a loaded one). tests/test_remote_record.py and
bench/remote_record.py use it; run at the robot site it needs the sites' clocks to agree only as
well as the recording itself assumes.
"""

from __future__ import annotations

import bisect
import json
import threading
import time
from dataclasses import dataclass

import numpy as np

from ar_puppeteer.recorder.dataset import read_episode, read_episodes
from ar_puppeteer.recorder.receipts import Receipts
from ar_puppeteer.wire import joint_state
from ar_puppeteer.wire.attachment import Attachment, AttachmentError


@dataclass(frozen=True)
class Agreement:
    frames: int
    states_equal: float        # share of frames whose state is the robot's sample, exactly
    actions_equal: float       # share whose action is the command the robot site had
    state_err_rad: float       # largest |state - robot's| over the frames (arm joint positions)
    action_err_rad: float      # largest |action - robot site's command| (arm joint targets)
    age_err_s: float           # largest |sample.state_age_s - (instant - the state's stamp)|
    command_step_rad: float    # largest change between two consecutive commands (the scale)


class RobotSiteLog:
    """Subscribes to `state` and `command` on a robot-site session; `close()` undeclares."""

    def __init__(self, session, keys, n_joints: int):
        self.n = n_joints
        self._lock = threading.Lock()
        self.states: list[tuple[int, np.ndarray]] = []     # (stamp ns, [q, qdot, gripper])
        self.commands: list[tuple[int, np.ndarray]] = []   # (arrival wall ns, position)
        self.command_ids: list[tuple[str, int]] = []       # (sender hex, seq) of each command
        self.receipts = Receipts(keep_s=3600.0)            # what the follower says it received
        self._subs = [session.declare_subscriber(keys.state, self._state),
                      session.declare_subscriber(keys.command, self._command),
                      session.declare_subscriber(keys.follower_status, self._status)]

    def _state(self, sample) -> None:
        try:
            att = Attachment.decode(None if sample.attachment is None else sample.attachment.to_bytes())
            msg = joint_state.decode(sample.payload.to_bytes())
        except (AttachmentError, joint_state.DecodeError):
            return
        n = self.n
        with self._lock:
            self.states.append((att.stamp_ns, np.concatenate(
                [msg.position[:n], msg.velocity[:n], msg.position[n:n + 1]])))

    def _command(self, sample) -> None:
        now = time.time_ns()
        try:
            att = Attachment.decode(None if sample.attachment is None else sample.attachment.to_bytes())
            pos = joint_state.decode(sample.payload.to_bytes()).position
        except (AttachmentError, joint_state.DecodeError):
            return
        with self._lock:
            self.commands.append((now, pos.copy()))
            self.command_ids.append((att.sender_hex, att.seq))

    def _status(self, sample) -> None:
        try:
            status = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if isinstance(status, dict):
            self.receipts.add_status(status)

    def follower_commands(self) -> list[tuple[int, np.ndarray]]:
        """The commands the follower listed as accepted, by its own reception time (ns)."""
        with self._lock:
            pairs = list(zip(self.command_ids, self.commands))
        out = [(self.receipts.received_ns(*ident), pos) for ident, (_, pos) in pairs]
        return sorted(((t, p) for t, p in out if t is not None), key=lambda x: x[0])

    @staticmethod
    def _at(items: list, t_ns: int):
        i = bisect.bisect_right([t for t, _ in items], t_ns) - 1
        return items[max(i, 0)]

    def compare(self, root, episode: int = 0, by_follower: bool = False) -> Agreement:
        """`by_follower`: the command at an instant is the newest the follower says it had
        received by then (its receipts) instead of the newest that had reached this log."""
        with self._lock:
            states, commands = list(self.states), list(self.commands)
        if by_follower:
            commands = self.follower_commands()
        ep = read_episode(root, episode)
        t = read_episodes(root)[episode]["health/start_unix_s"] + ep["sample.time_s"] - ep["sample.time_s"][0]
        n = self.n
        s_eq, a_eq, s_err, a_err, age_err = [], [], [], [], []
        for k, tk in enumerate(t):
            t_ns = int(round(tk * 1e9))
            stamp, q = self._at(states, t_ns)
            got = ep["observation.state"][k]
            s_eq.append(np.array_equal(got, q.astype(np.float32)))
            s_err.append(float(np.abs(got[:n] - q[:n]).max()))
            age_err.append(abs(float(ep["sample.state_age_s"][k]) - (t_ns - stamp) / 1e9))
            _, cmd = self._at(commands, t_ns) if commands else (0, ep["action"][k])
            a_eq.append(np.array_equal(ep["action"][k], np.asarray(cmd).astype(np.float32)))
            a_err.append(float(np.abs(ep["action"][k][:n] - cmd[:n]).max()))
        steps = (np.abs(np.diff(np.array([c[:n] for _, c in commands]), axis=0)).max()
                 if len(commands) > 1 else 0.0)
        return Agreement(len(t), float(np.mean(s_eq)), float(np.mean(a_eq)), max(s_err),
                         max(a_err), max(age_err), float(steps))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
