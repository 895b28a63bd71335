"""`ar-puppeteer follower`: the process entry point (one tyro CLI: the follower's options plus
the chosen backend's), signal handling and the exit codes; the node itself is
`follower/node.py`."""

from __future__ import annotations

import logging
import sys
from dataclasses import fields, make_dataclass
from typing import Annotated, Any

from ar_puppeteer.core.errors import ArPuppeteerError
from ar_puppeteer.follower import node as _node
from ar_puppeteer.follower.backend import backend_names, backend_spec
from ar_puppeteer.follower.node import FollowerNode
from ar_puppeteer.follower.options import FollowerOptions
from ar_puppeteer.follower.realtime import raise_nice

log = logging.getLogger("ar_puppeteer.follower")


def parse_cli(argv: list[str] | None) -> tuple[FollowerOptions, Any]:
    """`FollowerOptions` plus the chosen backend's own options dataclass, as one tyro CLI: the
    backend is read from `--backend` first, so `--backend NAME --help` lists its options."""
    import argparse
    import sys

    import tyro

    from ar_puppeteer.apps.options import cli, quiet_parse

    args = sys.argv[1:] if argv is None else list(argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--backend", default=FollowerOptions.backend)
    name = pre.parse_known_args(args)[0].backend
    try:
        extra = backend_spec(name).options
    except ArPuppeteerError:
        extra = None   # unknown backend: parse the rest, FollowerNode says which are valid
    listing = "; ".join(f"{n}: {backend_spec(n).summary}" if backend_spec(n).summary else n
                        for n in backend_names())
    description = (_node.__doc__.split("\n\n")[0] + f" Backends ({listing}). "
                   "`--backend NAME --help` lists that backend's options.")
    if extra is None:
        return cli(FollowerOptions, args, "ar-puppeteer follower", description), None
    clash = {f.name for f in fields(FollowerOptions)} & {f.name for f in fields(extra)}
    if clash:
        raise TypeError(f"backend '{name}' options clash with follower options: {sorted(clash)}")
    omit = tyro.conf.OmitArgPrefixes
    group = name if name.isidentifier() and name != "follower" else "backend"   # the help's group title
    both = make_dataclass("FollowerCli", [("follower", Annotated[FollowerOptions, omit]),
                                         (group, Annotated[extra, omit])], frozen=True)
    parsed = quiet_parse("ar-puppeteer follower",
                         lambda: tyro.cli(both, args=args, prog="ar-puppeteer follower", description=description))
    return parsed.follower, getattr(parsed, group)


def main(argv: list[str] | None = None) -> int:
    from ar_puppeteer.apps.options import fail
    from ar_puppeteer.apps.process import StopSignals, watch_lifeline

    prog = "ar-puppeteer follower"
    with StopSignals() as stopper:
        opts, backend_options = parse_cli(argv)
        try:
            opts.setup_logging()
            # A thread waiting for the GIL gets it after at most this long (default 5 ms): the
            # 1 kHz loop must not wait a whole default interval behind a zenoh callback.
            sys.setswitchinterval(5e-4)
            opts.check()
            # Before the session exists: every thread created from here on (zenoh's) inherits
            # it. Only in the process, never for an in-process FollowerNode (it would renice
            # its caller).
            nice_note = (raise_nice(-10, "follower zenoh and main threads") if opts.rt_priority > 0
                         else None)
            node = _make_node(opts, backend_options)
        except ArPuppeteerError as exc:
            return fail(prog, exc)
        if nice_note is not None:
            node.realtime["other"] = nice_note
        if opts.lifeline_fd is not None:
            watch_lifeline(opts.lifeline_fd, stopper)
        stopper.running(node.stop_event)
        try:
            node.start()
        except ArPuppeteerError as exc:   # e.g. the robot is unreachable: one clear line
            log.error("follower failed to start: %s", exc)
            node.stop()
            return 2
        except Exception as exc:  # e.g. the listen endpoint is taken: say so and exit non-zero
            log.error("follower failed to start: %s", _start_error(exc, node.listen))
            node.stop()
            return 1
        try:
            node.wait()
        finally:
            node.stop()
        log.info("follower stopped")
        return 0


def _make_node(opts: FollowerOptions, backend_options: Any):
    """A FollowerNode, or for `--robot <pair>` a PairFollower: every arm's own node in one
    simulated world (follower/pair_host.py); both start, wait and stop alike."""
    from ar_puppeteer.core.pair import is_pair, load_pair

    if is_pair(opts.robot):
        from ar_puppeteer.follower.pair_host import PairFollower

        return PairFollower(opts, load_pair(opts.robot), backend_options)
    return FollowerNode(opts, backend_options=backend_options)


def _start_error(exc: Exception, listen: tuple[str, ...]) -> str:
    text = str(exc)
    if "in use" in text.lower():
        return f"{', '.join(listen)}: the port is in use (another follower?): {text}"
    return text
