"""`ar-puppeteer follower` options: what the process and an in-process `FollowerNode` accept,
validated before anything starts (`FollowerOptions.check`)."""

from __future__ import annotations

from dataclasses import dataclass

from ar_puppeteer.apps.options import LogOptions, RobotOptions, Secured, SecurityOptions
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.follower.realtime import DEFAULT_PRIORITY


@dataclass(frozen=True, kw_only=True)
class FollowerOptions(LogOptions, SecurityOptions, RobotOptions):
    """Follower process options (`ar-puppeteer follower --help`)."""

    backend: str = "sim"
    """arm backend; `sim` simulates the arm"""
    listen: tuple[str, ...] = ("127.0.0.1:7447",)
    """endpoints to listen on: tls/HOST:PORT (bare HOST:PORT = tls/, tcp/ with --insecure); the follower certificate must name HOST"""
    follower_id: str = ""
    """this follower's name in follower/status; a leader with --expect-follower-id binds only that name"""
    state_rate_hz: float | None = None
    """state publish rate (default: robot TOML [follower] state_rate_hz; at most the control rate)"""
    control_rate_hz: float | None = None
    """control loop rate (default: robot TOML [follower] control_rate_hz)"""
    status_rate_hz: float = 2.0
    """follower/status publish rate (it is also a queryable)"""
    multicast: bool = False
    """enable zenoh multicast scouting (off: peers must connect to a listen endpoint)"""
    rebind_after_s: float = 2.0
    """a bound leader that never declared a liveliness token may be replaced after this silence"""
    future_tolerance_s: float = 0.05
    """accept command stamps at most this far in the future (clock skew between hosts)"""
    max_catchup_s: float = 0.05
    """longest stall the control loop integrates through in sub-steps; beyond, time is dropped"""
    smoothing: str | None = None
    """target smoothing (default: robot TOML [follower] smoothing): lowpass (the paper's),
    oneeuro_ruckig, oneeuro, ruckig, none"""
    gain_set: str | None = None
    """PD gain set (default: robot TOML [follower] gain_set), e.g. paper or derived"""
    rt_priority: int = DEFAULT_PRIORITY
    """SCHED_FIFO priority of the control thread (the state publisher runs one below; the other
    threads of the process get nice -10); refused without CAP_SYS_NICE / rtprio (one warning line, then normal
    scheduling); 0 = do not ask"""
    publish_target: bool = False
    """also publish the smoothed, limited target on follower/target at the state rate (benchmarks)"""
    scene_rate_hz: float = 60.0
    """publish rate of scene/poses (object poses), when the backend has a world (`mujoco`)"""
    max_message_bytes: int = 1 << 20
    """largest message the router accepts, larger ones are dropped (a command is ~270 bytes; room left for camera images)"""
    lifeline_fd: int | None = None
    """(set by a supervisor such as `ar-puppeteer demo`) stop when this pipe reports EOF"""

    def check(self) -> Secured:
        """Validate what can be checked before starting; the checked endpoints and credentials."""
        from ar_puppeteer.apps.options import check_positive

        for flag, value in (("--status-rate-hz", self.status_rate_hz),
                            ("--rebind-after-s", self.rebind_after_s),
                            ("--future-tolerance-s", self.future_tolerance_s),
                            ("--max-catchup-s", self.max_catchup_s),
                            ("--scene-rate-hz", self.scene_rate_hz)):
            check_positive(flag, value)
        for flag, value in (("--state-rate-hz", self.state_rate_hz),
                            ("--control-rate-hz", self.control_rate_hz)):
            if value is not None:
                check_positive(flag, value, 100_000)
        if not 4096 <= self.max_message_bytes <= 1 << 30:
            raise ConfigError(f"--max-message-bytes {self.max_message_bytes} must be in [4096, 2^30]")
        if not 0 <= self.rt_priority <= 99:
            raise ConfigError(f"--rt-priority {self.rt_priority} is outside 0-99")
        if len(self.follower_id) > 64 or not self.follower_id.isprintable():
            raise ConfigError("--follower-id must be at most 64 printable characters")
        return self.check_security("follower", self.listen, listening=True)
