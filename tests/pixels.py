"""Colour classes of screenshot pixels, for the browser tests: which of the UI's designed colours
(sphere amber/blue/green/red, ghost teal/violet, the leader arm's own greys) a picture holds."""

from __future__ import annotations

from io import BytesIO

import numpy as np

# hue range (degrees), minimum saturation, minimum value
CLASSES = {
    "amber": ((22.0, 45.0), 0.45, 0.45),      # idle sphere
    "red": ((-12.0, 10.0), 0.55, 0.4),        # FAULT sphere only
    "teal": ((172.0, 200.0), 0.3, 0.3),       # aligned ghost
    "violet": ((255.0, 292.0), 0.3, 0.3),     # locked ghost
    "green": ((110.0, 150.0), 0.45, 0.35),    # grasped sphere
}


def rgb(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(BytesIO(png)).convert("RGB")).astype(float) / 255.0


def hsv(img: np.ndarray):
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    mx, mn = img.max(axis=-1), img.min(axis=-1)
    d = np.where(mx - mn > 1e-9, mx - mn, 1.0)
    h = np.where(mx == r, (g - b) / d % 6, np.where(mx == g, (b - r) / d + 2, (r - g) / d + 4))
    h = np.where(mx - mn > 1e-9, h * 60.0, 0.0)
    h = np.where(h > 180.0 + 168.0, h - 360.0, h)   # reds near 360 become negative
    s = np.where(mx > 1e-9, (mx - mn) / np.where(mx > 1e-9, mx, 1.0), 0.0)
    return h, s, mx


def counts(png: bytes, region: tuple[slice, slice] | None = None) -> dict[str, int]:
    img = rgb(png)
    if region is not None:
        img = img[region]
    h, s, v = hsv(img)
    out = {}
    for name, ((lo, hi), s_min, v_min) in CLASSES.items():
        out[name] = int(np.count_nonzero((h >= lo) & (h <= hi) & (s >= s_min) & (v >= v_min)))
    out["grey"] = int(np.count_nonzero((s < 0.12) & (v > 0.15)))
    return out
