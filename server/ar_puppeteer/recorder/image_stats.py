"""Per-channel image statistics in LeRobot's layout, from histograms (no frames kept).

LeRobot normalises image features with dataset stats of shape (3, 1, 1) per key (min, max, mean,
std, q01..q99 on [0, 1], count = images sampled), so they broadcast over (C, H, W) tensors.
Counting 256 values per channel makes every statistic exact for the pixels seen, at the cost
of one `np.bincount` per channel and frame, and a frame's pixels need not be kept.
"""

from __future__ import annotations

import math

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(round(q * 100)):02d}" for q in QUANTILES)


class ImageStats:
    """Per-channel RGB histograms of (downscaled) frames: exact min/max/mean/std/quantiles of the
    sampled pixels on [0, 1], in LeRobot's image-stats layout."""

    def __init__(self):
        self.hist = np.zeros((3, 256), dtype=np.int64)
        self.frames = 0

    def add(self, rgb: np.ndarray) -> None:
        flat = rgb.reshape(-1, 3)
        for c in range(3):
            self.hist[c] += np.bincount(flat[:, c], minlength=256)
        self.frames += 1

    def result(self) -> dict[str, np.ndarray]:
        values = np.arange(256) / 255.0
        out: dict[str, list] = {k: [] for k in ("min", "max", "mean", "std", *QUANTILE_KEYS)}
        for h in self.hist:
            n = h.sum()
            if n == 0:
                for k in out:
                    out[k].append(0.0)
                continue
            nz = np.flatnonzero(h)
            mean = float((h * values).sum() / n)
            out["min"].append(values[nz[0]])
            out["max"].append(values[nz[-1]])
            out["mean"].append(mean)
            out["std"].append(math.sqrt(max(float((h * (values - mean) ** 2).sum() / n), 0.0)))
            cum = np.cumsum(h)
            for key, q in zip(QUANTILE_KEYS, QUANTILES):   # np.quantile's linear rule, from counts
                pos = q * (n - 1)
                lo, hi = int(math.floor(pos)), int(math.ceil(pos))
                v_lo = values[np.searchsorted(cum, lo + 1)]
                v_hi = values[np.searchsorted(cum, hi + 1)]
                out[key].append(v_lo + (pos - lo) * (v_hi - v_lo))
        stats = {k: np.asarray(v, dtype=np.float64).reshape(3, 1, 1) for k, v in out.items()}
        stats["count"] = np.array([self.frames], dtype=np.int64)
        return stats
