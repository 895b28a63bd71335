"""IK benchmark: ar_puppeteer's solver vs a Python peer (pink) and a naive Algorithm 1, same run.

Cases are reachable by construction: a warm start q0 (random, inside the limits) and a target
pose that is the FK of a nearby in-limit q, accepted only when the end-effector moves by the
requested distance and angle:

- drag: 1-2 cm and 2-5 deg (one viser/XR drag update at ~20-90 Hz)
- jump: 10-20 cm and 0-20 deg (a re-grasp far from the current pose)

Peers, timed on the same cases in alternating blocks:
- pink (`pip install '.[bench]'`: pin-pink + the daqp QP solver): differential IK as a QP on
  the same Pinocchio model, iterated with dt = 1 until the same tolerance. It is the fastest
  Python peer measured here (mink is about as fast and needs MuJoCo); target: ours >= 1.5x.
- naive pinv + clip: Algorithm 1 as usually written (world-aligned J, pinv, np.clip).
- ours without chord steps (a fresh Jacobian every iteration): what that one trick buys.
- placo 0.9.0 (C++, a QP per step), with `--placo-python PY`: its wheel needs Pinocchio 3.4, so it
  runs in its own venv (bench/ik_placo.py says how to make it) on the same cases in the same run,
  after the in-process solvers (one block per suite, not alternating). Target: ours >= 1.3x at
  p99 on the jumps.
Target for ours: drag median <= 35 us on a quiet 2-core VM.

Then every shipped arm (`available_robots()`), ours only, on the same two kinds of case built
from its own model: median / p99 and success per arm. For arms with fewer than 6 joints a third
suite turns the hand by 0-25 deg at random (mostly outside what the arm can do): success there
is converged with the position within 1 mm; the share marked `orientation_partial` is printed.

Run: python bench/ik.py [--samples N] [--arm-samples M] [--seed S] [--arms panda,so101]
         [--placo-python .placo-venv/bin/python]
"""

from __future__ import annotations

import os

# Every solver runs in one thread, as in the leader: multi-threaded BLAS would only add
# thread hand-offs to the peers' small matrix calls (and stall them on a loaded machine).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import gc  # noqa: E402
import math  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402
from ar_puppeteer.core.config import available_robots  # noqa: E402
from ar_puppeteer.core.ik import IkConfig, IkSolver  # noqa: E402
from ar_puppeteer.core.robot_model import RobotModel  # noqa: E402


def sample_cases(robot: RobotModel, rng: np.random.Generator, count: int,
                 pos_m: tuple[float, float], rot_rad: tuple[float, float]):
    """(q_start, target, q_target) triples with the EE displacement inside the given ranges."""
    span = robot.q_max - robot.q_min
    lo, hi = robot.q_min + 0.05 * span, robot.q_max - 0.05 * span
    data = robot.new_data()
    cases = []
    while len(cases) < count:
        q0 = rng.uniform(lo, hi)
        p0 = robot.fk(q0, data)
        j = robot.jacobian(q0, data)
        u = rng.normal(size=robot.nq)
        rate = float(np.linalg.norm(j[:3] @ u))
        if rate < 1e-6:
            continue
        q1 = q0 + u * (rng.uniform(*pos_m) / rate)
        if not robot.within_limits(q1):
            continue
        p1 = robot.fk(q1, data)
        dp = float(np.linalg.norm(p1.translation - p0.translation))
        dr = float(np.linalg.norm(pin.log3(p0.rotation.T @ p1.rotation)))
        if pos_m[0] <= dp <= pos_m[1] and rot_rad[0] <= dr <= rot_rad[1]:
            cases.append((q0, p1, q1))
    return cases


class NaiveIk:
    """Algorithm 1 as usually written: world-aligned Jacobian, pinv, full step, np.clip."""

    def __init__(self, robot: RobotModel, config: IkConfig = IkConfig()):
        self.robot, self.config = robot, config
        self.data = robot.new_data()

    def solve(self, target: pin.SE3, q_start: np.ndarray):
        r, m, d, fid = self.robot, self.robot.model, self.data, self.robot.ee_frame_id
        q = np.clip(np.array(q_start, dtype=float), r.q_min, r.q_max)
        for it in range(self.config.max_iterations + 1):
            jac = pin.computeFrameJacobian(m, d, q, fid, pin.LOCAL_WORLD_ALIGNED)
            pose = d.oMf[fid]
            local = pin.log6(pose.actInv(target)).vector
            err = np.concatenate([pose.rotation @ local[:3], pose.rotation @ local[3:]])
            if (np.linalg.norm(target.translation - pose.translation) <= self.config.tol_position_m
                    and np.linalg.norm(err[3:]) <= self.config.tol_rotation_rad):
                return q, True, it
            if it == self.config.max_iterations:
                break
            q = np.clip(q + np.linalg.pinv(jac) @ err, r.q_min, r.q_max)
        return q, False, self.config.max_iterations


class PinkIk:
    """pink's differential IK (a QP per step; joint limits as constraints), iterated to the
    tolerance with full steps (dt = 1), warm-started like ours."""

    def __init__(self, robot: RobotModel, config: IkConfig = IkConfig()):
        import pink
        from pink.tasks import FrameTask

        self.pink, self.robot, self.config = pink, robot, config
        self.data = robot.new_data()
        self.task = FrameTask(robot.config.ee_frame, position_cost=1.0, orientation_cost=1.0)

    def solve(self, target: pin.SE3, q_start: np.ndarray):
        r, cfg = self.robot, self.config
        conf = self.pink.Configuration(r.model, self.data, np.array(q_start, dtype=float),
                                       copy_data=False)
        self.task.set_target(target)
        for it in range(cfg.max_iterations + 1):
            pose = conf.get_transform_frame_to_world(r.config.ee_frame)
            err = pin.log6(pose.actInv(target)).vector
            if np.linalg.norm(err[:3]) <= cfg.tol_position_m and \
                    np.linalg.norm(err[3:]) <= cfg.tol_rotation_rad:
                return conf.q, True, it
            if it == cfg.max_iterations:
                break
            v = self.pink.solve_ik(conf, [self.task], 1.0, solver="daqp", damping=cfg.damping)
            conf.integrate_inplace(v, 1.0)
        return conf.q, False, cfg.max_iterations


def run(solvers: dict, robot: RobotModel, cases, block: int = 100) -> dict:
    """Time each solve. Solvers alternate in blocks of cases, so each runs with warm caches
    and load bursts on this shared VM hit them alike. `solvers` maps a name to (solve, unpack):
    only the solve call is timed; unpack turns its result into (q, converged, iterations).

    Success = converged, within 1 mm / 0.5 deg of the target (checked by FK) and in limits.
    """
    data = robot.new_data()
    stats = {name: ([], [], [0]) for name in solvers}
    for start in range(0, len(cases), block):
        chunk = cases[start:start + block]
        for name, (solve, unpack) in solvers.items():
            times, iters, ok = stats[name]
            results = []
            gc.disable()
            try:
                for q0, target, _ in chunk:
                    t0 = time.perf_counter_ns()
                    results.append(solve(target, q0))
                    times.append(time.perf_counter_ns() - t0)
            finally:
                gc.enable()
            for result, (_, target, _) in zip(results, chunk):
                q, converged, it = unpack(result)
                iters.append(it)
                pose = robot.fk(q, data)
                dp = float(np.linalg.norm(pose.translation - target.translation))
                dr = float(np.linalg.norm(pin.log3(pose.rotation.T @ target.rotation)))
                if (converged and dp <= 1e-3 and dr <= math.radians(0.5)
                        and robot.within_limits(q)):
                    ok[0] += 1
    out = {}
    for name, (times, iters, ok) in stats.items():
        us = np.asarray(times) / 1e3
        out[name] = {"median": float(np.median(us)), "p99": float(np.percentile(us, 99)),
                     "iters": float(np.mean(iters)), "success": ok[0] / len(cases)}
    return out


def placo_rows(robot: RobotModel, cases, python: str) -> dict:
    """placo on `cases` in its own interpreter (bench/ik_placo.py), judged like `run` judges."""
    from ar_puppeteer.core.robot_model import bounded_urdf_xml

    cfg, ik = robot.config, IkConfig()
    with tempfile.TemporaryDirectory(prefix="ik-placo-") as tmp:
        urdf = Path(tmp) / "robot.urdf"
        xml = bounded_urdf_xml(cfg)
        for root in cfg.package_dirs:          # placo resolves meshes by path only
            xml = xml.replace("package://", f"{root}/")
        urdf.write_text(xml)
        src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(src, urdf=str(urdf), ee_frame=cfg.ee_frame, arm_joints=np.array(cfg.arm_joints),
                 tol_p=ik.tol_position_m, tol_r=ik.tol_rotation_rad,
                 max_iterations=ik.max_iterations,
                 q0=np.array([c[0] for c in cases]),
                 targets=np.array([c[1].homogeneous for c in cases]))
        env = dict(os.environ, PYTHONPATH="")
        subprocess.run([python, str(Path(__file__).with_name("ik_placo.py")), str(src), str(dst)],
                       check=True, env=env)
        out = np.load(dst)
        times, qs, conv, iters = out["times_ns"], out["q"], out["converged"], out["iterations"]
    data, ok = robot.new_data(), 0
    for q, c, (_, target, _) in zip(qs, conv, cases):
        pose = robot.fk(q, data)
        dp = float(np.linalg.norm(pose.translation - target.translation))
        dr = float(np.linalg.norm(pin.log3(pose.rotation.T @ target.rotation)))
        ok += bool(c and dp <= 1e-3 and dr <= math.radians(0.5) and robot.within_limits(q, 1e-6))
    us = times / 1e3
    return {"median": float(np.median(us)), "p99": float(np.percentile(us, 99)),
            "iters": float(np.mean(iters)), "success": ok / len(cases)}


def turned_cases(robot: RobotModel, rng: np.random.Generator, count: int):
    """(q_start, target) with the hand moved 1-2 cm and turned 0-25 deg about a random axis."""
    span = robot.q_max - robot.q_min
    lo, hi = robot.q_min + 0.05 * span, robot.q_max - 0.05 * span
    data = robot.new_data()
    out = []
    for _ in range(count):
        q0 = rng.uniform(lo, hi)
        ee = robot.fk(q0, data)
        axis = rng.normal(size=3)
        turn = pin.exp3(axis / np.linalg.norm(axis) * rng.uniform(0.0, math.radians(25)))
        step = rng.normal(size=3)
        move = step / np.linalg.norm(step) * rng.uniform(0.01, 0.02)
        out.append((q0, pin.SE3(ee.rotation @ turn, ee.translation + move)))
    return out


def arms_table(names: list[str], samples: int, seed: int) -> None:
    """Ours on every arm: drag and jump (reachable by construction), and turned hands."""
    print(f"\nPer arm, ar_puppeteer IkSolver, {samples} samples per suite, seed {seed}, "
          f"load average {os.getloadavg()[0]:.1f}")
    header = f"{'arm':8s} {'dof':>3s} {'suite':26s} {'median us':>10s} {'p99 us':>9s} " \
             f"{'mean it':>8s} {'success':>8s} {'partial':>8s}"
    print(header)
    print("-" * len(header))
    for name in names:
        robot = RobotModel.load(name)
        rng = np.random.default_rng(seed)
        solver = IkSolver(robot)
        unpack = lambda r: (r.q, r.converged, r.iterations)  # noqa: E731
        suites = {
            "drag 1-2 cm / 2-5 deg": sample_cases(robot, rng, samples, (0.01, 0.02),
                                                   (math.radians(2), math.radians(5))),
            "jump 10-20 cm / 0-20 deg": sample_cases(robot, rng, samples, (0.10, 0.20),
                                                      (0.0, math.radians(20))),
        }
        for suite, cases in suites.items():
            r = run({"ours": (solver.solve, unpack)}, robot, cases)["ours"]
            print(f"{name:8s} {robot.nq:3d} {suite:26s} {r['median']:10.1f} {r['p99']:9.1f} "
                  f"{r['iters']:8.2f} {r['success'] * 100:7.1f}% {'':>8s}")
        if robot.nq < 6:
            cases = turned_cases(robot, rng, samples)
            times, ok, partial, iters = [], 0, 0, []
            data = robot.new_data()
            for q0, target in cases:
                t0 = time.perf_counter_ns()
                res = solver.solve(target, q0)
                times.append((time.perf_counter_ns() - t0) / 1e3)
                iters.append(res.iterations)
                dp = float(np.linalg.norm(robot.fk(res.q, data).translation - target.translation))
                ok += res.converged and dp <= 1e-3 and robot.within_limits(res.q)
                partial += res.orientation_partial
            print(f"{name:8s} {robot.nq:3d} {'turned hand 1-2 cm/0-25 deg':26s} "
                  f"{np.median(times):10.1f} {np.percentile(times, 99):9.1f} "
                  f"{np.mean(iters):8.2f} {ok / len(cases) * 100:7.1f}% "
                  f"{partial / len(cases) * 100:7.1f}%")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--arm-samples", type=int, default=1000,
                        help="samples per suite in the per-arm table (0: skip it)")
    parser.add_argument("--arms", default=",".join(available_robots()),
                        help="comma-separated robots for the per-arm table")
    parser.add_argument("--placo-python", default=None,
                        help="interpreter of a venv with placo 0.9.0 (see bench/ik_placo.py)")
    args = parser.parse_args()
    robot = RobotModel.load("panda")
    rng = np.random.default_rng(args.seed)
    suites = {
        "drag 1-2 cm / 2-5 deg": sample_cases(robot, rng, args.samples, (0.01, 0.02),
                                               (math.radians(2), math.radians(5))),
        "jump 10-20 cm / 0-20 deg": sample_cases(robot, rng, args.samples, (0.10, 0.20),
                                                  (0.0, math.radians(20))),
    }
    ours = IkSolver(robot)
    no_chord = IkSolver(robot)
    no_chord.chord_max_e2 = 0.0        # what the chord steps buy, in this run
    naive = NaiveIk(robot)
    unpack = lambda r: (r.q, r.converged, r.iterations)  # noqa: E731
    solvers = {"ar_puppeteer IkSolver": (ours.solve, unpack),
               "ours, no chord steps": (no_chord.solve, unpack),
               "naive pinv + clip": (naive.solve, lambda r: r)}
    try:
        solvers["pink 4.4 (QP, daqp)"] = (PinkIk(robot).solve, lambda r: r)
    except ImportError:
        print("pink not installed (pip install '.[bench]'): no peer baseline in this run")
    run(solvers, robot, next(iter(suites.values()))[:200])   # warm up caches, lazy imports
    print(f"IK benchmark, Panda 7-DoF, {args.samples} samples per suite, seed {args.seed}, "
          f"tol 0.1 mm / 1 mrad, cap {IkConfig().max_iterations} iterations, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    header = f"{'suite':26s} {'solver':22s} {'median us':>10s} {'p99 us':>9s} " \
             f"{'mean it':>8s} {'success':>8s}"
    print(header)
    print("-" * len(header))
    for suite, cases in suites.items():
        rows = run(solvers, robot, cases)
        if args.placo_python:
            rows["placo 0.9.0 (QP, C++)"] = placo_rows(robot, cases, args.placo_python)
        for name, r in rows.items():
            print(f"{suite:26s} {name:22s} {r['median']:10.1f} {r['p99']:9.1f} "
                  f"{r['iters']:8.2f} {r['success'] * 100:7.1f}%")
        a = rows["ar_puppeteer IkSolver"]
        short = {"ours, no chord steps": "no-chord", "naive pinv + clip": "naive",
                 "pink 4.4 (QP, daqp)": "pink", "placo 0.9.0 (QP, C++)": "placo"}
        for name, b in rows.items():
            if b is not a:
                print(f"{suite:26s} {'ratio ' + short[name] + ' / ours':22s} "
                      f"{b['median'] / a['median']:9.2f}x {b['p99'] / a['p99']:8.2f}x")
    if args.arm_samples > 0:
        arms_table([a for a in args.arms.split(",") if a], args.arm_samples, args.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
