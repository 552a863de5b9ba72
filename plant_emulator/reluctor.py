"""Reluctor (tone-wheel) speed sensor: tooth edges from the integrated shaft angle, a capture timer, and
speed from tooth periods -- the way an ECM/TCU capture unit measures speed, errors included.

Physics of the errors (design notes §2)
---------------------------------------
* Timer quantization ``dt_q``: an edge time is floored to the timer tick, so one period is off by up to
  ``dt_q`` and the speed by ``dn ~ n^2 N dt_q / 60`` (RPM) -- it grows with speed squared.
* Pitch error: tooth ``k`` sits at ``2 pi (k + eps_k) / N``; ``eps`` is fixed per wheel (seeded) so the
  speed error repeats once per revolution, ``~ eps n``.
* Missing teeth (60-2 crank wheel): the gap spans ``missing + 1`` pitches.  A capture unit that knows the
  gap divides by the right angle (``handle_gap=True``); a naive one reports a speed spike.
* Few teeth (12-tooth turbine wheel) give a new edge only every few ms: the sampled value is the last
  completed period, held between edges (zero-order hold), so it lags.
* No edge for ``timeout`` s reads as 0 speed (a real capture unit's stall detection).

Faults (set at run time with :meth:`ReluctorSensor.set_faults`, for fault injection)
-----------------------------------------------------------------------------------
* Missing teeth (a broken tooth, or debris that bridges a gap): those edges never come.  The capture
  unit does not know, so it credits the next edge with one nominal pitch over twice the time: one or
  more samples read about half the speed, once per revolution.
* Open circuit (sensor dropout): no edges at all.  The unit keeps reporting its last period until its
  stall ``timeout``, then 0 -- the held value before the 0 is what a real one does too.
* Extra edges (a tooth-count glitch: ignition or solenoid interference): a spurious edge halfway through
  a tooth period, counted as a tooth, makes the next periods read about double the speed.

Pure object: the plant calls :meth:`advance` with the shaft angle/speed at both ends of each step.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from itertools import islice

import numpy as np

from tcc_shared.errors import ConfigError

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class ReluctorParams:
    """Tone wheel and capture unit."""

    teeth: int = 60
    """Tooth positions on the wheel, missing ones included (60 for a 60-2 wheel)."""
    missing: int = 0
    """Consecutive missing teeth (2 for a 60-2 crank wheel)."""
    pitch_error_std: float = 0.001
    """Standard deviation of tooth position error, fraction of a pitch."""
    timer_resolution: float = 1e-6
    """Capture timer tick, s."""
    average_teeth: int = 1
    """Periods averaged per speed value (1: last tooth period only)."""
    handle_gap: bool = True
    """Whether the capture unit knows where the missing-tooth gap is."""
    timeout: float = 0.05
    """No edge for this long reads 0 speed, s."""

    def __post_init__(self) -> None:
        if self.teeth < 2 or self.missing < 0 or self.missing >= self.teeth - 1:
            raise ConfigError(f"reluctor: need teeth >= 2 and 0 <= missing < teeth-1, got {self}")
        for name in ("pitch_error_std", "timer_resolution", "timeout"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise ConfigError(f"reluctor: {name} must be finite and >= 0, got {v!r}")
        if self.average_teeth < 1:
            raise ConfigError("reluctor: average_teeth must be >= 1")


class ReluctorSensor:
    """One wheel on one shaft."""

    def __init__(self, params: ReluctorParams, seed: int) -> None:
        self.params = params
        n = params.teeth
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7EE7]))
        eps = rng.standard_normal(n) * params.pitch_error_std
        present = [k for k in range(n) if not (params.missing and k >= n - params.missing)]
        # edge angles within one revolution, sorted, with the angle (in pitches) since the previous edge
        self._edges = [TWO_PI * (k + float(eps[k])) / n for k in present]
        self._pitches = []
        for i, k in enumerate(present):
            prev = present[i - 1] if i > 0 else present[-1] - n
            self._pitches.append(k - prev)
        # the angle credited to an edge, per pitch count since the previous one, rad
        self._pitch_angles = {k: k * TWO_PI / params.teeth for k in {1, *self._pitches}}
        self.set_faults()
        self.reset()

    def set_faults(self, missing_teeth: frozenset[int] = frozenset(), open_circuit: bool = False) -> None:
        """Active faults: ``missing_teeth`` are indices of the wheel's present teeth (0 .. edges-1) whose
        edges never come; ``open_circuit`` suppresses every edge.  Counters keep running."""
        bad = [k for k in missing_teeth if not 0 <= k < len(self._edges)]
        if bad:
            raise ConfigError(f"reluctor: tooth indices {bad} outside 0..{len(self._edges) - 1}")
        self.missing_teeth = frozenset(missing_teeth)
        self.open_circuit = open_circuit

    def add_spurious_edge(self) -> None:
        """One spurious edge halfway through the next tooth period (a tooth-count glitch)."""
        self._spurious_pending = True

    @property
    def teeth_present(self) -> int:
        return len(self._edges)

    def reset(self, angle: float = 0.0, time: float = 0.0) -> None:
        self._rev = math.floor(angle / TWO_PI)
        within = angle - self._rev * TWO_PI
        self._idx = next((i for i, e in enumerate(self._edges) if e > within), len(self._edges))
        if self._idx == len(self._edges):
            self._idx = 0
            self._rev += 1
        self._times: deque[float] = deque(maxlen=self.params.average_teeth + 1)
        self._angles: deque[float] = deque(maxlen=self.params.average_teeth + 1)
        self._last_edge_time = time
        self.speed = 0.0
        self.edges_seen = 0
        self.edges_suppressed = 0
        self.edges_added = 0
        self._spurious_pending = False

    def advance(self, t0: float, theta0: float, omega0: float, t1: float, theta1: float, omega1: float) -> None:
        """Record every tooth edge the shaft passed between ``(t0, theta0)`` and ``(t1, theta1)``.

        The angle in between follows the quadratic with end speeds ``omega0``, ``omega1``.
        """
        edges = self._edges
        idx = self._idx
        target = self._rev * TWO_PI + edges[idx]  # the next edge's angle
        if not target <= theta1:
            return  # no edge in this step (most steps of the turbine wheel)
        h = t1 - t0
        if h <= 0.0:
            return
        p = self.params
        acc = (omega1 - omega0) / h
        if not (math.isfinite(theta0) and math.isfinite(theta1)) or theta1 - theta0 > 1e3:
            return  # a diverged shaft: no edges (the plant reports the divergence)
        resolution = p.timer_resolution
        n_edges = len(edges)
        sqrt, floor = math.sqrt, math.floor
        constant_speed = abs(acc) < 1e-9 or omega0 <= 0.0
        while target <= theta1:
            dtheta = target - theta0
            if constant_speed:
                tau = dtheta / max(omega0, 1e-9) if omega0 > 0.0 else h * dtheta / max(theta1 - theta0, 1e-12)
            else:
                disc = omega0 * omega0 + 2.0 * acc * dtheta
                tau = (-omega0 + sqrt(0.0 if disc < 0.0 else disc)) / acc  # max(disc, 0.0)
            tau = 0.0 if tau < 0.0 else tau  # min(max(tau, 0.0), h)
            tau = h if h < tau else tau
            t_edge = t0 + tau
            if resolution > 0.0:
                t_edge = floor(t_edge / resolution) * resolution
            pitches = self._pitches[idx] if p.handle_gap else 1
            if self.open_circuit or idx in self.missing_teeth:
                self.edges_suppressed += 1
            else:
                if self._spurious_pending and self.edges_seen:
                    self._spurious_pending = False
                    self.edges_added += 1
                    self._record(0.5 * (self._last_edge_time + t_edge), pitches)
                self._record(t_edge, pitches)
            idx += 1
            if idx == n_edges:
                idx = 0
                self._rev += 1
            self._idx = idx
            target = self._rev * TWO_PI + edges[idx]

    def _record(self, t_edge: float, pitches: int) -> None:
        """A captured edge, credited with ``pitches`` nominal tooth pitches since the previous one."""
        times, angles = self._times, self._angles
        times.append(t_edge)
        angles.append(self._pitch_angles[pitches])
        self._last_edge_time = t_edge
        self.edges_seen += 1
        n = len(times)
        if n >= 2:
            span = t_edge - times[0]  # times[-1] - times[0]
            # the angles since the oldest edge; one period (two edges) is the angle itself
            angle = angles[1] if n == 2 else sum(islice(angles, 1, None))
            if span > 0.0:
                self.speed = angle / span

    def sample(self, t: float) -> float:
        """Speed (rad/s) the capture unit reports at time ``t``: last periods, or 0 after a stall."""
        if t - self._last_edge_time > self.params.timeout:
            self.speed = 0.0
            self._times.clear()
            self._angles.clear()
        return self.speed


def prime_sensors(pump: ReluctorSensor, turbine: ReluctorSensor, omega_p: float, omega_t: float) -> None:
    """Spin both tone wheels up at constant speed (rad/s) over one turbine revolution ending at t = 0,
    so they report a speed from the first sample instead of waiting for edges."""
    t0 = -2.0 * math.pi / max(omega_t, 1.0) * 1.05
    for sensor, w in ((pump, omega_p), (turbine, omega_t)):
        sensor.reset(angle=w * t0, time=t0)
        sensor.advance(t0, w * t0, w, 0.0, 0.0, w)
