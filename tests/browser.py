"""The headless browser every browser test launches: Debian's Chromium driven by Playwright,
and Meta's IWER emulator (a Quest 3) injected by an init script, never shipped in the page.

Without the background-networking flags Chromium keeps opening connections this machine's
closed network refuses; the headset page is HTTPS with a self-signed certificate. The browser
benches (bench/glass.py, camera_view.py, xr.py) import these too: one set of flags.
"""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
XR_ARGS = [*ARGS, "--ignore-certificate-errors"]   # the headset page's self-signed certificate
IWER = ROOT / "web" / "node_modules" / "iwer" / "build" / "iwer.min.js"
DEVICE = """
window.__xrDevice = new IWER.XRDevice(IWER.metaQuest3);
window.__xrDevice.installRuntime({forceInstall: true});
"""
