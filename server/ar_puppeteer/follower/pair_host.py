"""One follower process for every arm of a pair in one simulated world (`ar-puppeteer follower
--robot <pair> --backend mujoco --scene handover`).

Each arm keeps a whole `FollowerNode` of its own, exactly what a single-arm follower runs: its
own keys (`<prefix>/<pair>/<arm>/<robot>/`), router session and listen endpoint, follower id
(`<id>-<arm>`), boot id, binding, command validation, limits, Controller and watchdog, state
and status publishers. Only the physics is shared (follower/mujoco/world.py), and exactly one
thread steps it: this host's control thread. Each tick it runs every arm's Controller in
lockstep (`begin`: the watchdog decides hold or follow; per sub-step every arm's `substep`
writes that arm's torques, then the world takes one MuJoCo step; `finish`), then each node's
`after_tick` (its recover / scene reset requests, and the scene publisher of the first arm).
A bad or missing command for one arm only makes that arm's controller hold; the others go on.

Endpoints: one `--listen` per arm in the pair's order, or one whose port the first arm takes
and each next arm the next port.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import replace

from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.pair import PairConfig, arm_follower_id
from ar_puppeteer.follower.controller import reduce_timer_slack
from ar_puppeteer.follower.node import FollowerNode
from ar_puppeteer.follower.options import FollowerOptions
from ar_puppeteer.follower.realtime import request_fifo

log = logging.getLogger("ar_puppeteer.follower")


def arm_endpoints(listen: tuple[str, ...], n_arms: int) -> tuple[str, ...]:
    """One listen endpoint per arm: as given, or consecutive ports from a single one."""
    if len(listen) == n_arms:
        return tuple(listen)
    if len(listen) != 1:
        raise ConfigError(f"--listen: give one endpoint per arm ({n_arms}) or one (its port for "
                          f"the first arm, the next ports for the others), got {len(listen)}")
    head, _, port = listen[0].rpartition(":")
    if not head or not port.isdigit() or int(port) + n_arms - 1 > 65535:
        raise ConfigError(f"--listen {listen[0]!r}: expected [tls/|tcp/]HOST:PORT")
    return tuple(f"{head}:{int(port) + i}" for i in range(n_arms))



def lockstep_tick(world, ctrls, now_s: float) -> int:
    """One control tick of every arm on one world: each controller decides (watchdog: hold or
    follow) and plans its sub-steps; per sub-step every arm writes its torques, then the world
    takes one MuJoCo step. Returns the number of sub-steps."""
    plans = [c.begin(now_s) for c in ctrls]
    n = max(k for k, _ in plans)
    dt = max(k * d for k, d in plans) / n
    for _ in range(n):
        for c in ctrls:
            c.substep(dt)
        world.step(dt)
    for c in ctrls:
        c.finish(n)
    return n

class PairFollower:
    """`with PairFollower(opts, pair, mujoco_options) as host: host.wait()`; `nodes`: arm name
    -> FollowerNode, in the pair's order."""

    def __init__(self, options: FollowerOptions, pair: PairConfig, backend_options=None):
        from ar_puppeteer.follower.mujoco import MujocoOptions
        from ar_puppeteer.follower.mujoco.world import SharedWorld

        if options.backend != "mujoco":
            raise ConfigError(f"--robot {pair.name} is a pair: one follower process hosts every "
                              "arm only with --backend mujoco (one simulated world); for backend "
                              f"'{options.backend}' start one follower per arm, e.g. --robot "
                              f"{pair.arms[0].robot.name} --prefix "
                              f"{pair.arm_prefix(options.prefix, pair.arms[0].name)}")
        bo = backend_options or MujocoOptions()
        if bo.cameras:
            raise ConfigError("--cameras: simulated cameras are single-arm only for now")
        self.pair = pair
        self.options = options
        self.listen = arm_endpoints(options.listen, len(pair.arms))
        self.world = SharedWorld(pair, bo.scene, bo.seed, bo.trial_time_s)
        self.nodes: dict[str, FollowerNode] = {}
        for arm, view, endpoint in zip(pair.arms, self.world.arms, self.listen):
            opts = replace(options, robot=str(arm.robot.toml_path), listen=(endpoint,),
                           prefix=pair.arm_prefix(options.prefix, arm.name),
                           follower_id=arm_follower_id(options.follower_id, arm.name) or "")
            self.nodes[arm.name] = FollowerNode(opts, robot=arm.robot, backend=view,
                                                drive_control=False)
        self.stop_event = threading.Event()
        self.realtime: dict[str, str] = {}
        self._thread: threading.Thread | None = None
        self._status_threads: list[threading.Thread] = []
        self._active: tuple[FollowerNode, ...] = ()     # started nodes (replaced, never mutated)
        self.error: str | None = None

    def start(self) -> "PairFollower":
        """Starts the control thread first: a node that is up ticks (and publishes its state)
        at once, while the world waits, unstepped, for the others (opening a router session
        takes a while; a leader bound to the first arm would otherwise see it silent)."""
        self._thread = threading.Thread(target=self._control_thread, name="pair-control",
                                        daemon=True)
        self._thread.start()
        try:
            for node in self.nodes.values():
                node.realtime.update(self.realtime)
                node.start()
                self._active = self._active + (node,)     # the control thread takes it from here
        except BaseException:
            self.stop()
            raise
        log.info("pair follower ready: %s, %d arms in one MuJoCo world (scene %s): %s",
                 self.pair.name, len(self.nodes), self.world.scene.name,
                 ", ".join(f"{n} on {e}" for n, e in zip(self.nodes, self.listen)))
        return self

    def wait(self) -> None:
        """Publish every node's status (a thread each) until stopped or one node stops."""
        self._status_threads = [threading.Thread(target=n.wait, name=f"status-{name}", daemon=True)
                                for name, n in self.nodes.items()]
        for t in self._status_threads:
            t.start()
        while not self.stop_event.wait(0.2):
            if any(n.stop_event.is_set() for n in self.nodes.values()):
                break
        self.stop_event.set()

    def stop(self) -> None:
        self.stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for node in self.nodes.values():
            node.stop()
        for t in self._status_threads:
            t.join(timeout=2.0)

    def __enter__(self) -> "PairFollower":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # the one thread that steps the world
    def _control_thread(self) -> None:
        note = request_fifo(self.options.rt_priority, "pair follower control thread")
        for node in self.nodes.values():
            node.realtime["control"] = note
        try:
            self._run()
        except Exception as exc:
            log.exception("pair control loop failed; stopping every arm's follower")
            self.error = str(exc)
            self.stop_event.set()

    def _run(self) -> None:
        world, stop = self.world, self.stop_event
        reduce_timer_slack()
        period = min(n.controller.period_s for n in self.nodes.values())
        clock = time.monotonic
        deadline = clock()
        nodes: tuple[FollowerNode, ...] = ()
        while not stop.is_set():
            if len(nodes) < len(self.nodes):   # still starting: tick the started arms, no physics
                nodes, ctrls = self._active, [n.controller for n in self._active]
                now = clock()
                for c in ctrls:
                    c.begin(now)
                    c.finish(0)
                for node in nodes:
                    node.after_tick(now)
                time.sleep(period)
                deadline = clock()
                continue
            now = clock()
            lockstep_tick(world, ctrls, now)
            for node in nodes:
                node.after_tick(now)
            deadline += period
            now = clock()
            if deadline < now - period:
                deadline = now
            delay = deadline - now
            time.sleep(delay if delay > 1e-4 else 1e-4)
