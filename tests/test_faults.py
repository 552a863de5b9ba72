"""Fault injection on the virtual bus (lockstep), each with its pass criterion stated."""

import json
import random
import re
from pathlib import Path

import can
import numpy as np
import pytest

from tcc_shared.contract.codec import Classification, Receiver, Transmitter
from tcc_tools.runner import RunSpec, run_closed_loop


def run(faults, level=25.0, controller="idobc"):
    return run_closed_loop(RunSpec(controller=controller, level_pct=level, seed=0, faults=faults), keep_nodes=True)


def test_loss10_no_lockup_no_false_failsafe():
    """Pass: 10 % random loss + 5-frame bursts, 25 % disturbance: no false fail-safe; lock-ups no worse
    than without loss (at 25 % the disturbance itself causes some, see README)."""
    base = run_closed_loop(RunSpec(controller="idobc", level_pct=25.0, seed=0)).metrics
    m = run("loss10").metrics
    print(
        f"loss10: RMS {m['rms_error_rpm']:.2f} RPM (no loss {base['rms_error_rpm']:.2f}), lock-ups {m['lockup_events']}"
    )
    assert m["false_failsafe_events"] == 0 and m["failsafe_entries"] == 0
    assert m["lockup_events"] <= base["lockup_events"] + 1
    assert m["tracking_rms_rpm"] < base["tracking_rms_rpm"] + 1.0


def test_sensor_stop_reaches_zero_pressure_within_80ms_and_recovers_without_step():
    res = run("sensor-stop", level=0.0)
    m = res.metrics
    print(f"sensor-stop: failsafe_reaction_ms = {m['failsafe_reaction_ms']:.0f}")
    assert m["failsafe_reaction_ms"] <= 80.0
    assert m["failsafe_entries"] == 1 and m["false_failsafe_events"] == 0
    t, p, mode = res.data["t"], res.data["pressure_cmd_kpa"], res.data["mode"]
    p = p[np.isfinite(p)]
    assert np.max(np.abs(np.diff(p))) <= 100e5 * 1e-3 / 1e3 + 0.1  # never beyond the 100 bar/s rate limit (kPa/ms)
    assert mode[-1] == 2 and np.any((t > 7.0) & (mode == 4))  # back in SLIP after FAIL_SAFE


@pytest.mark.parametrize(
    ("faults", "kind", "cls"),
    [
        ("corrupt", "corrupt", "WRONG_CRC"),
        ("replay", "replay", "WRONG_SEQUENCE"),
        ("forge", "forge_command", "FOREIGN_TX"),
        ("flood-zero", "flood_zero", "UNKNOWN_ID"),
        ("flood-random", "flood_random", "UNKNOWN_ID"),
        ("error-frames", "error_frames", "ERROR_FRAME"),
    ],
)
def test_every_injected_frame_is_rejected_and_counted(faults, kind, cls):
    res = run(faults)
    m = res.metrics
    assert m["injected_faults"][kind] > 0
    assert m["rejected_frames"] == {cls: m["injected_faults"][kind]}
    if faults == "forge":
        assert res.tcu is not None and res.tcu.counters.foreign_commands == m["injected_faults"][kind]
    if faults.startswith("flood"):
        assert m["false_failsafe_events"] == 0  # the TCU kept ticking and controlling through the flood
        assert res.tcu is not None and res.tcu.counters.ticks == 10_000


def test_delay_and_jitter_reorder_frames_which_are_rejected_without_failsafe():
    """Pass: 3 ms late + 0-3 ms jitter: reordered frames are rejected (WRONG_SEQUENCE), no fail-safe."""
    m = run("delay", level=10.0).metrics
    assert m["injected_faults"]["delay"] == 5000
    assert m["rejected_frames"].get("WRONG_SEQUENCE", 0) > 0 and m["failsafe_entries"] == 0
    assert m["lockup_events"] == 0


def test_tooth_count_glitches_are_held_and_counted():
    m = run("glitch", level=10.0).metrics
    assert m["implausible_samples"] == m["injected_faults"]["glitch"] == 10
    assert m["failsafe_entries"] == 0 and m["lockup_events"] == 0


def test_sensor_dropout_to_zero_drives_the_safe_state():
    m = run("dropout", level=10.0).metrics
    assert m["failsafe_entries"] == 1 and m["false_failsafe_events"] == 0
    assert m["lockup_events"] == 0  # nor on the re-engagement after it


def test_stale_values_behind_a_valid_counter_drive_the_safe_state():
    """Pass: frozen values (valid counter and CRC, so E2E sees nothing) are caught by the stale rule:
    one fail-safe entry, at most 80 ms after the values froze, and no lock-up."""
    res = run("stale", level=10.0)
    m = res.metrics
    print(f"stale: failsafe_reaction_ms = {m['failsafe_reaction_ms']:.0f}")
    assert m["injected_faults"]["stale"] == 500
    assert m["rejected_frames"] == {} and m["failsafe_entries"] == 1 and m["false_failsafe_events"] == 0
    assert res.tcu is not None and res.tcu.counters.stale_samples > 0
    assert m["failsafe_reaction_ms"] <= 80.0 and m["lockup_events"] == 0


def test_forged_sensor_frames_with_a_correct_crc_are_stopped_by_sequence_or_plausibility():
    """Pass: a foreign node's SPEED_SENSORS frames (correct CRC, its own counter) claiming 2500 RPM of
    slip: E2E rejects those whose counter does not fit the sequence, the plausibility rules hold the
    ones that happen to fit (E2E is not authentication); no fail-safe, no lock-up, tracking within
    0.5 RPM of the fault-free run."""
    base = run_closed_loop(RunSpec(controller="idobc", level_pct=10.0, seed=0)).metrics
    m = run("forge-sensor", level=10.0).metrics
    forged = m["injected_faults"]["forge_sensor"]
    print(f"forge-sensor: {forged} forged, rejected {m['rejected_frames']}, held {m['implausible_samples']}")
    assert forged == 500
    assert m["rejected_frames"].get("WRONG_SEQUENCE", 0) > 0 and m["implausible_samples"] > 0
    assert sum(m["rejected_frames"].values()) + m["implausible_samples"] >= forged
    assert m["failsafe_entries"] == 0 and m["lockup_events"] == 0
    assert m["tracking_rms_rpm"] < base["tracking_rms_rpm"] + 0.5


def test_a_frozen_alive_counter_is_no_new_data():
    """Pass: the speed frames' counter stops (CRC valid): every repeat is rejected as REPEATED, the data
    turns invalid and the TCU reaches zero pressure within 80 ms; the one frame after the fault, whose
    counter jumps, is WRONG_SEQUENCE and the sequence resynchronises."""
    m = run("frozen-counter", level=10.0).metrics
    print(f"frozen-counter: failsafe_reaction_ms = {m['failsafe_reaction_ms']:.0f}, {m['rejected_frames']}")
    assert m["rejected_frames"]["REPEATED"] == m["injected_faults"]["frozen_counter"] - 1
    assert m["rejected_frames"].get("WRONG_SEQUENCE", 0) <= 1
    assert m["failsafe_entries"] == 1 and m["failsafe_reaction_ms"] <= 80.0 and m["lockup_events"] == 0


def test_missing_teeth_in_the_reluctor_are_held_without_failsafe():
    """Pass: two broken teeth on the turbine wheel (the plant's reluctor model, not the frames): every
    revolution's low readings are rejected as implausible steps and counted; no fail-safe, no lock-up,
    tracking no worse than 0.5 RPM over the fault-free run."""
    base = run_closed_loop(RunSpec(controller="idobc", level_pct=10.0, seed=0)).metrics
    res = run("missing-teeth", level=10.0)
    m = res.metrics
    revolutions = m["injected_faults"]["missing_teeth"] / 2
    print(f"missing-teeth: {revolutions:.0f} revolutions, {m['implausible_samples']} implausible samples")
    assert revolutions > 80  # 5 s at ~1300 RPM
    assert m["implausible_samples"] >= revolutions  # each missing edge spoils at least one sample
    assert m["failsafe_entries"] == 0 and m["lockup_events"] == 0
    assert m["tracking_rms_rpm"] < base["tracking_rms_rpm"] + 0.5


def test_reluctor_open_circuit_drives_the_safe_state():
    """Pass: the turbine sensor goes open: its capture unit holds the last period for its 50 ms stall
    timeout, then reads 0; the TCU reaches zero pressure within 80 ms of the open circuit, no lock-up."""
    m = run("sensor-open", level=10.0).metrics
    print(f"sensor-open: failsafe_reaction_ms = {m['failsafe_reaction_ms']:.0f}")
    assert m["injected_faults"]["sensor_open"] > 0
    assert m["failsafe_entries"] == 1 and m["false_failsafe_events"] == 0
    assert m["failsafe_reaction_ms"] <= 80.0 and m["lockup_events"] == 0


def test_spurious_reluctor_edges_are_held_and_counted():
    """Pass: a spurious crank-wheel edge every 0.25 s from 5 s: 20 injected; the TCU rejects the
    readings they spoil (some fall between two samples and spoil none), no fail-safe, no lock-up."""
    m = run("tooth-glitch", level=10.0).metrics
    assert m["injected_faults"]["tooth_glitch"] == 20
    assert 10 <= m["implausible_samples"] <= 2 * 20
    assert m["failsafe_entries"] == 0 and m["lockup_events"] == 0


def test_faults_in_a_scenario_file_are_applied(tmp_path):
    """The scenario format carries faults too: a file with a sensor and a frame fault injects both."""
    raw = json.loads((Path(__file__).parents[1] / "plant_emulator" / "scenarios" / "cruise.json").read_text())
    raw["faults"] = [
        {"kind": "missing_teeth", "sensor": "turbine", "teeth": [3], "start": 2.0},
        {"kind": "corrupt", "pct": 1.0, "start": 2.0},
    ]
    path = tmp_path / "faulty.json"
    path.write_text(json.dumps(raw))
    m = run_closed_loop(RunSpec(controller="ddobc", level_pct=0.0, seed=2, scenario=str(path))).metrics
    assert m["injected_faults"]["missing_teeth"] > 0 and m["injected_faults"]["corrupt"] > 0
    assert m["rejected_frames"] == {"WRONG_CRC": m["injected_faults"]["corrupt"]}
    assert m["failsafe_entries"] == 0 and m["lockup_events"] == 0


@pytest.mark.parametrize(
    ("spec", "needle"),
    [
        ({"kind": "teleport"}, "unknown fault kind 'teleport'"),
        ({"kind": "missing_teeth", "sensor": "cam"}, "sensor must be one of"),
        ({"kind": "missing_teeth", "teeth": [99]}, "outside 0..39"),
        ({"kind": "drop", "pct": float("nan")}, "'pct' must be a finite number"),
    ],
)
def test_bad_fault_specs_are_config_errors(spec, needle):
    from plant_emulator.scenario import load_scenario
    from plant_emulator.service import EmulatorConfig, EmulatorCore
    from tcc_shared.contract.codec import Contract
    from tcc_shared.errors import ConfigError

    with pytest.raises(ConfigError, match=re.escape(needle)):
        EmulatorCore(EmulatorConfig(scenario=load_scenario("cruise"), faults=(spec,)), Contract())


def test_bus_off_indications_drive_the_safe_state():
    m = run("bus-off", level=10.0).metrics
    assert m["rejected_frames"] == {"ERROR_FRAME": m["injected_faults"]["error_frames"]} and m["failsafe_entries"] == 1


def test_memory_stays_bounded_under_a_flood():
    import tracemalloc

    def peak(faults):
        tracemalloc.start()
        m = run_closed_loop(RunSpec(controller="pi", level_pct=0.0, seed=0, duration=6.5, faults=faults)).metrics
        p = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return p, m

    base, _ = peak(None)
    flood, m = peak("flood-zero")
    print(
        f"peak traced memory: {base / 1e6:.1f} MB without faults, {flood / 1e6:.1f} MB with "
        f"{m['injected_faults']['flood_zero']} flood frames"
    )
    assert m["injected_faults"]["flood_zero"] > 4000
    assert flood < 1.2 * base


def test_a_million_random_and_mutated_frames_are_all_classified(contract):
    rng = random.Random(5)
    rx = Receiver(contract, "TCU")
    tx = Transmitter(contract, ["SPEED_SENSORS", "ENGINE_TORQUE", "TESTER_REQUEST"])
    good = [tx.frame(n, {}) for n in ("SPEED_SENSORS", "ENGINE_TORQUE", "TESTER_REQUEST") for _ in range(15)]
    n = 1_000_000
    for i in range(n):
        if i % 2:
            base = rng.choice(good)
            data = bytearray(base.data)
            for _ in range(rng.randrange(1, 4)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            msg = can.Message(
                arbitration_id=base.arbitration_id,
                data=bytes(data[: rng.randrange(len(data) + 1)]),
                is_extended_id=False,
            )
        else:
            ext = rng.random() < 0.2
            size = rng.randrange(9)
            msg = can.Message(
                arbitration_id=rng.randrange(0x20000000 if ext else 0x800),
                is_extended_id=ext,
                data=bytes(rng.randrange(256) for _ in range(size)),
                is_remote_frame=rng.random() < 0.01,
            )
        rx.receive(msg, i * 1e-4)
    assert sum(rx.counts.values()) == n
    assert all(isinstance(c, Classification) for c in rx.counts)


def test_injector_node_interrupted_returns_what_it_injected(contract):
    """Ctrl-C ends an open-ended injector run (no --duration): the node returns its counts, not the
    KeyboardInterrupt, so `tcc-study inject` can print them.  Fails if the interrupt escapes."""
    from collections import Counter

    from plant_emulator.faults import run_injector_node

    class InterruptedBus:
        calls = 0

        def recv(self, timeout=None):
            self.calls += 1
            if self.calls > 3:
                raise KeyboardInterrupt
            return None

        def send(self, msg):
            pass

    counts = run_injector_node("flood-random", InterruptedBus(), contract, seed=0, duration=None)
    assert isinstance(counts, Counter)
