"""Robot TOML loading: the shipped Panda values and every way a TOML can be wrong."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from ar_puppeteer.core.config import (
    available_robots,
    gain_set,
    load_robot,
    robots_dir,
    with_follower,
)
from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError

PANDA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))


@pytest.fixture()
def panda_text() -> str:
    return (robots_dir() / "panda.toml").read_text()


def write(tmp_path: Path, text: str, name: str = "robot.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def replace_line(text: str, key: str, new_line: str | None, section: str | None = None) -> str:
    """Replace (or drop, new_line=None) the first `key = ...` line, optionally in [section]."""
    lines = text.splitlines()
    current = None
    for i, line in enumerate(lines):
        header = re.match(r"\[([\w.]+)\]", line.strip())
        if header:
            current = header.group(1)
            continue
        if re.match(rf"{re.escape(key)}\s*=", line) and (section is None or current == section):
            j = i   # a list value may continue over several lines
            while "".join(lines[i:j + 1]).count("[") > "".join(lines[i:j + 1]).count("]"):
                j += 1
            del lines[i:j + 1]
            if new_line is not None:
                lines.insert(i, new_line)
            return "\n".join(lines) + "\n"
    raise AssertionError(f"{key} not found in section {section}")


def test_panda_values():
    cfg = load_robot("panda")
    assert cfg.name == "panda"
    assert cfg.n_joints == 7
    assert cfg.arm_joints == PANDA_JOINTS
    assert cfg.joint_names == (*PANDA_JOINTS, "panda_finger_joint1")
    assert cfg.ee_frame == "panda_hand_tcp"
    assert cfg.base_frame == "panda_link0"
    assert cfg.urdf_path.is_file() and cfg.urdf_path.name == "panda.urdf"
    assert cfg.gripper_open_m == 0.04 and cfg.gripper_closed_m == 0.0
    assert cfg.rest_q_rad == pytest.approx((0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398))
    # Follower: the paper's gains and low-pass stay selectable; the defaults are derived gains
    # and One Euro + ruckig.
    paper = gain_set(cfg.follower.gain_sets, "paper")
    assert paper.kp_nm_per_rad == (600.0, 600.0, 600.0, 250.0, 150.0, 50.0, 1.0)
    assert paper.kd_nms_per_rad == (50.0, 50.0, 20.0, 20.0, 20.0, 10.0, 1.0)
    assert cfg.follower.gain_set == "derived" and cfg.follower.smoothing == "oneeuro_ruckig"
    as_paper = with_follower(cfg, smoothing="lowpass", gain_set_name="paper").follower
    assert as_paper.gains.kp_nm_per_rad == paper.kp_nm_per_rad
    assert as_paper.gains.kd_nms_per_rad == paper.kd_nms_per_rad
    assert as_paper.smoothing == "lowpass" and as_paper.lowpass_alpha == 0.02
    lim = cfg.limits
    assert lim.velocity_max_rad_s == cfg.velocity_max_rad_s == (2.175,) * 4 + (2.61,) * 3
    assert lim.acceleration_max_rad_s2 == (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0)
    assert lim.jerk_max_rad_s3 == (7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0)
    assert lim.torque_max_nm == (87.0,) * 4 + (12.0,) * 3
    assert lim.torque_rate_max_nm_s == (1000.0,) * 7
    assert cfg.follower.control_rate_hz == 1000.0
    thr = cfg.thresholds
    assert thr.ee_speed_max_m_s == 2.0
    assert thr.joint_speed_max_rad_s == 1.0
    assert thr.divergence_rad == 0.2
    assert thr.virtual_joint_speed_max_rad_s == 1.0
    assert thr.follower_timeout_s == 0.25
    assert cfg.position_margin_rad == 0.01
    assert len(cfg.velocity_max_rad_s) == 7
    assert cfg.sphere_radius_m == 0.08


def test_load_by_path_equals_load_by_name(tmp_path, panda_text):
    by_path = load_robot(write(tmp_path, panda_text, "copy.toml"))
    by_name = load_robot("panda")
    assert by_path.arm_joints == by_name.arm_joints
    assert by_path.follower == by_name.follower
    assert by_path.thresholds == by_name.thresholds
    assert by_path.urdf_path == by_name.urdf_path


def test_config_is_frozen():
    cfg = load_robot("panda")
    with pytest.raises(AttributeError):
        cfg.ee_frame = "elsewhere"


def test_unknown_robot_lists_available():
    assert "panda" in available_robots()
    with pytest.raises(ConfigError) as exc:
        load_robot("ur5e_nonexistent")
    assert "ur5e_nonexistent" in str(exc.value)
    assert "panda" in str(exc.value)
    assert isinstance(exc.value, ArPuppeteerError)


def test_missing_toml_path(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_robot(tmp_path / "nope.toml")


def test_bad_toml(tmp_path, panda_text):
    path = write(tmp_path, panda_text.replace("[model]", "[model"))
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_robot(path)


@pytest.mark.parametrize("key, section", [
    ("ee_frame", "model"),
    ("arm_joints", "model"),
    ("rest_q_rad", "posture"),
    ("follower_timeout_s", "thresholds"),
    ("kd_nms_per_rad", "follower.gain_sets.paper"),
    ("lowpass_alpha", "follower"),
    ("jerk_max_rad_s3", "limits"),
    ("smoothing", "follower"),
    ("damping_ratio", "follower.gain_sets.derived"),
])
def test_missing_key_is_named(tmp_path, panda_text, key, section):
    path = write(tmp_path, replace_line(panda_text, key, None, section))
    with pytest.raises(ConfigError) as exc:
        load_robot(path)
    assert f"'{key}'" in str(exc.value)
    assert section in str(exc.value)


def test_missing_table_is_named(tmp_path, panda_text):
    text = panda_text.replace("[thresholds]", "[thresholds_renamed]")
    with pytest.raises(ConfigError, match="'thresholds'"):
        load_robot(write(tmp_path, text))


@pytest.mark.parametrize("key, section, line", [
    ("kp_nm_per_rad", "follower.gain_sets.paper",
     "kp_nm_per_rad = [600.0, 600.0, 600.0, 250.0, 150.0, 50.0]"),
    ("torque_max_nm", "limits", "torque_max_nm = [87.0, 87.0]"),
    ("rest_q_rad", "posture", "rest_q_rad = [0.0, 0.0]"),
    ("velocity_max_rad_s", "limits", "velocity_max_rad_s = [1, 2, 3, 4, 5, 6, 7, 8]"),
])
def test_wrong_list_length(tmp_path, panda_text, key, section, line):
    path = write(tmp_path, replace_line(panda_text, key, line, section))
    with pytest.raises(ConfigError) as exc:
        load_robot(path)
    assert key in str(exc.value) and "expected 7 values" in str(exc.value)


def test_non_numeric_list(tmp_path, panda_text):
    line = 'kd_nms_per_rad = [50.0, "fifty", 20.0, 20.0, 20.0, 10.0, 1.0]'
    path = write(tmp_path, replace_line(panda_text, "kd_nms_per_rad", line, "follower.gain_sets.paper"))
    with pytest.raises(ConfigError, match="kd_nms_per_rad: expected a list of numbers"):
        load_robot(path)


def test_non_numeric_scalar(tmp_path, panda_text):
    line = 'ee_speed_max_m_s = "fast"'
    path = write(tmp_path, replace_line(panda_text, "ee_speed_max_m_s", line, "thresholds"))
    with pytest.raises(ConfigError, match="ee_speed_max_m_s: expected a number"):
        load_robot(path)


def test_missing_urdf(tmp_path, panda_text):
    line = 'urdf = "does/not/exist.urdf"'
    path = write(tmp_path, replace_line(panda_text, "urdf", line, "model"))
    with pytest.raises(ConfigError, match="URDF not found"):
        load_robot(path)


@pytest.mark.parametrize("key, section, line, message", [
    ("smoothing", "follower", 'smoothing = "kalman"', "unknown smoother 'kalman'; valid: lowpass"),
    ("gain_set", "follower", 'gain_set = "mine"', "unknown gain set 'mine'; valid: paper, derived"),
    ("gain_set", "virtual_arm", 'gain_set = "x"', "unknown gain set 'x'; valid: derived, hand_tuned"),
    ("torque_rate_max_nm_s", "limits", "torque_rate_max_nm_s = [1000, 1000, 1000, 0, 1, 1, 1]",
     "every value must be finite and > 0"),
    ("bandwidth_rad_s", "follower.gain_sets.derived", "bandwidth_rad_s = -3.0", "must be > 0"),
])
def test_bad_follower_choice_names_the_field(tmp_path, panda_text, key, section, line, message):
    path = write(tmp_path, replace_line(panda_text, key, line, section))
    with pytest.raises(ConfigError) as exc:
        load_robot(path)
    assert message in str(exc.value) and key.split("_")[0] in str(exc.value)


def test_override_names_valid_choices():
    cfg = load_robot("panda")
    with pytest.raises(ConfigError, match="unknown smoothing 'fast'; valid: lowpass, oneeuro_ruckig"):
        with_follower(cfg, smoothing="fast")
    with pytest.raises(ConfigError, match="unknown gain set 'x'; valid: paper, derived"):
        with_follower(cfg, gain_set_name="x")


# --- every shipped robot: a wrong value is one ConfigError naming the file and the field -------

def _variant(tmp_path: Path, robot: str, edit) -> Path:
    return write(tmp_path, edit((robots_dir() / f"{robot}.toml").read_text()), f"{robot}_variant.toml")


@pytest.mark.parametrize("robot", available_robots())
@pytest.mark.parametrize("key, section, line, field", [
    ("ee_frame", "model", 'ee_frame = "nowhere"', "[model].ee_frame"),
    ("arm_joints", "model", None, "[model].arm_joints"),
    ("rest_q_rad", "posture", "rest_q_rad = [0.0]", "[posture].rest_q_rad"),
    ("velocity_max_rad_s", "limits", "velocity_max_rad_s = [1.0]", "[limits].velocity_max_rad_s"),
    ("torque_max_nm", "limits", "torque_max_nm = [1, 1, 1, 1, 1, 1, 1, 1, 1]",
     "[limits].torque_max_nm"),
    ("divergence_rad", "thresholds", 'divergence_rad = "a lot"', "[thresholds].divergence_rad"),
])
def test_every_robot_names_the_file_and_field(tmp_path, robot, key, section, line, field):
    if line is None:   # the right number of joints, one of them not in the URDF
        first = load_robot(robot).arm_joints[0]
        path = _variant(tmp_path, robot, lambda t: t.replace(f'"{first}"', '"not_a_joint"', 1))
    else:
        path = _variant(tmp_path, robot, lambda t: replace_line(t, key, line, section))
    with pytest.raises(ConfigError) as exc:
        load_robot(path)
    assert str(exc.value).startswith(f"{robot}_variant.toml"), exc.value
    assert field in str(exc.value), exc.value


def test_shipped_grippers():
    so101, z1, panda = load_robot("so101"), load_robot("z1"), load_robot("panda")
    assert so101.has_gripper and so101.gripper_unit == "rad" and so101.gripper_joint == "gripper"
    assert z1.has_gripper and z1.gripper_unit == "rad"
    assert panda.has_gripper and panda.gripper_unit == "m"
    for name in ("ur5", "kinova", "xarm7"):
        cfg = load_robot(name)
        assert not cfg.has_gripper and cfg.joint_names[-1] == "no_gripper"
        assert cfg.gripper_open_m == cfg.gripper_closed_m == cfg.rest_gripper_m == 0.0
    assert load_robot("so101").n_joints == 5 and load_robot("ur5").n_joints == 6
    assert load_robot("kinova").continuous_joint_limit_rad == pytest.approx(6.2832)


@pytest.mark.parametrize("robot, edit, message", [
    # a revolute jaw given in metres (and a prismatic finger in rad)
    ("so101", lambda t: t.replace("gripper_open_rad", "gripper_open_m")
                        .replace("gripper_closed_rad", "gripper_closed_m")
                        .replace("rest_gripper_rad", "rest_gripper_m"),
     "[model].gripper_joint 'gripper' is revolute in the URDF but its range is given in m"),
    ("panda", lambda t: t.replace("gripper_open_m", "gripper_open_rad")
                        .replace("gripper_closed_m", "gripper_closed_rad")
                        .replace("rest_gripper_m", "rest_gripper_rad"),
     "is prismatic in the URDF but its range is given in rad"),
    ("so101", lambda t: t.replace("gripper_open_rad = 1.2", "gripper_open_rad = 3.0"),
     "[model].gripper_open_rad: 3.0 is outside the URDF range"),
    ("so101", lambda t: t.replace("rest_gripper_rad = 0.3", "rest_gripper_rad = 1.5"),
     "[posture].rest_gripper_rad: 1.5 is outside the gripper range"),
    ("so101", lambda t: t.replace('gripper_joint = "gripper"', 'gripper_joint = "jaw"'),
     "[model].gripper_joint: unknown joints ['jaw']"),
    ("so101", lambda t: t.replace("gripper_open_rad = 1.2\n", "gripper_open_rad = 1.2\ngripper_open_m = 0.1\n"),
     "exactly one of them"),
    ("ur5", lambda t: t.replace('ee_frame = "tool0"', 'ee_frame = "tool0"\ngripper_open_m = 0.04'),
     "['gripper_open_m'] given but no [model].gripper_joint"),
    ("kinova", lambda t: replace_line(t, "continuous_joint_limit_rad", None, "limits"),
     "[limits].continuous_joint_limit_rad: joints ['j2s6s200_joint_1', 'j2s6s200_joint_4', "
     "'j2s6s200_joint_6'] are continuous"),
    ("kinova", lambda t: t.replace("continuous_joint_limit_rad = 6.2832", "continuous_joint_limit_rad = -1"),
     "[limits].continuous_joint_limit_rad: must be finite and > 0"),
])
def test_gripper_and_joint_type_errors_name_the_field(tmp_path, robot, edit, message):
    with pytest.raises(ConfigError) as exc:
        load_robot(_variant(tmp_path, robot, edit))
    assert str(exc.value).startswith(f"{robot}_variant.toml"), exc.value
    assert message in str(exc.value), exc.value
