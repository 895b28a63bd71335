"""Backends declare their own options (a frozen dataclass in the registry); the follower CLI
composes them; hardware drivers are never imported unless their backend connects."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass

import pytest
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower import backend as reg
from ar_puppeteer.apps.follower import parse_cli
from ar_puppeteer.follower.ros2 import Ros2Backend, Ros2Options


def test_builtin_backends_and_options():
    assert {"sim", "franky", "ros2"} <= set(reg.backend_names())
    assert reg.backend_spec("sim").options is None
    assert reg.backend_spec("ros2").options is Ros2Options
    with pytest.raises(ConfigError, match="unknown follower backend 'x'; valid: .*franky.*ros2.*sim"):
        reg.backend_spec("x")


def test_options_must_be_frozen_dataclasses_and_match_their_backend():
    @dataclass
    class Mutable:
        a: int = 1

    with pytest.raises(TypeError, match="frozen dataclass"):
        reg.register_backend("bad", Ros2Backend, Mutable)
    model = RobotModel(load_robot("panda"))
    with pytest.raises(ConfigError, match="takes no options"):
        reg.make_backend("sim", model, Ros2Options())
    with pytest.raises(ConfigError, match="takes Ros2Options"):
        reg.make_backend("ros2", model, object())
    with pytest.raises(ConfigError, match="needs options"):   # franky has a required --robot-ip
        reg.make_backend("franky", model)
    b = reg.make_backend("ros2", model)   # defaults; nothing connects before connect()
    assert b.command_key == "joint_trajectory_controller/joint_trajectory"
    with pytest.raises(ConfigError, match="gives 2 names, the robot has 7"):
        Ros2Backend(model, Ros2Options(ros2_joint_names=("a", "b")))


def test_cli_composes_the_chosen_backends_options(capsys):
    opts, extra = parse_cli(["--state-rate-hz", "50"])
    assert opts.backend == "sim" and opts.state_rate_hz == 50.0 and extra is None
    opts, extra = parse_cli(["--backend", "ros2", "--ros2-connect", "tcp/127.0.0.1:9", "tcp/127.0.0.1:8",
                             "--ros2-command", "forward", "--ros2-joint-names", *"abcdefg"])
    assert extra == Ros2Options(ros2_connect=("tcp/127.0.0.1:9", "tcp/127.0.0.1:8"),
                                ros2_command="forward", ros2_joint_names=tuple("abcdefg"))
    with pytest.raises(SystemExit):
        parse_cli(["--backend", "ros2", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for name in Ros2Options.__dataclass_fields__:
        assert f"--{name.replace('_', '-')}" in text
    assert "ros2 options" in text and "zenoh-bridge-ros2dds" in text
    with pytest.raises(SystemExit):   # sim has no such option
        parse_cli(["--ros2-connect", "tcp/127.0.0.1:9"])


def test_option_names_may_not_clash_with_the_followers(monkeypatch):
    @dataclass(frozen=True)
    class Clash:
        listen: str = "x"

    monkeypatch.setitem(reg._REGISTRY, "clash", reg.BackendSpec("clash", Ros2Backend, Clash))
    with pytest.raises(TypeError, match=r"clash with follower options: \['listen'\]"):
        parse_cli(["--backend", "clash"])


def test_listing_backends_imports_no_hardware_driver():
    code = ("import sys; from ar_puppeteer.apps.follower import parse_cli; "
            "from ar_puppeteer.follower.backend import backend_names; backend_names(); "
            "parse_cli(['--backend', 'franky', '--robot-ip', '1.2.3.4']); "
            "assert 'franky' not in sys.modules and 'franky_sim' not in sys.modules, 'franky imported'")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
