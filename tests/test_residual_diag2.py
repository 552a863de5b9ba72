"""TCU_DIAG2 (issue #16 item 7): the TcuCounters that TCU_DIAG has no room for, on the bus as rolling
counters, E2E protected, in TcuCore's frame schedule."""

import math

import can

from tcc_shared.contract.codec import Classification, Receiver, Transmitter
from tcu.service import TccState, TcuConfig, TcuCore


class FailingBus(can.BusABC):
    """A bus whose every send fails (as SocketCAN's ENOBUFS would)."""

    def __init__(self):
        super().__init__(channel="failing")

    def send(self, msg, timeout=None):
        raise can.CanOperationError("ENOBUFS")

    def _recv_internal(self, timeout):
        return None, False


def _decode(contract, msg):
    return contract.spec("TCU_DIAG2").decode(msg.data)


def test_diag2_is_an_e2e_message_of_the_tcu_next_to_tcu_diag(contract):
    spec = contract.spec("TCU_DIAG2")
    assert spec.frame_id == 0x182 and spec.data_id == 0x1182 and spec.e2e and spec.length == 8
    assert spec.cycle_time == contract.spec("TCU_DIAG").cycle_time == 0.1
    assert spec.frame_id in contract.tx_ids("TCU") and spec.frame_id in contract.rx_ids("TESTER")


def test_diag2_round_trip_reports_every_counter_modulo_its_length(contract):
    core = TcuCore(TcuConfig(), contract)
    c = core.counters
    c.tx_failures, c.output_gaps, c.residual_alarms, c.stale_samples = 5000, 17, 300, 7
    core.rx.floods = 12
    core.rx.counts[Classification.STALE] = 4097
    frame = core.diag2_frame(0.0)
    assert Receiver(contract, "TESTER").receive(frame, 0.0) == Classification.OK  # CRC and counter valid
    v = _decode(contract, frame)
    counts = core.diag2_counts()
    assert counts == {
        "OutputGaps": 17,
        "TxFailures": 5000,
        "StaleFrames": 4097,
        "FloodWindows": 12,
        "ResidualAlarms": 300,
        "StaleSamples": 7,
    }
    for name, modulus in core.DIAG2_ROLLING:
        assert v[name] == counts[name] % modulus, name
        bits = contract.spec("TCU_DIAG2").message.get_signal_by_name(name).length
        assert modulus == 2**bits, name  # the modulus is the signal's full range: a true rolling counter
    assert (v["TxFailures"], v["OutputGaps"], v["StaleFrames"], v["ResidualAlarms"]) == (904, 1, 1, 44)


def test_diag2_is_sent_every_100_ms_half_a_cycle_after_diag_and_matches_the_counters(contract):
    """In the frame schedule: TCU_DIAG at ticks 0, 100, ...; TCU_DIAG2 at 50, 150, ...; the decoded
    counters follow TcuCounters as send failures (reported by the scheduler) accumulate."""
    from tcc_shared.node.scheduler import send_all

    core = TcuCore(TcuConfig(controller="pi", always_enabled=True), contract)
    bus = FailingBus()
    diag_id, diag2_id = contract.spec("TCU_DIAG").frame_id, contract.spec("TCU_DIAG2").frame_id
    seen = []
    try:
        for k in range(400):
            now = k * 1e-3
            frames = core.tick(now)
            ids = [m.arbitration_id for m in frames]
            if diag2_id in ids:
                msg = frames[ids.index(diag2_id)]
                seen.append((k, _decode(contract, msg), core.diag2_counts()))
            assert (diag_id in ids) == (k % 100 == 0)
            send_all(bus, core, frames, now)  # every send fails: report_bus_error per frame
    finally:
        bus.shutdown()
    assert [k for k, _, _ in seen] == [50, 150, 250, 350]
    for _, v, counts in seen:
        for name, modulus in core.DIAG2_ROLLING:
            assert v[name] == counts[name] % modulus
    assert seen[-1][1]["TxFailures"] == seen[-1][2]["TxFailures"] > 300  # one per sent frame: 1 ms TCC_COMMAND...


def test_diag2_counts_stale_frames_and_the_output_gap_after_a_stall(contract):
    """A 200 ms stall in SLIP, then the queued frames at once (as in tests/attack's stall case): TCU_DIAG2
    reports the STALE frames and the output gap the TCU counted."""
    core = TcuCore(TcuConfig(controller="idobc", always_enabled=True, slip_target=50 * math.pi / 30), contract)
    epoch0 = 1.7e9
    core.set_frame_epoch(epoch0)
    tx = Transmitter(contract, ["SPEED_SENSORS", "ENGINE_TORQUE"])

    def frames(now):
        pump = 1500.0 + 3.0 * math.sin(2 * math.pi * 45 * now)
        turbine = 1450.0 + 1.0 * math.sin(2 * math.pi * 45 * now + 1.0)
        out = [
            tx.frame(
                "SPEED_SENSORS",
                {"PumpSpeed": pump, "TurbineSpeed": turbine, "PumpSpeedValid": 1, "TurbineSpeedValid": 1},
            ),
            tx.frame("ENGINE_TORQUE", {"EngineTorque": 60.0, "EngineTorqueValid": 1.0}),
        ]
        for m in out:
            m.timestamp = epoch0 + now
        return out

    diag2 = contract.spec("TCU_DIAG2").frame_id
    last = None
    for k in range(400):
        for m in frames(k * 1e-3):
            core.on_frame(m, k * 1e-3)
        core.tick(k * 1e-3)
    assert core.state == TccState.SLIP
    now = 0.599
    for j in range(400, 600):
        for m in frames(j * 1e-3):
            core.on_frame(m, now)
    for j in range(599, 800):
        if j > 599:
            for m in frames(j * 1e-3):
                core.on_frame(m, j * 1e-3)
        for m in core.tick(j * 1e-3):
            if m.arbitration_id == diag2:
                last = _decode(contract, m)
    stale = core.rx.counts[Classification.STALE]
    assert stale > 0 and core.counters.output_gaps == 1
    assert last is not None and last["StaleFrames"] == stale % 4096 and last["OutputGaps"] == 1
