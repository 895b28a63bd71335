"""The views' colours for the grasp sphere and the ghost, chosen with `--palette` (both views).

`default` keeps one colour per meaning (amber idle, blue hover, green grasped, red fault only;
teal aligned ghost, violet locked ghost): it reads on the desktop's white background and never
reuses red. `paper` is the look of "Puppeteer Your Robot" (KTH, 2024): a white idle sphere, blue
hover, green grasped, red on a fault; the ghost green while aligned and red when it diverged. The
desktop takes the RGB tuples, the headset the same colours as 0xRRGGBB numbers (its hello).
"""

from __future__ import annotations

from dataclasses import dataclass

from ar_puppeteer.core.errors import ConfigError

RGB = tuple[int, int, int]


@dataclass(frozen=True)
class Palette:
    name: str
    sphere: dict[str, RGB]     # IDLE, HOVER, GRASPED, FAULT, PARTIAL (position only, < 6 joints)
    ghost: dict[str, RGB]      # aligned, locked

    def to_web(self) -> dict:
        """{"sphere": {state: 0xRRGGBB}, "ghost": {...}} for the headset page."""
        def hexed(table):
            return {k: (r << 16) | (g << 8) | b for k, (r, g, b) in table.items()}
        return {"name": self.name, "sphere": hexed(self.sphere), "ghost": hexed(self.ghost)}


PALETTES = {
    "default": Palette("default",
                       sphere={"IDLE": (255, 150, 0), "HOVER": (40, 100, 255),
                               "GRASPED": (20, 190, 60), "FAULT": (230, 20, 20),
                               "PARTIAL": (170, 210, 0)},
                       ghost={"aligned": (0, 175, 190), "locked": (150, 50, 230)}),
    "paper": Palette("paper",
                     sphere={"IDLE": (255, 255, 255), "HOVER": (40, 100, 255),
                             "GRASPED": (20, 190, 60), "FAULT": (230, 20, 20),
                             "PARTIAL": (170, 210, 0)},
                     ghost={"aligned": (20, 190, 60), "locked": (230, 20, 20)}),
}


def palette(name: str) -> Palette:
    if name not in PALETTES:
        raise ConfigError(f"--palette '{name}' is not one of {sorted(PALETTES)}")
    return PALETTES[name]
