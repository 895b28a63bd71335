"""GLB conversion of the URDF visuals: every link present, decimated under budget, cached."""

from __future__ import annotations

import io

import numpy as np
import trimesh
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.render.assets import load_meshes


def test_glb_has_every_visual_link_decimated(tmp_path):
    robot = load_robot("panda")
    meshes = load_meshes(robot, tmp_path)
    assert meshes.path.parent == tmp_path / "meshes"
    assert meshes.links == ("panda_link0", "panda_link1", "panda_link2", "panda_link3",
                            "panda_link4", "panda_link5", "panda_link6", "panda_link7",
                            "panda_hand", "panda_leftfinger", "panda_rightfinger")
    assert 50_000 < len(meshes.glb) < 1_500_000          # link0 alone was 1.5 MB undecimated
    assert meshes.faces <= 2500 * len(meshes.links) * 1.1
    scene = trimesh.load(io.BytesIO(meshes.glb), file_type="glb")
    names = {n.split("__")[0] for n in scene.graph.nodes_geometry}
    assert names == set(meshes.links)
    # Geometry stays in its link frame: link0 (the base) sits on z = 0 and is ~0.14 m tall.
    link0 = [scene.geometry[n] for n in scene.graph.nodes_geometry if n.startswith("panda_link0__")]
    lo = np.min([g.bounds[0] for g in link0], axis=0)
    hi = np.max([g.bounds[1] for g in link0], axis=0)
    assert abs(lo[2]) < 0.01 and 0.1 < hi[2] < 0.2
    # Colours survive (the Panda is white with dark joints).
    colors = {tuple(g.visual.material.baseColorFactor[:3]) for g in scene.geometry.values()}
    assert len(colors) >= 2


def test_cache_reused_and_keyed_on_budget(tmp_path):
    robot = load_robot("panda")
    first = load_meshes(robot, tmp_path)
    mtime = first.path.stat().st_mtime_ns
    again = load_meshes(robot, tmp_path)
    assert again.path == first.path and again.path.stat().st_mtime_ns == mtime
    assert again.glb == first.glb
    smaller = load_meshes(robot, tmp_path, max_faces_per_link=500)
    assert smaller.path != first.path and len(smaller.glb) < len(first.glb)
    first.path.write_bytes(b"")  # a damaged cache entry is rebuilt, never served
    rebuilt = load_meshes(robot, tmp_path)
    assert rebuilt.glb[:4] == b"glTF" and len(rebuilt.glb) == len(first.glb)


def test_mesh_parts_are_the_glb_per_link_in_link_frames(tmp_path):
    """The viser UI's meshes are the headset's GLB read back: same links, faces and colours."""
    from ar_puppeteer.render.assets import mesh_parts

    meshes = load_meshes(load_robot("panda"), tmp_path, max_faces_per_link=500)
    parts = mesh_parts(meshes)
    assert tuple(parts) == meshes.links and all(parts[link] for link in meshes.links)
    assert sum(len(p.faces) for ps in parts.values() for p in ps) == meshes.faces
    base = np.concatenate([p.vertices for p in parts["panda_link0"]])
    assert abs(base[:, 2].min()) < 0.01 and 0.1 < base[:, 2].max() < 0.2   # link frame kept
    part = parts["panda_link1"][0]
    assert np.allclose(np.linalg.norm(part.normals, axis=1), 1.0, atol=1e-3)
    shell = part.inflated(0.004)
    assert np.allclose(np.linalg.norm(shell - part.vertices, axis=1), 0.004, atol=1e-5)
    assert len({p.rgba for ps in parts.values() for p in ps}) >= 2


def test_resolve_package_and_relative_paths():
    from ar_puppeteer.render.assets import MeshError, resolve

    robot = load_robot("panda")
    path = resolve("package://example-robot-data/robots/panda_description/meshes/visual/link0.dae",
                   robot)
    assert path.is_file() and path.name == "link0.dae"
    assert resolve("meshes/x.stl", robot) == robot.urdf_path.parent / "meshes/x.stl"
    import pytest

    with pytest.raises(MeshError, match="not found under"):
        resolve("package://nope/x.dae", robot)
