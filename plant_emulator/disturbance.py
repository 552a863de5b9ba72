"""The thesis' random state disturbance (2.46): seeded impulses through a lowpass state filter.

    d'(t) = M d(t) + N x(t) + R(t)                                                    (2.46)

Decisions
---------
* **"20 Hz with a period of 5 ms".**  The two numbers disagree as one rate.  We read them as two things:
  impulses arrive every **5 ms** (R is a train of random-area impulses) and the state filter's corner is
  **20 Hz**, ``M = -2 pi 20 I``.  Both numbers of the text are then used, the filter sets the bandwidth
  the controllers face, and the impulse rate is fast enough that the filtered process is smooth.
* **N = 0.**  The thesis gives no value for the state feedback of the disturbance; parameter errors are
  studied separately (``--mismatch``).
* **Level "% of state RPM".**  The thesis plots d itself in RPM (Fig. 2.4) and says the 10 % case is
  "about +-10 % of the state values".  d enters ``x' = A x + B u + d`` (2.47), so d is an acceleration:
  we scale each channel so that ``3 sigma(d_i) = level/100 * |x_op,i|`` in (rad/s)/s -- a disturbance of
  "L % of state RPM" stays within +-L % of the operating speed (per second) 99.7 % of the time.
  Unit variance of the filtered impulse train is obtained analytically (variance of filtered Poisson-
  rate impulses: ``a^2 / (2 omega_c T_i)``), so the scaling does not depend on the seed.
"""

from __future__ import annotations

import math

import numpy as np


class ThesisDisturbance:
    """Three-channel disturbance in rad/s^2.  Pure object: :meth:`step` takes dt."""

    def __init__(
        self,
        level_pct: float,
        operating_point: tuple[float, float, float],
        seed: int,
        impulse_period: float = 5e-3,
        corner_hz: float = 20.0,
    ) -> None:
        if not (math.isfinite(level_pct) and 0.0 <= level_pct <= 1000.0):
            from tcu.errors import ConfigError

            raise ConfigError(f"disturbance level must be in 0..1000 %, got {level_pct!r}")
        self.level_pct = level_pct
        self.omega_c = 2.0 * math.pi * corner_hz
        self.impulse_period = impulse_period
        unit_area = math.sqrt(2.0 * self.omega_c * impulse_period)
        self._area = [unit_area * level_pct / 100.0 * abs(x) / 3.0 for x in operating_point]
        self._seed = seed
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(np.random.SeedSequence([self._seed, 0xD15]))
        self.value = [0.0, 0.0, 0.0]
        self._t = 0.0
        self._next = self.impulse_period

    def step(self, dt: float) -> list[float]:
        """Advance by ``dt`` s; return ``d`` (rad/s^2) at the end of the step."""
        t_end = self._t + dt
        d = self.value
        t = self._t
        while self._next <= t_end + 1e-12:
            decay = math.exp(-self.omega_c * (self._next - t))
            kicks = self._rng.standard_normal(3)
            d = [d[i] * decay + self._area[i] * float(kicks[i]) for i in range(3)]
            t = self._next
            self._next += self.impulse_period
        decay = math.exp(-self.omega_c * (t_end - t))
        self.value = [v * decay for v in d]
        self._t = t_end
        return self.value
