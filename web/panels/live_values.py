"""Reading a live frame's window: the newest value of a recorded field."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np


def newest(window: Mapping[str, np.ndarray], field: str) -> float | None:
    """The newest finite value of ``field`` (None: no tick yet, or a lost measurement)."""
    column = window.get(field)
    if column is None or len(column) == 0:
        return None
    value = float(column[-1])
    return value if math.isfinite(value) else None
