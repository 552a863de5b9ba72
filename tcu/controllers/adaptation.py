"""Online clutch calibration: the clutch's torque-pressure line, learned in a held slip.

The TCU converts a torque request to pressure with (2.5), ``T = k (p - p_kiss)``; ``k = mu n r A``
varies by 20-30 % with lining temperature, ageing and part tolerance, ``p_kiss = F_s / A`` with the
return spring, and nothing in the thesis' designs learns either.  As production TCUs adapt their clutch
tables, the torque balance of the pump shaft gives the clutch torque actually transmitted while the
clutch slips,

    T_c = T_engine - T_pump(omega_p, omega_t) - J_p omega_p'                     (2.6) with T_p = 0

(``T_engine`` from ENGINE_TORQUE, ``T_pump`` from the TCU's K-factor map, ``J_p`` nominal; all four
signals pass the same low-pass, so the firing pulses and the signals' different lags do not enter).

Two parameters, learned from different evidence:

* the **level** -- the line's torque at the pressure the clutch runs at -- from every sample of a held
  slip (a scalar Kalman filter on ``k p_kiss``): it is what a held slip measures;
* the **slope** ``k`` only from the pressure moves that the *known* engine torque causes (a tip-in):
  an instrumental-variable fit with ENGINE_TORQUE as the instrument.

A held slip excites one pressure, where a gain and an offset fit the balance equally well, and every
unreported torque on the pump shaft (an A/C compressor, a misfire, the K-factor map's error, an
ENGINE_TORQUE bias) is additive: learned as gain it scales the loop gain and can use up the 6 dB gain
margin, learned as level it leaves the loop gain alone.  A pressure move with no engine-torque change is
the controller answering an unknown load, not evidence of the slope, so it only moves the level.  The
kiss pressure reported is therefore the *apparent* one (it absorbs those additive errors); the output
stage keeps its floors at the nominal kiss point.  A driver or an engine governor that answers an
unreported load moves ENGINE_TORQUE too, in step with the load, which would bias the slope upwards
(less pressure per N·m: a slower loop); such answers are slower than a pedal move, so the slope learns
only in the half second after the engine torque moved at 40 N·m/s or faster, and the band bounds what
remains.

Both are bounded (``band``, ``kiss_band``, relative to the nominal), learn only when the shell says so
(held slip, no saturation, no fault, valid engine torque), move the level by at most ``level_rate``
N·m/s and no faster than a first-order lag of ``level_time`` (a jump of the calibration is a torque step
inside the loop, and an adaptation as fast as the loop fights it), and relax towards their prior
variance over ``forgetting_time`` (the calibration drifts).  How a learned level reaches the loop --
at the next engagement, without a pressure step -- is :class:`tcu.controllers.slip.SlipController`'s.
Pure object: ``step`` takes dt.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from tcc_shared.errors import ConfigError
from tcc_shared.physics.converter import CapacityMap

GAIN_BAND = (0.5, 1.6)
"""Learned torque per Pa, relative to the nominal: wider than a lining's 20-30 % so the bound only
catches a wrong fit."""
MAX_REFERENCE_LAG = 0.3
"""s, the largest slip-loop lag a calibration may carry (:attr:`tcu.controllers.reference.ReferenceLead.MAX_LAG`)."""
KISS_BAND = (0.0, 3.0)
"""Learned (apparent) kiss pressure, relative to the nominal: the kiss point's tolerance plus the
additive torque errors at the operating point, up to about 60 N·m on the nominal clutch."""


@dataclass(frozen=True)
class Calibration:
    """A clutch calibration: torque per Pa above the kiss point and the kiss pressure."""

    torque_per_pa: float
    """N·m/Pa."""
    kiss_pa: float
    """Pa."""
    updates: int = 0
    """Regression updates it is based on (0: the nominal)."""
    reference_lag: float | None = None
    """s, the slip loop's learned lag behind a target ramp (:class:`tcu.controllers.reference.ReferenceLead`);
    None: not learned yet (the nominal loop's is used)."""

    def to_json(self) -> str:
        raw: dict[str, float | int] = {
            "format": 1,
            "torque_per_pa": self.torque_per_pa,
            "kiss_kpa": self.kiss_pa / 1e3,
            "updates": self.updates,
        }
        if self.reference_lag is not None:
            raw["reference_lag_s"] = self.reference_lag
        return json.dumps(raw, indent=2)

    @classmethod
    def load(
        cls,
        path: str | Path,
        nominal: Calibration,
        band: tuple[float, float] = GAIN_BAND,
        kiss_band: tuple[float, float] = KISS_BAND,
    ) -> Calibration:
        """Read a calibration file; a missing file gives ``nominal``.  A gain outside ``band`` or a kiss
        pressure outside ``kiss_band`` (both relative to nominal) is a :class:`ConfigError`."""
        p = Path(path)
        if not p.exists():
            return nominal
        try:
            raw = json.loads(p.read_text())
            lag = raw.get("reference_lag_s")
            cal = cls(
                float(raw["torque_per_pa"]),
                float(raw["kiss_kpa"]) * 1e3,
                int(raw.get("updates", 0)),
                None if lag is None else float(lag),
            )
        except (OSError, ValueError, KeyError, TypeError, RecursionError) as exc:
            raise ConfigError(
                f"calibration file {p}: not a tcc-hil calibration ({type(exc).__name__}: {exc})"
            ) from None
        for name, v, v0, (lo, hi) in (
            ("torque_per_pa", cal.torque_per_pa, nominal.torque_per_pa, band),
            ("kiss", cal.kiss_pa, nominal.kiss_pa, kiss_band),
        ):
            if not (math.isfinite(v) and lo * v0 <= v <= hi * v0):
                raise ConfigError(f"calibration file {p}: {name} = {v:g} is outside {lo:g}..{hi:g} x nominal")
        lag = cal.reference_lag
        if lag is not None and not (math.isfinite(lag) and 0.0 <= lag <= MAX_REFERENCE_LAG):
            raise ConfigError(f"calibration file {p}: reference_lag_s = {lag:g} is outside 0..{MAX_REFERENCE_LAG:g} s")
        return cal

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json() + "\n")


class _Lp:
    __slots__ = ("w", "y")

    def __init__(self, w: float) -> None:
        self.w = w
        self.y = math.nan

    def step(self, x: float, dt: float) -> float:
        if self.y != self.y:
            self.y = x
        else:
            a = math.exp(-self.w * dt)
            self.y = a * self.y + (1.0 - a) * x
        return self.y


class ClutchAdaptation:
    """Level and slope of the clutch's torque-pressure line (see the module docstring)."""

    def __init__(
        self,
        nominal: Calibration,
        capacity_map: CapacityMap,
        pump_inertia: float,
        *,
        filter_hz: float = 3.0,
        forgetting_time: float = 20.0,
        gain_sigma: float = 0.3,
        kiss_sigma: float = 0.2,
        noise_nm: float = 2.0,
        band: tuple[float, float] = GAIN_BAND,
        kiss_band: tuple[float, float] = KISS_BAND,
        slope_filter_hz: float = 0.3,
        slope_torque_step: float = 3.0,
        slope_move_rate: float = 40.0,
        slope_move_window: float = 0.5,
        level_rate: float = 50.0,
        level_time: float = 0.3,
    ) -> None:
        if not (forgetting_time > 0 and filter_hz > 0 and noise_nm > 0 and 0 < band[0] < 1 < band[1]):
            raise ConfigError("clutch adaptation: forgetting time, filter, noise must be > 0 and band around 1")
        if not (0 <= kiss_band[0] < 1 < kiss_band[1] and 0 < slope_filter_hz < filter_hz):
            raise ConfigError("clutch adaptation: kiss band around 1, slope filter within 0..filter_hz")
        self.nominal = nominal
        self.map = capacity_map
        self.j_pump = pump_inertia
        self.wc = 2.0 * math.pi * filter_hz
        self.forgetting_time = forgetting_time
        self.noise_var = noise_nm**2
        self.band = band
        self.kiss_band = kiss_band
        self.slow_w = 2.0 * math.pi * slope_filter_hz
        self.slope_torque_step = slope_torque_step
        self.slope_move_rate = slope_move_rate
        self.slope_move_window = slope_move_window
        self.level_rate = level_rate
        self.level_time = level_time
        self._level_var0 = (kiss_sigma * nominal.torque_per_pa * nominal.kiss_pa) ** 2
        """Prior variance of the level ``k p_kiss``, N·m²."""
        self._slope_var0 = (gain_sigma * nominal.torque_per_pa) ** 2
        """Prior variance of the slope, (N·m/Pa)²."""
        self._filters = [_Lp(self.wc) for _ in range(4)]  # engine torque, pump torque, omega_p, pressure
        self._dt = math.nan
        self._a = self._a_slow = 0.0
        self.calibration = nominal
        self.reset(nominal)

    def reset(self, calibration: Calibration | None = None) -> None:
        """Start from ``calibration`` (default: the current one) with the prior variances."""
        cal = calibration or self.calibration
        self.calibration = cal
        self.slope = cal.torque_per_pa
        self.offset = cal.torque_per_pa * cal.kiss_pa
        """``k p_kiss``, N·m: the line is ``T = slope p - offset``."""
        self.level_var = self._level_var0
        self.slope_info = self.noise_var / self._slope_var0
        """Information on the slope, Pa^2 (N·m² of noise per (N·m/Pa)² of variance)."""
        self.updates = cal.updates
        self.slope_updates = 0
        self.residual = 0.0
        self._slow = [math.nan, math.nan, math.nan]
        self._since_move = math.inf
        for f in self._filters:
            f.y = math.nan

    @property
    def operating_pressure(self) -> float:
        """The low-passed pressure the level is learned at and the slope pivots about, Pa (NaN before the
        first sample): a calibration update leaves the line's torque here changed by the level alone."""
        return self._filters[3].y

    def step(
        self, omega_p: float, omega_t: float, engine_torque: float, pressure: float, dt: float, learn: bool
    ) -> Calibration:
        """Filter the signals (always, so they are settled when learning starts) and, with ``learn``,
        update the fit.  ``pressure`` is the predicted applied pressure, Pa; speeds rad/s; N·m; s."""
        if not (math.isfinite(engine_torque) and math.isfinite(pressure) and dt > 0):
            for f in self._filters:
                f.y = math.nan
            return self.calibration
        f_te, f_tp, f_wp, f_p = self._filters
        wp_prev = f_wp.y
        if dt != self._dt:  # the filters' coefficients (_Lp.step's), computed again only when dt changes
            self._dt = dt
            self._a = math.exp(-self.wc * dt)
            self._a_slow = math.exp(-self.slow_w * dt)
        a = self._a
        b = 1.0 - a
        tp_in = self.map.pump_torque(omega_p, omega_t)
        # _Lp.step for the four filters (one cut-off): the first sample starts the filter
        y = te_prev = f_te.y
        f_te.y = te = engine_torque if y != y else a * y + b * engine_torque
        y = f_tp.y
        f_tp.y = tp = tp_in if y != y else a * y + b * tp_in
        y = wp_prev
        f_wp.y = wp = omega_p if y != y else a * y + b * omega_p
        y = f_p.y
        f_p.y = p = pressure if y != y else a * y + b * pressure
        # a pedal move: the low-passed engine torque moving at least slope_move_rate (see _learn_slope)
        self._since_move = 0.0 if abs(te - te_prev) >= self.slope_move_rate * dt else self._since_move + dt
        if not learn or wp_prev != wp_prev or p <= self.nominal.kiss_pa:
            return self.calibration
        torque = te - tp - self.j_pump * (wp - wp_prev) / dt  # (2.6) solved for the clutch torque
        # the level: T = slope p - offset, a scalar Kalman update of the offset on a random walk whose
        # variance relaxes to the prior over the forgetting time
        err = torque - (self.slope * p - self.offset)
        self.residual = err
        relax = dt / self.forgetting_time
        var = self.level_var + (self._level_var0 - self.level_var) * relax
        # no faster than level_time: an adaptation inside the slip loop's band would be a second integrator
        # fighting the controller's
        gain = min(var / (var + self.noise_var), dt / self.level_time)
        step = self.level_rate * dt  # small steps: a jump of the calibration is a torque step in the loop
        self.offset -= min(max(gain * err, -step), step)
        self.level_var = (1.0 - gain) * var
        self._learn_slope(p, torque, te, dt)
        kiss = self._clip()
        self.updates += 1
        self.calibration = Calibration(self.slope, kiss, self.updates)
        return self.calibration

    def _learn_slope(self, p: float, torque: float, te: float, dt: float) -> None:
        """Instrumental-variable fit of the slope on the moves the known engine torque causes.

        Deviations from slow means: ``x`` the pressure's, ``y`` the balance torque's and, as the
        instrument, ``z`` the reported engine torque's (divided by the nominal slope, so it is in Pa).
        ``y = k x`` whatever moved the pressure, but an unreported load moves ``x`` and ``y`` apart without
        moving ``z``, so ``k = sum(z y) / sum(z x)`` is not biased by it where least squares would be.  An
        engine that answers an unreported load (an idle or speed governor) moves ``z`` without ``x``: only
        samples where the pressure moved as the engine torque asks (``x / z`` within the gain band) count.
        A driver or a speed governor answering an unreported load also moves ``z``, in step with the load,
        so the instrument is then correlated with the error; such answers are slower than a pedal move,
        so samples count only within ``slope_move_window`` (0.5 s) of the low-passed engine torque moving
        at ``slope_move_rate`` (40 N·m/s) or faster -- a tip-in of 30 N·m in 0.3 s moves at 100 N·m/s --
        and with ``|z|`` of at least ``slope_torque_step`` (3 N·m).  The update is the recursive form,
        each sample weighted per correlation time of the filtered signals, from the prior's information."""
        a = self._a_slow if dt == self._dt else math.exp(-self.slow_w * dt)
        for i, v in enumerate((p, torque, te)):
            m = self._slow[i]
            self._slow[i] = v if m != m else a * m + (1.0 - a) * v
        x = p - self._slow[0]
        y = torque - self._slow[1]
        z = (te - self._slow[2]) / self.nominal.torque_per_pa
        prior = self.noise_var / self._slope_var0
        # information (Pa^2) relaxes towards the prior's over the forgetting time, as the level's variance
        self.slope_info += (prior - self.slope_info) * dt / self.forgetting_time
        if abs(z * self.nominal.torque_per_pa) < self.slope_torque_step or self._since_move > self.slope_move_window:
            return
        lo, hi = self.band
        if not 1.0 / hi <= x / z <= 1.0 / lo:
            return  # the pressure did not move as the engine torque asks: something else moved it
        w = dt * self.wc / math.pi  # independent samples per sample of the filtered signals
        info = self.slope_info + w * z * x
        if not (info > 0.1 * prior and math.isfinite(info)):
            return
        new_slope = self.slope + w * z * (y - self.slope * x) / info
        self.slope_info = info
        # pivot the line about the current point: its torque here is what the level has learned
        self.offset += (new_slope - self.slope) * p
        self.slope = new_slope
        self.slope_updates += 1

    def _clip(self) -> float:
        """Hold slope and (apparent) kiss pressure inside their bands; returns the kiss pressure, Pa (as
        clipped: ``offset / slope`` may round past the band's edge)."""
        nom = self.nominal
        lo, hi = self.band
        slope = min(max(self.slope, lo * nom.torque_per_pa), hi * nom.torque_per_pa)
        self.offset *= slope / self.slope
        self.slope = slope
        klo, khi = self.kiss_band
        kiss = min(max(self.offset / slope, klo * nom.kiss_pa), khi * nom.kiss_pa)
        self.offset = kiss * slope
        return kiss
