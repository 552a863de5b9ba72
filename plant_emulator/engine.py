"""Engine torque at the crank: mean torque plus firing pulsation with cycle-to-cycle variation.

A 4-stroke engine with ``z`` cylinders fires ``z/2`` times per crank revolution, so the pulsation is at
``(z/2) n / 60`` Hz (40 Hz at 1200 RPM, 50 Hz at 1500 RPM for z = 4).  We model its fundamental:

    T(theta) = T_mean + A_k cos((z/2) theta),   A_k = (c_gas T_mean^+ + A_0) (1 + cov xi_k)

``A_k`` is redrawn at every firing event ``k`` (``xi_k ~ N(0, 1)``, seeded): cycle-to-cycle combustion
variation.  Defaults: ``c_gas = 1.2`` (the fundamental of a 4-cylinder's gas torque at part load is
about the mean torque or more), ``A_0 = 30 N·m`` (reciprocating inertia torque's 2nd order at 1500 RPM,
0.5 kg per cylinder, 45 mm crank radius), ``cov = 0.05`` (typical combustion CoV of IMEP at part load).

Idle governor.  An engine ECU never lets the crank fall through idle because the driver lifted off: its
idle speed control adds air and advance below idle.  Modelled as a proportional governor on the mean
torque, ``T_mean = max(T_request, k_idle (n_idle - n))``: inactive above idle (the request wins), it
holds the crank about ``T/k_idle`` below ``n_idle`` against a load ``T``.  Defaults 700 RPM and
0.5 N·m/RPM: 10 RPM of droop per 5 N·m, a ~40 ms time constant with the engine + pump inertia.
Without it a scenario that coasts (a tip-out, or a mismatched plant whose driver asks for little
torque) stalled the emulated engine to 0 RPM with the converter open.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tcc_shared.physics.params import _param, _Validated
from tcc_shared.units import RAD_S_PER_RPM, RPM_PER_RAD_S

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class EngineParams(_Validated):
    """Firing-pulse model parameters."""

    cylinders: float = _param(4.0, "-", "4-cylinder 4-stroke")
    gas_pulse_ratio: float = _param(1.2, "-", "fundamental amplitude / mean torque", positive=False)
    pulse_offset: float = _param(30.0, "N m", "inertia-torque 2nd order at ~1500 RPM", positive=False)
    cycle_cov: float = _param(0.05, "-", "cycle-to-cycle amplitude CoV", positive=False)
    idle_speed: float = _param(700.0 * RAD_S_PER_RPM, "rad/s", "idle speed control target (700 RPM)")
    idle_gain: float = _param(0.5 * RPM_PER_RAD_S, "N m s/rad", "idle governor gain (0.5 N m per RPM)")

    def __post_init__(self) -> None:
        super().__post_init__()
        from tcc_shared.errors import ConfigError

        if self.cylinders < 1 or self.cylinders != int(self.cylinders):
            raise ConfigError(f"EngineParams.cylinders must be a positive whole number, got {self.cylinders}")


class Engine:
    """Crank torque source.  Pure object: the caller passes the crank angle."""

    def __init__(self, params: EngineParams, seed: int) -> None:
        self.params = params
        self._seed = seed
        self._firings = params.cylinders / 2.0
        self._gas_pulse_ratio, self._pulse_offset, self._cov = (
            params.gas_pulse_ratio,
            params.pulse_offset,
            params.cycle_cov,
        )
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(np.random.SeedSequence([self._seed, 0xE9]))
        self._event = -1
        self._gain = 1.0

    def governed(self, request: float, omega: float) -> float:
        """Mean torque, N·m: the request, or the idle governor's torque at crank speed ``omega`` rad/s
        if that is larger."""
        p = self.params
        return max(request, p.idle_gain * (p.idle_speed - omega))

    @property
    def firings_per_rev(self) -> float:
        return self._firings

    def torque(self, crank_angle: float, mean_torque: float, misfire_every: int = 0) -> float:
        """Crank torque, N·m, at ``crank_angle`` rad for the given mean (indicated minus friction).

        ``misfire_every = N > 0``: firing events ``k`` with ``k % N == N - 1`` misfire.  Such an event
        loses its gas pulse and the combustion part of the mean, ``max(T_mean, 0)``, and keeps the
        inertia pulse ``A_0``: over that firing period the crank sees ``min(T_mean, 0) + A_0 cos``, so
        the mean crank torque falls by about ``max(T_mean, 0) / N``.  Friction is part of ``T_mean``
        here, so a misfire's own drag is not modelled (a real one costs that much more).  The
        cycle-to-cycle draw is made for every event, misfiring or not, so the random stream does not
        depend on ``N``.
        """
        phase = self._firings * crank_angle
        event = math.floor(phase / TWO_PI)
        if event != self._event:
            self._event = event
            self._gain = 1.0 + self._cov * float(self._rng.standard_normal())
        if misfire_every > 0 and event % misfire_every == misfire_every - 1:
            return min(mean_torque, 0.0) + self._pulse_offset * self._gain * math.cos(phase)
        combustion = 0.0 if mean_torque < 0.0 else mean_torque  # max(mean_torque, 0.0)
        amplitude = (self._gas_pulse_ratio * combustion + self._pulse_offset) * self._gain
        return mean_torque + amplitude * math.cos(phase)
