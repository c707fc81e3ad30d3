"""The accelerations the ODS publishes with each state, for the controllers' predicted feed-forward (issue 17).

- linear: eqs. (1)–(3) evaluated at the published state with the force applied in the last step, F/m (the ODS
  holds a measured wrench until the next one arrives): exactly the acceleration the integrator continues with
  while that wrench holds (`services.core.cw.cw_rhs`);
- angular (relative to R, R axes, as `twist.angular`): the change of the published rate over the scenario time
  since the previous publication (the mean over that interval; zero when the clock stood still). Attitude
  rates change slowly outside contacts (gravity gradient, gyroscopic terms), so the mean lags by half a
  publication interval at most.

A prediction from them cannot know a wrench that has not arrived yet: a contact that starts after the state was
computed shows at the next state (docs/controller.md).
"""

from __future__ import annotations

import numpy as np

from services.core.cw import cw_rhs


class AccelerationEstimator:
    """Per-satellite accelerations for the published states (module docstring)."""

    def __init__(self, n_sats: int, omega: float) -> None:
        self.omega = float(omega)
        self._t_prev: float | None = None
        self._w_prev = np.zeros((n_sats, 3))
        self._alpha = np.zeros((n_sats, 3))

    def update(self, time_s: float, positions: np.ndarray, velocities: np.ndarray, rates_R: np.ndarray,
               force_over_mass: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(linear (N,3) [m/s²], angular (N,3) [rad/s²]) at scenario time `time_s` for the states given."""
        states = np.concatenate([np.asarray(positions, float), np.asarray(velocities, float)], axis=1)
        lin = cw_rhs(states, np.asarray(force_over_mass, float), self.omega)[:, 3:6]
        w = np.asarray(rates_R, float)
        if self._t_prev is not None:
            dt = time_s - self._t_prev
            if dt > 0.0:
                self._alpha = (w - self._w_prev) / dt
            elif dt < 0.0:  # reset / reload: the clock went back
                self._alpha = np.zeros_like(w)
        if self._t_prev is None or time_s != self._t_prev:
            self._w_prev = w.copy()
            self._t_prev = time_s
        return lin, self._alpha.copy()
