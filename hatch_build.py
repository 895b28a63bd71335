"""Hatch build hook: bundle the WebXR page (web/) into server/ar_puppeteer/web_dist/.

Runs for wheel and editable builds, so `pip install .` and `pip install -e .` both leave a
working page with no manual npm step. The build is skipped when web_dist already holds a build
of the same inputs (a SHA-256 of web/'s sources and lock file, stored in web_dist/.inputs); npm
is needed only when they changed. AR_PUPPETEER_SKIP_WEB=1 skips the page (server-only installs).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
from pathlib import Path

try:
    from hatchling.builders.hooks.plugin.interface import BuildHookInterface
except ImportError:  # tests import build_web() without hatchling; hatch always has it
    BuildHookInterface = object

INPUTS = ("index.html", "build.mjs", "package.json", "package-lock.json")
STAMP = ".inputs"


def inputs_digest(web: Path) -> str:
    h = hashlib.sha256()
    files = [web / name for name in INPUTS] + sorted((web / "src").rglob("*.js"))
    for path in files:
        h.update(path.relative_to(web).as_posix().encode() + b"\0")
        h.update(path.read_bytes() + b"\0")
    return h.hexdigest()


def _run(cmd: list[str], cwd: Path) -> None:
    exe = shutil.which(cmd[0])
    if exe is None:
        raise RuntimeError(f"building the WebXR page needs `{cmd[0]}` (Node.js >= 18) on PATH; "
                           "install Node.js, or set AR_PUPPETEER_SKIP_WEB=1 to skip the page")
    result = subprocess.run([exe, *cmd[1:]], cwd=cwd, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"`{' '.join(cmd)}` in {cwd} failed ({result.returncode}):\n"
                           f"{result.stdout[-2000:]}\n{result.stderr[-4000:]}")


def build_web(root: Path) -> bool:
    """Build web_dist if missing or stale; returns True when it built."""
    web = root / "web"
    dist = root / "server" / "ar_puppeteer" / "web_dist"
    if not (web / "package.json").is_file():
        return False  # an sdist or tree without the page sources: keep what is there
    digest = inputs_digest(web)
    stamp = dist / STAMP
    if (dist / "index.html").is_file() and (dist / "app.js").is_file() and \
            stamp.is_file() and stamp.read_text().strip() == digest:
        return False
    lock = web / "package-lock.json"
    installed = web / "node_modules" / ".package-lock.json"
    if not installed.is_file() or installed.stat().st_mtime < lock.stat().st_mtime:
        _run(["npm", "ci", "--no-audit", "--no-fund"], web)
    _run(["npm", "run", "build"], web)
    (dist / STAMP).write_text(digest + "\n")
    return True


class WebBuildHook(BuildHookInterface):
    PLUGIN_NAME = "custom"

    def initialize(self, version: str, build_data: dict) -> None:
        if os.environ.get("AR_PUPPETEER_SKIP_WEB") == "1":
            return
        if build_web(Path(self.root)):
            self.app.display_info("ar-puppeteer: built the WebXR page into server/ar_puppeteer/web_dist")
