"""Leader-vs-follower agreement: per-joint divergence."""

from __future__ import annotations

from collections.abc import Sequence

from ar_puppeteer.core.safety.vectors import label


def divergence(leader_q: list[float], follower_q: list[float]) -> tuple[float, ...]:
    """|leader - follower| per joint, rad."""
    return tuple(abs(a - b) for a, b in zip(leader_q, follower_q))


def divergence_problems(div: tuple[float, ...], limit_rad: float,
                        names: Sequence[str] | None) -> list[str]:
    return [f"{names[j] if names is not None else label(j, None)} diverged {d:.3f} rad > "
            f"{limit_rad:.3f} rad" for j, d in enumerate(div) if d > limit_rad]

