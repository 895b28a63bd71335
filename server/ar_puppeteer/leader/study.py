"""The user study of "Puppeteer Your Robot" (KTH, 2024) as data: its plan, its questionnaire,
and what each trial is scored with. Pure (no zenoh, no viser): `apps/study.py` runs it against
a live leader and follower; `leader/study_results.py` writes the table and the plot.

The protocol: per task (the paper's ten-cube stacking, then rice scooping), a practice period in
the task's scene, then two scored trials, each on a fresh placement from a fixed seed so every
participant gets the same layouts (the seeds are part of the plan and land in the results).
After the trials, six 7-point Likert questions.

A scored trial's timer starts at the participant's first grasp (leader/trial.py), so a trial
nobody grasps would never end: `StartWatch` ends it as `not_started` (score 0) once its
placement has waited `start_within_s` (default: the trial's own time limit), and the study
moves on.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from ar_puppeteer.core.errors import ConfigError

# key, label, the statement the participant rates (1 = strongly disagree .. 7 = strongly agree;
# workload: 1 = very low .. 7 = very high)
QUESTIONS: tuple[tuple[str, str, str], ...] = (
    ("ease_of_use", "Ease of use", "The system was easy to use."),
    ("intention_to_use", "Intention to use", "I would use this system to control a robot again."),
    ("perceived_safety", "Perceived safety", "I felt safe while controlling the robot."),
    ("ease_of_learning", "Ease of learning", "Learning to use the system was easy."),
    ("workload", "Workload", "How much mental and physical effort did the tasks take? "
                             "(1 = very little, 7 = very much)"),
    ("likeability", "Likeability", "I liked using the system."),
)
LIKERT = tuple(range(1, 8))
# Practice seed, then one seed per scored trial: the same for every participant.
DEFAULT_SEEDS: dict[str, tuple[int, ...]] = {"stack10": (100, 101, 102), "rice": (200, 201, 202)}
_PARTICIPANT = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,31}$")
NOT_STARTED = "not_started"          # a scored trial nobody grasped in time (results.csv `state`)


@dataclass(frozen=True)
class TaskPlan:
    scene: str                       # urdf/scenes/<scene>.toml, a scene with a scored [trial]
    practice_seed: int
    trial_seeds: tuple[int, ...]     # one per scored trial
    time_limit_s: float | None = None   # None: the scene's own [trial] time_limit_s (120 s)


@dataclass(frozen=True)
class StudyPlan:
    participant: str
    tasks: tuple[TaskPlan, ...]
    practice_s: float = 300.0        # practice per task (the paper: a few minutes)
    start_within_s: float | None = None   # a scored trial not grasped this long after its
    # placement ends as not started (None: after the trial's own time limit)

    @classmethod
    def make(cls, participant: str, scenes: tuple[str, ...] = ("stack10", "rice"),
             trials: int = 2, practice_s: float = 300.0, time_limits_s: tuple[float, ...] = (),
             seeds: dict[str, tuple[int, ...]] | None = None,
             start_within_s: float | None = None) -> "StudyPlan":
        """`time_limits_s`: none (the scenes' own), one for every task, or one per task."""
        if not _PARTICIPANT.match(participant):
            raise ConfigError(f"participant id {participant!r}: 1-32 letters, digits, '-' or '_' "
                              "(it names files)")
        if trials < 1 or practice_s < 0 or not all(t > 0 for t in time_limits_s):
            raise ConfigError("a study needs >= 1 trial per task, practice_s >= 0 and time "
                              "limits > 0")
        if start_within_s is not None and not start_within_s > 0:
            raise ConfigError(f"start_within_s {start_within_s}: give a time > 0 s, or none "
                              "(the trial's own time limit)")
        if len(time_limits_s) not in (0, 1, len(scenes)):
            raise ConfigError(f"{len(time_limits_s)} time limits for {len(scenes)} tasks: give "
                              "none, one for all, or one per task")
        limits = (tuple(time_limits_s) * len(scenes))[:len(scenes)] if time_limits_s else \
            (None,) * len(scenes)
        seeds = DEFAULT_SEEDS if seeds is None else seeds
        tasks = []
        for scene in scenes:
            s = seeds.get(scene) or tuple(1000 * (len(tasks) + 1) + k for k in range(trials + 1))
            if len(s) < trials + 1:
                raise ConfigError(f"scene {scene}: {len(s)} seeds for a practice and {trials} trials")
            tasks.append(TaskPlan(scene, s[0], tuple(s[1:trials + 1]), limits[len(tasks)]))
        return cls(participant, tuple(tasks), practice_s, start_within_s)


@dataclass(frozen=True)
class StartWatch:
    """Ends a scored trial nobody starts: `placed_s` (time.monotonic()) is when its placement
    appeared, `limit_s` how long it may wait for the first grasp (None: the trial's own
    `time_limit_s`, so an untouched trial takes no longer than a used one)."""

    placed_s: float
    limit_s: float | None = None

    def left_s(self, trial: dict, now_s: float) -> float:
        """Seconds until an unstarted `trial` (the leader's trial status) ends unscored."""
        limit = self.limit_s if self.limit_s is not None else float(trial["time_limit_s"])
        return limit - (now_s - self.placed_s)

    def expired(self, trial: dict, now_s: float) -> bool:
        return not trial.get("started") and not trial.get("done") and self.left_s(trial, now_s) <= 0

    @staticmethod
    def ended(trial: dict) -> dict:
        """The trial status as the study records it: not started, nothing scored, no time."""
        return {**trial, "state": NOT_STARTED, "done": True, "success": False, "elapsed_s": 0.0,
                "score": None if trial.get("score") is None else 0.0,
                "detail": "nobody grasped the sphere: not started"}


@dataclass
class TrialMeter:
    """Counts what went wrong during one trial from the leader statuses it is fed: locks (the
    status's `lock_events` counter, so none is missed between samples) and faults (rising
    edges of an IK or velocity fault, sampled)."""

    locks: int = 0
    faults: int = 0
    _lock_base: int | None = None
    _fault: bool = False
    samples: int = field(default=0)

    def feed(self, status) -> None:
        self.samples += 1
        if self._lock_base is None:
            self._lock_base = status.lock_events
        self.locks = status.lock_events - self._lock_base
        fault = bool(status.ik_fault or status.velocity_fault)
        self.faults += fault and not self._fault
        self._fault = fault


@dataclass(frozen=True)
class TrialResult:
    participant: str
    task: str                       # the scene name
    trial: int                      # 1, 2 (per task)
    seed_planned: int
    seed: int | None                # the placement the follower used (a low gripper skips seeds)
    score: float
    max_score: float
    unit: str                       # "cubes" or "g"
    time_s: float                   # elapsed from the first grasp to the end
    state: str                      # success | timeout | not_started (NOT_STARTED: score 0)
    locks: int
    faults: int
    episode: int | None             # the LeRobot episode index of this trial

    COLUMNS = ("participant", "task", "trial", "seed_planned", "seed", "score", "max_score",
               "unit", "time_s", "state", "locks", "faults", "episode")

    def row(self) -> dict:
        return {c: getattr(self, c) for c in self.COLUMNS}


def result_of(participant: str, task: TaskPlan, number: int, trial: dict, meter: TrialMeter,
              episode: int | None) -> TrialResult:
    """One row from the leader's final `trial` status of a scored trial."""
    unit = trial.get("unit") or ("cubes" if trial.get("kind") == "stack_count" else "")
    score = trial.get("score")
    if score is None:                       # `stack`: success or not
        score, max_score = float(trial.get("success", False)), 1.0
    else:
        max_score = float(trial.get("max_score") or 0.0)
    return TrialResult(participant, task.scene, number, task.trial_seeds[number - 1],
                       trial.get("seed"), float(score), max_score, unit,
                       round(float(trial.get("elapsed_s", 0.0)), 3), str(trial.get("state")),
                       meter.locks, meter.faults, episode)


def check_answers(answers: dict) -> dict[str, int]:
    """The questionnaire's answers, every question rated 1..7 (ConfigError says which not)."""
    out = {}
    for key, label, _ in QUESTIONS:
        v = answers.get(key)
        if type(v) is not int or v not in LIKERT:
            raise ConfigError(f"{label}: answer {v!r} is not one of {list(LIKERT)}")
        out[key] = v
    return out
