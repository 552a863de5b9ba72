"""The metric set's lock-up definition (tcc_tools/metrics.py): the band |slip| < 5 RPM around zero, so a
coast (the converter overrunning, slip far below zero with the clutch open) is not a lock-up, while the
zero crossings into and out of it and a touch of the clutch from above are."""

from __future__ import annotations

import numpy as np
import pytest

from tcc_tools.metrics import LOCKUP_RPM, SLIP_MODE, event_metrics, slip_metrics

DT = 1e-3


def _record(slip: np.ndarray) -> dict[str, np.ndarray]:
    n = len(slip)
    turbine = np.full(n, 1250.0)
    return {
        "t": np.arange(n) * DT,
        "pump_rpm": turbine + slip,
        "turbine_rpm": turbine,
        "target_rpm": np.full(n, 40.0),
        "mode": np.full(n, float(SLIP_MODE)),
        "pressure_cmd_kpa": np.full(n, 100.0),
    }


def _coast_and_touch() -> np.ndarray:
    """40 RPM to 2 s; down to -300 RPM in 0.1 s, held 1 s, back in 0.1 s; at 4 s a 50 ms touch at 2 RPM."""
    t = np.arange(0.0, 5.0, DT)
    slip = np.full_like(t, 40.0)
    down = (t >= 2.0) & (t < 2.1)
    slip[down] = 40.0 - 3400.0 * (t[down] - 2.0)
    slip[(t >= 2.1) & (t < 3.1)] = -300.0
    up = (t >= 3.1) & (t < 3.2)
    slip[up] = -300.0 + 3400.0 * (t[up] - 3.1)
    slip[(t >= 4.0) & (t < 4.05)] = 2.0
    return slip


def test_a_coast_is_not_a_lockup_but_its_zero_crossings_and_a_touch_are():
    slip = _coast_and_touch()
    m = slip_metrics(_record(slip))
    crossing = 2 * LOCKUP_RPM / 3400.0  # s inside the band per crossing at 3400 RPM/s
    assert m["lockup_events"] == 3
    assert m["lockup_time_s"] == pytest.approx(2 * crossing + 0.05, abs=3 * DT)
    assert m["min_slip_rpm"] == pytest.approx(-300.0)
    # the one-sided count (slip < 5 RPM) would have called the whole coast a lock-up
    assert np.sum(slip < LOCKUP_RPM) * DT > 1.0
    (ev,) = event_metrics(_record(slip), [1.9], window=2.5)
    assert ev["lockup_events"] == 3 and ev["lockup_time_s"] == pytest.approx(m["lockup_time_s"], abs=2 * DT)


def test_a_slip_held_inside_the_band_on_either_side_is_one_lockup():
    for level in (-3.0, 3.0):
        slip = np.full(3000, 40.0)
        slip[1500:2500] = level
        m = slip_metrics(_record(slip))
        assert m["lockup_events"] == 1 and m["lockup_time_s"] == pytest.approx(1.0, abs=2 * DT)
