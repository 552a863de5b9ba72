"""The TCU's configuration (:class:`TcuConfig`: plausibility constants, engagement, learning gate, the
controller's) and its diagnostic counters (:class:`TcuCounters`), shared by the core's pieces."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from tcc_shared.contract.codec import ValidityPolicy
from tcc_shared.contract.secoc import KeyRing
from tcc_shared.errors import ConfigError
from tcc_shared.physics.params import NominalModel
from tcc_shared.units import RAD_S_PER_RPM, RPM_PER_RAD_S
from tcu.controllers.adaptation import Calibration
from tcu.controllers.slip import CONTROLLERS, ControllerConfig
from tcu.faults import Fault
from tcu.plausibility import ResidualConfig
from tcu.thermal import ThermalConfig


@dataclass(frozen=True)
class TcuConfig:
    """Everything the TCU core needs, validated once at the entry point.  SI inside."""

    controller: str = "idobc"
    slip_target: float | None = None
    """rad/s; when set it overrides the tester's target."""
    always_enabled: bool = False
    """Slip control without a tester request (``--no-tester``)."""
    tick: float = 1e-3
    engage_rate: float = 5e5
    """ENGAGING pressure ramp, Pa/s (5 bar/s)."""
    release_rate: float = 60e5
    """OPEN / FAIL_SAFE pressure ramp to zero, Pa/s (60 bar/s: 1.7 bar lock pressure gone in 28 ms)."""
    entry_margin: float = 100.0 * RAD_S_PER_RPM
    """ENGAGING hands over to SLIP once the predicted slip < target + this, rad/s."""
    entry_lead: float = 0.05
    """ENGAGING predicts the slip this far ahead (s) from its filtered rate of change, to hand over before
    the apply pressure, which lags its command by the circuit's response time, pulls the slip through the
    target.  A calibration of the TCU's own hydraulics, not of the plant: about twice the apply circuit's
    lag plus dead time."""
    entry_target_rate: float = 400.0 * RAD_S_PER_RPM
    """On entering SLIP the controller's target starts at the measured slip and moves to the tester's at
    this rate, rad/s^2 (400 RPM/s): a reference ramp instead of a step of up to ``entry_margin``, which
    drives a controller's proportional action into a pressure jump and the slip through its target."""
    entry_pressure_max: float = 4e5
    """ENGAGING also hands over at this pressure, Pa, whatever the slip."""
    recovery_time: float = 0.1
    """Valid, plausible input needed before leaving FAIL_SAFE, s."""
    max_reverse_slip_rpm: float = 200.0
    """Turbine faster than pump by more than this (RPM) is implausible in drive (:mod:`tcu.rx_checks`)."""
    drive_torque_min: float = 40.0
    """Engine torque (N·m) at and above which the engine drives the pump."""
    reverse_slip_settle: float = 0.5
    """Drive lasting this long (s) before a reverse slip counts as implausible: a tip-in's settling time."""
    max_accel: float = 5000.0
    """Largest plausible shaft acceleration, rad/s^2 (firing pulses reach ~500 rad/s^2)."""
    implausible_after: int = 3
    dropout_rpm: float = 300.0
    stale_after: float = 0.04
    """A speed value unchanged this long (s) or longer may be frozen (see ``stale_moved_rpm``)."""
    stale_min_rpm: float = 300.0
    """... above this speed (RPM); a shaft at rest reads a constant 0."""
    stale_moved_rpm: float = 2.0
    """... and is frozen once the model says the shaft moved this far (RPM: 8 steps of 0.25) since the value
    last changed; the bound grows with time (:class:`~tcu.plausibility.FreezeMonitor`)."""
    learn_after: float = 1.0
    """The clutch adaptation learns from this long (s) after entering SLIP, in a held slip only."""
    learn_band_rpm: float = 30.0
    """... while the measured slip is within this of the target (RPM: the firing ripple is ~+-15)."""
    nominal: NominalModel = field(default_factory=NominalModel)
    control: ControllerConfig = field(default_factory=ControllerConfig)
    policy: ValidityPolicy = field(default_factory=ValidityPolicy)
    calibration: Calibration | None = None
    """The stored clutch calibration to start from (``--calibration FILE``); None: the nominal clutch."""
    secoc_keys: KeyRing | None = field(default=None, repr=False)
    """SecOC keys (``--secoc-keys FILE``): authenticate the messages the DBC marks; None: E2E only."""
    residual: ResidualConfig | None = field(default_factory=ResidualConfig)
    """Residual-based plausibility (:mod:`tcu.plausibility`), judged in SLIP; on by default, its bounds
    calibrated on the fault-free study (BENCHMARKS.md, "Reliability and security"); None: off."""
    thermal: ThermalConfig | None = field(default_factory=ThermalConfig)
    """Clutch thermal protection (:mod:`tcu.thermal`): the clutch opens while its estimated temperature
    rise is above the limit (``CLUTCH_OVERLOAD``); None: off."""

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:  # a registered or MODULE:CLASS plug-in, or a one-line error
            from tcu.controllers.registry import resolve

            resolve(self.controller)
        for name in (
            "tick",
            "engage_rate",
            "release_rate",
            "entry_margin",
            "entry_lead",
            "entry_target_rate",
            "entry_pressure_max",
            "recovery_time",
            "max_reverse_slip_rpm",
            "drive_torque_min",
            "reverse_slip_settle",
            "max_accel",
            "dropout_rpm",
            "stale_after",
            "stale_min_rpm",
            "stale_moved_rpm",
            "learn_after",
            "learn_band_rpm",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"TCU config: {name} must be a finite positive number, got {v!r}")
        if self.slip_target is not None and not (
            math.isfinite(self.slip_target) and 0 < self.slip_target <= 500 * RAD_S_PER_RPM
        ):
            raise ConfigError(f"slip target must be in (0, 500] RPM, got {self.slip_target * RPM_PER_RAD_S!r}")


@dataclass
class TcuCounters:
    ticks: int = 0
    overruns: int = 0
    failsafe_entries: int = 0
    failsafe_causes: dict[str, int] = field(default_factory=dict)
    """Fail-safe entries by the fault flag(s) that caused them."""
    implausible_samples: int = 0
    stale_samples: int = 0
    """Samples rejected because a speed value stayed put while the model says its shaft moved (frozen; a
    subset of ``implausible_samples``)."""
    foreign_commands: int = 0
    tx_failures: int = 0
    output_gaps: int = 0
    """Ticks that came later than the actuator's command timeout (a stall): the clutch had released."""
    flood_windows: int = 0
    """Receive windows in which one of the TCU's receive IDs was flooded with rejected frames."""
    residual_alarms: int = 0
    """Samples whose model residual was beyond its bound for ``ResidualConfig.confirm`` or longer (a subset
    of ``implausible_samples``)."""
    clutch_overloads: int = 0
    """Times the clutch thermal model opened the clutch (:mod:`tcu.thermal`)."""

    def count_failsafe(self, causes: Fault) -> None:
        """One fail-safe entry, by the fault flag(s) that caused it."""
        self.failsafe_entries += 1
        key = "|".join(f.name or "" for f in Fault if f and f in causes)
        self.failsafe_causes[key] = self.failsafe_causes.get(key, 0) + 1
