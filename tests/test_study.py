"""`ar-puppeteer study`: a scripted operator runs through the protocol headless.

Real parts: `run_study` with its in-process leader (viser page, no headset server), real MuJoCo
follower processes (one per task, `stack10` then `rice`), the in-process recorder writing one
LeRobot dataset per task, and headless Chromium answering the questionnaire on the desktop
page. The operator submits input events to the leader (the path every input takes). Trials are
short (`--trial-time-s`); in the stacking trial the operator pushes the cube nearest to the
white square into it (a freestanding tower of one: score 1), in the rice trial it only grasps.
"""

from __future__ import annotations

import csv
import json
import threading
import time

import numpy as np
import pinocchio as pin
import pyarrow.parquet as pq
import pytest
from ar_puppeteer.apps.leader import LeaderOptions
from ar_puppeteer.apps.study import StudyOptions, run_study
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.ik import IkSolver
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.mujoco.scene import load_scene
from ar_puppeteer.inputs.events import InputEvent, parse_event
from ar_puppeteer.leader.study import (
    NOT_STARTED,
    QUESTIONS,
    StartWatch,
    StudyPlan,
    TrialMeter,
    TrialResult,
    check_answers,
    result_of,
)
from ar_puppeteer.leader.study_results import plot_trials, write_table
from browser import ARGS, CHROMIUM, ROOT
from mujoco_support import cache_home
from waiting import wait_until

SQUARE = np.array([0.5, 0.0])
ARTIFACTS = ROOT / "artifacts"
PERIOD_S = 0.02


def test_the_plan_fixes_one_seed_per_trial_and_time_limits_per_task():
    a = StudyPlan.make("P07", trials=2, time_limits_s=(30.0, 10.0))
    b = StudyPlan.make("P08", trials=2, time_limits_s=(30.0, 10.0))
    assert [t.trial_seeds for t in a.tasks] == [t.trial_seeds for t in b.tasks] == [(101, 102), (201, 202)]
    assert [t.time_limit_s for t in a.tasks] == [30.0, 10.0]
    assert [t.time_limit_s for t in StudyPlan.make("P1", time_limits_s=(5.0,)).tasks] == [5.0, 5.0]
    for bad in ({"participant": "../x"}, {"participant": "P1", "trials": 0},
                {"participant": "P1", "time_limits_s": (1.0, 2.0, 3.0)}):
        with pytest.raises(ConfigError):
            StudyPlan.make(**bad)
    with pytest.raises(ConfigError, match="Workload"):
        check_answers({k: 4 for k, _, _ in QUESTIONS} | {"workload": 8})


def test_a_reset_seed_rides_on_leader_input_and_is_validated():
    ev = parse_event(b'{"source": "s", "reset_scene": true, "seed": 101}')
    assert ev.reset_scene and ev.seed == 101
    for bad in (b'{"reset_scene": true, "seed": -1}', b'{"reset_scene": true, "seed": 1.5}',
                b'{"reset_scene": true, "seed": 2147483648}', b'{"seed": 3}'):
        with pytest.raises(Exception, match="seed"):
            parse_event(bad)


def test_the_meter_counts_every_lock_and_each_fault_once():
    class S:
        def __init__(self, locks, ik=False, vel=False):
            self.lock_events, self.ik_fault, self.velocity_fault = locks, ik, vel

    m = TrialMeter()
    for s in (S(3), S(3, ik=True), S(3, ik=True), S(5), S(5, vel=True), S(6)):
        m.feed(s)
    assert (m.locks, m.faults) == (3, 2)


def test_a_trial_nobody_grasps_ends_not_started_scored_zero(tmp_path):
    """The timer starts at the first grasp; a placement nobody grasps ends after the trial's
    time limit (or `start_within_s`) as not started, score 0, and is recorded as such."""
    trial = {"state": "running", "done": False, "started": False, "number": 3, "seed": 101,
             "kind": "stack_count", "score": 2, "max_score": 10.0, "unit": "cubes",
             "elapsed_s": 0.0, "time_limit_s": 30.0}
    watch = StartWatch(placed_s=100.0)
    assert watch.left_s(trial, 120.0) == pytest.approx(10.0)
    assert not watch.expired(trial, 129.9) and watch.expired(trial, 130.0)
    assert not watch.expired({**trial, "started": True}, 500.0)   # its own timer ends it
    assert not watch.expired({**trial, "done": True}, 500.0)
    short = StartWatch(placed_s=100.0, limit_s=5.0)
    assert not short.expired(trial, 104.9) and short.expired(trial, 105.0)
    plan = StudyPlan.make("P1", trials=1, start_within_s=5.0)
    assert plan.start_within_s == 5.0
    with pytest.raises(ConfigError, match="start_within_s"):
        StudyPlan.make("P1", start_within_s=0.0)
    counted = result_of("P1", plan.tasks[0], 1, watch.ended(trial), TrialMeter(), None)
    tower = result_of("P1", plan.tasks[0], 1, watch.ended(
        {**trial, "kind": "stack", "score": None, "max_score": None, "success": True}),
        TrialMeter(), None)
    assert (counted.state, counted.score, counted.max_score, counted.time_s) == \
        (NOT_STARTED, 0.0, 10.0, 0.0)
    assert (tower.state, tower.score, tower.max_score) == (NOT_STARTED, 0.0, 1.0)
    csv_path, _ = write_table(tmp_path, [counted])
    row = next(csv.DictReader(open(csv_path)))
    assert (row["state"], row["score"], row["time_s"]) == ("not_started", "0.0", "0.0")


def test_results_table_and_plot(tmp_path):
    rows = [TrialResult("P1", "stack10", k, 100 + k, 100 + k, float(k), 10.0, "cubes", 60.0, "timeout",
                        k, 0, k - 1) for k in (1, 2)]
    rows.append(TrialResult("P1", "rice", 1, 201, 201, 12.5, 32.0, "g", 120.0, "timeout", 0, 1, 0))
    csv_path, pq_path = write_table(tmp_path, rows)
    table = list(csv.DictReader(open(csv_path)))
    assert [(r["task"], r["trial"], r["score"]) for r in table] == \
        [("stack10", "1", "1.0"), ("stack10", "2", "2.0"), ("rice", "1", "12.5")]
    assert pq.read_table(pq_path).column("score").to_pylist() == [1.0, 2.0, 12.5]
    png = plot_trials(tmp_path / "trials.png", rows)
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert img.shape[1] > 600
    blue = (np.abs(img - [66, 120, 200]).sum(axis=2) < 10).sum()
    orange = (np.abs(img - [230, 140, 40]).sum(axis=2) < 10).sum()
    assert blue > 500 and orange > 500       # a bar per trial of each task


class Operator:
    """Drags the sphere through `Leader.submit`, paced so the follower keeps up (as in
    tests/test_mujoco_pick_place.py), fingers closed (a paddle to push with)."""

    def __init__(self, leader, robot: RobotModel):
        self.leader, self.robot = leader, robot
        self.ik = IkSolver(robot)
        f = robot.config.follower
        tau_s = 1.0 / (f.lowpass_alpha * f.control_rate_hz) + \
            np.array(f.gains.kd_nms_per_rad) / np.array(f.gains.kp_nm_per_rad)
        self.max_rate = 0.08 / tau_s
        self.pose = None
        self.until = lambda: False           # stop dragging once this is true (the trial ended)

    def _ee(self) -> pin.SE3:
        e = self.leader.status().ee
        w, x, y, z = e.wxyz
        return pin.SE3(pin.Quaternion(w, x, y, z).toRotationMatrix(), np.array(e.position))

    def send(self, grasp: bool) -> None:
        self.leader.submit(InputEvent(source="op", pose=self.pose, grasp=grasp, gripper=1.0))

    def press(self) -> None:
        """Grasp at the end-effector; a locked arm is realigned first (X), as a person would."""
        end = time.monotonic() + 30.0
        while self.leader.status().locked:
            assert time.monotonic() < end, f"never unlocked: {self.leader.status().lock_reasons}"
            if self.leader.status().follower_present:
                self.leader.submit(InputEvent(source="op", realign=True))
                self.leader.submit(InputEvent(source="op", realign=False))
            time.sleep(0.3)
        self.pose = self._ee()
        self.send(False)
        self.send(True)
        wait_until(lambda: self.leader.status().sphere == "GRASPED", 5.0, "GRASPED")

    def release(self) -> None:
        self.send(False)

    def move(self, xyz, speed_m_s=0.15) -> None:
        """A straight paced drag to `xyz` (rotation kept); re-grasps after a lock."""
        for _attempt in range(6):
            if self.until() or self._drag(np.asarray(xyz, float), speed_m_s):
                return
            self.release()
            self.press()
        raise AssertionError(f"locked again and again: {self.leader.status().lock_reasons}")

    def _drag(self, goal, speed_m_s) -> bool:
        start = self.pose.copy()
        q = np.array(self.leader.status().q)
        sol = self.ik.solve(pin.SE3(start.rotation, goal), q)
        assert sol.converged, sol.reason
        duration = max(np.linalg.norm(goal - start.translation) / speed_m_s,
                       1.3 * float(np.max(np.abs(sol.q - q) / self.max_rate)))
        steps = max(1, int(duration / PERIOD_S))
        for k in range(1, steps + 1):
            self.pose = pin.SE3(start.rotation, start.translation + (goal - start.translation) * k / steps)
            self.send(True)
            time.sleep(PERIOD_S)
            if self.leader.status().locked or self.until():
                return self.until()
        end = time.monotonic() + 10.0       # the follower arrives (joint 7 trails)
        while time.monotonic() < end:
            st = self.leader.status()
            if st.locked:
                return False
            if st.follower_q is not None and np.linalg.norm(
                    self.robot.fk(np.array(st.follower_q)).translation - goal) < 0.01:
                return True
            self.send(True)
            time.sleep(PERIOD_S)
        return False


def _push_plan(seed: int):
    """Where to push from and to: the cube of `seed`'s layout nearest to the square."""
    poses = load_scene("stack10").sample_poses(seed)
    cube = min((np.array(p[:2]) for p, _ in poses.values()), key=lambda c: np.linalg.norm(c - SQUARE))
    d = (SQUARE - cube) / np.linalg.norm(SQUARE - cube)
    return cube - d * 0.055, SQUARE - d * 0.03, d


def _answer_in_browser(url: str, answers: dict[str, int], done: threading.Event) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url)
            # A click event on the button itself: the leader page's software-WebGL toast may lie
            # over the panel, which a pointer click would wait for.
            for i, (key, label, _) in enumerate(QUESTIONS):
                page.get_by_text(f"Question {i + 1} of {len(QUESTIONS)}").wait_for(timeout=120_000)
                page.get_by_role("button", name=str(answers[key]), exact=True).dispatch_event("click")
            page.get_by_role("button", name="Submit answers").dispatch_event("click")
            page.get_by_text("Thank you").wait_for(timeout=60_000)   # the page stays up 2 s
        except Exception:
            page.screenshot(path=str(ARTIFACTS / "study_questionnaire.png"))
            raise
        finally:
            browser.close()
            done.set()


def test_a_scripted_operator_completes_a_short_study(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(cache_home()))     # the session's mesh cache
    robot = RobotModel.load("panda")
    plan = StudyPlan.make("P01", trials=2, practice_s=1.0, time_limits_s=(10.0, 2.0))
    seed = plan.tasks[0].trial_seeds[0]
    start, end, d = _push_plan(seed)
    opts = StudyOptions(participant="P01", out=tmp_path, insecure=True, xr_port=0, port=0,
                        answers_timeout_s=120.0)
    from ar_puppeteer.apps.demo import free_port

    port = free_port()
    leader_opts = LeaderOptions(connect=(f"tcp/127.0.0.1:{port}",), insecure=True, xr_port=0,
                                port=free_port(), expect_follower_id="study-test", auto_realign_s=0.5,
                                palette="paper")
    parts, code = {}, {}
    ready = threading.Event()

    study_runs = []

    def on_ready(leader, ui, run):
        parts.update(leader=leader, ui=ui)
        study_runs.append(run)
        ready.set()

    study = threading.Thread(target=lambda: code.setdefault(
        "rc", run_study(opts, plan, leader_opts, port, "study-test", on_ready=on_ready)), daemon=True)
    study.start()
    assert ready.wait(60.0)
    leader = parts["leader"]
    op = Operator(leader, robot)
    answers = {k: v for (k, _, _), v in zip(QUESTIONS, (6, 5, 7, 6, 2, 6))}
    answered = threading.Event()
    try:
        # practice: park above where trial 1's push starts (high enough for the reset to keep
        # its seed: above 15 cm nothing is "under the gripper")
        wait_until(lambda: (t := leader.status().trial) and t.get("scene") == "stack10", 60.0,
                   "the stack10 scene")
        op.press()
        op.move([*start, 0.2], speed_m_s=0.25)
        op.release()
        wait_until(lambda: (t := leader.status().trial) and t.get("seed") == seed
                   and t.get("number", 0) >= 2, 30.0, "the scored trial's placement")
        op.press()                                   # the trial's timer starts here
        number = leader.status().trial["number"]
        op.until = lambda: (t := leader.status().trial) is None or t["number"] != number or t["done"]
        op.move([*start, 0.04], speed_m_s=0.2)      # fingertips 4 cm up: above the cube's centre
        op.move([*end, 0.04], speed_m_s=0.1)
        op.move([*(end - 0.03 * d), 0.1])            # back off and up: the cube stands free
        op.release()
        wait_until(lambda: leader.status().trial["done"], 30.0, "the end of the stacking trial")
        op.until = lambda: False
        # the second stacking trial: nobody grasps, so its timer never starts; it ends as not
        # started after its time limit (score 0); then rice
        wait_until(lambda: (t := leader.status().trial) and t["number"] > number and not t["done"],
                   30.0, "the second stacking trial")
        wait_until(lambda: (t := leader.status().trial) and t.get("scene") == "rice", 60.0,
                   "the rice task", 0.2)
        trial_number = leader.status().trial["number"]
        wait_until(lambda: leader.status().trial["number"] > trial_number, 30.0, "the rice trial")
        op.press()
        run = wait_until(lambda: study_runs and study_runs[0].questionnaire_url and study_runs[0],
                         60.0, "the questionnaire page")
        browser = threading.Thread(target=_answer_in_browser,
                                   args=(run.questionnaire_url, answers, answered), daemon=True)
        browser.start()
        study.join(timeout=150.0)
        assert not study.is_alive(), "the study did not finish"
    finally:
        answered.wait(30.0)
    assert code.get("rc") == 0
    out = tmp_path / "P01"
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert [(r["task"], r["trial"], r["seed_planned"]) for r in rows] == [
        (task.scene, str(k + 1), str(task.trial_seeds[k])) for task in plan.tasks for k in range(2)]
    assert rows[0]["seed"] == str(seed)            # the seed the follower used (planned: seed_planned)
    stack = rows[0]
    assert float(stack["score"]) >= 1 and stack["unit"] == "cubes", rows
    assert float(stack["time_s"]) == pytest.approx(10.0, abs=0.5), rows
    assert float(rows[1]["score"]) == 0 and rows[1]["state"] == "not_started", rows   # untouched
    assert float(rows[1]["time_s"]) == 0 and rows[0]["state"] != "not_started", rows
    assert all(r["unit"] == "g" and float(r["max_score"]) == 32.0 for r in rows[2:]), rows
    assert pq.read_table(out / "results.parquet").num_rows == 4
    assert (out / "trials.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stored = json.loads((out / "answers.json").read_text())
    assert stored["participant"] == "P01" and stored["answers"] == answers
    for task in ("stack10", "rice"):               # each trial one LeRobot episode
        info = json.loads((out / f"dataset-{task}" / "meta" / "info.json").read_text())
        assert info["total_episodes"] == 2, info
