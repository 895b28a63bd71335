"""Support for the tests and benches that read datasets with LeRobot's own reader (no tests here).

Two ways to run the reader, in a subprocess:

- default, the suite's venv (`pip install -e '.[test]'`): lerobot-dataset 0.4.4 beside the CPU
  torch 2.13.0 wheel. lerobot-dataset imports torchvision at module level without declaring it,
  and PyPI's torchvision does not load beside that CPU wheel, so an empty stand-in module is put
  in its place; the reader's video decoder here is torchcodec, which does not need torchvision.
  This keeps CI's install small (the torchvision that loads is a 5.5 GB CUDA build of torch).
- the reader as a user installs it, with its real dependencies and no stand-in: the venv at
  `.venv-lerobot/` in the repository when it exists (`.ci/run` makes it; docs/recording.md,
  "Reading a dataset", gives the command), or any interpreter named by
  `AR_PUPPETEER_LEROBOT_PYTHON=/path/to/venv/bin/python`. Checked with lerobot-dataset 0.4.4,
  torch 2.14.1, torchvision 0.29.1 and torchcodec 0.14.0.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

READER_ENV = "AR_PUPPETEER_LEROBOT_PYTHON"
READER_VENV = Path(__file__).resolve().parent.parent / ".venv-lerobot"
STANDIN_MARK = "#STANDIN"

_STANDIN = (
    "import sys, types\n"
    "import datasets  # before the stand-in: datasets probes for torchvision at import\n"
    "tv = types.ModuleType('torchvision'); tv.transforms = types.ModuleType('torchvision.transforms')\n"
    "sys.modules.setdefault('torchvision', tv); sys.modules.setdefault('torchvision.transforms', tv.transforms)\n"
)


def reader_command(script: str, *args: str) -> list[str]:
    """`[python, "-c", script, *args]` for a reader script that holds a line `#STANDIN` where the
    torchvision stand-in goes when (and only when) the suite's own venv runs it."""
    python = user_python()
    body = script.replace(STANDIN_MARK, "" if python else _STANDIN)
    return [python or sys.executable, "-c", body, *args]


def user_python() -> str | None:
    """The interpreter of the reader as a user installs it, or None (the suite's venv + stand-in)."""
    if os.environ.get(READER_ENV):
        return os.environ[READER_ENV]
    python = READER_VENV / "bin" / "python"
    return str(python) if python.exists() else None


def user_reader() -> bool:
    """Whether the reader runs as a user installs it (real torchvision, no stand-in)."""
    return user_python() is not None
