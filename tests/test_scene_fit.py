"""Scenes sized for the arm (follower/mujoco/scene_fit.py): the stack scene, drawn for the
Panda, scaled to each robot's `[mujoco.workspace]`; the workspace keys checked."""

from __future__ import annotations

import tomllib

import pytest
from ar_puppeteer.core.config import available_robots, load_robot
from ar_puppeteer.follower.mujoco.scene import load_scene
from ar_puppeteer.follower.mujoco.scene_fit import fit_to_robot, load_workspace

MUJOCO_ARMS = [r for r in available_robots()
               if "mujoco" in tomllib.loads(load_robot(r).toml_path.read_text())]


def test_every_arm_has_a_mujoco_model_and_a_workspace():
    assert set(MUJOCO_ARMS) == set(available_robots())
    for name in MUJOCO_ARMS:
        assert load_workspace(load_robot(name)) is not None, name


def test_the_stack_scene_is_scaled_to_each_arm():
    base = load_scene("stack")
    assert fit_to_robot(base, load_robot("panda")) == base          # drawn for the Panda
    small = fit_to_robot(base, load_robot("so101"))
    ws = load_workspace(load_robot("so101"))
    k, o = ws.reach_m / 0.5, ws.object_m / 0.05
    table = {b.name: b for b in small.fixed}["table"]
    assert table.size_m == pytest.approx((0.6 * k, 0.8 * k, 0.04))
    assert table.position_m == pytest.approx((0.5 * k, 0.0, -0.02))
    assert small.spawn.x_m == pytest.approx((0.35 * k, 0.6 * k))
    assert all(obj.size_m == pytest.approx((0.05 * o,) * 3) for obj in small.objects)
    assert small.objects[0].mass_kg == pytest.approx(0.1 * o ** 3)
    assert small.trial.xy_tolerance_m == pytest.approx(0.02 * o)
    poses = small.sample_poses(3)                 # the cubes land in the arm's own area
    assert all(0.35 * k <= p[0] <= 0.6 * k and p[2] == pytest.approx(0.025 * o)
               for p, _ in poses.values())


def test_a_wrong_workspace_is_one_clear_error(tmp_path):
    from ar_puppeteer.core.errors import ConfigError

    text = load_robot("so101").toml_path.read_text()
    bad = tmp_path / "so101_bad.toml"
    bad.write_text(text.replace("closing_axis = [1.0, 0.0, 0.0]", "closing_axis = [0.0, 0.0, 1.0]")
                   .replace('urdf = "erd:', 'urdf = "erd:'))
    with pytest.raises(ConfigError, match=r"so101_bad.toml\[mujoco.workspace\]: closing_axis "
                                          r"must be orthogonal to approach_axis"):
        load_workspace(load_robot(bad))
