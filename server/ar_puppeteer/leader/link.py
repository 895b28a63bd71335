"""`LeaderLinkApi`: everything the leader's owner loop needs from the network, and nothing more.

`transport/leader_link.py` implements it over zenoh; the owner loop never imports zenoh. Keeping
the seam this small means a link that must first bind to a (re)started follower, or that runs
over TLS, changes the transport only: `on_aligned` is where such a link learns that the leader
has just realigned to the follower (leader := follower) and may now announce itself.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable

import numpy as np

from ar_puppeteer.core.state import FollowerState
from ar_puppeteer.leader.scene import EMPTY as EMPTY_SCENE
from ar_puppeteer.leader.scene import SceneSnapshot
from ar_puppeteer.leader.teleop import FollowerView


class LeaderLinkApi(ABC):
    endpoint: str = ""          # where the follower is expected, for the status line

    @abstractmethod
    def follower(self) -> FollowerView:
        """The newest follower state and liveliness (cheap: called every tick)."""

    @abstractmethod
    def send_command(self, q: np.ndarray, gripper_m: float) -> None:
        """Stream one joint target (dropped while the link is not up)."""

    @abstractmethod
    def publish_status(self, status_json: str) -> None: ...

    @abstractmethod
    def send_recorder_control(self, message: dict) -> None: ...

    @abstractmethod
    def recorder_status(self) -> dict | None:
        """The newest `recorder/status` object, or None."""

    def network_rtt_ms(self) -> float | None:
        """The measured round trip to the follower through the network, ms (None: unknown)."""
        return None

    def recorder_age_s(self) -> float | None:
        """Seconds since the newest `recorder/status` arrived, or None if none did."""
        return None

    @abstractmethod
    def subscribe_input(self, callback: Callable[[bytes, float | None, float], None],
                        on_overflow: Callable[[], None] | None = None) -> Callable[[], None]:
        """Deliver every `leader/input` payload to `callback(raw, sent_wall_s, received_s)`
        (the sender's timestamp, Unix s, or None; the reception, time.monotonic()), report
        any it had no room for to `on_overflow`; returns the unsubscribe call."""

    def input_backlog(self) -> int:
        """`leader/input` samples received and not yet handed to `callback` (still counted)."""
        return 0

    def subscribe_cameras(self, callback: Callable[[str, object], None]) -> Callable[[], None]:
        """Deliver camera frames (`name, transport.camera.CameraFrame`) to `callback` until the
        returned call; a link without cameras delivers none."""
        return lambda: None

    def scene(self) -> SceneSnapshot:
        """The follower's world (description, object poses, last reset reply); empty when the
        follower has none (sim, franky)."""
        return EMPTY_SCENE

    def reset_scene(self, seed: int | None = None) -> None:
        """Ask the follower to re-place its objects (`None`: a fresh seed); never blocks."""

    def on_aligned(self, state: FollowerState) -> None:
        """The leader has just set itself to `state` (start-up or realign)."""

    @abstractmethod
    def close(self) -> None: ...
