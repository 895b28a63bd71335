"""The interface between the follower's controller and an arm, plus the registry of backends.

A backend is either torque-driven (`mode = "torque"`: the controller sends PD torques, like a
torque-controlled Panda with its own gravity compensation) or position-driven (`mode =
"position"`: the controller sends the low-passed joint target and the arm's own servo tracks it).
The controller always passes both, so a backend simply uses the one its hardware takes.

A real arm can fail on its own (a reflex, a lost link): such a backend reports it in `fault`
(None while healthy). The node then refuses commands, reports `holding` with the reason on
`follower/status`, and `recover()` clears the fault when the arm allows it.

Registering: `register_backend(name, factory, options=OptionsDataclass)`. The options class is a
frozen dataclass whose fields (with docstrings) become that backend's own follower CLI options
(`ar-puppeteer follower --backend NAME --help`); `make_backend` passes an instance to the
factory as `options=`. A module that registers itself is listed in `_BUILTIN` and imported only
when the registry is first used, and it must not import hardware drivers at import time.
"""

from __future__ import annotations

import dataclasses
import importlib
from abc import ABC, abstractmethod
from typing import Any, Callable, ClassVar, NamedTuple, Sequence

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

    @property
    def fault(self) -> str | None:
        """Why the arm cannot follow right now (a reflex, a lost link), or None. While set, the
        node refuses commands and the arm holds (or is stopped by its own safety)."""
        return None

    @property
    def state_fresh(self) -> bool:
        """Whether `read_state()` is a current measurement. False (a lost link) stops the node
        publishing `state`, so consumers time out instead of trusting a frozen arm."""
        return True

    def recover(self) -> str:
        """Clear `fault` so the arm can follow again; returns what was done. Called by the node
        from its control thread while holding; raises ArPuppeteerError if the arm cannot
        recover. After it returns, `read_state()` must be the arm's actual position (the
        controller restarts from it, so nothing jumps)."""
        from ar_puppeteer.core.errors import ArPuppeteerError

        raise ArPuppeteerError(f"backend '{self.name}' has no fault to recover from")

    def status(self) -> dict[str, Any]:
        """Backend-specific fields for `follower/status` (JSON-serialisable)."""
        return {}

    def __enter__(self) -> "Backend":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()


BackendFactory = Callable[..., Backend]


@dataclasses.dataclass(frozen=True)
class BackendSpec:
    name: str
    factory: BackendFactory
    options: type | None = None   # frozen dataclass of this backend's CLI options, or None
    summary: str = ""


_REGISTRY: dict[str, BackendSpec] = {}
# modules (or packages) in ar_puppeteer.follower that register a backend
_BUILTIN = ("sim", "franky", "ros2", "mujoco")
_loaded = False


def register_backend(name: str, factory: BackendFactory, options: type | None = None,
                     summary: str = "") -> None:
    """Make `name` selectable with `ar-puppeteer follower --backend NAME`. `options`, if given,
    is a frozen dataclass with a default or a CLI value for every field."""
    if options is not None and not (dataclasses.is_dataclass(options)
                                    and options.__dataclass_params__.frozen):
        raise TypeError(f"backend '{name}': options must be a frozen dataclass, got {options!r}")
    _REGISTRY[name] = BackendSpec(name, factory, options, summary)


def backend_names() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def backend_spec(name: str) -> BackendSpec:
    _load_builtin()
    if name not in _REGISTRY:
        raise ConfigError(f"unknown follower backend '{name}'; valid: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]


def make_backend(name: str, robot: RobotModel, options: Any = None, **kwargs) -> Backend:
    """Build backend `name`; `options` is its options dataclass (its defaults if None and every
    field has one)."""
    spec = backend_spec(name)
    if spec.options is None:
        if options is not None:
            raise ConfigError(f"backend '{name}' takes no options, got {options!r}")
        return spec.factory(robot, **kwargs)
    if options is None:
        try:
            options = spec.options()
        except TypeError as exc:
            raise ConfigError(f"backend '{name}' needs options: {exc}") from None
    if not isinstance(options, spec.options):
        raise ConfigError(f"backend '{name}' takes {spec.options.__name__}, got {type(options).__name__}")
    return spec.factory(robot, options=options, **kwargs)


def _load_builtin() -> None:
    global _loaded
    if not _loaded:
        _loaded = True
        for module in _BUILTIN:
            importlib.import_module(f"ar_puppeteer.follower.{module}")
