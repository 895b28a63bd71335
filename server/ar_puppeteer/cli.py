"""`ar-puppeteer <command> [options]`: one small CLI per process, dispatched by name.

Each command lives in its own module exposing `main(argv: list[str]) -> int` (a tyro CLI),
imported only when used so `ar-puppeteer follower` never imports viser.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "demo": ("ar_puppeteer.apps.demo", "leader + supervised sim follower on one machine"),
    "leader": ("ar_puppeteer.apps.leader", "the leader alone (viser UI, headset server)"),
    "follower": ("ar_puppeteer.follower.node", "the follower process (sim or real backend)"),
    "probe": ("ar_puppeteer.client", "headless client: stream targets, read states, liveliness"),
    "record": ("ar_puppeteer.apps.record", "record demonstrations to a LeRobot v3 dataset"),
    "replay": ("ar_puppeteer.recorder.replay", "replay a recorded episode on a follower"),
    "camera": ("ar_puppeteer.apps.camera", "publish a camera (UVC device or FFmpeg input) as JPEG"),
    "dataset": ("ar_puppeteer.recorder.dataset_cli", "check or repair a recorded dataset"),
    "tune": ("ar_puppeteer.apps.tune", "PD gains from the robot model's inertia, stability check"),
}


def _usage() -> str:
    rows = "\n".join(f"  {name:<9} {help_}" for name, (_, help_) in COMMANDS.items())
    return f"usage: ar-puppeteer <command> [options]\n\ncommands:\n{rows}\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        sys.stdout.write(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        sys.stderr.write(f"unknown command '{name}'; valid: {', '.join(COMMANDS)}\n\n{_usage()}")
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
