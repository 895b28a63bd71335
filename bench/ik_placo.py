"""The placo peer of bench/ik.py, run by ANOTHER interpreter: placo 0.9.0's wheel is built against
Pinocchio 3.4 (its libraries are linked to pin 3.4's), while ar-puppeteer needs Pinocchio 4, so
the two cannot share a venv. bench/ik.py writes the cases (warm starts and target poses) to an
.npz file and runs this script with `--placo-python`; it solves them and writes the times back.

Set-up, once, in a separate venv (the versions placo 0.9.0's binaries were linked against):

    python -m venv .placo-venv
    .placo-venv/bin/pip install numpy pin==3.4.0 placo==0.9.0 'cmeel-urdfdom<5' 'cmeel-tinyxml2<11'

Each solve: set the arm joints to the warm start, then `KinematicsSolver.solve(True)` +
`update_kinematics()` (placo's QP with joint limits, full step) until the same tolerances as
ar-puppeteer's solver or the same iteration cap; the timed span includes the error test.

Usage (by bench/ik.py): <python> bench/ik_placo.py IN.npz OUT.npz
"""

from __future__ import annotations

import gc
import math
import sys
import time

import numpy as np
import placo


def _within(m: list, t: list, tol_p2: float, cos_tol: float) -> bool:
    """Is pose `m` within the tolerances of target `t` (4x4 as nested lists)? On Python floats
    (~7 us per test, a numpy version costs twice that): the angle of R_m^T R_t is below tol iff
    (trace(R_m^T R_t) - 1) / 2 >= cos(tol), and trace(A^T B) = sum A_ij B_ij."""
    dp2 = (m[0][3] - t[0][3]) ** 2 + (m[1][3] - t[1][3]) ** 2 + (m[2][3] - t[2][3]) ** 2
    if dp2 > tol_p2:
        return False
    tr = sum(m[i][j] * t[i][j] for i in range(3) for j in range(3))
    return (tr - 1.0) / 2.0 >= cos_tol


def main(src: str, dst: str) -> int:
    job = np.load(src)
    urdf, ee = str(job["urdf"]), str(job["ee_frame"])
    joints = [str(j) for j in job["arm_joints"]]
    tol_p, tol_r, cap = float(job["tol_p"]), float(job["tol_r"]), int(job["max_iterations"])
    tol_p2, cos_tol = tol_p * tol_p, math.cos(tol_r)
    robot = placo.RobotWrapper(urdf, placo.Flags.ignore_collisions)
    solver = placo.KinematicsSolver(robot)
    solver.mask_fbase(True)
    solver.enable_joint_limits(True)
    solver.enable_velocity_limits(False)
    for name in robot.joint_names():
        if name not in joints:
            solver.mask_dof(name)          # fingers: locked, as in ar-puppeteer's reduced model
    task = solver.add_frame_task(ee, np.eye(4))
    task.configure("ee", "soft", 1.0, 1.0)
    q0s, targets = job["q0"], job["targets"]
    times = np.zeros(len(q0s), dtype=np.int64)
    q_out = np.zeros_like(q0s)
    converged = np.zeros(len(q0s), dtype=bool)
    iterations = np.zeros(len(q0s), dtype=np.int64)
    gc.disable()
    for k, (q0, target) in enumerate(zip(q0s, targets)):
        for name, value in zip(joints, q0.tolist()):
            robot.set_joint(name, value)
        t0 = time.perf_counter_ns()
        robot.update_kinematics()
        task.T_world_frame = target
        goal = target.tolist()
        ok, it = False, 0
        for it in range(cap + 1):
            if _within(robot.get_T_world_frame(ee).tolist(), goal, tol_p2, cos_tol):
                ok = True
                break
            if it == cap:
                break
            solver.solve(True)
            robot.update_kinematics()
        times[k] = time.perf_counter_ns() - t0
        q_out[k] = [robot.get_joint(name) for name in joints]
        converged[k], iterations[k] = ok, it
    gc.enable()
    np.savez(dst, times_ns=times, q=q_out, converged=converged, iterations=iterations)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(*sys.argv[1:3]))
