"""`ar-puppeteer study`: run one participant through the paper's protocol on simulated followers.

Per task (default: `stack10`, the ten-cube stacking, then `rice`, rice scooping), a MuJoCo
follower process with the task's scene, a practice period (not scored), then two scored trials,
each on a placement from a fixed seed (leader/study.py DEFAULT_SEEDS: every participant gets the
same layouts). Each trial's timer starts at the participant's first grasp and ends at the
scene's time limit (or success); a trial nobody grasps ends unscored as `not_started` after
`--start-within-s` (default: its time limit) and the study moves on. Each trial is one LeRobot
episode (the recorder, in this process, one dataset per task). After the trials the desktop
page's Study panel asks the six 7-point Likert questions. Results (leader/study_results.py) land in `--out/<participant>/`:
results.csv / .parquet, answers.json, trials.png, and `dataset-<task>/`. The questionnaire has
a page of its own (its address is printed and linked from the desktop page's Study panel).

The leader (desktop page and headset server) runs as in `ar-puppeteer demo`, with the paper's
palette by default; the follower of each task listens on the same loopback port under the same
id, so the leader rebinds to the next task's follower by itself (auto-realign included).
"""

from __future__ import annotations

import logging
import secrets
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ar_puppeteer.apps.demo import FollowerSupervisor, ensure_pki, free_port
from ar_puppeteer.apps.leader import LeaderOptions, UiOptions, run_leader
from ar_puppeteer.apps.options import (
    LogOptions,
    RobotOptions,
    SecurityOptions,
    check_port,
    cli,
    fail,
)
from ar_puppeteer.apps.process import StopSignals
from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.leader.study import (
    StartWatch,
    StudyPlan,
    TaskPlan,
    TrialMeter,
    check_answers,
    result_of,
)
from ar_puppeteer.leader.trial import format_clock

log = logging.getLogger("ar_puppeteer.study")
SOURCE = "study"


@dataclass(frozen=True, kw_only=True)
class StudyOptions(LogOptions, SecurityOptions, UiOptions, RobotOptions):
    """Study options (`ar-puppeteer study --help`)."""

    participant: str = "P01"
    """participant id (letters, digits, - and _): names the results directory"""
    out: Path = Path("study-results")
    """where results go: OUT/<participant>/results.csv, .parquet, answers.json, trials.png, datasets"""
    tasks: tuple[str, ...] = ("stack10", "rice")
    """scenes of the tasks, in order (each a urdf/scenes/ scene with a scored [trial])"""
    trials: int = 2
    """scored trials per task"""
    practice_s: float = 300.0
    """practice time per task before its scored trials, s (0: none)"""
    trial_time_s: tuple[float, ...] = ()
    """time limit of the scored trials, s: one for all tasks or one per task (default: each
    scene's own, 120 s as in the paper)"""
    start_within_s: float = 0.0
    """a scored trial nobody grasps within this long after its placement ends as not_started,
    score 0, s (0: the trial's own time limit)"""
    answers_timeout_s: float = 0.0
    """give up waiting for the questionnaire after this long, s (0: wait until answered)"""
    palette: str = "paper"
    """sphere and ghost colours (the paper's by default)"""
    follower_port: int = 0
    """loopback port of the simulated followers; 0 = pick a free one"""
    xr_host: str = "127.0.0.1"
    """headset server address (0.0.0.0 serves a Quest over Wi-Fi; warns)"""
    auto_realign_s: float | None = 1.0
    """realign by itself once a follower has been back this long and nobody holds the arm"""
    fps: int = 30
    """recording rate of the trials' LeRobot episodes"""


class StudyRun:
    """The protocol against a running leader: owns the followers, the recorder and the panel."""

    def __init__(self, opts: StudyOptions, plan: StudyPlan, leader, ui, port: int,
                 follower_id: str, stop: threading.Event, log_dir: Path):
        from ar_puppeteer.inputs.viser_survey import StudyPanel

        self.opts, self.plan, self.leader, self.ui = opts, plan, leader, ui
        self.port, self.follower_id, self.stop, self.log_dir = port, follower_id, stop, log_dir
        self.out = Path(opts.out) / plan.participant
        self.panel = StudyPanel(ui.server, plan.participant)
        self.results = []
        self.answers: dict[str, int] | None = None
        self.questionnaire_url: str | None = None

    def run(self) -> list:
        from ar_puppeteer.leader import study_results

        try:
            for i, task in enumerate(self.plan.tasks):
                self._task(i, task)
            study_results.write_table(self.out, self.results)
            study_results.plot_trials(self.out / "trials.png", self.results,
                                      f"participant {self.plan.participant}")
            self.answers = self._questionnaire()
            if self.answers is not None:
                study_results.write_answers(self.out, self.plan.participant, self.answers)
            self.panel.show(f"done: results in {self.out}")
            print(f"study done: results in {self.out}", flush=True)
            return self.results
        finally:
            self.panel.close()

    # --- one task -------------------------------------------------------------------------
    def _task(self, index: int, task: TaskPlan) -> None:
        args = ["--scene", task.scene, "--seed", str(task.practice_seed)]
        if task.time_limit_s is not None:
            args += ["--trial-time-s", str(task.time_limit_s)]
        sup = FollowerSupervisor(self.opts.robot, self.opts.prefix, self.port, self.log_dir,
                                 insecure=self.opts.insecure, pki_dir=self.opts.pki,
                                 follower_id=self.follower_id, backend="mujoco",
                                 backend_args=tuple(args))
        try:
            self._wait(lambda: (t := self._trial()) is not None and t.get("scene") == task.scene,
                       60.0, f"the {task.scene} scene from its follower", sup)
            self._practice(index, task, sup)
            with self._recorder(task) as rec:
                for k in range(1, len(task.trial_seeds) + 1):
                    self._scored(task, k, rec, sup)
        finally:
            sup.close()

    def _practice(self, index: int, task: TaskPlan, sup) -> None:
        end = time.monotonic() + self.plan.practice_s
        while time.monotonic() < end:
            self._check(sup)
            self.panel.show(f"task {index + 1}/{len(self.plan.tasks)} **{task.scene}** · practice "
                            f"(not scored): {format_clock(end - time.monotonic())} left")
            if self.stop.wait(0.2):
                raise ArPuppeteerError("study stopped")

    def _scored(self, task: TaskPlan, k: int, rec, sup) -> None:
        seed = task.trial_seeds[k - 1]
        before = (self._trial() or {}).get("number", 0)
        self.leader.submit(InputEvent(source=SOURCE, reset_scene=True, seed=seed))
        trial = self._wait(lambda: (t := self._trial()) is not None and t.get("number", 0) > before
                           and t.get("scene") == task.scene and t, 20.0,
                           f"the placement of seed {seed}", sup)
        watch = StartWatch(time.monotonic(), self.plan.start_within_s)
        rec.request("start", f"{task.scene} trial {k} (participant {self.plan.participant}, "
                             f"seed {trial.get('seed')})")
        meter = TrialMeter()
        episode = None
        while True:
            self._check(sup)
            st = self.leader.status()
            meter.feed(st)
            trial = st.trial or trial
            episode = rec.status().get("episode", episode) if episode is None else episode
            if watch.expired(trial, time.monotonic()):
                trial = watch.ended(trial)
                break
            line = (f"{format_clock(trial['remaining_s'])} left" if trial.get("started")
                    else f"starts at your first grasp (skipped in "
                         f"{format_clock(max(0.0, watch.left_s(trial, time.monotonic())))})")
            self.panel.show(f"**{task.scene}** · trial {k}/{len(task.trial_seeds)} · {line}"
                            + (f" · score {trial['score']}{trial.get('unit', '')}"
                               if "score" in trial else ""))
            if trial.get("done"):
                break
            if self.stop.wait(0.05):
                raise ArPuppeteerError("study stopped")
        rec.request("stop")
        result = result_of(self.plan.participant, task, k, trial, meter, episode)
        self.results.append(result)
        log.info("trial done: %s", result.row())
        print(f"{task.scene} trial {k}: {result.state}, score {result.score:g} {result.unit}, "
              f"{result.time_s:.1f} s, {result.locks} locks, {result.faults} faults", flush=True)

    def _recorder(self, task: TaskPlan):
        return _TaskRecorder(self.opts, task, self.out / f"dataset-{task.scene}",
                             f"{'tcp' if self.opts.insecure else 'tls'}/127.0.0.1:{self.port}")

    # --- the questionnaire ----------------------------------------------------------------
    def _questionnaire(self) -> dict[str, int] | None:
        """On a page of its own (a viser server with nothing but the questions: light enough
        for any laptop, unlike the 3D leader page); the leader page links to it."""
        import viser

        from ar_puppeteer.inputs.viser_survey import StudyPanel

        server = viser.ViserServer(host=self.opts.host, port=free_port(), verbose=False)
        try:
            self.questionnaire_url = f"http://{self.opts.host}:{server.get_port()}"
            panel = StudyPanel(server, self.plan.participant)
            panel.show("the trials are done: please answer six questions")
            panel.ask()
            self.panel.show(f"trials done: please answer the questions at "
                            f"[{self.questionnaire_url}]({self.questionnaire_url})")
            print(f"questionnaire: open {self.questionnaire_url}", flush=True)
            limit = self.opts.answers_timeout_s
            end = time.monotonic() + limit if limit > 0 else None
            while not panel.poll(0.1):
                if self.stop.is_set() or (end is not None and time.monotonic() > end):
                    print("questionnaire not answered; results written without answers",
                          flush=True)
                    return None
            self.stop.wait(2.0)          # the page says thank you before it closes
            return check_answers(panel.answers)
        finally:
            server.stop()

    # --- helpers --------------------------------------------------------------------------
    def _trial(self) -> dict | None:
        return self.leader.status().trial

    def _check(self, sup) -> None:
        if sup.gave_up:
            raise ArPuppeteerError(f"the simulated follower keeps dying (log {sup.log_path})")

    def _wait(self, predicate, timeout_s: float, what: str, sup):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self._check(sup)
            value = predicate()
            if value:
                return value
            if self.stop.wait(0.05):
                raise ArPuppeteerError("study stopped")
        raise ArPuppeteerError(f"timed out after {timeout_s:.0f} s waiting for {what}")


class _TaskRecorder:
    """The recorder of one task's trials (as `ar-puppeteer record --scene` runs it), in this
    process: its own session with the recorder's certificate, one LeRobot dataset per task
    (the scene's object poses are features, so tasks cannot share one)."""

    def __init__(self, opts: StudyOptions, task: TaskPlan, root: Path, endpoint: str):
        self.opts, self.task, self.root, self.endpoint = opts, task, root, endpoint

    def __enter__(self):
        from ar_puppeteer.follower.mujoco.granules import load_extras
        from ar_puppeteer.follower.mujoco.scene import load_scene
        from ar_puppeteer.recorder.recorder import Recorder, RecorderConfig, open_writer
        from ar_puppeteer.recorder.scene_channel import SceneChannel
        from ar_puppeteer.transport.link import open_session

        robot, keys = self.opts.check_robot()
        sec = SecurityOptions(insecure=self.opts.insecure, pki=self.opts.pki).check_security(
            "recorder", (self.endpoint,))
        scene = load_scene(self.task.scene)
        names = (*(o.name for o in scene.objects), *(p.body.name for p in load_extras(scene).tool))
        channels = [SceneChannel(tuple(names))]
        cfg = RecorderConfig(root=self.root, fps=self.opts.fps)
        self.writer = open_writer(robot, cfg, channels)
        self.session = open_session(sec.link("client"))
        self.rec = Recorder(self.session, keys, robot, cfg, writer=self.writer, channels=channels)
        self.rec.wait_follower(10.0)
        self.rec.start()
        return self.rec

    def __exit__(self, *exc) -> None:
        try:
            self.rec.close()
        finally:
            self.session.close()


def main(argv: list[str] | None = None) -> int:
    prog = "ar-puppeteer study"
    with StopSignals() as signals:
        opts = cli(StudyOptions, argv, prog)
        try:
            opts.setup_logging()
            opts.check_robot()
            opts.check_ui()
            check_port("--follower-port", opts.follower_port)
            plan = StudyPlan.make(opts.participant, tuple(opts.tasks), opts.trials,
                                  opts.practice_s, tuple(opts.trial_time_s),
                                  start_within_s=opts.start_within_s or None)
            from ar_puppeteer.follower.mujoco.scene import load_scene

            for task in plan.tasks:
                if load_scene(task.scene).trial is None:
                    raise ConfigError(f"scene {task.scene} has no scored [trial]; a study task "
                                      "needs one (stack, stack10, rice)")
            if not opts.insecure:
                ensure_pki(opts.pki)
            port = opts.follower_port or free_port()
            follower_id = f"study-{secrets.token_hex(4)}"
            endpoint = f"{'tcp' if opts.insecure else 'tls'}/127.0.0.1:{port}"
            leader_opts = LeaderOptions(
                robot=opts.robot, connect=(endpoint,), prefix=opts.prefix, host=opts.host,
                port=opts.port, rate_hz=opts.rate_hz, xr_port=opts.xr_port, xr_host=opts.xr_host,
                insecure=opts.insecure, pki=opts.pki, expect_follower_id=follower_id,
                auto_realign_s=opts.auto_realign_s if opts.auto_realign_s else None,
                log_level=opts.log_level, palette=opts.palette)
            leader_opts.check()
        except ArPuppeteerError as exc:
            return fail(prog, exc)
        return run_study(opts, plan, leader_opts, port, follower_id, signals)


def run_study(opts: StudyOptions, plan: StudyPlan, leader_opts: LeaderOptions, port: int,
              follower_id: str, signals: StopSignals | None = None,
              on_ready=None) -> int:
    """The leader on a thread of its own, the protocol on this one; `on_ready(leader, ui, run)`
    (tests) is called once the leader is up, before the first task."""
    prog = "ar-puppeteer study"
    stop = threading.Event()
    ready = threading.Event()
    parts: dict = {}
    outcome: dict = {}

    def ready_cb(leader, ui):
        parts.update(leader=leader, ui=ui)
        ready.set()

    def leader_main():
        try:
            outcome["code"] = run_leader(leader_opts, stop=stop, on_ready=ready_cb)
        except ArPuppeteerError as exc:
            outcome["error"] = exc
            ready.set()

    thread = threading.Thread(target=leader_main, name="study-leader", daemon=True)
    thread.start()
    if signals is not None:
        signals.running(stop)
    try:
        ready.wait()
        if "error" in outcome:
            return fail(prog, outcome["error"])
        log_dir = Path(tempfile.mkdtemp(prefix="ar-puppeteer-study-"))
        run = StudyRun(opts, plan, parts["leader"], parts["ui"], port, follower_id, stop, log_dir)
        if on_ready is not None:
            on_ready(parts["leader"], parts["ui"], run)
        run.run()
        return 0
    except ArPuppeteerError as exc:
        return fail(prog, exc)
    finally:
        stop.set()
        thread.join(timeout=10.0)


if __name__ == "__main__":
    raise SystemExit(main())
