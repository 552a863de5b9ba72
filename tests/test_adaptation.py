"""Clutch adaptation (pure object): the level converges at one pressure, the slope only on moves the
known engine torque causes (not on an unknown load), both bounded, frozen when told not to learn; the
calibration file; the learned calibration reaches the output stage in closed loop."""

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from tcc_shared.errors import ConfigError
from tcc_shared.physics.converter import CapacityMap
from tcc_shared.physics.params import NominalModel
from tcu.controllers.adaptation import GAIN_BAND, KISS_BAND, Calibration, ClutchAdaptation

RPM = math.pi / 30
NOMINAL = NominalModel()
NOM = Calibration(6.0e-4, 50e3)
WP, WT = 1450 * RPM, 1410 * RPM


def _adaptation():
    return ClutchAdaptation(NOM, CapacityMap(NOMINAL.converter), NOMINAL.pump_side_inertia)


def _line(cal, p):
    return cal.torque_per_pa * (p - cal.kiss_pa)


def _drive(ad, true, seconds, learn=True, seed=0, clutch_torque=lambda t: 60.0, unknown=lambda t: 0.0):
    """Steady slip on a clutch ``true``: the clutch transmits ``clutch_torque(t)`` N·m at the pressure that
    needs; the engine supplies it, the pump's fluid torque and ``unknown(t)`` (a load nobody reports, the
    ENGINE_TORQUE signal does not carry it)."""
    rng = np.random.default_rng(seed)
    fluid = ad.map.pump_torque(WP, WT)
    for k in range(round(seconds / 1e-3)):
        t = k * 1e-3
        tc = clutch_torque(t)
        p = true.kiss_pa + tc / true.torque_per_pa
        te = fluid + tc - unknown(t) + rng.normal(0.0, 1.0)
        ad.step(WP + rng.normal(0.0, 0.02), WT, te, p, 1e-3, learn)
    return ad.calibration


def _tipins(t):
    """Known torque moves: 60 N·m with +-25 N·m steps every 0.5 s."""
    return 60.0 + (25.0 if int(t / 0.5) % 2 else -25.0) * (t > 0.5)


@settings(max_examples=10, deadline=None)
@given(st.floats(0.65, 1.45), st.floats(0.7, 1.4), st.integers(0, 10_000))
def test_the_level_converges_at_one_pressure_and_the_slope_stays(gain_ratio, kiss_ratio, seed):
    true = Calibration(gain_ratio * NOM.torque_per_pa, kiss_ratio * NOM.kiss_pa)
    p = true.kiss_pa + 60.0 / true.torque_per_pa
    cal = _drive(_adaptation(), true, 4.0, seed=seed)
    assert _line(cal, p) == pytest.approx(60.0, abs=1.0)
    assert cal.torque_per_pa == NOM.torque_per_pa  # one pressure: no evidence of the slope


@settings(max_examples=8, deadline=None)
@given(st.floats(0.65, 1.45), st.integers(0, 10_000))
def test_the_slope_converges_on_known_torque_moves(gain_ratio, seed):
    true = Calibration(gain_ratio * NOM.torque_per_pa, NOM.kiss_pa)
    ad = _adaptation()
    cal = _drive(ad, true, 10.0, seed=seed, clutch_torque=_tipins)
    assert cal.torque_per_pa == pytest.approx(true.torque_per_pa, rel=0.05)
    assert ad.slope_updates > 0


def test_an_unknown_load_moves_the_level_not_the_slope():
    """The pressure moves (the clutch carries 15 N·m less) with the reported engine torque constant."""
    ad = _adaptation()
    load = lambda t: 15.0 * (t > 2.0)  # noqa: E731
    cal = _drive(ad, NOM, 6.0, clutch_torque=lambda t: 60.0 - load(t), unknown=load)
    assert cal.torque_per_pa == NOM.torque_per_pa
    assert ad.slope_updates == 0
    assert cal.kiss_pa != NOM.kiss_pa  # the apparent kiss carries the load


@pytest.mark.parametrize("event", ["misfire", "accessory"])
def test_closed_loop_an_unreported_load_the_driver_answers_does_not_move_the_slope(event):
    """Misfire or A/C load on the nominal plant: the driver holding the speed raises the engine torque in
    step with the lost torque, so ENGINE_TORQUE is no instrument there: the slope stays within 5 % of
    the nominal."""
    from tcc_tools.runner import RunSpec, run_closed_loop

    res = run_closed_loop(RunSpec(scenario="hold", duration=7.0, disturbances=(event,)), keep_nodes=True)
    assert res.tcu is not None
    assert res.tcu.calibration.torque_per_pa == pytest.approx(NOM.torque_per_pa, rel=0.05)


def test_frozen_when_not_learning_and_when_the_torque_signal_is_invalid():
    ad = _adaptation()
    assert _drive(ad, Calibration(0.7 * NOM.torque_per_pa, NOM.kiss_pa), 1.0, learn=False) == NOM
    ad.step(150.0, 148.0, math.nan, 1.5e5, 1e-3, True)
    assert ad.calibration == NOM


def test_the_level_moves_in_small_steps():
    ad = _adaptation()
    before = ad.offset
    _drive(ad, Calibration(NOM.torque_per_pa, 2.0 * NOM.kiss_pa), 0.1)
    assert abs(ad.offset - before) <= ad.level_rate * 0.1 + 1e-9


@settings(max_examples=10, deadline=None)
@given(st.floats(0.2, 5.0), st.floats(0.2, 4.0), st.floats(-0.8, 0.8), st.floats(-200.0, 200.0))
@example(0.45, 1.7274025592419133, -0.6188245376328666, 30.0)  # offset / slope rounded past 3x the kiss point
def test_stays_within_its_bands_whatever_the_data(gain_ratio, kiss_ratio, correlated, offset):
    """Any clutch, an unreported load that moves with the known torque and a standing one: bounded."""
    true = Calibration(gain_ratio * NOM.torque_per_pa, kiss_ratio * NOM.kiss_pa)
    ad = _adaptation()
    cal = _drive(ad, true, 6.0, clutch_torque=_tipins, unknown=lambda t: offset + correlated * (_tipins(t) - 60.0))
    assert GAIN_BAND[0] * NOM.torque_per_pa <= cal.torque_per_pa <= GAIN_BAND[1] * NOM.torque_per_pa
    assert KISS_BAND[0] * NOM.kiss_pa <= cal.kiss_pa <= KISS_BAND[1] * NOM.kiss_pa


def test_no_error_no_drift():
    """Exactly the nominal clutch, known torque moves included: the estimate stays at the nominal."""
    cal = _drive(_adaptation(), NOM, 6.0, clutch_torque=_tipins)
    assert cal.torque_per_pa == pytest.approx(NOM.torque_per_pa, rel=0.02)
    assert cal.kiss_pa == pytest.approx(NOM.kiss_pa, rel=0.03)


def test_calibration_file_round_trip_and_errors(tmp_path):
    path = tmp_path / "cal.json"
    assert Calibration.load(path, NOM) == NOM  # no file yet: the nominal
    Calibration(4.2e-4, 95e3, 1234).save(path)
    assert Calibration.load(path, NOM) == Calibration(4.2e-4, 95e3, 1234)
    path.write_text('{"torque_per_pa": 1.0, "kiss_kpa": 50}')
    with pytest.raises(ConfigError, match=r"torque_per_pa .* outside"):
        Calibration.load(path, NOM)
    path.write_text('{"torque_per_pa": 6e-4, "kiss_kpa": 500}')
    with pytest.raises(ConfigError, match=r"kiss .* outside"):
        Calibration.load(path, NOM)
    path.write_bytes(b"\x00\xff garbage")
    with pytest.raises(ConfigError, match="not a tcc-hil calibration"):
        Calibration.load(path, NOM)


def test_closed_loop_learns_a_weak_clutch_from_a_tipin_and_the_cli_stores_it(tmp_path, capsys):
    from tcc_tools.study_cli import main

    cal = tmp_path / "clutch.json"
    weak = ["--disturbance", "friction:start=0,end=0.001,scale=0.7"]
    args = ["run", "--scenario", "hold", "--duration", "7", *weak, "--disturbance", "tipin"]
    assert main([*args, "--calibration", str(cal)]) == 0
    learned = Calibration.load(cal, NOM)
    assert learned.torque_per_pa == pytest.approx(0.7 * NOM.torque_per_pa, rel=0.06)
    assert learned.updates > 1000
    assert "clutch calibration" in capsys.readouterr().out
    assert main([*args, "--calibration", str(tmp_path / "missing" / "c.json")]) == 2


def test_closed_loop_without_a_known_torque_move_learns_the_level_only(tmp_path):
    """A held slip on the weak clutch: the line's torque where the clutch runs is learned (the apparent
    kiss point moves), the slope stays nominal."""
    from tcc_tools.runner import RunSpec, run_closed_loop

    res = run_closed_loop(
        RunSpec(scenario="hold", duration=5.0, disturbances=("friction:start=0,end=0.001,scale=0.7",)),
        keep_nodes=True,
    )
    assert res.tcu is not None
    learned = res.tcu.calibration
    assert learned.torque_per_pa == pytest.approx(NOM.torque_per_pa, rel=0.02)
    assert learned.kiss_pa > 1.1 * NOM.kiss_pa


# -- the learned line handed to the loop (tcu.controllers.slip.SlipController) ----------------------------


class _ScriptedAdaptation:
    """Stands in for ClutchAdaptation: returns ``next_cal`` once and holds it, at a given operating pressure."""

    def __init__(self, cal: Calibration, operating_pressure: float) -> None:
        self.calibration = cal
        self.operating_pressure = operating_pressure
        self.next_cal: Calibration | None = None

    def reset(self, cal: Calibration | None = None) -> None:
        pass

    def step(self, wp, wt, te, p, dt, learn):
        if learn and self.next_cal is not None:
            self.calibration, self.next_cal = self.next_cal, None
        return self.calibration


def _held_pair(bumpless: bool, controller: str):
    """Two identical controllers in a held slip; returns them after 0.5 s at the same inputs."""
    from tcu.controllers.slip import ControllerConfig, make_slip_controller

    pair = []
    for _ in range(2):
        c = make_slip_controller(controller, config=ControllerConfig(bumpless_calibration=bumpless))
        c.adaptation = _ScriptedAdaptation(Calibration(NOM.torque_per_pa, NOM.kiss_pa, 1), 150e3)  # type: ignore[assignment]
        c.reset(WP, WT, 150e3, 100.0)
        pair.append(c)
    for _ in range(500):
        for c in pair:
            c.step(WP, WT, WP - WT, 100.0, 1e-3, learn=False)
    return pair


def _after_update(pair, cal: Calibration, steps: int = 300) -> list[tuple[float, float]]:
    """Pressures (Pa) of the pair for ``steps`` ticks after the first one learns ``cal``."""
    learning, reference = pair
    learning.adaptation.next_cal = cal
    out = []
    for _ in range(steps):
        a = learning.step(WP, WT, WP - WT, 100.0, 1e-3, learn=True).pressure
        b = reference.step(WP, WT, WP - WT, 100.0, 1e-3, learn=False).pressure
        out.append((a, b))
    return out


@pytest.mark.parametrize("controller", ["idobc", "ddobc", "dopc", "pi"])
def test_a_learned_level_makes_no_pressure_step_and_waits_for_the_next_engagement(controller):
    """A level update of 12 N·m (kiss +20 kPa at the operating pressure): bumpless, the pressures of the
    learning controller and of one that learned nothing stay equal tick for tick; applied at once, the
    learning one's pressure moves towards the new line's.  After a reset the whole line is in use."""
    shifted = Calibration(NOM.torque_per_pa, NOM.kiss_pa + 20e3, 2)
    for a, b in _after_update(_held_pair(True, controller), shifted):
        assert a == pytest.approx(b, abs=1e-6)
    moved = _after_update(_held_pair(False, controller), shifted)
    assert moved[0][0] == moved[0][1]  # the line changes after this tick's pressure
    assert max(a - b for a, b in moved[:10]) > 15e3  # then the request maps through the new line
    pair = _held_pair(True, controller)
    _after_update(pair, shifted, steps=5)
    learning = pair[0]
    assert learning.handover_torque == pytest.approx(-NOM.torque_per_pa * 20e3)
    learning.reset(WP, WT, learning.stage.pressure, 100.0)
    assert learning.handover_torque == 0.0
    assert learning.stage.p_stroke == shifted.kiss_pa


def test_a_slope_update_acts_at_once_and_hands_nothing_over_at_its_pivot():
    """A slope 20 % lower pivoting about the operating pressure: the line's torque there is unchanged, so
    nothing is handed over, and the commanded pressure (above the pivot) rises at once -- the weaker
    clutch needs more pressure for the torque of the excursion."""
    pair = _held_pair(True, "pi")
    pivot = 110e3  # the operating pressure, 40 kPa below the commanded 150 kPa
    pair[0].adaptation.operating_pressure = pivot
    k = 0.8 * NOM.torque_per_pa
    pivoted = Calibration(k, pivot - NOM.torque_per_pa * (pivot - NOM.kiss_pa) / k, 2)
    after = _after_update(pair, pivoted, steps=3)
    assert pair[0].handover_torque == pytest.approx(0.0, abs=1e-9)
    assert after[2][0] > after[2][1] + 5e3  # 40 kPa x 20 % = 10 kPa more, less the loop's answer


def test_closed_loop_the_learned_level_leaves_no_steady_error_on_the_kfactor_plant(monkeypatch):
    """On the K-factor plant the TCU's map is off, so the level has much to learn in the first second of
    slip.  Applied at once, its convergence is a ramp inside the loop and leaves the PI a mean slip error
    of more than 2 RPM from 2 s after SLIP entry; handed over at the next engagement, less than 1 RPM."""
    import functools

    import tcc_tools.runner as runner
    from tcu.controllers.slip import ControllerConfig

    spec = runner.RunSpec(controller="pi", scenario="hold", duration=4.0, plant="kfactor", disturbances=("tipin",))
    bumpless = runner.run_closed_loop(spec).metrics["steady_mean_rpm"]
    monkeypatch.setattr(runner, "ControllerConfig", functools.partial(ControllerConfig, bumpless_calibration=False))
    at_once = runner.run_closed_loop(spec).metrics["steady_mean_rpm"]
    assert abs(bumpless) < 1.0
    assert abs(at_once) > 2.0


@pytest.mark.parametrize("controller", ["idobc", "ddobc"])
def test_closed_loop_a_light_load_below_the_learned_kiss_point_keeps_the_observers_loop(controller, tmp_path):
    """At 2200 RPM and 80 RPM of slip on a 30 %-mismatched plant the engine gives ~10 N·m and the clutch
    ~6 N·m at ~52 kPa, while the TCU's K-factor map is off by more than that: the level learns an apparent
    kiss point near 83 kPa, above the pressure the clutch runs at.  With the line flat below it, the
    observers lost the pressure's effect and the slip sank ~17 RPM below its target for seconds (5 Hz-LP
    RMS 4.6 / 3.8 RPM); with the line linear down to the nominal kiss point, the hold is as without
    adaptation."""
    import json

    import plant_emulator
    from tcc_tools.runner import RunSpec, run_closed_loop

    scenario = json.loads((Path(plant_emulator.__file__).parent / "scenarios" / "hold.json").read_text())
    scenario.update(name="light-load", initial_pump_rpm=2200, initial_slip_rpm=250, slip_target=[[0.0, 80]])
    path = tmp_path / "light-load.json"
    path.write_text(json.dumps(scenario))
    r = run_closed_loop(RunSpec(controller=controller, scenario=str(path), mismatch_pct=30, seed=11), keep_nodes=True)
    assert r.tcu is not None
    assert r.tcu.calibration.kiss_pa > 1.4 * 50e3  # the case: an apparent kiss point far above the nominal
    assert r.metrics["steady_rms_lp_rpm"] < 1.0
    assert abs(r.metrics["steady_mean_rpm"]) < 0.3
