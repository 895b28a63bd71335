"""The URDF's visual meshes as OBJ files MuJoCo can read, converted once and cached on disk.

MuJoCo compiles URDF but reads only STL/OBJ/MSH meshes, and the Panda's visuals are COLLADA. Each
link's visuals are loaded with trimesh, placed in the link frame (visual origin and scale
applied), merged per colour, decimated to a face budget and written as one OBJ per colour. The
result lives in `$XDG_CACHE_HOME/ar-puppeteer/mujoco/<robot>-<key>/`, where the key hashes the
URDF, every mesh file it names and the conversion settings: a changed input is a new directory,
never a stale reuse. The collision geometry is the URDF's own (STL meshes and boxes), untouched.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.render.assets import MeshError, cache_dir, merged_color_parts, resolve

__all__ = ["MeshError", "VisualPart", "mesh_visuals", "visual_parts"]

_FORMAT_VERSION = 1   # bump when the conversion changes


@dataclass(frozen=True)
class VisualPart:
    """One colour of one link's visuals, already in the link frame."""

    link: str
    path: Path        # OBJ file
    rgba: tuple[float, float, float, float]


def _origin(elem: ET.Element | None) -> np.ndarray:
    """4x4 transform of a URDF <origin xyz rpy> (rpy = fixed-axis roll, pitch, yaw)."""
    t = np.eye(4)
    if elem is None:
        return t
    xyz = [float(v) for v in elem.get("xyz", "0 0 0").split()]
    r, p, y = (float(v) for v in elem.get("rpy", "0 0 0").split())
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    t[:3, :3] = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                 [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                 [-sp, cp * sr, cp * cr]]
    t[:3, 3] = xyz
    return t


def mesh_visuals(config: RobotConfig) -> list[tuple[str, Path, np.ndarray]]:
    """(link, mesh file, 4x4 origin with scale) of every <visual><mesh> in the URDF."""
    root = ET.fromstring(config.urdf_path.read_text())
    out = []
    for link in root.findall("link"):
        for visual in link.findall("visual"):
            mesh = visual.find("geometry/mesh")
            if mesh is None:
                continue
            place = _origin(visual.find("origin"))
            scale = [float(v) for v in mesh.get("scale", "1 1 1").split()]
            out.append((link.get("name"), resolve(mesh.get("filename"), config),
                        place @ np.diag([*scale, 1.0])))
    return out


def _key(config: RobotConfig, visuals, faces_per_link: int) -> str:
    h = hashlib.sha256(f"{_FORMAT_VERSION}|{faces_per_link}|".encode())
    h.update(config.urdf_path.read_bytes())
    for link, path, place in visuals:
        h.update(f"{link}|{path.name}|".encode() + hashlib.sha256(path.read_bytes()).digest())
        h.update(np.round(place, 9).tobytes())
    return h.hexdigest()[:16]


def _convert_link(items, faces_per_link: int) -> list[tuple[object, tuple[float, ...]]]:
    """(trimesh mesh, rgba 0..1) per colour for one link (`items`: (path, 4x4 placement))."""
    return [(mesh, tuple(round(c / 255.0, 4) for c in color))
            for mesh, color in merged_color_parts(items, faces_per_link) if len(mesh.faces) >= 4]


def _read_manifest(target: Path) -> list[VisualPart] | None:
    try:
        parts = [VisualPart(p["link"], target / p["file"], tuple(p["rgba"]))
                 for p in json.loads((target / "parts.json").read_text())]
    except (OSError, ValueError, KeyError, TypeError):
        return None   # missing or damaged: (re)built by the caller
    return parts if all(p.path.is_file() for p in parts) else None


def visual_parts(config: RobotConfig, faces_per_link: int, directory: Path | None = None
                 ) -> list[VisualPart]:
    """The converted visuals of `config`'s URDF, from the cache or converted now."""
    visuals = mesh_visuals(config)
    key = _key(config, visuals, faces_per_link)
    root = (cache_dir() if directory is None else Path(directory)) / "mujoco"
    target = root / f"{config.name}-{key}"
    cached = _read_manifest(target)
    if cached is not None:
        return cached
    per_link: dict[str, list] = {}
    for link, path, place in visuals:
        per_link.setdefault(link, []).append((path, place))
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{config.name}-", dir=root))
    try:
        entries = []
        for link, items in per_link.items():
            for i, (mesh, rgba) in enumerate(_convert_link(items, faces_per_link)):
                name = f"{link}__{i}.obj"
                (tmp / name).write_text(mesh.export(file_type="obj", include_normals=True,
                                                    include_texture=False))
                entries.append({"link": link, "file": name, "rgba": list(rgba)})
        (tmp / "parts.json").write_text(json.dumps(entries))
        for _attempt in range(2):
            try:
                os.replace(tmp, target)   # atomic; fails if target is a non-empty directory
                break
            except OSError:
                cached = _read_manifest(target)
                if cached is not None:    # another process finished first: use its copy
                    return cached
                shutil.rmtree(target, ignore_errors=True)   # a damaged entry: replace it
        else:
            raise MeshError(f"cannot write the converted meshes to {target}")
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return [VisualPart(e["link"], target / e["file"], tuple(e["rgba"])) for e in entries]
