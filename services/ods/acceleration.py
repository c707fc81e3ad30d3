"""The accelerations the ODS publishes with each state, for the controllers' predicted feed-forward (issue 17).

- linear: eqs. (1)–(3) evaluated at the published state with the force applied in the last step, F/m (the ODS
  holds a measured wrench until the next one arrives): exactly the acceleration the integrator continues with
  while that wrench holds (the terms of `services.core.cw.cw_rhs`);
- angular (relative to R, R axes, as `twist.angular`): the change of the published rate over the scenario time
  since the previous publication (the mean over that interval; zero when the clock stood still). Attitude
  rates change slowly outside contacts (gravity gradient, gyroscopic terms), so the mean lags by half a
  publication interval at most.

A prediction from them cannot know a wrench that has not arrived yet: a contact that starts after the state was
computed shows at the next state (docs/controller.md).
"""

from __future__ import annotations


class AccelerationEstimator:
    """Per-satellite accelerations for the published states (module docstring); plain floats (the ODS publishes
    at up to 500 Hz: a handful of satellites costs a few µs, not the numpy call overhead)."""

    def __init__(self, n_sats: int, omega: float) -> None:
        self.omega = float(omega)
        self._t_prev: float | None = None
        self._w_prev: list[list[float]] = [[0.0, 0.0, 0.0] for _ in range(n_sats)]
        self._alpha: list[list[float]] = [[0.0, 0.0, 0.0] for _ in range(n_sats)]

    def update(self, time_s: float, positions: list, velocities: list, rates_R: list,
               force_over_mass: list) -> tuple[list[list[float]], list[list[float]]]:
        """(linear [m/s²], angular [rad/s²]) per satellite at scenario time `time_s` for the states given
        (sequences of 3-sequences: position, velocity, rate relative to R in R axes, F/m)."""
        om = self.omega
        om2 = om * om
        lin = []
        for (x, _y, z), (vx, vy, _vz), (fx, fy, fz) in zip(positions, velocities, force_over_mass, strict=True):
            # eqs. (1)-(3), the same terms as services.core.cw.cw_rhs
            lin.append([3.0 * om2 * x + 2.0 * om * vy + fx, -2.0 * om * vx + fy, -om2 * z + fz])
        w = [[float(c) for c in r] for r in rates_R]
        if self._t_prev is not None:
            dt = time_s - self._t_prev
            if dt > 0.0:
                self._alpha = [[(a - b) / dt for a, b in zip(wi, pi, strict=True)]
                               for wi, pi in zip(w, self._w_prev, strict=True)]
            elif dt < 0.0:  # reset / reload: the clock went back
                self._alpha = [[0.0, 0.0, 0.0] for _ in w]
        if self._t_prev is None or time_s != self._t_prev:
            self._w_prev = w
            self._t_prev = time_s
        return lin, [list(a) for a in self._alpha]
