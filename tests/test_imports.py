"""The core and the leader's logic import no UI or network library (so they run and test alone).

Each check runs in a fresh interpreter: a clean `sys.modules`, nothing imported by other tests.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

FORBIDDEN = ("viser", "zenoh", "websockets")
CODE = """
import importlib, json, pkgutil, sys
import ar_puppeteer.{pkg} as pkg
names = [m.name for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + ".")]
for name in names:
    importlib.import_module(name)
print(json.dumps({{"modules": names,
                  "forbidden": sorted(m for m in sys.modules if m.split(".")[0] in {forbidden})}}))
"""


@pytest.mark.parametrize("pkg", ["core", "leader"])
def test_package_imports_no_ui_or_network_library(pkg):
    out = subprocess.run([sys.executable, "-c", CODE.format(pkg=pkg, forbidden=FORBIDDEN)],
                         capture_output=True, text=True, timeout=120, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(result["modules"]) >= 4, result      # the walk did find the package's modules
    assert result["forbidden"] == [], result
