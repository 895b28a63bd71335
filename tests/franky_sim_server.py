"""A simulated Franka arm for the franky backend's tests: franky-sim (PyPI), a MuJoCo FR3 behind
the real libfranka network protocol (robot server version 10, gripper server 3), so franky and
its bundled libfranka connect to it exactly as to a robot. It is NOT hardware: it enforces no
safety limits and raises no reflexes (its own README says so).

`python tests/franky_sim_server.py [--q0 ...]` binds the first free loopback address (port 1337
for the arm, 1338 for the hand), prints `franky-sim ready <ip>` and runs until SIGTERM.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--q0", type=float, nargs=7,
                    default=[0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398])
    ap.add_argument("--hostname", default=None)
    args = ap.parse_args()
    from franky_sim import LocalHostnames, SimulationServer
    from franky_sim.mujoco_simulator import MujocoSimulator

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    hostnames = [args.hostname] if args.hostname else LocalHostnames()
    with MujocoSimulator(enable_visualization=False) as sim:
        robot = sim.add_robot(initial_q=args.q0, initial_hand_width=0.04)
        with SimulationServer(sim, hostname_candidates=hostnames) as server:
            server.run_async()
            print(f"franky-sim ready {robot.hostname}", flush=True)
            stop.wait()
            server.running = False
    return 0


if __name__ == "__main__":
    sys.exit(main())
