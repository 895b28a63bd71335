"""The URDF's COLLADA visuals converted for MuJoCo: placed in the link frame, cached by inputs."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.follower.mujoco import meshes
from ar_puppeteer.render.assets import resolve

FINGER = "package://example-robot-data/robots/panda_description/meshes/visual/finger.dae"


def _robot(tmp_path: Path, origin: str = 'xyz="0.1 0 0" rpy="0 0 1.5707963267948966"',
           scale: str = "1 1 1"):
    urdf = tmp_path / "tiny.urdf"
    urdf.write_text(f"""<robot name="tiny">
  <link name="base"><visual><origin {origin}/><geometry>
    <mesh filename="{FINGER}" scale="{scale}"/></geometry></visual>
  <visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual></link>
</robot>""")
    return dataclasses.replace(load_robot("panda"), name="tiny", urdf_path=urdf)


def test_visuals_are_placed_in_the_link_frame_and_cached(tmp_path):
    robot = _robot(tmp_path)
    parts = meshes.visual_parts(robot, 400, tmp_path / "cache")
    assert parts and all(p.link == "base" and p.path.suffix == ".obj" for p in parts)
    assert all(len(p.rgba) == 4 and all(0 <= c <= 1 for c in p.rgba) for p in parts)
    source = trimesh.load(str(resolve(FINGER, robot)), force="scene").to_geometry()
    got = trimesh.util.concatenate([trimesh.load(str(p.path), force="mesh") for p in parts])
    # The origin (0.1 m along x, 90 deg about z) is applied: source x -> -y, y -> x, then +0.1 x.
    lo, hi = source.bounds
    want_lo = np.array([-hi[1] + 0.1, lo[0], lo[2]])
    want_hi = np.array([-lo[1] + 0.1, hi[0], hi[2]])
    assert np.allclose(got.bounds, [want_lo, want_hi], atol=2e-3)
    assert sum(len(trimesh.load(str(p.path), force="mesh").faces) for p in parts) <= 450

    again = meshes.visual_parts(robot, 400, tmp_path / "cache")   # from the cache: same files
    assert [p.path for p in again] == [p.path for p in parts]
    other = meshes.visual_parts(robot, 200, tmp_path / "cache")   # another setting: new key
    assert other[0].path.parent != parts[0].path.parent
    (tmp_path / "scaled").mkdir()
    scaled = meshes.visual_parts(_robot(tmp_path / "scaled", scale="2 2 2"), 400,
                                 tmp_path / "cache")              # a changed URDF: new key
    assert scaled[0].path.parent not in (parts[0].path.parent, other[0].path.parent)


def test_a_damaged_cache_entry_is_rebuilt(tmp_path):
    robot = _robot(tmp_path)
    parts = meshes.visual_parts(robot, 300, tmp_path / "cache")
    manifest = parts[0].path.parent / "parts.json"
    manifest.write_text("{not json")
    rebuilt = meshes.visual_parts(robot, 300, tmp_path / "cache")
    assert json.loads(manifest.read_text()) and [p.path for p in rebuilt] == [p.path for p in parts]
    parts[0].path.unlink()
    assert meshes.visual_parts(robot, 300, tmp_path / "cache")[0].path.is_file()


def test_a_missing_mesh_is_named(tmp_path):
    robot = _robot(tmp_path)
    robot.urdf_path.write_text(robot.urdf_path.read_text().replace("finger.dae", "nothing.dae"))
    with pytest.raises(meshes.MeshError, match="nothing.dae not found"):
        meshes.visual_parts(robot, 300, tmp_path / "cache")
