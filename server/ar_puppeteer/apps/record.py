"""`ar-puppeteer record`: record demonstrations from zenoh into a LeRobot v3 dataset.

Episodes start and stop on `<prefix>/<robot>/recorder/control` (JSON {"cmd": "start", "task":
"..."} / {"cmd": "stop"} / {"cmd": "discard"}), which the leader's GUI and headset forward to;
`--task` starts one episode right away. SIGINT/SIGTERM save the open episode and exit (an
episode still being saved after SAVE_WAIT_S goes to a side file, videos included, which the next
start writes); a SIGKILL loses only the open episode. Exit codes: 0 stopped, 2 bad options or unusable dataset (another
recorder holds it, corrupt, other fps/features, not writable), 3 follower unreachable. Layout,
flags and health: docs/recording.md.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated

import tyro

from ar_puppeteer.apps.options import ConnectOptions, LogOptions, RobotOptions, SecurityOptions

log = logging.getLogger("ar_puppeteer.recorder")

EXIT_OK, EXIT_USAGE, EXIT_UNREACHABLE = 0, 2, 3
SAVE_WAIT_S = 2.0       # after a signal: how long a pending save may run before it is spilled
SIGNAL_GRACE_S = 8.0    # after a signal: the process ends by then whatever it is doing


@dataclass(frozen=True, kw_only=True)
class RecordOptions(LogOptions, SecurityOptions, ConnectOptions, RobotOptions):
    """Recorder process options (`ar-puppeteer record --help`)."""

    root: Path
    """dataset directory (created, or appended to if it already holds a dataset)"""
    mode: str = "client"
    """zenoh mode: client | peer"""
    fps: int = 30
    """sampling rate of the recorded frames"""
    wait: float = 0.0
    """seconds to keep retrying while the follower is unreachable (0: fail at once, exit 3)"""
    rate_threshold: float = 0.84
    """episodes whose achieved rate is below this fraction of --fps are flagged (health/rate_ok)"""
    max_bad_share: float = 0.1
    """episodes with more than this share of missed, late or stale ticks are flagged (health/rate_ok)"""
    command_timeout_s: float = 0.1
    """a latest command older than this marks the frame flags.command_stale"""
    leader_timeout_s: float = 0.5
    """a leader/status older than this marks the frame flags.leader_stale"""
    state_timeout_s: float | None = None
    """a follower state older than this marks the frame stale and comms_lost (default: robot TOML thresholds.follower_timeout_s)"""
    file_size_mb: float = 4.0
    """data files take episodes until they reach this size, then a new file starts (0: one per episode)"""
    spill_dir: Path | None = None
    """where episodes the dataset cannot take yet are kept (default $XDG_STATE_HOME/ar-puppeteer/pending)"""
    retry_s: float = 5.0
    """how often an episode the dataset could not take (disk full, read-only) is retried"""
    timeline: str = "auto"
    """how frames are dated: arrival (the newest of everything as it arrives here: a recorder at
    the robot site), robot (the robot's instants, from the states' stamps and the measured delay
    to the robot: a recorder at another site) or auto (robot from a 10 ms round trip up)"""
    task: str | None = None
    """start one episode with this task text at launch (stop it with recorder/control or SIGINT)"""
    camera: Annotated[tuple[tuple[str, ...], ...], tyro.conf.UseAppendAction] = ()
    """record these cameras (`--camera front wrist`, or repeat `--camera front --camera wrist`):
    NAME, or NAME:WIDTHxHEIGHT; as LeRobot video observation.images.NAME with per-frame
    camera.NAME.age_s and flags.camera_NAME_stale"""
    camera_size: str = "320x240"
    """size cameras are recorded at unless NAME:WxH says otherwise (other sizes are scaled)"""
    video_codec: str = "h264"
    """h264 (libx264, light) or av1 (libsvtav1, LeRobot's default, ~30x the CPU)"""
    camera_stale_s: float = 0.1
    """a camera frame further than this from its tick marks the frame flags.camera_NAME_stale"""
    scene: str | None = None
    """a simulated scene with objects (urdf/scenes/<name>.toml, e.g. `stack`): also record its
    object poses (observation.environment_state), the trial's next.success / next.done and the
    episode's success, duration_s and seed"""


def connect_with_retry(link, wait_s: float):
    """Open the zenoh session of `link` (a LinkConfig), retrying for `wait_s`; returns
    (session, None) or (None, reason)."""
    import zenoh

    from ar_puppeteer.transport.link import open_session

    end = time.monotonic() + max(0.0, wait_s)
    while True:
        try:
            return open_session(link), None
        except zenoh.ZError as exc:
            reason = str(exc).split(" at /")[0].strip()
            if time.monotonic() >= end:
                return None, reason
            time.sleep(0.2)


def pair_arm_keys(opts: RecordOptions, pair) -> list:
    """Each arm's keys (`<prefix>/<pair>/<arm>/<robot>/`), in the pair's column order."""
    from ar_puppeteer.wire.keys import Keys

    return [Keys(pair.arm_prefix(opts.prefix, arm.name), arm.robot.name) for arm in pair.arms]


def camera_channels(opts: RecordOptions) -> list:
    """One recorder channel per --camera (recorder/camera_channel.py)."""
    from ar_puppeteer.core.errors import ConfigError
    from ar_puppeteer.recorder.camera_channel import CameraChannel, parse_camera
    from ar_puppeteer.transport.camera import parse_size
    from ar_puppeteer.recorder.video import VideoConfig

    default = parse_size(opts.camera_size)
    video = VideoConfig(codec=opts.video_codec)
    cams = [parse_camera(spec, default) for specs in opts.camera for spec in specs]
    names = [n for n, _ in cams]
    if len(set(names)) != len(names):
        raise ConfigError(f"--camera names must differ, got {names}")
    return [CameraChannel(name, opts.root, opts.fps, w, h, video, opts.camera_stale_s) for name, (w, h) in cams]


def main(argv: list[str] | None = None) -> int:
    from ar_puppeteer.apps.options import check_positive, cli, fail
    from ar_puppeteer.apps.process import StopSignals
    from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError
    from ar_puppeteer.recorder.arm_feed import RecordedArm
    from ar_puppeteer.recorder.recorder import Recorder, RecorderConfig, open_writer

    prog = "ar-puppeteer record"
    # On SIGINT/SIGTERM the open episode is saved, or (after SAVE_WAIT_S) kept in a side file
    # with its videos; the grace covers that under load, then the process ends regardless.
    with StopSignals(grace_s=SIGNAL_GRACE_S) as stopper:
        opts = cli(RecordOptions, argv, prog, __doc__.split("\n\n")[0])
        try:
            opts.setup_logging()
            pair = opts.pair()
            if pair is None:
                robot, keys = opts.check_robot()
            else:
                robot, keys = pair.arms[0].robot, pair_arm_keys(opts, pair)[0]
            if opts.mode not in ("client", "peer"):
                raise ConfigError(f"--mode {opts.mode!r} is not one of client, peer")
            check_positive("--fps", opts.fps, 1000)
            if opts.wait < 0:
                raise ConfigError(f"--wait {opts.wait} must be >= 0")
            sec = opts.check_security("recorder", opts.connect)
            link = sec.link(opts.mode)
            cfg = RecorderConfig(root=opts.root, fps=opts.fps, rate_threshold=opts.rate_threshold,
                                 max_bad_share=opts.max_bad_share,
                                 command_timeout_s=opts.command_timeout_s,
                                 leader_timeout_s=opts.leader_timeout_s,
                                 state_timeout_s=opts.state_timeout_s,
                                 file_size_mb=opts.file_size_mb, spill_dir=opts.spill_dir,
                                 retry_every_s=opts.retry_s, timeline=opts.timeline)
            channels = camera_channels(opts)
            if opts.scene:
                from ar_puppeteer.recorder.scene_channel import SceneChannel
                channels.append(SceneChannel.for_scene(opts.scene))
            arm_specs = None if pair is None else [
                RecordedArm(f"{arm.name}_", k, arm.robot)
                for arm, k in zip(pair.arms, pair_arm_keys(opts, pair))]
            # lock first: a second recorder leaves the root untouched
            writer = open_writer(robot, cfg, channels, arm_specs,
                                 robot_type=None if pair is None else pair.name)
        except ArPuppeteerError as exc:
            return fail(prog, exc)
        # A pair with one endpoint per arm: one session per arm's follower, else one for all.
        links = ([replace(link, connect=(ep,)) for ep in link.connect]
                 if pair is not None and len(link.connect) == len(pair.arms) > 1 else [link])
        sessions = []
        for one in links:
            session, reason = connect_with_retry(one, opts.wait)
            if session is None:
                for s in sessions:
                    s.close()
                writer.close()
                log.error("follower unreachable at %s: %s (is it running? --wait S retries for "
                          "S seconds)", ",".join(one.connect), reason)
                return EXIT_UNREACHABLE
            sessions.append(session)
        session = sessions[0]
        if arm_specs is not None:
            arm_specs = [replace(a, session=sessions[i if len(sessions) > 1 else 0])
                         for i, a in enumerate(arm_specs)]
        try:
            try:
                rec = Recorder(session, keys, robot, cfg, writer=writer, channels=channels,
                               arms=arm_specs)
            except ArPuppeteerError as exc:
                writer.close()
                return fail(prog, exc)
            stopper.running(rec.stop_event)
            if opts.task:
                if not rec.wait_follower(max(5.0, opts.wait)):
                    log.warning("no follower state yet on %s; --task will be refused", keys.state)
                rec.request("start", opts.task)
            log.info("recorder ready: %s at %d fps, %d episodes so far, control on %s",
                     opts.root, opts.fps, rec.writer.total_episodes, keys.recorder_control)
            try:
                rec.run()
            finally:
                rec.close(save_wait_s=SAVE_WAIT_S if stopper.signum is not None else 10.0)
            log.info("recorder stopped: %d episodes in %s", rec.writer.total_episodes, opts.root)
            return EXIT_OK
        finally:
            for s in sessions:
                s.close()
