"""Camera images for people to look at: scaled to a width, depth through a colour map. Shared by
the console's camera panel (app/web/camera.py) and the recording (app/export/recording.py)."""

from __future__ import annotations

import cv2
import numpy as np


def fit_width(image: np.ndarray, width: int, *, nearest: bool = False) -> tuple[np.ndarray, float]:
    """`image` scaled down (aspect kept) to at most `width` px wide, never up, and the scale applied.
    nearest: no blending (a depth edge must not average its two sides into a third depth)."""
    h, w = image.shape[:2]
    if w <= width:
        return image, 1.0
    s = width / w
    return cv2.resize(image, (width, max(1, round(h * s))),
                      interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA), s


def colorize_depth(depth: np.ndarray, *, min_m: float, max_m: float, width_px: int) -> np.ndarray:
    """BGR (h, w, 3) of a depth image [m] (float; uint16 [mm]) clipped to [min_m, max_m] through the
    turbo colour map, near blue and far red; invalid pixels (0, NaN, inf) black."""
    d = np.asarray(depth)
    d = d.astype(np.float32) * np.float32(0.001) if d.dtype == np.uint16 else d.astype(np.float32, copy=False)
    d, _ = fit_width(d, width_px, nearest=True)
    valid = np.isfinite(d) & (d > 0)
    span = max(max_m - min_m, 1e-3)
    level = (np.where(valid, d, min_m) - np.float32(min_m)) * np.float32(255.0 / span)  # a new array: the frame stays
    out = cv2.applyColorMap(np.clip(level, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[~valid] = 0
    return out
