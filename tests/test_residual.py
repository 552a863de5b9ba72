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
from tcu.plausibility import ResidualConfig, ResidualMonitor, clutch_torque_residual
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
    for bad in (-0.1, 1.0, math.nan):
        with pytest.raises(ConfigError, match="clutch_uncertainty"):
            ResidualConfig(clutch_uncertainty=bad)
    with pytest.raises(ConfigError, match="confirm"):
        ResidualConfig(confirm=-0.01)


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


def _weak_clutch(fraction_short, engine_nm, commanded_nm, uncertainty):
    """The monitor on the nominal model's trajectory whose clutch gives ``1 - fraction_short`` of the
    torque the TCU commands (its pressure): the settled pump residual, RPM, and whether it stayed plausible."""
    nominal, xs, _p, _t = _trajectory(n=2000, torque=engine_nm, clutch_nm=commanded_nm * (1.0 - fraction_short))
    clutch = nominal.clutch
    pressure = commanded_nm / (clutch.torque_per_newton * clutch.piston_area) + clutch.spring_force / clutch.piston_area
    monitor = ResidualMonitor(ResidualConfig(clutch_uncertainty=uncertainty), nominal, 1e-3)
    ok = [monitor.plausible(x[0], x[1], pressure, engine_nm, k * 1e-3) for k, x in enumerate(xs)]
    return monitor.residual_rpm()[0], all(ok)


def test_a_weak_clutch_at_full_load_is_plausible_and_a_wound_up_command_is_not():
    """A clutch error is a torque fraction: the pump residual settles at the observer's static gain times
    the missing torque (:func:`clutch_torque_residual`), so at full load a healthy clutch 40 % short crosses
    the fixed bound; the torque-scaled slack admits it.  The same missing torque with the command wound up
    far above the engine torque (what a forged slip makes the TCU do) stays beyond the capped slack."""
    nominal = NominalModel()
    monitor = ResidualMonitor(ResidualConfig(), nominal, 1e-3)
    per_nm_pump, per_nm_turbine = clutch_torque_residual(monitor._ad, monitor._b, monitor._l)
    assert per_nm_pump < 0 < per_nm_turbine  # more clutch torque than modelled slows the pump
    settled, plausible = _weak_clutch(0.4, 350.0, 450.0, ResidualConfig().clutch_uncertainty)
    assert settled == pytest.approx(-per_nm_pump * 0.4 * 450.0, rel=0.02)
    assert settled > ResidualConfig().pump_bound_rpm and plausible
    assert not _weak_clutch(0.4, 350.0, 450.0, 0.0)[1]  # the fixed bound alone: a false alarm
    # the clutch holds the engine's 150 N·m while the command sits at 450: the cap keeps the slack at the
    # torque a clutch 45 % weak could carry against 150 N·m, not the 450 commanded
    assert not _weak_clutch(300.0 / 450.0, 150.0, 450.0, ResidualConfig().clutch_uncertainty)[1]


def test_a_healthy_weak_clutch_at_full_load_does_not_latch_a_sensor_fault(tmp_path):
    """350 N·m held on the K-factor plant, whose clutch gives 27 % less torque per Pa than the TCU's line
    (kiss point 60 kPa): the clutch torque missing during the engagement is a fraction of a large torque,
    beyond the fixed bound, and a healthy clutch short of capacity is not a sensor fault."""
    import json
    from importlib import resources

    scenario = json.loads((resources.files("plant_emulator") / "scenarios" / "hold.json").read_text())
    scenario.update(name="full-load", engine_torque=[[0.0, 350.0]], initial_pump_rpm=2500, duration=4.0)
    path = tmp_path / "full_load.json"
    path.write_text(json.dumps(scenario))
    res = run_closed_loop(RunSpec(controller="idobc", scenario=str(path), plant="kfactor"), keep_nodes=True)
    assert res.tcu is not None and res.tcu.residual is not None
    assert res.metrics["failsafe_entries"] == 0 and not res.tcu.residual_latched
    assert res.tcu.residual.peak_rpm[0] > ResidualConfig().pump_bound_rpm  # beyond the fixed bound: the slack held


def test_a_residual_beyond_its_bound_is_implausible_only_once_it_has_stayed_there_for_confirm():
    """A clutch 40 % short at 450 N·m commanded, no torque slack: the pump residual crosses its fixed
    bound and stays beyond; the samples stay plausible for ``confirm`` after the crossing and are
    implausible from then on."""
    nominal, xs, _p, _t = _trajectory(n=2000, torque=350.0, clutch_nm=450.0 * 0.6)
    clutch = nominal.clutch
    pressure = 450.0 / (clutch.torque_per_newton * clutch.piston_area) + clutch.spring_force / clutch.piston_area
    cfg = ResidualConfig(clutch_uncertainty=0.0)
    monitor = ResidualMonitor(cfg, nominal, 1e-3)
    crossed = first_alarm = math.nan
    for k, x in enumerate(xs):
        now = k * 1e-3
        ok = monitor.plausible(x[0], x[1], pressure, 350.0, now)
        if math.isnan(crossed) and not math.isnan(monitor.beyond_since):
            crossed = monitor.beyond_since
        if not ok and math.isnan(first_alarm):
            first_alarm = now
        if not math.isnan(first_alarm):
            assert not ok  # beyond for good: every later sample is implausible
    assert crossed < first_alarm
    assert first_alarm - crossed == pytest.approx(cfg.confirm, abs=1.5e-3)


def test_a_driveline_transient_at_low_engine_speed_does_not_latch_a_sensor_fault():
    """A 150 N·m tip-in in 0.1 s at ~690 RPM: the clutch nearly locks and the driveline's shuffle, which
    the rigid model lacks, takes the turbine residual beyond its bound for a few ms -- shorter than
    ``confirm``, while a forgery keeps it beyond for seconds."""
    res = run_closed_loop(
        RunSpec(controller="dopc", scenario="low_rpm", duration=5.0, disturbances=("tipin:delta=150,rise=0.1",)),
        keep_nodes=True,
    )
    assert res.tcu is not None and res.tcu.residual is not None
    assert res.metrics["failsafe_entries"] == 0 and res.tcu.counters.residual_alarms == 0
    assert res.tcu.residual.peak_rpm[1] > ResidualConfig().turbine_bound_rpm  # beyond the bound, not confirmed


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
