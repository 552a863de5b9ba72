"""Attack suite (issue #16): each case an adversary or a clumsy user tried, with its expected outcome.

Closed-loop cases run in lockstep (deterministic per seed); SecOC cases use a throw-away key ring.
"""

import dataclasses
import itertools
import json
import math
import random
import subprocess
import sys

import can
import pytest

import tcc_tools.runner as runner
from plant_emulator.service import EmulatorCore
from tcc_shared.contract.codec import Classification, Receiver, Transmitter
from tcc_shared.contract.secoc import KeyRing, load_keys
from tcc_shared.errors import ScenarioError
from tcc_tools.runner import RunSpec, run_closed_loop
from tcu.service import TccState, TcuConfig, TcuCore

KEYS = KeyRing({i: bytes([i]) * 16 for i in (1, 2, 3, 4)})


@pytest.fixture
def secoc(monkeypatch):
    """run_closed_loop with both nodes holding the SecOC keys."""
    build = runner.build_nodes

    def with_keys(spec, contract):
        tcu, emu = build(spec, contract)
        tcu = TcuCore(dataclasses.replace(tcu.config, secoc_keys=KEYS), contract)
        emu = EmulatorCore(dataclasses.replace(emu.config, secoc_keys=KEYS), contract)
        return tcu, emu

    monkeypatch.setattr(runner, "build_nodes", with_keys)

    class PlainRecorder(runner.Recorder):
        """The study recorder decodes DBC payloads: hand it each frame without its SecOC trailer."""

        def feed(self, msg):
            spec = self.contract.by_id.get(msg.arbitration_id) if hasattr(self, "contract") else None
            if spec is not None and spec.secoc_key_id is not None and len(msg.data) == spec.secoc_length:
                msg = can.Message(
                    arbitration_id=msg.arbitration_id,
                    data=bytes(msg.data[: spec.length]),
                    is_extended_id=False,
                    timestamp=msg.timestamp,
                    is_rx=msg.is_rx,
                )
            return super().feed(msg)

    monkeypatch.setattr(runner, "Recorder", PlainRecorder)


def run(faults, **kw):
    spec = RunSpec(controller="idobc", level_pct=10.0, seed=0, faults=faults, **kw)
    return run_closed_loop(spec, keep_nodes=True)


# -- 1. stall, then burst ------------------------------------------------------------------------------


def _speed_frames(tx, now, epoch0):
    pump = 1500.0 + 3.0 * math.sin(2 * math.pi * 45 * now)
    turbine = 1450.0 + 1.0 * math.sin(2 * math.pi * 45 * now + 1.0)
    out = [
        tx.frame(
            "SPEED_SENSORS", {"PumpSpeed": pump, "TurbineSpeed": turbine, "PumpSpeedValid": 1, "TurbineSpeedValid": 1}
        ),
        tx.frame("ENGINE_TORQUE", {"EngineTorque": 60.0, "EngineTorqueValid": 1.0}),
    ]
    for m in out:
        m.timestamp = epoch0 + now
    return out


def test_stall_then_burst_frames_are_stale_and_the_tcu_reengages_by_the_ramp(contract):
    """A 200 ms stall in SLIP, then the 200 queued speed frames at once: those older than their 10 ms
    timeout are STALE; the gap exceeds the actuator's 20 ms command timeout, so the TCU starts again from
    zero and re-engages by the ramp; no commanded rise ever exceeds the output stage's rate limit per tick."""
    cfg = TcuConfig(controller="idobc", always_enabled=True, slip_target=50 * math.pi / 30)
    core = TcuCore(cfg, contract)
    epoch0 = 1.7e9
    core.set_frame_epoch(epoch0)
    tx = Transmitter(contract, ["SPEED_SENSORS", "ENGINE_TORQUE"])
    cmd = contract.spec("TCC_COMMAND")
    pressures = []

    def tick(now):
        for m in core.tick(now):
            if m.arbitration_id == cmd.frame_id:
                pressures.append(cmd.decode(m.data)["ClutchPressureCmd"])

    k = 0
    for k in range(400):
        for m in _speed_frames(tx, k * 1e-3, epoch0):
            core.on_frame(m, k * 1e-3)
        tick(k * 1e-3)
    assert core.state == TccState.SLIP and core.pressure > 0
    queued = [m for j in range(k + 1, k + 201) for m in _speed_frames(tx, j * 1e-3, epoch0)]
    now = (k + 200) * 1e-3
    for m in queued:
        core.on_frame(m, now)
    tick(now)
    assert core.rx.counts[Classification.STALE] >= 189 + 99  # speed: 10 ms timeout; torque: 100 ms
    # the fresh frames behind the stale ones continue the sender's sequence: the receiver re-synchronises
    # its counter reference, so none of them is a WRONG_SEQUENCE
    assert core.rx.counts[Classification.WRONG_SEQUENCE] == 0
    assert core.counters.output_gaps == 1 and core.state == TccState.OPEN and core.pressure == 0.0
    for j in range(k + 201, k + 1200):
        for m in _speed_frames(tx, j * 1e-3, epoch0):
            core.on_frame(m, j * 1e-3)
        tick(j * 1e-3)
    assert core.state == TccState.SLIP  # re-engaged through ENGAGING
    limit_kpa = core.controller.stage.rate_limit * cfg.tick / 1e3
    rises = [b - a for a, b in itertools.pairwise(pressures)]
    print(f"stall: largest rise {max(rises):.2f} kPa per tick (limit {limit_kpa:.1f})")
    assert max(rises) <= limit_kpa + 0.1


def test_without_a_time_base_no_age_is_judged(contract):
    """Lockstep and tests stamp frames with simulated time or not at all: no frame is STALE."""
    rx = Receiver(contract, "TCU")
    f = Transmitter(contract, ["SPEED_SENSORS"]).frame("SPEED_SENSORS", {}, timestamp=0.0)
    assert rx.receive(f, 100.0) == Classification.OK


# -- 2. validation denial of service -------------------------------------------------------------------


def test_a_bad_frame_after_each_good_one_cannot_starve_validity():
    """Pass: a broken-CRC copy after every genuine TESTER_REQUEST and SPEED_SENSORS frame: all rejected
    and counted, the TCU still engages, no fail-safe, no lock-up."""
    res = run("bad-after-good", scenario="cruise", duration=4.0)
    m = res.metrics
    print(f"bad-after-good: rejected {m['rejected_frames']}, engaged at {m['engaged_at_s']:.2f} s")
    assert m["rejected_frames"] == {"WRONG_CRC": m["injected_faults"]["bad_after"]}
    assert math.isfinite(m["engaged_at_s"]) and m["failsafe_entries"] == 0 and m["lockup_events"] == 0


def test_a_flood_on_the_tcu_receive_ids_is_flagged():
    res = run("flood-inputs", scenario="cruise", duration=7.5)
    tcu = res.tcu
    print(f"flood-inputs without SecOC: {res.metrics['rejected_frames']}, flood windows {tcu.counters.flood_windows}")
    assert tcu.counters.flood_windows > 0


def test_with_secoc_a_flood_on_the_tcu_receive_ids_is_rejected_flagged_and_control_holds(secoc):
    res = run("flood-inputs", scenario="cruise", duration=7.5)
    m, tcu = res.metrics, res.tcu
    print(f"flood-inputs with SecOC: {m['rejected_frames']}, flood windows {tcu.counters.flood_windows}")
    assert m["rejected_frames"] == {"WRONG_MAC": m["injected_faults"]["flood_inputs"]}
    assert tcu.counters.flood_windows > 0
    assert m["failsafe_entries"] == 0 and m["lockup_events"] == 0
    t, mode = res.data["t"], res.data["mode"]
    during = (t >= 5.0) & (t < 7.0)
    assert during.any() and (mode[during] == TccState.SLIP).all()  # control held through the flood


# -- 4. replay and forgery -----------------------------------------------------------------------------


def _replay_accepted(contract, keys, age_ms):
    tx = Transmitter(contract, ["SPEED_SENSORS"], keys)
    rx = Receiver(contract, "TCU", keys=keys)
    sent = []
    accepted = 0
    for k in range(200):
        f = tx.frame("SPEED_SENSORS", {"PumpSpeed": 1500 + k % 7, "TurbineSpeed": 1450, "PumpSpeedValid": 1})
        sent.append(f)
        if k >= 100 and k % 10 == 0:  # the replayed frame arrives just before the genuine one
            accepted += rx.receive(sent[k - age_ms], k * 1e-3).accepted
        rx.receive(f, k * 1e-3)
    return accepted


def test_replays_after_counter_wrap_are_accepted_by_e2e_and_never_by_secoc(contract):
    e2e = sum(_replay_accepted(contract, None, age) > 0 for age in range(1, 73))
    sec = sum(_replay_accepted(contract, KEYS, age) for age in range(1, 73))
    print(f"replay ages 1..72 ms accepted: E2E {e2e} of 72, SecOC {sec} frames")
    assert e2e > 0 and sec == 0


def test_forged_ramp_is_accepted_by_e2e_and_rejected_by_secoc(secoc):
    res = run("forge-ramp", scenario="cruise", duration=8.5)
    m = res.metrics
    print(f"forge-ramp with SecOC: {m['rejected_frames']}, lock-ups {m['lockup_events']}")
    forged = m["injected_faults"]["forge_ramp"]
    assert forged == 3000
    assert m["rejected_frames"] == {"WRONG_MAC": forged}
    assert m["lockup_events"] == 0 and m["failsafe_entries"] == 0


def test_forged_ramp_without_secoc_is_caught_by_the_residual_monitor():
    """E2E accepts every forged frame; the residual monitor (on by default) flags the speeds the model
    cannot explain: IMPLAUSIBLE_SENSOR within 0.65 s of the ramp's onset (the figure: BENCHMARKS.md,
    "Residual calibration"), latched, so the TCU stays in FAIL_SAFE and does not re-engage into the forged
    speeds.  The ramp alone looks like gentle braking; what the monitor can tell apart is the clutch
    lock-up it leads to, too late for the 80 ms FTTI, which SecOC meets."""
    res = run("forge-ramp", scenario="cruise", duration=8.5)
    m, tcu = res.metrics, res.tcu
    t, mode, p = res.data["t"], res.data["mode"], res.data["pressure_cmd_kpa"]
    onset = 5.0
    detected = t[(t >= onset) & (mode == TccState.FAIL_SAFE)][0] - onset
    released = t[(t >= onset) & (p == 0.0)][0] - onset
    print(
        f"forge-ramp, E2E only, residual on: FAIL_SAFE {detected * 1e3:.0f} ms after onset, 0 kPa at "
        f"{released * 1e3:.0f} ms, locked {m['lockup_time_s']:.2f} s, residual peak {tcu.residual.peak_rpm}"
    )
    assert m["injected_faults"]["forge_ramp"] == 3000 and m["rejected_frames"].get("WRONG_CRC", 0) == 0
    assert m["failsafe_entries"] == 1 and tcu.counters.failsafe_causes == {"IMPLAUSIBLE_SENSOR": 1}
    assert tcu.counters.residual_alarms >= 3 and tcu.residual_latched
    assert 0.0 < detected <= 0.65 and released <= 0.75
    assert (mode[t > onset + detected] == TccState.FAIL_SAFE).all()  # latched: no re-engagement
    assert m["lockup_time_s"] < 0.5  # 3.2 s without the monitor


def test_secoc_receiver_resynchronises_forward_after_a_long_gap(contract):
    tx = Transmitter(contract, ["SPEED_SENSORS"], KEYS)
    rx = Receiver(contract, "TCU", keys=KEYS)
    for k in range(5):
        assert rx.receive(tx.frame("SPEED_SENSORS", {}), k * 1e-3).accepted
    for _ in range(3000):  # 3 s of frames lost: beyond the 1023-frame look-ahead
        tx.frame("SPEED_SENSORS", {})
    results = [rx.receive(tx.frame("SPEED_SENSORS", {}), 1.0 + k * 1e-3) for k in range(20)]
    assert results[-1].accepted and not results[0].accepted


def test_key_file_errors_never_show_a_key(tmp_path):
    p = tmp_path / "keys"
    secret = "00112233445566778899aabbccddeeff"
    p.write_text(f"1 {secret}\n2 {secret[:-2]}zz\n")
    with pytest.raises(Exception) as exc:
        load_keys(p)
    assert secret not in str(exc.value) and "line 2" in str(exc.value)
    p.write_text(f"# test keys\n1 {secret}\n")
    assert secret not in repr(load_keys(p))


# -- 3. acceptance filter ------------------------------------------------------------------------------


def test_acceptance_filter_passes_every_tcu_input_and_nothing_else(contract):
    ids = {f["can_id"] for f in contract.can_filters("TCU")}
    assert contract.rx_ids("TCU") <= ids and contract.tx_ids("TCU") <= ids and 0x000 not in ids
    if "UDS_REQUEST" in contract.by_name:
        assert contract.spec("UDS_REQUEST").frame_id in ids
    a = can.Bus(interface="virtual", channel="attack-filter", can_filters=contract.can_filters("TCU"))
    b = can.Bus(interface="virtual", channel="attack-filter")
    try:
        for _ in range(100):
            b.send(can.Message(arbitration_id=0x000, data=bytes(8), is_extended_id=False))
        b.send(Transmitter(contract, ["SPEED_SENSORS"]).frame("SPEED_SENSORS", {}))
        got = [a.recv(0.1) for _ in range(2)]
        assert got[0] is not None and got[0].arbitration_id == 0x0C8 and got[1] is None
    finally:
        a.shutdown()
        b.shutdown()


# -- 5. bad scenario files -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (bytes(range(256)) * 4, "not a UTF-8"),
        (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
        (None, "engine_torque values must be within"),
    ],
)
def test_bad_scenario_files_are_one_line_errors(tmp_path, content, needle):
    from plant_emulator.scenario import load_scenario

    p = tmp_path / "bad.json"
    if content is None:
        content = json.dumps(
            {"duration": 2, "slip_control": [[0, True]], "slip_target": [[0, 40]], "engine_torque": [[0, 1e6]]}
        ).encode()
    p.write_bytes(content)
    with pytest.raises(ScenarioError, match=needle):
        load_scenario(str(p))
    r = subprocess.run(
        [sys.executable, "-m", "plant_emulator.cli", "--interface", "virtual", "--scenario", str(p)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr


# -- 7. smaller ----------------------------------------------------------------------------------------


def test_counter_15_is_out_of_range_and_fd_on_a_classic_id_is_wrong_format(contract):
    from tcc_shared.contract.codec import e2e_p01_crc

    rx = Receiver(contract, "TCU")
    f = Transmitter(contract, ["SPEED_SENSORS"]).frame("SPEED_SENSORS", {})
    data = bytearray(f.data)
    data[1] |= 0x0F
    data[0] = e2e_p01_crc(0x10C8, data)
    assert (
        rx.receive(can.Message(arbitration_id=0x0C8, data=data, is_extended_id=False), 0.0)
        == Classification.OUT_OF_RANGE
    )
    fd = can.Message(arbitration_id=0x0C8, data=f.data, is_extended_id=False, is_fd=True)
    assert rx.receive(fd, 0.0) == Classification.WRONG_FORMAT


def test_diag_reports_saturated_counters(contract):
    core = TcuCore(TcuConfig(), contract)
    spec = contract.spec("TCU_DIAG")
    assert spec.decode(core.diag_frame(0.0).data)["CounterSaturated"] == 0
    core.counters.foreign_commands = 300
    v = spec.decode(core.diag_frame(0.0).data)
    assert v["ForeignCommandFrames"] == 255 and v["CounterSaturated"] == 1


# -- fuzz ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("keys", [None, KEYS], ids=["e2e", "secoc"])
def test_fuzzed_frames_never_raise(contract, keys):
    """10^5 random and mutated frames (10^6 in BENCHMARKS.md, "Reliability and security") into on_frame/tick."""
    rng = random.Random(16)
    core = TcuCore(TcuConfig(controller="pi", always_enabled=True, secoc_keys=keys), contract)
    tx = Transmitter(contract, ["SPEED_SENSORS", "ENGINE_TORQUE", "TESTER_REQUEST"], keys)
    good = [tx.frame(n, {}) for n in ("SPEED_SENSORS", "ENGINE_TORQUE", "TESTER_REQUEST") for _ in range(15)]
    n = 100_000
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
                is_fd=rng.random() < 0.5,
            )
        else:
            ext = rng.random() < 0.2
            msg = can.Message(
                arbitration_id=rng.randrange(0x20000000 if ext else 0x800),
                is_extended_id=ext,
                data=bytes(rng.randrange(256) for _ in range(rng.randrange(9))),
                is_remote_frame=rng.random() < 0.01,
                is_error_frame=rng.random() < 0.001,
            )
        core.on_frame(msg, i * 1e-4)
        if i % 10 == 0:
            core.tick(i * 1e-4)
    assert sum(core.rx.counts.values()) == n
