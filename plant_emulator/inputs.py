"""What the physical disturbances do to a plant, per step: the one interface every emulated plant takes.

A plant (:class:`plant_emulator.plant.Plant`, :class:`plant_emulator.kfactor.KFactorPlant`) receives a
:class:`PlantInputs` with each :meth:`step` and applies it in its own physics: the events in
:mod:`plant_emulator.events` describe *what* happens (an A/C compressor clutching in, a pothole, a hot
clutch), the plant decides *how* it acts on its own shafts, clutch and hydraulics.  All SI.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class PlantInputs:
    """Physical disturbance inputs held over one plant step.  The defaults are "no disturbance"."""

    engine_torque_delta: float = 0.0
    """N·m added to the engine's mean torque request (tip-in > 0, tip-out < 0).  The ECM knows it: it
    reaches ENGINE_TORQUE through the ECM's own lag and error."""
    pump_load: float = 0.0
    """N·m loading the pump (crank) shaft that no CAN signal reports (accessory drive, A/C clutch-in)."""
    misfire_every: int = 0
    """One missing firing pulse per this many firings (0: none).  The ECM does not report it."""
    output_torque: float = 0.0
    """N·m loading the vehicle side of the driveline, referred to the turbine shaft (a pothole's impulse,
    a trailer snatch); negative drives it."""
    grade_delta: float = 0.0
    """Road grade added to the plant's own, rise over run (0.05 = a 5 % climb)."""
    friction_scale: float = 1.0
    """Clutch friction coefficient relative to the plant's own (temperature, ageing)."""
    friction_slope: float = 0.0
    """Relative change of the clutch friction coefficient per 100 RPM of slip, 1/(100 RPM): mu(s) =
    mu (1 + friction_slope (|s|/100 RPM - 1)), equal to mu at 100 RPM; a negative slope (mu falling as
    slip rises) is negative damping and excites judder."""
    hydraulic_gain: float = 1.0
    """Apply pressure per commanded pressure, relative to the plant's own (solenoid gain drift)."""
    kiss_offset: float = 0.0
    """Pa added to the clutch's kiss (stroke) pressure (return spring, seal drag)."""

    def friction_factor(self, slip_rpm: float) -> float:
        """Friction coefficient factor at ``slip_rpm`` (RPM), never below 0.05."""
        f = self.friction_scale
        if self.friction_slope:
            f *= 1.0 + self.friction_slope * (abs(slip_rpm) / 100.0 - 1.0)
        return f if f > 0.05 else 0.05


NO_INPUTS = PlantInputs()
"""The inputs of an undisturbed step (do not mutate)."""
