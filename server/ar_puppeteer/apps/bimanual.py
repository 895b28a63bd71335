"""`--robot <pair>` in the leader: one leader process, one pipeline per arm.

Each arm of the pair (core/pair.py) gets its own `Leader`: its own keys
(`<prefix>/<pair>/<arm>/<robot>/`), zenoh link, owner loop, grasp, IK, virtual arm, safety gate
and binding, so a lock, a fault or a lost follower on one arm never stops the other. The
desktop UI (inputs/viser_pair.py) shows every arm on one page; the headset server routes each
controller to the arm its hand drives.

Followers: `--connect` gives one endpoint per arm, in the pair's order (one follower process
per arm), or endpoints every arm's link uses (a router both followers reach).
`--expect-follower-id ID` expects `ID-<arm>` of each arm's follower (what the demo starts).
"""

from __future__ import annotations

import logging
import threading
from contextlib import ExitStack
from dataclasses import replace
from typing import Callable

from ar_puppeteer.apps.options import Secured
from ar_puppeteer.core.pair import PairConfig, arm_follower_id  # noqa: F401 (re-exported)


def arm_endpoints(sec: Secured, pair: PairConfig, index: int) -> Secured:
    """The endpoints arm `index` connects to: its own when one per arm was given, else all."""
    if len(sec.endpoints) == len(pair.arms) and len(pair.arms) > 1:
        return replace(sec, endpoints=(sec.endpoints[index],))
    return sec


def make_arm_leaders(opts, pair: PairConfig, sec: Secured, stack: ExitStack) -> dict:
    """Start one Leader per arm (closed by `stack`); name -> Leader, in the pair's order."""
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.leader.loop import Leader, LeaderConfig
    from ar_puppeteer.leader.metrics import RateLimitedLog
    from ar_puppeteer.leader.pair_lock import LockTogether
    from ar_puppeteer.wire.keys import Keys

    realign = opts.auto_realign_s if opts.auto_realign_s else None
    leaders = {}
    for i, arm in enumerate(pair.arms):
        keys = Keys(pair.arm_prefix(opts.prefix, arm.name), arm.robot.name)
        link = arm_endpoints(sec, pair, i).link(
            opts.zenoh_mode, follower_id=arm_follower_id(opts.expect_follower_id, arm.name))
        leader = Leader(RobotModel(arm.robot), link, keys,
                        LeaderConfig(rate_hz=opts.rate_hz, auto_realign_after_s=realign),
                        base=arm.base)
        # Its terminal lines name the arm (ar_puppeteer.leader.left: LOCKED ...).
        leader.log = RateLimitedLog(logging.getLogger(f"ar_puppeteer.leader.{arm.name}"))
        leaders[arm.name] = leader
    for name, leader in leaders.items():   # any arm's first grasp starts the pair's trial
        others = [other for n, other in leaders.items() if n != name]
        leader.pair_grasped = lambda others=others: any(
            o.status().sphere in ("GRASPED", "PARTIAL") for o in others)
    if pair.lock == "all":
        together = LockTogether(leaders)
        for name, leader in leaders.items():
            leader.held_by = lambda name=name: together.hold_for(name)
    for leader in leaders.values():
        stack.enter_context(leader)
    return leaders


def run_pair_leader(opts, pair: PairConfig, sec: Secured, stop: threading.Event | None = None,
                    on_ready: Callable[[object, object], None] | None = None,
                    banner: Callable[[str], None] | None = None, signals=None) -> int:
    """`run_leader` for a pair: `on_ready(leaders, ui)` gets the name -> Leader dict."""
    from ar_puppeteer.apps.leader import start_xr, warn_exposed
    from ar_puppeteer.inputs.viser_pair import PairUi

    stop = stop or threading.Event()
    banner = banner or (lambda line: print(line, flush=True))
    warn_exposed("leader UI", opts.host)
    with ExitStack() as stack:
        leaders = make_arm_leaders(opts, pair, sec, stack)
        ui = stack.enter_context(PairUi(leaders, host=opts.host, port=opts.port,
                                        palette=opts.palette))
        hint = (f"ar-puppeteer record --robot {opts.robot} --connect "
                f"{' '.join(sec.endpoints)} --root DATASET_DIR")   # one dataset for the pair
        for view in ui.views.values():
            view.record_hint = hint
        xr = start_xr({a.name: (a, leaders[a.name]) for a in pair.arms}, opts, pair=True)
        if xr is not None:
            stack.callback(xr.__exit__, None, None, None)
        if signals is not None:
            signals.running(stop)
        arms = ", ".join(f"{name} ({l.robot.config.name}, keys {l.keys.root}/...)"
                         for name, l in leaders.items())
        banner(f"leader ready: open {ui.url}  (pair {pair.name}: {arms}; follower "
               f"{', '.join(sec.endpoints)})")
        if on_ready is not None:
            on_ready(leaders, ui)
        while not stop.wait(0.2):
            pass
    return 0
