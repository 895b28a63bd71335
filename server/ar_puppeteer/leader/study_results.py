"""A study's results on disk: one table per study (CSV, and Parquet), the questionnaire's
answers, and the per-trial plot as a PNG a user can open.

Layout under the study directory:
    results.csv, results.parquet   one row per scored trial (leader/study.py TrialResult.COLUMNS)
    answers.json                   the participant, the six Likert answers, when
    trials.png                     per task, each trial's score (bars), locks and faults
The plot is drawn with Pillow (no plotting library needed).
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from ar_puppeteer.leader.study import QUESTIONS, TrialResult

W_PANEL, H_PLOT, MARGIN = 360, 260, 48
BAR_RGB = [(66, 120, 200), (230, 140, 40), (80, 170, 90), (170, 80, 170)]


def write_table(directory: Path, results: list[TrialResult]) -> tuple[Path, Path]:
    directory.mkdir(parents=True, exist_ok=True)
    rows = [r.row() for r in results]
    csv_path = directory / "results.csv"
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=TrialResult.COLUMNS)
        w.writeheader()
        w.writerows(rows)
    pq_path = directory / "results.parquet"
    pq.write_table(pa.Table.from_pylist(rows, schema=_schema()), pq_path)
    return csv_path, pq_path


def _schema() -> pa.Schema:
    types = {"participant": pa.string(), "task": pa.string(), "trial": pa.int32(),
             "seed_planned": pa.int64(), "seed": pa.int64(), "score": pa.float64(),
             "max_score": pa.float64(), "unit": pa.string(), "time_s": pa.float64(),
             "state": pa.string(), "locks": pa.int32(), "faults": pa.int32(),
             "episode": pa.int64()}
    return pa.schema([(c, types[c]) for c in TrialResult.COLUMNS])


def write_answers(directory: Path, participant: str, answers: dict[str, int]) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "answers.json"
    path.write_text(json.dumps({
        "participant": participant, "t_ns": time.time_ns(), "scale": "1..7",
        "answers": answers,
        "questions": {k: {"label": label, "statement": text} for k, label, text in QUESTIONS}},
        indent=2))
    return path


def read_table(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def plot_trials(path: Path, results: list[TrialResult], title: str = "") -> Path:
    """One panel per task: a bar per trial (its score against the task's maximum), the score
    above it, locks and faults below it."""
    from PIL import Image, ImageDraw, ImageFont

    tasks = list(dict.fromkeys(r.task for r in results)) or ["(no trials)"]
    width = MARGIN + W_PANEL * len(tasks)
    height = H_PLOT + 3 * MARGIN
    img = Image.new("RGB", (width, height), "white")
    d = ImageDraw.Draw(img)
    font = ImageFont.load_default(size=14)
    small = ImageFont.load_default(size=12)
    d.text((MARGIN, 8), title or "Score per trial", fill="black", font=font)
    for i, task in enumerate(tasks):
        rows = [r for r in results if r.task == task]
        x0, y0 = MARGIN + i * W_PANEL, 2 * MARGIN // 1 - 12
        y1 = y0 + H_PLOT - MARGIN
        top = max([r.max_score for r in rows] + [r.score for r in rows] + [1.0])
        unit = rows[0].unit if rows else ""
        d.text((x0, y0 - 20), f"{task} (max {top:g} {unit})", fill="black", font=font)
        d.line([(x0, y0), (x0, y1), (x0 + W_PANEL - MARGIN, y1)], fill="black", width=1)
        for frac in (0.5, 1.0):
            y = y1 - frac * (y1 - y0)
            d.line([(x0 - 4, y), (x0, y)], fill="black")
            d.text((x0 - 40, y - 7), f"{frac * top:g}", fill="black", font=small)
        slot = (W_PANEL - MARGIN) / max(1, len(rows))
        for k, r in enumerate(rows):
            bx = x0 + k * slot + slot * 0.2
            by = y1 - (r.score / top) * (y1 - y0)
            d.rectangle([bx, by, bx + slot * 0.6, y1], fill=BAR_RGB[i % len(BAR_RGB)])
            d.text((bx, by - 16), f"{r.score:g}", fill="black", font=small)
            d.text((bx, y1 + 4), f"trial {r.trial}", fill="black", font=small)
            d.text((bx, y1 + 20), f"{r.time_s:.0f} s, {r.locks} lock, {r.faults} fault",
                   fill=(90, 90, 90), font=small)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path, format="PNG")
    return path
