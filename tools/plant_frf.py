#!/usr/bin/env python3
"""The plant the loops see, against the model they are designed on: slip per N·m of clutch torque.

    python tools/plant_frf.py [--rpm 1450,2200,3200] [--slip 40,40,25]

The emulator's nominal driveline (:class:`plant_emulator.plant.Plant`: the converter with its torus flow
as a state, (2.1)-(2.4), the compliant driveline and the road load) is linearised by central differences
of its right-hand side (``TorqueConverter.rates_kernel``) at the converter's steady point for each pump
speed and slip, the engine torque held (no firing, no driver), the clutch applied; its frequency response
from clutch torque to slip is printed beside the TCU's design model (:func:`physical_form`, the fixed-flow
linearisation (2.27)-(2.38)) and the margins' compliant model (:func:`tcc_tools.margins.compliant_model`).
An analysis of the nominal plant, not something the TCU runs or is tuned from.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from plant_emulator.plant import Plant, PlantConfig
from tcc_shared.physics.converter import steady_point
from tcc_shared.physics.linear_model import physical_form
from tcc_shared.physics.params import NominalModel
from tcc_tools.margins import compliant_model

RAD_S_PER_RPM = math.pi / 30.0
OMEGAS = (1.0, 3.0, 10.0, 25.0, 60.0)
"""rad/s: below, around and above the designs' 16-28 rad/s crossovers."""


def _frf(A: np.ndarray, B: np.ndarray, C: np.ndarray, omegas: tuple[float, ...]) -> np.ndarray:
    eye = np.eye(A.shape[0])
    return np.array([(C @ np.linalg.solve(1j * w * eye - A, B)).item() for w in omegas])


def linearised_plant(pump_rpm: float, slip_rpm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A, b, c)`` of the nominal plant's state ``(w_p, w_t, w_s, Q, twist, w_v)`` at the converter's
    steady point, input the clutch torque (N·m), output the slip (rad/s)."""
    nominal = NominalModel()
    plant = Plant(PlantConfig(initial_pump_rpm=pump_rpm, initial_slip_rpm=slip_rpm))
    op = steady_point(nominal.converter, pump_rpm * RAD_S_PER_RPM, (pump_rpm - slip_rpm) * RAD_S_PER_RPM)
    x0 = np.array([op.omega_p, op.omega_t, op.omega_s, op.q, op.turbine_torque / plant.k_shaft, op.omega_t])
    w_roll, c_aero, r_wheel, ratio, ratio_eff = plant._road_fixed
    road = (w_roll, c_aero, plant._weight * plant.grade, r_wheel, ratio, ratio_eff)
    pressure = 3.0e5  # Pa: the clutch applied, well above its kiss point

    def rates(x: np.ndarray, p: float) -> np.ndarray:
        f = plant.converter.rates_kernel(p, 0.0, 0.0, plant.k_shaft, plant.c_shaft, road, 0.0, plant._inv_j_vehicle)
        return np.array(f(tuple(x), op.pump_torque)[:6])

    A = np.zeros((6, 6))
    for j in range(6):
        h = 1e-4 * max(abs(x0[j]), 1e-3)
        e = np.zeros(6)
        e[j] = h
        A[:, j] = (rates(x0 + e, pressure) - rates(x0 - e, pressure)) / (2.0 * h)
    per_pa = (rates(x0, pressure + 50.0) - rates(x0, pressure - 50.0)) / 100.0
    torque_per_pa = -per_pa[0] * plant.j_pump  # the clutch loads the pump shaft
    return A, (per_pa / torque_per_pa)[:, None], np.array([[1.0, -1.0, 0.0, 0.0, 0.0, 0.0]])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rpm", default="1450,2200,3200", help="pump speeds, RPM")
    p.add_argument("--slip", default="40,40,25", help="slips, RPM (one per pump speed)")
    args = p.parse_args(argv)
    try:
        rpms = [float(v) for v in args.rpm.split(",")]
        slips = [float(v) for v in args.slip.split(",")]
    except ValueError:
        print("plant_frf: error: --rpm and --slip take comma-separated numbers", file=sys.stderr)
        return 2
    if len(rpms) != len(slips) or not all(600 <= r <= 6000 and 5 <= s <= 500 for r, s in zip(rpms, slips, strict=True)):
        print("plant_frf: error: one slip (5..500 RPM) per pump speed (600..6000 RPM)", file=sys.stderr)
        return 2
    nominal = NominalModel()
    design = physical_form(nominal)
    Ac, Bc, _ = compliant_model(nominal)
    ref = _frf(design.A, design.B, np.array([[1.0, -1.0, 0.0]]), OMEGAS)
    comp = _frf(Ac, Bc, np.array([[1.0, -1.0, 0.0, 0.0, 0.0]]), OMEGAS)
    print("slip per N·m of clutch torque, (rad/s)/(N·m): |G| and phase (deg)")
    print("| pump / slip, RPM | rad/s | plant | design model | compliant model |")
    print("|---|---|---|---|---|")
    for rpm, slip in zip(rpms, slips, strict=True):
        A, b, c = linearised_plant(rpm, slip)
        true = _frf(A, b, c, OMEGAS)
        for w, g, g0, g1 in zip(OMEGAS, true, ref, comp, strict=True):
            cells = " | ".join(f"{abs(v):.3f} ∠{math.degrees(np.angle(v)):.0f}°" for v in (g, g0, g1))
            print(f"| {rpm:.0f} / {slip:.0f} | {w:g} | {cells} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
