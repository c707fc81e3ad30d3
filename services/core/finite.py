"""Finiteness checks for the small vectors of a control cycle (one definition for every core and service)."""

from __future__ import annotations

import math

import numpy as np


def all_finite(x: np.ndarray) -> bool:
    """``np.all(np.isfinite(x))``. Fast path: the sum of the entries is finite only if every entry is (NaN and
    ±inf propagate); a sum that overflows falls back to the elementwise test. Plain floats for 1-D float
    arrays of a few entries: a numpy reduction costs more than the whole sum of 6 or 9 numbers."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.size <= 64:
        if math.isfinite(sum(x.ravel().tolist())):
            return True
    elif math.isfinite(float(np.asarray(x).sum())):
        return True
    return bool(np.all(np.isfinite(x)))
