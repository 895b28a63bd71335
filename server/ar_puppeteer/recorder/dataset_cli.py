"""`ar-puppeteer dataset check ROOT` / `ar-puppeteer dataset repair ROOT`.

`check` validates a dataset as the recorder does when it opens one (check.py) and lists every
problem, marking what `repair` can fix; it changes nothing and needs no lock, so it also works
on a dataset being recorded (it may then see an episode half-written: run it again). `repair`
takes the writer lock (refused while a recorder holds the root), fixes what a crashed writer
leaves (temp files, uncommitted frames, stale info/stats) and refuses, changing nothing, if
anything else is wrong; with `--drop-broken` it drops the committed episodes whose video is
missing or unreadable (saying which) when nothing else is corrupt (drop.py). Both list side files of episodes that have not reached the dataset yet.

Exit codes: 0 clean (after repair), 1 problems remain, 2 not a dataset / bad options / locked.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import tyro

from ar_puppeteer.recorder.check import corrupt_message, inspect_dataset, repair
from ar_puppeteer.recorder.drop import broken_episodes, drop_episodes
from ar_puppeteer.recorder.files import DatasetError, DatasetLock
from ar_puppeteer.recorder.layout import read_info
from ar_puppeteer.recorder.spill import SpillDir, default_spill_dir


@dataclass(frozen=True)
class Check:
    """validate a dataset and list its problems (changes nothing)"""

    root: tyro.conf.Positional[Path]
    quick: bool = False
    """skip recomputing every episode's stats from its frames"""
    spill_dir: Path | None = None
    """where the recorder keeps episodes it could not write (default $XDG_STATE_HOME/ar-puppeteer/pending)"""


@dataclass(frozen=True)
class Repair:
    """fix what a crashed writer left behind (refused while a recorder holds the dataset)"""

    root: tyro.conf.Positional[Path]
    spill_dir: Path | None = None
    """where the recorder keeps episodes it could not write (default $XDG_STATE_HOME/ar-puppeteer/pending)"""
    drop_broken: bool = False
    """drop the committed episodes whose video is missing or unreadable (each is listed) and
    renumber the rest, so the remaining dataset loads; nothing else that is corrupt is touched"""


def _summary(st) -> str:
    return f"{len(st.episodes)} episodes, {st.total_frames} frames, {len(st.tasks)} tasks"


def _pending(root: Path, spill_dir: Path | None, out) -> None:
    spill = SpillDir(spill_dir or default_spill_dir(), root)
    found = sorted(p for p in spill.path.glob("*.parquet") if not p.name.startswith("video-")) \
        if spill.path.is_dir() else []             # video-*: a side file's camera parts
    for path in found:
        out.write(f"  side file not yet in the dataset: {path}\n")
    if found:
        out.write(f"  ({len(found)} side file(s): the next `ar-puppeteer record --root {root}` writes them)\n")


def run(cmd: Check | Repair, out=None) -> int:
    out = out or sys.stdout          # read at call time (a test may have replaced it)
    root = cmd.root
    if isinstance(cmd, Check):
        st = inspect_dataset(root, deep=not cmd.quick)
        if not st.problems:
            out.write(f"{root}: OK ({_summary(st)})\n")
            _pending(root, cmd.spill_dir, out)
            return 0
        out.write(f"{root}: {len(st.problems)} problem(s) ({_summary(st)} committed)\n")
        for p in st.problems:
            out.write(f"  {p}\n")
        if st.corrupt:
            out.write(f"  {len(st.corrupt)} corrupt: `dataset repair` will not touch this dataset\n")
            if broken_episodes(st) and all(p.kind == "video" for p in st.corrupt):
                out.write(f"  only videos are broken: ar-puppeteer dataset repair {root} --drop-broken "
                          f"drops episodes {sorted(broken_episodes(st))}\n")
        else:
            out.write(f"  all repairable: ar-puppeteer dataset repair {root}\n")
        _pending(root, cmd.spill_dir, out)
        return 1
    read_info(root)                    # not a dataset: say so before creating the lock file
    with DatasetLock(root):
        st = inspect_dataset(root, deep=True)
        broken = broken_episodes(st)
        if cmd.drop_broken and broken and all(p.kind == "video" for p in st.corrupt):
            for line in drop_episodes(st, set(broken)):
                out.write(f"repaired: {line}\n")
            st = inspect_dataset(root, deep=True)
        if st.corrupt:
            out.write(corrupt_message(st).replace("refusing to append", "nothing was changed") + "\n")
            if broken and not cmd.drop_broken and all(p.kind == "video" for p in st.corrupt):
                out.write(f"only videos are broken: --drop-broken drops episodes {sorted(broken)}\n")
            return 1
        for line in repair(st):
            out.write(f"repaired: {line}\n")
        st = inspect_dataset(root, deep=False)
    if st.problems:
        for p in st.problems:
            out.write(f"  still: {p}\n")
        return 1
    out.write(f"{root}: OK ({_summary(st)})\n")
    _pending(root, cmd.spill_dir, out)
    return 0


def main(argv: list[str] | None = None) -> int:
    from ar_puppeteer.apps.options import subcommand_cli

    cmd = subcommand_cli({"check": Check, "repair": Repair}, argv, "ar-puppeteer dataset",
                         "check or repair a recorded dataset")
    try:
        return run(cmd)
    except DatasetError as exc:
        sys.stderr.write(f"dataset: {exc}\n")
        return 2
    except OSError as exc:
        sys.stderr.write(f"dataset: {cmd.root}: {exc.strerror or exc}\n")
        return 2
