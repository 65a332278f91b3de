"""Box periodic in x and y, open in z: wrapping and minimum image."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["validate_box", "wrap", "minimum_image"]


def validate_box(box) -> tuple[float, float]:
    """Return ``(lx, ly)`` as floats, rejecting non-finite or non-positive lengths."""
    try:
        lx, ly = (float(v) for v in box)
    except (TypeError, ValueError):
        raise ValueError(f"box must be a pair (lx, ly) of lengths, got {box!r}") from None
    for name, value in (("lx", lx), ("ly", ly)):
        if not math.isfinite(value) or value <= 0.0:
            raise ValueError(f"box {name} must be a finite length > 0, got {value!r}")
    return lx, ly


def wrap(positions: np.ndarray, box) -> np.ndarray:
    """Copy of ``positions`` (N, 3) with x, y wrapped into [0, lx) × [0, ly); z untouched."""
    lx, ly = validate_box(box)
    out = np.array(positions, dtype=np.float64, copy=True)
    out[..., 0] -= lx * np.floor(out[..., 0] / lx)
    out[..., 1] -= ly * np.floor(out[..., 1] / ly)
    # floor can round x/lx up for x just below 0, leaving x == lx: map it to 0.
    out[..., 0][out[..., 0] >= lx] = 0.0
    out[..., 1][out[..., 1] >= ly] = 0.0
    return out


def minimum_image(separation: np.ndarray, box) -> np.ndarray:
    """Separation vectors (..., 3) mapped to their nearest periodic image in x and y."""
    lx, ly = validate_box(box)
    out = np.array(separation, dtype=np.float64, copy=True)
    out[..., 0] -= lx * np.round(out[..., 0] / lx)
    out[..., 1] -= ly * np.round(out[..., 1] / ly)
    return out
