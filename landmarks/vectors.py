"""Plain vector helpers shared by landmark extraction and the phantom (no image or anatomy knowledge)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def unit(v: ArrayLike) -> NDArray[np.float64]:
    """``v`` scaled to unit length."""
    v = np.asarray(v, dtype=np.float64)
    n = float(np.linalg.norm(v))
    if n == 0.0 or not np.isfinite(n):
        raise ZeroDivisionError("cannot normalise a zero or non-finite vector")
    return v / n
