"""Shared by the MuJoCo tests: one converted-mesh cache per test session (the conversion of the
Panda's COLLADA visuals takes seconds; every MuJoCo model and follower process of the session
reuses it), removed when the session ends."""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

_CACHE = Path(tempfile.mkdtemp(prefix="ar-puppeteer-mujoco-cache-"))
atexit.register(shutil.rmtree, _CACHE, True)


def cache_home() -> Path:
    """A private XDG_CACHE_HOME for this session (meshes land in <it>/ar-puppeteer/mujoco)."""
    return _CACHE


def mesh_cache_dir() -> Path:
    """The `cache_dir` argument that matches `cache_home()` for in-process backends."""
    return _CACHE / "ar-puppeteer"
