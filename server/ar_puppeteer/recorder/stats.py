"""Feature statistics as LeRobot stores them: per episode (meta/episodes) and for the whole
dataset (meta/stats.json): min, max, mean, std, count and the quantiles q01, q10, q50, q90, q99.

The dataset totals are kept as a running aggregate (`RunningStats`), so adding an episode costs
the same at episode 10 and at episode 10 000. Mean and std are pooled exactly with Chan et al.'s
parallel update (numerically stable, unlike sum / sum-of-squares); min and max are exact;
quantiles are the count-weighted mean of the episodes' quantiles, an approximation, as LeRobot's
own aggregation does.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(round(q * 100)):02d}" for q in QUANTILES)
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)


def episode_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Stats over frames (axis 0), each as wide as the feature."""
    x = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    out = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0),
           "std": x.std(axis=0), "count": np.array([len(x)], dtype=np.float64)}
    for key, q in zip(QUANTILE_KEYS, np.quantile(x, QUANTILES, axis=0)):
        out[key] = q
    return out


def columns_stats(columns: Mapping[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """`episode_stats` of several columns of one episode in one pass (one quantile call over all
    of them side by side: ~30x cheaper than one call per feature)."""
    names, bounds, mats = [], [0], []
    for name, values in columns.items():
        x = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
        names.append(name)
        mats.append(x)
        bounds.append(bounds[-1] + x.shape[1])
    if not mats:
        return {}
    x = np.concatenate(mats, axis=1)
    whole = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0), "std": x.std(axis=0)}
    for key, q in zip(QUANTILE_KEYS, np.quantile(x, QUANTILES, axis=0)):
        whole[key] = q
    count = np.array([len(x)], dtype=np.float64)
    return {name: {**{k: v[a:b] for k, v in whole.items()}, "count": count}
            for name, a, b in zip(names, bounds[:-1], bounds[1:])}


class RunningStats:
    """The dataset-wide aggregate of one feature, updated one episode at a time."""

    def __init__(self):
        self.n = 0.0
        self.mean: np.ndarray | None = None
        self.m2: np.ndarray | None = None          # sum of squared deviations from the mean
        self.min: np.ndarray | None = None
        self.max: np.ndarray | None = None
        self.qsum: dict[str, np.ndarray] = {}      # count-weighted quantile sums

    def add(self, st: Mapping[str, np.ndarray]) -> None:
        nb = float(np.asarray(st["count"]).ravel()[0])
        if nb <= 0:
            return
        mb = np.asarray(st["mean"], dtype=np.float64)
        m2b = np.asarray(st["std"], dtype=np.float64) ** 2 * nb
        if self.mean is None:
            self.n, self.mean, self.m2 = nb, mb.copy(), m2b
            self.min = np.asarray(st["min"], dtype=np.float64).copy()
            self.max = np.asarray(st["max"], dtype=np.float64).copy()
            self.qsum = {k: nb * np.asarray(st[k], dtype=np.float64) for k in QUANTILE_KEYS}
            return
        n = self.n + nb
        delta = mb - self.mean
        self.mean = self.mean + delta * (nb / n)
        self.m2 = self.m2 + m2b + delta ** 2 * (self.n * nb / n)
        self.n = n
        self.min = np.minimum(self.min, st["min"])
        self.max = np.maximum(self.max, st["max"])
        for k in QUANTILE_KEYS:
            self.qsum[k] = self.qsum[k] + nb * np.asarray(st[k], dtype=np.float64)

    def result(self) -> dict[str, np.ndarray] | None:
        if self.mean is None:
            return None
        out = {"min": self.min, "max": self.max, "mean": self.mean,
               "std": np.sqrt(np.maximum(self.m2 / self.n, 0.0)), "count": np.array([self.n])}
        for k in QUANTILE_KEYS:
            out[k] = self.qsum[k] / self.n
        return out


def aggregate(per_episode: list[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray] | None:
    agg = RunningStats()
    for st in per_episode:
        agg.add(st)
    return agg.result()


def stats_to_json(stats: Mapping[str, np.ndarray], integer: bool) -> dict:
    """One feature's stats as stats.json holds them (ints for int features' min/max and count)."""
    out = {}
    for k in STAT_KEYS:
        values = np.asarray(stats[k]).ravel()
        as_int = k == "count" or (integer and k in ("min", "max"))
        out[k] = [int(round(v)) for v in values] if as_int else [float(v) for v in values]
    return out


def stats_close(a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray], rtol: float = 1e-5,
                atol: float = 1e-6, keys=("min", "max", "mean", "std", "count")) -> list[str]:
    """The stat keys on which `a` and `b` differ (shape or value)."""
    bad = []
    for k in keys:
        x, y = np.asarray(a.get(k), dtype=np.float64).ravel(), np.asarray(b.get(k), dtype=np.float64).ravel()
        if x.shape != y.shape or not (np.abs(x - y) <= atol + rtol * np.abs(y)).all():
            bad.append(k)
    return bad
