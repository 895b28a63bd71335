"""Replaying a bimanual episode: every arm's columns go to that arm's follower, at once.

A pair's dataset (recorder/config.py, `arms` in info.json) holds every arm's state and action
one after the other. `split_episode` cuts one frame table into one single-arm episode per arm
(checked against the pair config: same arms, same robots, in the same order), and
`replay_pair` runs `replay.replay_episode` for every arm on its own follower client, in one
thread per arm started together, so both arms move as they were recorded, each with every
rule of a single-arm replay (checks, binding, approach, watchdog, abort).
"""

from __future__ import annotations

import threading

import numpy as np

from ar_puppeteer.core.errors import ArPuppeteerError
from ar_puppeteer.core.pair import PairConfig

_SHARED = ("timestamp", "sample.time_s", "sample.state_age_s")


class PairDatasetError(ArPuppeteerError):
    """The dataset is not a recording of this pair."""


def split_episode(episode: dict, info: dict, pair: PairConfig) -> dict[str, dict]:
    """arm name -> that arm's episode (`action`, `observation.state` and the shared columns)."""
    arms = (info.get("ar_puppeteer") or {}).get("arms")
    want = [{"prefix": f"{a.name}_", "robot": a.robot.name} for a in pair.arms]
    got = [{"prefix": a.get("prefix"), "robot": a.get("robot")} for a in arms or ()]
    if got != want:
        raise PairDatasetError(f"the dataset's arms {got or 'none (a single-arm recording)'} are "
                               f"not those of pair '{pair.name}': {want}")
    action = np.asarray(episode["action"], dtype=float)
    state = np.asarray(episode["observation.state"], dtype=float)
    widths = [(a.robot.n_joints + 1, 2 * a.robot.n_joints + 1) for a in pair.arms]
    if action.shape[1] != sum(w for w, _ in widths) or state.shape[1] != sum(w for _, w in widths):
        raise PairDatasetError(f"action/state widths {action.shape[1]}/{state.shape[1]} do not "
                               f"match the pair's arms {widths}")
    out, a0, s0 = {}, 0, 0
    for arm, (wa, ws) in zip(pair.arms, widths):
        one = {k: episode[k] for k in _SHARED if k in episode}
        one["action"], one["observation.state"] = action[:, a0:a0 + wa], state[:, s0:s0 + ws]
        out[arm.name] = one
        a0, s0 = a0 + wa, s0 + ws
    return out


def replay_pair(clients: dict, episodes: dict[str, dict], episode_index: int, fps: float,
                pair: PairConfig, limits: dict, settings) -> dict:
    """Replay every arm at once: arm name -> ReplayReport, or the ReplayError that stopped it
    before it started. `clients` and `limits` ((q_min, q_max)) are per arm name."""
    from ar_puppeteer.recorder.replay import replay_episode

    results: dict = {}
    go = threading.Barrier(len(pair.arms))

    def one(arm) -> None:
        try:
            go.wait(10.0)
            results[arm.name] = replay_episode(clients[arm.name], episodes[arm.name],
                                               episode_index, fps, arm.robot,
                                               *limits[arm.name], settings)
        except (ArPuppeteerError, threading.BrokenBarrierError) as exc:
            results[arm.name] = exc

    threads = [threading.Thread(target=one, args=(arm,), name=f"replay-{arm.name}")
               for arm in pair.arms]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return results


def run_pair_replay(opts, pair: PairConfig, sec, info: dict, episode: dict) -> int:
    """`ar-puppeteer replay --robot <pair>`: one follower client per arm (its own endpoint when
    `--connect` gives one per arm), every arm replayed at once; the worst exit code."""
    import sys

    import zenoh

    from ar_puppeteer.client import FollowerClient
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.recorder import replay as rp
    from ar_puppeteer.wire.keys import Keys

    episodes = split_episode(episode, info, pair)
    limits = {}
    for arm in pair.arms:
        model = RobotModel(arm.robot)
        rp.check_episode(np.asarray(episodes[arm.name]["action"]), arm.robot, model.q_min,
                         model.q_max)
        limits[arm.name] = (model.q_min, model.q_max)
    settings = rp.ReplaySettings(approach=opts.approach,
                                 approach_speed_rad_s=opts.approach_speed_rad_s,
                                 settle_rad=opts.settle_rad, align_timeout_s=opts.align_timeout_s,
                                 abort_error_rad=opts.abort_error_rad)
    per_arm = len(sec.endpoints) == len(pair.arms) > 1
    clients = {}
    try:
        for i, arm in enumerate(pair.arms):
            endpoints = (sec.endpoints[i],) if per_arm else sec.endpoints
            keys = Keys(pair.arm_prefix(opts.prefix, arm.name), arm.robot.name)
            try:
                clients[arm.name] = FollowerClient(endpoints, keys, arm.robot, role="leader",
                                                   pki=sec.pki, credentials=sec.credentials,
                                                   connect_timeout_s=opts.wait)
            except zenoh.ZError as exc:
                rp.log.error("arm %s: follower unreachable at %s: %s", arm.name,
                             ",".join(endpoints), str(exc).split(" at /")[0].strip())
                return rp.EXIT_UNREACHABLE
        for name, fc in clients.items():
            try:
                fc.wait_for_state(max(2.0, opts.wait))
            except TimeoutError:
                rp.log.error("arm %s: no follower state on %s (wrong --prefix?)", name,
                             fc.keys.state)
                return rp.EXIT_UNREACHABLE
        results = replay_pair(clients, episodes, opts.episode, float(info["fps"]), pair, limits,
                              settings)
    finally:
        for fc in clients.values():
            fc.close()
    code = rp.EXIT_OK
    for name, result in results.items():
        if isinstance(result, Exception):
            rp.log.error("arm %s: %s", name, result)
            code = max(code, rp.EXIT_NOT_STARTED)
            continue
        sys.stdout.write(f"[{name}] {result.table()}\n")
        if result.aborted:
            rp.log.error("arm %s: replay aborted: %s", name, result.aborted)
            code = max(code, rp.EXIT_ABORTED)
    if opts.json_out is not None:
        import json
        from dataclasses import asdict

        opts.json_out.write_text(json.dumps(
            {n: (asdict(r) if not isinstance(r, Exception) else {"error": str(r)})
             for n, r in results.items()}, indent=2))
    return code
