"""Collision meshes MuJoCo cannot read (COLLADA), as STL files it can, converted once and cached.

MuJoCo reads STL, OBJ and MSH meshes only. Some descriptions (the Kinova's) give COLLADA (.dae)
collision meshes: each is loaded with trimesh (its scene graph flattened into the mesh frame)
and written as its convex hull, which is what MuJoCo collides with anyway (it builds the hull
of every collision mesh). Files are named by a hash of their content under
`<cache>/mujoco/collision/`, so a changed description converts again and an unchanged one never.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.render.assets import cache_dir

READABLE = (".stl", ".obj", ".msh")
_FORMAT_VERSION = 1


def readable_collision_mesh(path: Path, directory: Path | None = None) -> Path:
    """`path` itself if MuJoCo reads it, else a cached STL of its convex hull."""
    if path.suffix.lower() in READABLE:
        return path
    import trimesh

    digest = hashlib.sha256(f"{_FORMAT_VERSION}|".encode() + path.read_bytes()).hexdigest()[:16]
    root = (cache_dir() if directory is None else Path(directory)) / "mujoco" / "collision"
    target = root / f"{path.stem}-{digest}.stl"
    if target.is_file():
        return target
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as exc:     # trimesh raises many types for unreadable files
        raise ConfigError(f"cannot read the collision mesh {path}: {exc}") from None
    if len(mesh.faces) == 0:
        raise ConfigError(f"the collision mesh {path} has no faces")
    root.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}-", suffix=".stl", dir=root)
    with os.fdopen(fd, "wb") as out:
        out.write(mesh.convex_hull.export(file_type="stl"))
    os.replace(tmp, target)     # atomic: a concurrent converter writes the same bytes
    return target
