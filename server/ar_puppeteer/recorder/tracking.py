"""How closely a replay reproduced a recording, after aligning the two in time.

A replayed arm follows its commands with the same lag as the recorded one did, but the two
timelines are measured by different processes (the recorder samples at its own ticks, the replay
reads states as they arrive), so comparing frame k with frame k mixes in a constant offset of a
few tens of ms, which on a fast motion looks like a large error. `align` finds the time shift
that minimises the worst joint error (within `max_shift_s`), interpolating the replayed states at
the recorded states' times, and reports the errors at that shift next to the unshifted ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Alignment:
    shift_s: float                 # replay time = recorded time + shift (positive: replay lags)
    max_error: np.ndarray          # per joint, at that shift
    mean_error: np.ndarray
    frames: int                    # recorded frames compared at that shift


def _interp(t_query: np.ndarray, t: np.ndarray, q: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t_query, t, q[:, j]) for j in range(q.shape[1])], axis=1)


def align(t_rec: np.ndarray, q_rec: np.ndarray, t_rep: np.ndarray, q_rep: np.ndarray,
          max_shift_s: float = 0.5, step_s: float = 0.005, min_overlap: float = 0.8) -> Alignment:
    """`t_rec` (s from the recording's start) and `q_rec` (frames x joints) against the replay's
    `t_rep` (s from its start, increasing) and `q_rep`. Only shifts at which at least
    `min_overlap` of the recorded frames fall inside the replayed time span are considered."""
    t_rec, q_rec = np.asarray(t_rec, float), np.asarray(q_rec, float)
    if len(t_rep) < 2 or len(t_rec) < 2:
        raise ValueError("need at least two samples on each side to align")
    order = np.argsort(t_rep, kind="stable")
    t_rep, q_rep = np.asarray(t_rep, float)[order], np.asarray(q_rep, float)[order]
    keep = np.concatenate([[True], np.diff(t_rep) > 0])
    t_rep, q_rep = t_rep[keep], q_rep[keep]
    best: Alignment | None = None
    for shift in np.arange(-max_shift_s, max_shift_s + step_s / 2, step_s):
        tq = t_rec + shift
        inside = (tq >= t_rep[0]) & (tq <= t_rep[-1])
        if inside.sum() < max(2, min_overlap * len(t_rec)):
            continue
        err = np.abs(_interp(tq[inside], t_rep, q_rep) - q_rec[inside])
        worst = err.max()
        if best is None or worst < best.max_error.max() - 1e-12:
            best = Alignment(float(shift), err.max(axis=0), err.mean(axis=0), int(inside.sum()))
    if best is None:
        raise ValueError("replayed and recorded timelines do not overlap enough to compare")
    return best
