"""URDF visual meshes as one small GLB for the headset page, built once and cached on disk.

The Panda's COLLADA meshes are far too heavy for a phone-class GPU and a Wi-Fi link (link0 alone
is 1.5 MB as GLB), and browsers cannot read COLLADA anyway. Each link's visuals are flattened
into its link frame, merged per colour, decimated to a face budget and written as GLB nodes named
`<link>__<i>`, so the page can group them by link and place each group with the link poses the
XR server streams (the page does no kinematics).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.core.errors import ArPuppeteerError

_FORMAT_VERSION = 3  # bump when the conversion changes, so old caches are not reused


class MeshError(ArPuppeteerError):
    """A URDF visual could not be loaded or converted."""


@dataclass(frozen=True)
class RobotMeshes:
    """The converted asset: GLB bytes, the links it holds (in URDF order) and where it is cached."""

    glb: bytes
    links: tuple[str, ...]
    path: Path
    faces: int


def cache_dir() -> Path:
    """`$XDG_CACHE_HOME/ar-puppeteer` (default `~/.cache/ar-puppeteer`)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "ar-puppeteer"


def _resolve(filename: str, package_dirs: tuple[Path, ...], urdf_dir: Path) -> Path:
    if filename.startswith("package://"):
        rel = filename[len("package://"):]
        for root in package_dirs:
            if (root / rel).is_file():
                return root / rel
        raise MeshError(f"mesh {filename} not found under {[str(p) for p in package_dirs]}")
    path = Path(filename.removeprefix("file://"))
    return path if path.is_absolute() else urdf_dir / path


def _visuals(config: RobotConfig):
    """(link name, mesh path, 4x4 visual origin, scale) for every mesh visual of the URDF."""
    import yourdfpy

    urdf = yourdfpy.URDF.load(str(config.urdf_path), build_scene_graph=False, load_meshes=False,
                              filename_handler=lambda f: f)
    out = []
    for link in urdf.robot.links:
        for visual in link.visuals:
            mesh = visual.geometry.mesh if visual.geometry is not None else None
            if mesh is None:
                continue
            origin = np.eye(4) if visual.origin is None else np.asarray(visual.origin, dtype=float)
            scale = np.ones(3) if mesh.scale is None else np.broadcast_to(
                np.asarray(mesh.scale, dtype=float), (3,))
            out.append((link.name, _resolve(mesh.filename, config.package_dirs,
                                            config.urdf_path.parent), origin, scale))
    return out


def _cache_key(config: RobotConfig, visuals, max_faces_per_link: int) -> str:
    h = hashlib.sha256()
    h.update(f"{_FORMAT_VERSION}|{max_faces_per_link}|".encode())
    h.update(config.urdf_path.read_bytes())
    for link, path, origin, scale in visuals:
        st = path.stat()
        h.update(f"{link}|{path}|{st.st_size}|{st.st_mtime_ns}|".encode())
        h.update(np.round(origin, 9).tobytes() + np.round(scale, 9).tobytes())
    return h.hexdigest()[:16]


def _link_parts(paths_origins, max_faces: int):
    """Merge one link's visuals per colour and decimate them to share `max_faces`."""
    import fast_simplification
    import trimesh

    by_color: dict[tuple[int, ...], list] = {}
    for path, origin, scale in paths_origins:
        try:
            scene = trimesh.load(str(path), force="scene")
        except Exception as exc:  # trimesh raises many types for a bad file
            raise MeshError(f"cannot load mesh {path}: {exc}") from None
        place = origin @ np.diag([*scale, 1.0])
        for mesh in scene.dump():
            if len(mesh.faces) == 0:
                continue
            color = (200, 200, 200, 255)
            material = getattr(mesh.visual, "material", None)
            if material is not None and getattr(material, "main_color", None) is not None:
                color = tuple(int(c) for c in material.main_color)
            elif hasattr(mesh.visual, "face_colors"):
                color = tuple(int(c) for c in mesh.visual.face_colors[0])
            mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
            mesh.apply_transform(place)
            by_color.setdefault(color, []).append(mesh)
    total = sum(len(m.faces) for ms in by_color.values() for m in ms)
    parts = []
    for color, meshes in by_color.items():
        merged = trimesh.util.concatenate(meshes)
        merged.merge_vertices()
        n = len(merged.faces)
        budget = max(12, int(max_faces * n / max(total, 1)))
        if n > budget:
            v, f = fast_simplification.simplify(np.asarray(merged.vertices, np.float32),
                                                np.asarray(merged.faces, np.int64),
                                                target_reduction=1.0 - budget / n)
            merged = trimesh.Trimesh(v, f, process=True)
        if len(merged.faces) == 0:
            continue
        merged.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(
            baseColorFactor=list(color), metallicFactor=0.1, roughnessFactor=0.6,
            doubleSided=True))
        parts.append(merged)
    return parts


def build_glb(config: RobotConfig, max_faces_per_link: int = 2500) -> tuple[bytes, tuple[str, ...], int]:
    """Convert the URDF's visual meshes; returns (GLB bytes, links, total faces)."""
    import trimesh

    visuals = _visuals(config)
    if not visuals:
        raise MeshError(f"{config.urdf_path.name} has no mesh visuals")
    per_link: dict[str, list] = {}
    for link, path, origin, scale in visuals:
        per_link.setdefault(link, []).append((path, origin, scale))
    scene = trimesh.Scene()
    faces = 0
    for link, items in per_link.items():
        for i, part in enumerate(_link_parts(items, max_faces_per_link)):
            scene.add_geometry(part, node_name=f"{link}__{i}", geom_name=f"{link}__{i}")
            faces += len(part.faces)
    glb = scene.export(file_type="glb", include_normals=True)
    return glb, tuple(per_link), faces


def load_meshes(config: RobotConfig, directory: Path | None = None,
                max_faces_per_link: int = 2500) -> RobotMeshes:
    """The cached GLB for `config`, converting it first when the cache has none for these inputs."""
    visuals = _visuals(config)
    key = _cache_key(config, visuals, max_faces_per_link)
    root = (cache_dir() if directory is None else Path(directory)) / "meshes"
    glb_path = root / f"{config.name}-{key}.glb"
    meta_path = glb_path.with_suffix(".json")
    if glb_path.is_file() and meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text())
            glb = glb_path.read_bytes()
            if glb[:4] == b"glTF" and len(glb) == int(meta["bytes"]):
                return RobotMeshes(glb, tuple(meta["links"]), glb_path, int(meta["faces"]))
        except (OSError, ValueError, KeyError, TypeError):
            pass  # a damaged cache entry is rebuilt below
    glb, links, faces = build_glb(config, max_faces_per_link)
    root.mkdir(parents=True, exist_ok=True)
    tmp = glb_path.with_suffix(".tmp")
    tmp.write_bytes(glb)
    os.replace(tmp, glb_path)
    meta_path.write_text(json.dumps({"links": list(links), "faces": faces, "bytes": len(glb)}))
    return RobotMeshes(glb, links, glb_path, faces)
