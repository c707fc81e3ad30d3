"""`services.core.finite.all_finite` against its definition, `np.all(np.isfinite(x))`."""

from __future__ import annotations

import numpy as np

from services.core.finite import all_finite


def test_all_finite_is_numpys_definition() -> None:
    rng = np.random.default_rng(3)
    cases = [np.array([1e308, 1e308]), np.array([np.inf, -np.inf]), np.full((3, 3), np.nan), np.zeros(0),
             [1.0, 2.0], np.ones(100), np.arange(6)]  # overflowing sum, inf − inf, 2-D, empty, list, large, int
    for shape in [(6,), (3,), (3, 3), (4, 4), (7, 6)]:
        for bad in [None, np.nan, np.inf, -np.inf]:
            x = rng.normal(size=shape) * 10.0 ** rng.integers(-300, 300, size=shape)
            if bad is not None:
                x.flat[int(rng.integers(x.size))] = bad
            cases.append(x)
    for x in cases:
        assert all_finite(x) == bool(np.all(np.isfinite(x))), x
