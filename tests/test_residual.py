"""Residual-based plausibility (issue #16 item 4, tcu/plausibility.py): the calibrated bound gives no
alarm on fault-free runs, the monitor's per-sample arithmetic is the model's, and its configuration is
validated.  The forge-ramp detection is in tests/attack/test_attacks.py.

Calibration (BENCHMARKS.md, "Reliability and security"): ``python tests/test_residual.py`` runs the whole fault-free
set sequentially and prints the largest residual per run (about 8 CPU-minutes).
"""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np
import pytest

from tcc_shared.errors import ConfigError
from tcc_shared.physics.linear_model import discretize, physical_form
from tcc_shared.physics.params import NominalModel
from tcc_shared.units import RAD_S_PER_RPM
from tcc_tools.physical_study import CONDITIONS, STUDY_SET
from tcc_tools.runner import RunSpec, run_closed_loop
from tcu.plausibility import ResidualConfig, ResidualMonitor
from tcu.service import TcuConfig

CONTROLLERS = ("idobc", "ddobc", "dopc", "pi")


def hold(condition: str, disturbance: str, controller: str = "idobc", seed: int = 0) -> RunSpec:
    c = CONDITIONS[condition]
    return RunSpec(
        controller=controller,
        seed=seed,
        scenario="hold",
        mismatch_pct=c["mismatch_pct"],
        plant=c["plant"],
        disturbances=(*c["extra"], *STUDY_SET[disturbance]),
    )


def calibration_set():
    """(label, spec): every STUDY_SET disturbance on every condition (idobc; all four controllers on the
    nominal plant), seeds 0-1, plus the thesis, cruise and tipout scenarios with all four controllers."""
    for cond in CONDITIONS:
        for dist in STUDY_SET:
            for ctrl in CONTROLLERS if cond == "nominal" else ("idobc",):
                for seed in (0, 1):
                    yield f"hold/{cond}/{dist}/{ctrl}/{seed}", hold(cond, dist, ctrl, seed)
    for sc in ("thesis", "cruise", "tipout"):
        for ctrl in CONTROLLERS:
            for seed in (0, 1):
                yield f"{sc}/{ctrl}/{seed}", RunSpec(controller=ctrl, seed=seed, scenario=sc)


# the worst cells of the calibration (largest pump or turbine residual), and the thesis scenario with the
# random disturbance the fault tests use (level 25 %)
CI_SUBSET = [
    ("clutch-30 grade", hold("clutch-30", "grade")),
    ("kfactor friction", hold("kfactor", "friction")),
    ("kfactor misfire", hold("kfactor", "misfire")),
    ("mismatch30 accessory (10 lock-ups)", hold("mismatch30", "accessory")),
    ("tipout ddobc", RunSpec(controller="ddobc", seed=0, scenario="tipout")),
    ("tipout idobc seed 1", RunSpec(controller="idobc", seed=1, scenario="tipout")),
    ("thesis 25 %", RunSpec(controller="idobc", level_pct=25.0, seed=0)),
]


def peaks(spec: RunSpec) -> tuple[list[float], Any]:
    res = run_closed_loop(spec, keep_nodes=True)
    assert res.tcu is not None and res.tcu.residual is not None  # on by default
    return res.tcu.residual.peak_rpm, res


@pytest.mark.parametrize(("label", "spec"), CI_SUBSET, ids=[c[0] for c in CI_SUBSET])
def test_no_residual_alarm_on_the_worst_fault_free_runs(label, spec):
    """Pass: 0 alarms, 0 fail-safe entries, and the largest residual keeps the calibration's margin
    (the bound is 1.5 x the worst fault-free value; here at least 1.4 x is left)."""
    cfg = ResidualConfig()
    (pump, turbine), res = peaks(spec)
    print(
        f"{label}: residual max pump {pump:.1f} RPM (bound {cfg.pump_bound_rpm}), turbine {turbine:.1f} RPM "
        f"(bound {cfg.turbine_bound_rpm})"
    )
    assert res.tcu.counters.residual_alarms == 0 and res.metrics["failsafe_entries"] == 0
    assert not res.tcu.residual_latched
    assert 0 < pump <= cfg.pump_bound_rpm / 1.4 and 0 < turbine <= cfg.turbine_bound_rpm / 1.4


def test_residual_monitor_is_on_by_default_and_validated():
    assert TcuConfig().residual == ResidualConfig()
    with pytest.raises(ConfigError, match="pump_bound_rpm"):
        ResidualConfig(pump_bound_rpm=0.0)
    with pytest.raises(ConfigError, match="observer_poles"):
        ResidualConfig(observer_poles=(-1.0, 2.0, -3.0))


def _trajectory(monitor_tick=1e-3, n=1500, torque=60.0, clutch_nm=55.0):
    """Speeds of the nominal linear model itself under a constant engine and clutch torque."""
    nominal = NominalModel()
    m = physical_form(nominal)
    Ad, Bd = discretize(m.A, np.hstack([m.B, m.G_w[:, :1], m.e[:, None]]), monitor_tick, "zoh")
    x = np.array([1500.0, 1460.0, 1480.0]) * RAD_S_PER_RPM
    out = []
    for _ in range(n):
        out.append(x.copy())
        x = Ad @ x + Bd[:, 0] * clutch_nm + Bd[:, 1] * torque + Bd[:, 2]
    clutch = nominal.clutch
    pressure = clutch_nm / (clutch.torque_per_newton * clutch.piston_area) + clutch.spring_force / clutch.piston_area
    return nominal, np.array(out), pressure, torque


def test_speeds_the_model_explains_give_no_residual_and_a_forged_ramp_does():
    """The monitor on the nominal model's own trajectory: residual ~0; the same with the turbine reading
    ramped down 100 RPM in 0.5 s (the forgery, without the TCU's reaction to it): the turbine residual
    rises to the ramp rate over the observer's bandwidth (~10 RPM)."""
    nominal, xs, pressure, torque = _trajectory()
    clean = ResidualMonitor(ResidualConfig(), nominal, 1e-3)
    forged = ResidualMonitor(ResidualConfig(), nominal, 1e-3)
    for k, x in enumerate(xs):
        now = k * 1e-3
        drop = 100.0 * RAD_S_PER_RPM * min(max(now - 0.7, 0.0) / 0.5, 1.0)
        assert clean.plausible(x[0], x[1], pressure, torque, now)
        forged.plausible(x[0], x[1] - drop, pressure, torque, now)
    assert max(clean.peak_rpm) < 0.5
    assert 8.0 < forged.peak_rpm[1] < ResidualConfig().turbine_bound_rpm  # alone, a gentle braking's size
    assert math.isfinite(forged.residual_rpm()[1])


def calibrate(out=sys.stdout) -> None:
    """The calibration table: the largest residual per run of :func:`calibration_set`."""
    worst = [0.0, 0.0]
    for label, spec in calibration_set():
        (pump, turbine), res = peaks(spec)
        worst = [max(worst[0], pump), max(worst[1], turbine)]
        print(
            f"{label}\t{pump:.1f}\t{turbine:.1f}\t{res.tcu.counters.residual_alarms}\t{res.metrics['lockup_events']}",
            file=out,
            flush=True,
        )
    print(f"worst\t{worst[0]:.1f}\t{worst[1]:.1f}", file=out)


if __name__ == "__main__":
    calibrate()
