"""The robot's visual meshes for both UIs: one URDF resolver, one decimator, one on-disk cache.

The Panda's COLLADA meshes (~135k faces) are far too heavy for a phone-class GPU and a Wi-Fi
link (link0 alone is 1.5 MB as GLB), and browsers cannot read COLLADA anyway. Each link's visuals
are flattened into its link frame, merged per colour, decimated to a face budget and written as
one GLB whose nodes are named `<link>__<i>`. The headset page loads that GLB and places each
link's group with the poses the XR server streams; the viser UI reads the same parts back
(`mesh_parts`) and draws one mesh per part under a scene frame per link, posed from
render/link_poses.py. Neither UI does kinematics of its own.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.core.errors import ArPuppeteerError

_FORMAT_VERSION = 4  # bump when the conversion changes, so old caches are not reused
# A mesh this many times over its face budget is first clustered (see _cluster) to about
# _CLUSTER_TO times the budget, then decimated by quadric error. The CAD exports of the SO-101
# (30-70k faces per link) took fast_simplification ~5 s per link here and still ended 5x over
# budget (a 2.8 MB GLB); clustered first they take ~0.4 s and meet it. The Panda's COLLADA
# meshes stay under 9x and are decimated as before.
_CLUSTER_ABOVE = 10.0
_CLUSTER_TO = 4.0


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


def resolve(filename: str, config: RobotConfig) -> Path:
    """A URDF mesh reference (`package://...`, `file://...`, relative or absolute) as a path:
    `package://` against the config's package roots, relative paths next to the URDF."""
    if filename.startswith("package://"):
        rel = filename[len("package://"):]
        for root in config.package_dirs:
            if (Path(root) / rel).is_file():
                return Path(root) / rel
        raise MeshError(f"mesh {filename} not found under {[str(p) for p in config.package_dirs]}")
    path = Path(filename.removeprefix("file://"))
    return path if path.is_absolute() else config.urdf_path.parent / path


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
            out.append((link.name, resolve(mesh.filename, config), origin, scale))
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


def _cluster(vertices: np.ndarray, faces: np.ndarray, target_faces: int):
    """Vertex clustering: snap vertices to a grid whose cell gives about `target_faces` faces
    over the mesh's area, average each cell, drop the faces that collapse."""
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())
    cell = math.sqrt(area / max(target_faces / 2.0, 1.0))
    if not cell > 0:
        return v, f
    key = np.floor((v - v.min(axis=0)) / cell).astype(np.int64)
    span = key.max(axis=0) + 1
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    _, inv = np.unique(flat, return_inverse=True)
    inv = inv.ravel()
    count = np.bincount(inv)
    nv = np.stack([np.bincount(inv, weights=v[:, k]) / count for k in range(3)], axis=1)
    nf = inv[f]
    nf = nf[(nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])]
    # A thin wall collapses onto itself: two faces on the same three cells, facing opposite
    # ways (their vertex normals would cancel). Keep one face per vertex set.
    _, first = np.unique(np.sort(nf, axis=1), axis=0, return_index=True)
    nf = nf[np.sort(first)]
    used, compact = np.unique(nf, return_inverse=True)   # drop the cells no face uses
    return nv[used], compact.reshape(nf.shape)


def merged_color_parts(placed, max_faces: int) -> list[tuple[object, tuple[int, ...]]]:
    """Load meshes (`placed`: (path, 4x4 placement) pairs), merge them per material colour and
    decimate the merged meshes to share `max_faces` in proportion to their size; returns
    (trimesh mesh, rgba 0..255) pairs. The headset GLB and the MuJoCo model both draw from this."""
    import fast_simplification
    import trimesh

    by_color: dict[tuple[int, ...], list] = {}
    for path, place in placed:
        try:
            scene = trimesh.load(str(path), force="scene")
        except Exception as exc:  # trimesh raises many types for a bad file
            raise MeshError(f"cannot load mesh {path}: {exc}") from None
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
            v, f = np.asarray(merged.vertices), np.asarray(merged.faces)
            if n > _CLUSTER_ABOVE * budget:
                v, f = _cluster(v, f, int(_CLUSTER_TO * budget))
            if len(f) > budget:
                v, f = fast_simplification.simplify(np.asarray(v, np.float32),
                                                    np.asarray(f, np.int64),
                                                    target_reduction=1.0 - budget / len(f))
            merged = trimesh.Trimesh(v, f, process=True)
            if n > _CLUSTER_ABOVE * budget:   # clustering can leave slivers of no area
                merged.update_faces(merged.nondegenerate_faces())
                merged.remove_unreferenced_vertices()
        if len(merged.faces) > 0:
            parts.append((merged, color))
    return parts


def _link_parts(paths_origins, max_faces: int):
    """One link's visuals, merged per colour and decimated, each with its PBR material."""
    import trimesh

    placed = [(path, origin @ np.diag([*scale, 1.0])) for path, origin, scale in paths_origins]
    parts = []
    for merged, color in merged_color_parts(placed, max_faces):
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


@dataclass(frozen=True)
class MeshPart:
    """One single-colour mesh of a link, in that link's frame (m)."""

    link: str
    vertices: np.ndarray           # (V, 3) float32
    faces: np.ndarray              # (F, 3) uint32
    normals: np.ndarray            # (V, 3) float32, unit vertex normals
    rgba: tuple[int, int, int, int]

    def inflated(self, offset_m: float) -> np.ndarray:
        """Vertices pushed out along their normals: a ghost drawn as a shell around the arm
        does not z-fight with it where the two coincide (the aligned case)."""
        return (self.vertices + offset_m * self.normals).astype(np.float32)


def mesh_parts(meshes: RobotMeshes) -> dict[str, list[MeshPart]]:
    """The GLB's parts grouped by link, in `meshes.links` order."""
    import trimesh

    scene = trimesh.load(io.BytesIO(meshes.glb), file_type="glb")
    out: dict[str, list[MeshPart]] = {link: [] for link in meshes.links}
    for node in sorted(scene.graph.nodes_geometry):
        transform, geom_name = scene.graph[node]
        link = node.split("__")[0]
        if link not in out:
            continue
        mesh = scene.geometry[geom_name].copy()
        mesh.apply_transform(transform)
        color = getattr(getattr(mesh.visual, "material", None), "baseColorFactor", None)
        rgba = (200, 200, 200, 255) if color is None else tuple(int(c) for c in color)
        out[link].append(MeshPart(link, np.asarray(mesh.vertices, np.float32),
                                  np.asarray(mesh.faces, np.uint32),
                                  np.asarray(mesh.vertex_normals, np.float32), rgba))
    return out
