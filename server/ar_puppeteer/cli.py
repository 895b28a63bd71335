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
    "follower": ("ar_puppeteer.apps.follower", "the follower process (sim or real backend)"),
    "probe": ("ar_puppeteer.client", "headless client: stream targets, read states, liveliness"),
    "study": ("ar_puppeteer.apps.study", "a participant through the paper's study (two tasks, Likert)"),
    "record": ("ar_puppeteer.apps.record", "record demonstrations to a LeRobot v3 dataset"),
    "replay": ("ar_puppeteer.recorder.replay", "replay a recorded episode on a follower"),
    "camera": ("ar_puppeteer.apps.camera", "publish a camera (UVC device or FFmpeg input) as JPEG"),
    "dataset": ("ar_puppeteer.recorder.dataset_cli", "check or repair a recorded dataset"),
    "tune": ("ar_puppeteer.apps.tune", "PD gains from the robot model's inertia, stability check"),
    "pair": ("ar_puppeteer.apps.pair", "make the certificates every session uses (mutual TLS)"),
    "router": ("ar_puppeteer.apps.router", "the operator site's router, relaying to a robot elsewhere"),
}


def _usage() -> str:
    rows = "\n".join(f"  {name:<9} {help_}" for name, (_, help_) in COMMANDS.items())
    return f"usage: ar-puppeteer <command> [options]\n\ncommands:\n{rows}\n"


def main(argv: list[str] | None = None) -> int:
    """Exit codes: 0 done, 1 failed while running, 2 bad usage or options (nothing started)."""
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ("-h", "--help"):
        sys.stdout.write(_usage())
        return 0
    if not argv:
        sys.stderr.write(f"ar-puppeteer: which command?\n\n{_usage()}")
        return 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        sys.stderr.write(f"unknown command '{name}'; valid: {', '.join(COMMANDS)}\n\n{_usage()}")
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(rest) or 0)


def run() -> None:
    """The `ar-puppeteer` script and `python -m ar_puppeteer`: `main`, then exit at once.

    Every command has closed its sessions, threads and files when it returns; what is left is
    the interpreter's own teardown of viser, Pinocchio and zenoh, which takes seconds on a
    loaded machine and would make a Ctrl-C feel ignored. So flush and leave."""
    import logging
    import os

    try:
        code = main()
    except KeyboardInterrupt:
        code = 130
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


if __name__ == "__main__":
    run()
