"""`ar-puppeteer record`: record demonstrations from zenoh into a LeRobot v3 dataset.

Episodes start and stop on `<prefix>/<robot>/recorder/control` (JSON {"cmd": "start", "task":
"..."} / {"cmd": "stop"} / {"cmd": "discard"}), which the leader's GUI and headset forward to;
`--task` starts one episode right away. SIGINT/SIGTERM save the open episode and exit; a SIGKILL
loses only the open episode. Layout and health fields: docs/recording.md.
"""

from __future__ import annotations

import logging
import signal
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("ar_puppeteer.recorder")


@dataclass(frozen=True)
class RecordOptions:
    """Recorder process options (`ar-puppeteer record --help`)."""

    root: Path
    """dataset directory (created, or appended to if it already holds a dataset)"""
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    """zenoh endpoints to connect to (the follower's router)"""
    mode: str = "client"
    """zenoh mode: client | peer"""
    robot: str = "panda"
    """robot name (urdf/<robot>.toml) or path to a robot TOML"""
    prefix: str = "puppeteer"
    """key prefix: keys live under <prefix>/<robot>/"""
    fps: int = 30
    """sampling rate of the recorded frames"""
    rate_threshold: float = 0.84
    """episodes whose achieved rate is below this fraction of --fps are flagged (health/rate_ok)"""
    command_timeout_s: float = 0.1
    """a latest command older than this marks the frame flags.command_stale"""
    leader_timeout_s: float = 0.5
    """a leader/status older than this marks the frame flags.leader_stale"""
    task: str | None = None
    """start one episode with this task text at launch (stop it with recorder/control or SIGINT)"""
    log_level: str = "INFO"


def main(argv: list[str] | None = None) -> int:
    import tyro

    from ar_puppeteer.core.config import load_robot
    from ar_puppeteer.core.errors import ArPuppeteerError
    from ar_puppeteer.recorder.recorder import Recorder, RecorderConfig
    from ar_puppeteer.transport.link import LinkConfig, open_session
    from ar_puppeteer.wire.keys import Keys

    opts = tyro.cli(RecordOptions, args=argv, description=__doc__.split("\n\n")[0])
    logging.basicConfig(level=opts.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        robot = load_robot(opts.robot)
        keys = Keys(opts.prefix, robot.name)
        session = open_session(LinkConfig(mode=opts.mode, connect=tuple(opts.connect)))
    except ArPuppeteerError as exc:
        log.error("%s", exc)
        return 2
    try:
        try:
            rec = Recorder(session, keys, robot, RecorderConfig(
                root=opts.root, fps=opts.fps, rate_threshold=opts.rate_threshold,
                command_timeout_s=opts.command_timeout_s, leader_timeout_s=opts.leader_timeout_s))
        except ArPuppeteerError as exc:
            log.error("%s", exc)
            return 2
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: rec.stop_event.set())
        if opts.task:
            if not rec.wait_follower(5.0):
                log.warning("no follower state yet on %s; --task will be refused", keys.state)
            rec.request("start", opts.task)
        log.info("recorder ready: %s at %d fps, %d episodes so far, control on %s",
                 opts.root, opts.fps, rec.writer.total_episodes, keys.recorder_control)
        try:
            rec.run()
        finally:
            rec.close()
        log.info("recorder stopped: %d episodes in %s", rec.writer.total_episodes, opts.root)
        return 0
    finally:
        session.close()
