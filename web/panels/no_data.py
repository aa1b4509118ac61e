"""What a uPlot chart is given before it has data to show.

viser 1.1.1's client never draws a chart created with zero-length arrays, whatever data it is
sent later (seen in chromium: the axes stay at their defaults and no line appears), while a
chart created with one point draws every later update. So a chart starts, and goes back to,
one point at x = 0 whose values are NaN: uPlot draws nothing for them.
"""

from __future__ import annotations

import math

import numpy as np


def no_data(columns: int) -> tuple[np.ndarray, ...]:
    """uPlot data of ``columns`` arrays (x, then each series) that draws nothing."""
    return (np.zeros(1), *(np.full(1, math.nan) for _ in range(columns - 1)))
