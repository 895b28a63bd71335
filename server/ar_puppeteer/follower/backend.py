"""The interface between the follower's controller and an arm, plus the registry of backends.

A backend is either torque-driven (`mode = "torque"`: the controller sends PD torques, like a
torque-controlled Panda with its own gravity compensation) or position-driven (`mode =
"position"`: the controller sends the low-passed joint target and the arm's own servo tracks it).
The controller always passes both, so a backend simply uses the one its hardware takes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable, ClassVar, NamedTuple, Sequence

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.robot_model import RobotModel


class BackendState(NamedTuple):
    """Measured arm state. A NamedTuple, not a dataclass: one is built per 1 kHz tick.

    The vectors are float sequences (lists or arrays) that the backend never mutates once
    returned: the controller works on Python floats, which at 7 joints beat numpy calls.
    """

    q: Sequence[float]          # rad, arm joints
    qdot: Sequence[float]       # rad/s
    effort: Sequence[float]     # N m, torque last applied (measured on a real arm)
    gripper_m: float            # finger travel, m


class Backend(ABC):
    """An arm. Use as a context manager: `with make_backend("sim", robot) as arm: ...`."""

    name: ClassVar[str]
    mode: ClassVar[str]  # "torque" | "position"

    def __init__(self, robot: RobotModel):
        self.robot = robot
        self.config: RobotConfig = robot.config

    @abstractmethod
    def connect(self) -> BackendState:
        """Open the arm; returns its first measured state (the controller starts holding it)."""

    @abstractmethod
    def read_state(self) -> BackendState:
        """The newest measured state; cheap, called every control tick."""

    @abstractmethod
    def apply_command(self, tau_nm: Sequence[float], q_target_rad: Sequence[float],
                      gripper_target_m: float, dt_s: float) -> None:
        """Apply one control step. A simulation advances by `dt_s`; real hardware ignores it
        (its time passes by itself) and takes `tau_nm` or `q_target_rad` according to `mode`."""

    @abstractmethod
    def disconnect(self) -> None:
        """Release the arm (brakes / idle); safe to call twice."""

    def __enter__(self) -> "Backend":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()


BackendFactory = Callable[..., Backend]
_REGISTRY: dict[str, BackendFactory] = {}


def register_backend(name: str, factory: BackendFactory) -> None:
    """Make `name` selectable with `ar-puppeteer follower --backend NAME`."""
    _REGISTRY[name] = factory


def backend_names() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def make_backend(name: str, robot: RobotModel, **options) -> Backend:
    _load_builtin()
    if name not in _REGISTRY:
        raise ConfigError(f"unknown follower backend '{name}'; valid: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name](robot, **options)


def _load_builtin() -> None:
    if "sim" not in _REGISTRY:
        from ar_puppeteer.follower import sim  # noqa: F401  (registers itself)
