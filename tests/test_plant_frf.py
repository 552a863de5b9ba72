"""``tools/plant_frf.py``: the nominal plant's linearisation agrees with the converter's own steady
capacity at low frequency and with the compliant model above the driveline mode."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from tcc_shared.physics.converter import CapacityMap
from tcc_shared.physics.params import NominalModel

sys.path.insert(0, str(Path(__file__).parents[1] / "tools"))
import plant_frf


def test_low_frequency_gain_is_the_capacity_maps_slope():
    rpm, slip = 1450.0, 40.0
    A, b, c = plant_frf.linearised_plant(rpm, slip)
    g = plant_frf._frf(A, b, c, (0.3,))[0]
    r = math.pi / 30.0
    cmap = CapacityMap(NominalModel().converter)
    wp, h = rpm * r, 0.5 * r
    slope = (cmap.pump_torque(wp, wp - (slip + 0.5) * r) - cmap.pump_torque(wp, wp - (slip - 0.5) * r)) / (2 * h)
    # quasi-statically the slip settles where the pump torque takes the clutch torque's change
    assert 0.8 / slope < abs(g) < 1.25 / slope
    assert np.cos(np.angle(g)) < -0.99  # more clutch torque, less slip


def test_cli_rejects_bad_input(capsys):
    assert plant_frf.main(["--rpm", "1450,2200", "--slip", "40"]) == 2
    assert "one slip" in capsys.readouterr().err
