"""Joint vectors from untrusted places: shape, finiteness and limits, with messages naming joints."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def label(j: int, names: Sequence[str] | None) -> str:
    return f"joint {j} ({names[j]})" if names is not None and j < len(names) else f"joint {j}"


def joint_floats(x, n: int, names: Sequence[str] | None = None) -> tuple[list[float] | None,
                                                                          str | None]:
    """(the n values as floats, None), or (None, why x is not a usable joint vector).

    The checks that follow run on Python floats: at 7 joints that is cheaper than numpy calls.
    """
    if x is None:
        return None, f"missing (expected {n} numbers)"
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (n,):
        values = x.tolist()
    else:
        try:
            v = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            return None, f"not a numeric vector (got {type(x).__name__})"
        if v.shape != (n,):
            return None, f"expected shape ({n},), got {v.shape}"
        values = v.tolist()
    if not all(map(math.isfinite, values)):
        bad = [j for j, f in enumerate(values) if not math.isfinite(f)]
        return None, "non-finite value at " + ", ".join(f"{label(j, names)} ({values[j]})"
                                                          for j in bad)
    return values, None


def validate_joint_vector(x, n: int, q_min=None, q_max=None, *,
                          names: Sequence[str] | None = None) -> str | None:
    """Why `x` is not a usable length-n joint vector within [q_min, q_max], or None if it is.

    Joints are named by index (0-based), plus their name when `names` is given.
    """
    values, reason = joint_floats(x, n, names)
    if reason is not None:
        return reason
    problems = []
    if q_min is not None:
        lo = np.asarray(q_min, dtype=float).tolist()
        problems += [f"{label(j, names)} = {v:.4f} rad below limit {lo[j]:.4f} rad"
                     for j, v in enumerate(values) if v < lo[j]]
    if q_max is not None:
        hi = np.asarray(q_max, dtype=float).tolist()
        problems += [f"{label(j, names)} = {v:.4f} rad above limit {hi[j]:.4f} rad"
                     for j, v in enumerate(values) if v > hi[j]]
    return "; ".join(problems) if problems else None


def finite_float(x) -> float | None:
    """x as a finite float, or None (NaN, inf, or not a number at all)."""
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None
