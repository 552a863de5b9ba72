"""The thesis' random state disturbance (2.46): seeded impulses through a lowpass state filter.

    d'(t) = M d(t) + N x(t) + R(t)                                                    (2.46)
    x'(t) = A x(t) + B u(t) + d(t)                                                    (2.47)
    x(k+1) = A~ x(k) + B~ u(k) + d(k)                                                 (2.49)

Decisions
---------
* **"20 Hz with a period of 5 ms".**  The two numbers disagree as one rate.  We read them as two things:
  impulses arrive every **5 ms** (R is a train of random-area impulses) and the state filter's corner is
  **20 Hz**, ``M = -2 pi 20 I``.  Both numbers of the text are then used, the filter sets the bandwidth
  the controllers face, and the impulse rate is fast enough that the filtered process is smooth.
* **N = 0.**  The thesis gives no value for the state feedback of the disturbance; parameter errors are
  studied separately (``--mismatch``).
* **The level.**  Every reading below starts from the same filtered impulse train ``p(t)``, scaled so
  that ``3 sigma(p_i) = level/100 * |x_op,i|`` in rad/s (the thesis: "about +-10 % of the state values"
  at 10 %, Fig. 4.5; "% of state RPM", Fig. 2.4).  Unit variance of the filtered impulse train is obtained
  analytically (variance of filtered fixed-rate impulses: ``a^2 / (2 omega_c T_i)``), so the scaling does
  not depend on the seed.  The readings differ in what ``p`` *is* -- the thesis never says whether d in
  (2.49) is added per sample as a speed or is the discretised d(t) of (2.47) -- and :meth:`step` always
  returns the acceleration (rad/s^2) that, added to ``x'``, realises the reading, so every plant takes the
  same signal:

  ``accel`` (default, the plants' behaviour since the start)
      d of (2.47) is an acceleration, ``d = p`` per second: 3 sigma = L % of the state speed per second.
  ``rpm-number``
      d of (2.47) is an acceleration whose *number* is L % of the state's RPM number, in the model's
      rad/s^2 -- a MATLAB model in SI fed an RPM-valued disturbance: ``d = p * 60/(2 pi)``, 9.55x
      ``accel``.
  ``per-sample``
      d(k) of (2.49) is a speed added once per 1 ms sample: ``x(k+1) += p(k)``, i.e. ``d = p / 1 ms``,
      1000x ``accel``.
  ``speed``
      d is a speed offset on the states, the "noisy plant [x + d]" of Section 5.5 (L1030): the state
      moves by the increments of ``p``, ``d = (p(t + dt) - p(t)) / dt``.

  ``scaled`` readings ``accel-xK`` (``K`` a number, e.g. ``accel-x6``) multiply ``accel`` by ``K``; the
  thesis study tabulates them beside the four readings above (see :mod:`tcc_tools.thesis_study`).
"""

from __future__ import annotations

import math
import re

import numpy as np

READINGS: tuple[str, ...] = ("accel", "rpm-number", "per-sample", "speed")
"""The named readings of the level; ``accel-x<K>`` (a scaled ``accel``) is accepted too."""

DEFAULT_READING = "accel"
SAMPLE_PERIOD = 1e-3
"""s, the sample period of (2.49) (the thesis' fixed 1 ms step, Section 3.2)."""

_SCALED = re.compile(r"^accel-x(\d+(?:\.\d+)?)$")


def reading_gain(reading: str) -> tuple[str, float]:
    """Kind (``accel``, ``per-sample`` or ``speed``) and gain on ``p`` of a reading name.

    Raises
    ------
    ConfigError
        For an unknown name.
    """
    if reading == "accel":
        return "accel", 1.0
    if reading == "rpm-number":
        return "accel", 60.0 / (2.0 * math.pi)
    if reading == "per-sample":
        return "per-sample", 1.0
    if reading == "speed":
        return "speed", 1.0
    m = _SCALED.match(reading)
    if m and math.isfinite(float(m.group(1))) and float(m.group(1)) > 0:
        return "accel", float(m.group(1))
    from tcc_shared.errors import ConfigError

    raise ConfigError(f"unknown disturbance reading {reading!r}; choose one of {', '.join(READINGS)} or accel-x<K>")


class ThesisDisturbance:
    """Three-channel disturbance in rad/s^2 under one reading of the level.  Pure object: :meth:`step`
    takes dt.

    Parameters
    ----------
    level_pct : float
        Disturbance level, % of state RPM, 0..1000.
    operating_point : tuple of 3 floats
        Speeds the level is a percentage of, rad/s.
    seed : int
        Seeds the impulse areas.
    impulse_period : float
        s between impulses (5 ms).
    corner_hz : float
        Corner of the state filter ``M = -2 pi corner_hz``, Hz.
    reading : str
        What the level means (module docstring); default ``accel``.
    """

    def __init__(
        self,
        level_pct: float,
        operating_point: tuple[float, float, float],
        seed: int,
        impulse_period: float = 5e-3,
        corner_hz: float = 20.0,
        reading: str = DEFAULT_READING,
    ) -> None:
        if not (math.isfinite(level_pct) and 0.0 <= level_pct <= 1000.0):
            from tcc_shared.errors import ConfigError

            raise ConfigError(f"disturbance level must be in 0..1000 %, got {level_pct!r}")
        self.reading = reading
        self._kind, gain = reading_gain(reading)
        self.level_pct = level_pct
        self.omega_c = 2.0 * math.pi * corner_hz
        self.impulse_period = impulse_period
        unit_area = math.sqrt(2.0 * self.omega_c * impulse_period)
        self._area = [gain * unit_area * level_pct / 100.0 * abs(x) / 3.0 for x in operating_point]
        self._seed = seed
        self.reset()

    @property
    def sigma(self) -> list[float]:
        """Standard deviation of the filtered process ``p`` per channel: rad/s^2 for ``accel`` (the
        variance of impulses of area ``a`` every ``T`` through the filter is ``a^2 / (2 omega_c T)``)."""
        return [a / math.sqrt(2.0 * self.omega_c * self.impulse_period) for a in self._area]

    def reset(self) -> None:
        self._rng = np.random.default_rng(np.random.SeedSequence([self._seed, 0xD15]))
        self.process = [0.0, 0.0, 0.0]
        """``p`` at the end of the last step (rad/s^2 for ``accel``, rad/s for the others)."""
        self.value = [0.0, 0.0, 0.0]
        self._t = 0.0
        self._next = self.impulse_period

    def step(self, dt: float) -> list[float]:
        """Advance by ``dt`` s; return ``d`` (rad/s^2) for the step just ended."""
        t_end = self._t + dt
        p0 = self.process
        d = p0
        t = self._t
        while self._next <= t_end + 1e-12:
            decay = math.exp(-self.omega_c * (self._next - t))
            kicks = self._rng.standard_normal(3)
            d = [d[i] * decay + self._area[i] * float(kicks[i]) for i in range(3)]
            t = self._next
            self._next += self.impulse_period
        decay = math.exp(-self.omega_c * (t_end - t))
        p1 = [v * decay for v in d]
        self.process = p1
        self._t = t_end
        if self._kind == "accel":
            self.value = p1
        elif self._kind == "per-sample":
            self.value = [v / SAMPLE_PERIOD for v in p1]
        else:  # speed: the state follows p
            self.value = [(b - a) / dt for a, b in zip(p0, p1, strict=True)] if dt > 0 else [0.0, 0.0, 0.0]
        return self.value
