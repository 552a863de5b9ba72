"""ISO-TP and UDS as pure objects: frames and time fed by the test, no bus, no threads, no clock.

The UDS tests close the loop in lockstep with the plant emulator: ``Loop`` calls the nodes' ``on_frame``
and ``tick`` directly, 1 ms per step, so every figure is deterministic.
"""

import itertools
import struct

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant_emulator.scenario import load_scenario
from plant_emulator.service import EmulatorConfig, EmulatorCore
from tcc_shared.contract.codec import Contract
from tcc_shared.errors import ConfigError, DbcError
from tcc_shared.units import RAD_S_PER_RPM
from tcu.faults import Fault
from tcu.isotp import IsoTpConfig, IsoTpLink, stmin_byte, stmin_seconds
from tcu.service import TccState, TcuConfig, TcuCore
from tcu.uds import (
    DTCS,
    DiagnosticTcu,
    ScenarioTester,
    UdsConfig,
)

# -- ISO-TP ---------------------------------------------------------------------------------------------


def test_single_frame_both_ways_padded_to_eight_bytes():
    a, b = IsoTpLink(), IsoTpLink()
    assert a.send(b"\x22\xf1\x95", 0.0)
    (frame,) = a.poll(0.0)
    assert frame == bytes([0x03, 0x22, 0xF1, 0x95]) + b"\xcc" * 4
    b.on_frame(frame, 0.0)
    assert b.recv() == b"\x22\xf1\x95" and b.recv() is None


def _pump(a, b, now, steps=2000, dt=1e-3):
    """Exchange frames between two links until both are idle; returns (time, frames a sent)."""
    sent = []
    for _ in range(steps):
        fa, fb = a.poll(now), b.poll(now)
        sent += [(now, f) for f in fa]
        for f in fa:
            b.on_frame(f, now)
        for f in fb:
            a.on_frame(f, now)
        if not (fa or fb or a.busy or b.busy or a.receiving or b.receiving):
            break
        now += dt
    return now, sent


def test_multi_frame_with_block_size_and_stmin():
    """The receiver's BS 2 / STmin 5 ms: a flow control after every 2 CFs, CFs at least 5 ms apart."""
    tx, rx = IsoTpLink(), IsoTpLink(IsoTpConfig(block_size=2, st_min=0.005))
    payload = bytes(range(40))
    assert tx.send(payload, 0.0)
    _now, sent = _pump(tx, rx, 0.0)
    assert rx.recv() == payload
    cfs = [(t, f) for t, f in sent if f[0] >> 4 == 2]
    assert [f[0] & 0x0F for _t, f in cfs] == [1, 2, 3, 4, 5]  # 6 + 5 x 7 >= 40
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(cfs)]
    assert min(gaps) >= 0.005 - 1e-9
    assert sent[0][1][:2] == bytes([0x10, 40])
    assert all(len(f) == 8 for _t, f in sent)


def test_stmin_zero_sends_a_bounded_burst_per_poll():
    tx, rx = IsoTpLink(IsoTpConfig(max_burst=4)), IsoTpLink()
    tx.send(bytes(100), 0.0)
    rx.on_frame(tx.poll(0.0)[0], 0.0)
    (fc,) = rx.poll(0.0)
    assert fc[:3] == b"\x30\x00\x00"
    tx.on_frame(fc, 0.0)
    assert len(tx.poll(0.0)) == 4 and tx.busy  # the rest next tick: the 1 ms loop stays bounded


def test_stmin_encoding():
    assert [stmin_seconds(b) for b in (0, 0x7F, 0xF1, 0xF9, 0x80, 0xFA)] == pytest.approx(
        [0, 0.127, 1e-4, 9e-4, 0.127, 0.127]
    )
    assert stmin_byte(0) == 0 and stmin_byte(0.005) == 5 and stmin_byte(3e-4) == 0xF3 and stmin_byte(1) == 0x7F


def test_receive_errors_are_dropped_and_counted_never_raised():
    rx = IsoTpLink(IsoTpConfig(max_rx=100))
    for bad in (b"", b"\x00", b"\x08" + bytes(7), b"\x05\x01", b"\x10\x05" + bytes(6), b"\x10\x20\x00", b"\x40" * 8):
        rx.on_frame(bad, 0.0)
    rx.on_frame(b"\x21" + bytes(7), 0.0)  # CF without FF
    rx.on_frame(b"\x30\x00\x00" + bytes(5), 0.0)  # FC while not sending
    assert rx.recv() is None
    assert rx.counts["rx_malformed"] == 7 and rx.counts["rx_unexpected"] == 2
    rx.on_frame(b"\x10\xc8" + bytes(6), 0.0)  # 200 bytes > max_rx: flow control overflow
    assert rx.poll(0.0)[0][:1] == b"\x32" and rx.counts["rx_overflow"] == 1
    rx.on_frame(b"\x10\x14" + bytes(6), 0.0)
    rx.poll(0.0)
    rx.on_frame(b"\x22" + bytes(7), 0.001)  # SN 2 where 1 is due: reception aborted
    assert not rx.receiving and rx.counts["rx_wrong_sn"] == 1
    rx.on_frame(b"\x10\x14" + bytes(6), 0.0)
    rx.poll(0.0)
    rx.poll(1.5)  # N_Cr 1 s
    assert not rx.receiving and rx.counts["rx_timeout"] == 1


def test_transmit_flow_control_wait_overflow_and_timeout():
    tx = IsoTpLink(IsoTpConfig(max_wait_frames=1))
    assert tx.send(bytes(20), 0.0) and not tx.send(b"\x01", 0.0)  # one transmission at a time
    tx.poll(0.0)
    tx.on_frame(b"\x31\x00\x00", 0.1)  # WAIT restarts N_Bs
    tx.poll(1.05)
    assert tx.busy
    tx.on_frame(b"\x31\x00\x00", 0.2)  # a second WAIT exceeds N_WFTmax = 1
    assert not tx.busy and tx.counts["tx_aborted"] == 1
    tx.send(bytes(20), 2.0)
    tx.poll(2.0)
    tx.on_frame(b"\x32\x00\x00", 2.0)  # overflow
    assert not tx.busy
    tx.send(bytes(20), 3.0)
    tx.poll(3.0)
    tx.poll(4.1)  # no flow control within N_Bs
    assert not tx.busy and tx.counts["tx_timeout"] == 1


@settings(max_examples=60, deadline=None)
@given(
    st.binary(min_size=1, max_size=600),
    st.integers(0, 5),
    st.sampled_from([0.0, 2e-4, 0.002]),
)
def test_any_message_arrives_intact(payload, block_size, st_min):
    tx, rx = IsoTpLink(), IsoTpLink(IsoTpConfig(block_size=block_size, st_min=st_min))
    assert tx.send(payload, 0.0)
    _pump(tx, rx, 0.0, steps=5000)
    assert rx.recv() == payload


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=8), max_size=30))
def test_random_frames_never_raise(frames):
    link = IsoTpLink()
    for i, f in enumerate(frames):
        link.on_frame(f, i * 1e-3)
        link.poll(i * 1e-3)


def test_config_is_validated():
    with pytest.raises(ConfigError):
        IsoTpConfig(block_size=300)
    with pytest.raises(ConfigError):
        UdsConfig(s3_timeout=0)


# -- the contract ----------------------------------------------------------------------------------------


def test_uds_messages_in_the_dbc_are_raw_spontaneous_and_unprotected(contract):
    req, resp = contract.spec("UDS_REQUEST"), contract.spec("UDS_RESPONSE")
    assert (req.frame_id, resp.frame_id, req.length, resp.length) == (0x7E1, 0x7E9, 8, 8)
    for spec in (req, resp):
        m = spec.message
        assert m.send_type == "spontaneous" and not m.cycle_time and spec.cycle_time == 0.0
        assert not m.signals and not spec.e2e and "ISO-TP" in m.comment and "no E2E" in m.comment
    assert req.message.senders == ["TESTER"] and resp.message.senders == ["TCU"]


def test_a_spontaneous_message_cannot_be_e2e_protected(tmp_path, contract):
    src = contract.path.read_text().replace(
        'BA_ "E2EDataId" BO_ 200 4296;', 'BA_ "E2EDataId" BO_ 200 4296;\nBA_ "E2EDataId" BO_ 2017 6113;'
    )
    p = tmp_path / "bad.dbc"
    p.write_text(src)
    with pytest.raises(DbcError, match="UDS_REQUEST cannot be E2E protected"):
        Contract(p)


def test_a_plain_tcu_ignores_uds_requests(contract):
    core = TcuCore(TcuConfig(), contract)
    c = core.on_frame(can.Message(arbitration_id=0x7E1, data=b"\x02\x10\x03" + b"\xcc" * 5, is_extended_id=False), 0)
    assert not c.rejected and all(f.arbitration_id != 0x7E9 for f in core.tick(0.0))


# -- UDS over the pure ISO-TP, closed loop in lockstep --------------------------------------------------


class Loop:
    """TCU (with the UDS server) + plant emulator + a client ISO-TP link, 1 ms per step, no bus."""

    def __init__(self, contract, uds=None, tcu=None, scenario="hold", play_tester=False):
        self.core = TcuCore(tcu or TcuConfig(), contract)
        self.node = DiagnosticTcu(self.core, uds or UdsConfig())
        self.emu = EmulatorCore(EmulatorConfig(scenario=load_scenario(scenario), play_tester=play_tester), contract)
        self.client = IsoTpLink()
        self.speed_id = contract.spec("SPEED_SENSORS").frame_id
        self.k = 0
        self.sensors = True
        self.responses = []

    @property
    def now(self):
        return self.k * 1e-3

    def step(self):
        now = self.now
        for f in self.emu.tick(now):
            if self.sensors or f.arbitration_id != self.speed_id:
                self.node.on_frame(f, now)
        for d in self.client.poll(now):
            self.node.on_frame(can.Message(arbitration_id=0x7E1, data=d, is_extended_id=False, dlc=8), now)
        for f in self.node.tick(now):
            if f.arbitration_id == 0x7E9:
                assert f.dlc == 8 and not f.is_extended_id
                self.client.on_frame(f.data, now)
            else:
                self.emu.on_frame(f, now)
        r = self.client.recv()
        if r is not None:
            self.responses.append(r)
        self.k += 1

    def run(self, seconds):
        for _ in range(round(seconds / 1e-3)):
            self.step()

    def request(self, data, ticks=200):
        """Send ``data``; the response (bytes) or None when none came within ``ticks``."""
        self.responses.clear()
        assert self.client.send(bytes(data), self.now)
        for _ in range(ticks):
            self.step()
            if self.responses:
                return self.responses[0]
        return None


@pytest.fixture
def loop(contract):
    return Loop(contract)


def test_sessions_and_tester_present(loop):
    assert loop.request([0x10, 0x03]) == bytes.fromhex("5003003201f4")  # P2 50 ms, P2* 5000 ms
    assert loop.request([0x22, 0xF1, 0x86]) == bytes.fromhex("62f18603")
    assert loop.request([0x3E, 0x00]) == b"\x7e\x00"
    assert loop.request([0x3E, 0x80], ticks=20) is None  # positive response suppressed
    assert loop.request([0x10, 0x02]) == b"\x7f\x10\x12"  # programming session: not supported
    assert loop.request([0x10]) == b"\x7f\x10\x13"
    assert loop.request([0x3E, 0x01]) == b"\x7f\x3e\x12"
    assert loop.request([0x10, 0x01]) == bytes.fromhex("5001003201f4")


def test_negative_responses_for_unknown_or_malformed_requests(loop):
    assert loop.request([0x11, 0x01]) == b"\x7f\x11\x11"  # ECUReset: serviceNotSupported
    assert loop.request([0x22, 0x01]) == b"\x7f\x22\x13"
    assert loop.request([0x22, 0x12, 0x34]) == b"\x7f\x22\x31"
    assert loop.request([0x19, 0x42, 0xFF]) == b"\x7f\x19\x12"
    assert loop.request([0x19, 0x02]) == b"\x7f\x19\x13"
    assert loop.request([0x14, 0xFF, 0xFF]) == b"\x7f\x14\x13"
    assert loop.request([0x14, 0x12, 0x34, 0x56]) == b"\x7f\x14\x31"
    assert loop.node.server.counts["negative"] == 7


def test_read_data_by_identifier_multi_frame(loop):
    loop.run(0.5)
    r = loop.request([0x22, 0x01, 0x06, 0x01, 0x07, 0x01, 0x04, 0x01, 0x10, 0xF1, 0x95, 0x01, 0x00])
    assert r[0] == 0x62 and len(r) > 7  # a multi-frame request and response
    pump, turbine = struct.unpack(">H", r[3:5])[0] / 4, struct.unpack(">H", r[7:9])[0] / 4
    assert pump == pytest.approx(1500, abs=30) and 1000 < turbine < pump
    assert r[9:12] == b"\x01\x04\x00"  # OPEN: nothing asked for slip control
    assert r[12:14] == b"\x01\x10"
    k, kiss, updates = struct.unpack(">ffH", r[14:24])
    cal = loop.core.calibration
    assert (k, kiss, updates) == (pytest.approx(cal.torque_per_pa, rel=1e-6), pytest.approx(cal.kiss_pa), 0)
    assert r[24:26] == b"\xf1\x95" and r[26:31] == b"0.1.0"
    assert r[31:33] == b"\x01\x00" and struct.unpack(">I", r[33:37])[0] == pytest.approx(loop.now * 1e3, abs=3)


def test_routine_drives_slip_control_instead_of_tester_request(contract):
    """The TCU drops the emulator's TESTER_REQUEST (which enables at 1 s): nothing engages until the
    routine starts; then SLIP at the routine's target, the target rewritten over WDBI, stop opens."""
    loop = Loop(contract, uds=UdsConfig(ignore_tester_request=True), play_tester=True)
    loop.run(2.0)
    assert loop.core.state == TccState.OPEN and loop.node.dropped_tester_frames > 0
    assert loop.request([0x31, 0x01, 0x03, 0x01, 0x01, 0x90]) == b"\x7f\x31\x7f"  # default session
    assert loop.request([0x2E, 0x01, 0x02, 0x01, 0x90]) == b"\x7f\x2e\x7f"
    assert loop.request([0x10, 0x03])[0] == 0x50
    assert loop.request([0x31, 0x02, 0x03, 0x01]) == b"\x7f\x31\x24"  # stop before start
    assert loop.request([0x31, 0x01, 0x03, 0x02]) == b"\x7f\x31\x31"  # unknown routine
    assert loop.request([0x31, 0x04, 0x03, 0x01]) == b"\x7f\x31\x12"
    assert loop.request([0x31, 0x01, 0x03, 0x01, 0x00, 0x00]) == b"\x7f\x31\x31"  # target 0
    assert loop.request([0x31, 0x01, 0x03, 0x01, 0x01]) == b"\x7f\x31\x13"
    assert loop.request([0x31, 0x01, 0x03, 0x01, 0x01, 0x90]) == bytes.fromhex("7101030101")  # 40.0 RPM
    for _ in range(20):  # keep the session alive past S3 while it engages
        loop.run(0.2)
        assert loop.request([0x3E, 0x80], ticks=2) is None
    assert loop.core.state == TccState.SLIP
    assert loop.core.slip_target == pytest.approx(40 * RAD_S_PER_RPM)
    assert loop.request([0x2E, 0x01, 0x02, 0x01, 0x2C]) == b"\x6e\x01\x02"  # 30.0 RPM
    assert loop.request([0x2E, 0x01, 0x02, 0x13, 0x89]) == b"\x7f\x2e\x31"  # 500.1 RPM
    assert loop.request([0x2E, 0x01, 0x02, 0x01]) == b"\x7f\x2e\x13"
    assert loop.request([0x2E, 0x01, 0x01, 0x00, 0x10]) == b"\x7f\x2e\x31"  # slip is read-only
    loop.run(1.0)
    r = loop.request([0x31, 0x03, 0x03, 0x01])
    assert r[:6] == bytes([0x71, 0x03, 0x03, 0x01, 0x01, int(TccState.SLIP)])
    slip, target = struct.unpack(">hH", r[6:10])
    assert target == 300 and abs(slip / 10 - 30) < 15
    assert loop.request([0x22, 0x01, 0x02, 0x01, 0x09]) == bytes.fromhex("620102012c0109012c")
    assert loop.request([0x31, 0x02, 0x03, 0x01]) == bytes.fromhex("7102030100")
    loop.run(0.5)
    assert loop.core.state == TccState.OPEN and loop.core.pressure == 0.0


def test_session_timeout_stops_the_routine(contract):
    loop = Loop(contract, uds=UdsConfig(ignore_tester_request=True, s3_timeout=1.0))
    loop.request([0x10, 0x03])
    loop.request([0x31, 0x01, 0x03, 0x01, 0x01, 0x90])
    loop.run(0.9)
    assert loop.core.state != TccState.OPEN
    loop.run(0.3)  # no request for S3 = 1 s: default session, routine stopped, clutch released
    assert loop.node.server.session == 0x01 and not loop.node.server.routine.active
    assert loop.node.server.counts["session_timeouts"] == 1
    loop.run(0.1)
    assert loop.core.state == TccState.OPEN


def test_fixed_target_and_no_tester_give_conditions_not_correct(contract):
    fixed = Loop(contract, tcu=TcuConfig(slip_target=45 * RAD_S_PER_RPM))
    fixed.request([0x10, 0x03])
    assert fixed.request([0x2E, 0x01, 0x02, 0x01, 0x90]) == b"\x7f\x2e\x22"
    assert fixed.request([0x22, 0x01, 0x02]) == bytes.fromhex("62010201c2")  # the fixed 45 RPM
    free = Loop(contract, tcu=TcuConfig(always_enabled=True))
    free.request([0x10, 0x03])
    assert free.request([0x31, 0x01, 0x03, 0x01]) == b"\x7f\x31\x22"


def test_failsafe_entry_sets_a_dtc_with_snapshot_and_clear_resets_it(contract):
    loop = Loop(contract, uds=UdsConfig(ignore_tester_request=True, s3_timeout=100.0))
    loop.request([0x10, 0x03])
    loop.request([0x31, 0x01, 0x03, 0x01])  # the default target, 50 RPM
    loop.run(3.0)
    assert loop.core.state == TccState.SLIP
    assert loop.request([0x19, 0x01, 0xFF]) == bytes.fromhex("59012b010000")
    pressure_before = loop.core.pressure
    loop.sensors = False  # the speed frames stop: sensor timeout -> FAIL_SAFE
    loop.run(0.05)
    assert loop.core.state == TccState.FAIL_SAFE
    code = DTCS[Fault.SENSOR_INVALID][0]
    assert loop.request([0x19, 0x02, 0x09]) == bytes([0x59, 0x02, 0x2B]) + code.to_bytes(3, "big") + b"\x2b"
    r = loop.request([0x19, 0x04, *code.to_bytes(3, "big"), 0x01])
    assert r[:6] == bytes([0x59, 0x04, *code.to_bytes(3, "big"), 0x2B]) and r[6:8] == b"\x01\x05"
    fields = {}
    i = 8
    for size in (4, 2, 2, 2, 1):
        fields[int.from_bytes(r[i : i + 2], "big")] = int.from_bytes(r[i + 2 : i + 2 + size], "big")
        i += 2 + size
    assert 3000 < fields[0x0100] < 3050  # ms: the time of the entry
    assert 1000 < fields[0x0107] / 4 < fields[0x0106] / 4 < 2000  # RPM, the held speeds
    # kPa: the pressure in force when the fault hit (the controller ran on for the 10 ms timeout)
    assert fields[0x0103] / 10 == pytest.approx(pressure_before / 1e3, rel=0.3)
    assert fields[0x0104] == int(TccState.SLIP)
    assert loop.request([0x19, 0x04, *code.to_bytes(3, "big"), 0x02]) == b"\x7f\x19\x31"
    assert loop.request([0x19, 0x04, 0x12, 0x34, 0x56, 0x01]) == b"\x7f\x19\x31"
    supported = loop.request([0x19, 0x0A])
    assert len(supported) == 3 + 4 * len(DTCS)
    loop.sensors = True
    loop.run(0.5)  # the sensor comes back: testFailed clears, confirmed stays
    assert loop.request([0x19, 0x02, 0xFF]).endswith(code.to_bytes(3, "big") + b"\x2a")
    assert loop.request([0x14, 0xFF, 0xFF, 0xFF]) == b"\x54"
    assert loop.request([0x19, 0x02, 0xFF]) == b"\x59\x02\x2b"
    assert loop.request([0x19, 0x04, *code.to_bytes(3, "big"), 0xFF]) == bytes(
        [0x59, 0x04, *code.to_bytes(3, "big"), 0]
    )


def test_a_failing_service_answers_general_reject_and_the_loop_goes_on(loop):
    loop.node.server._dids[0x0101] = lambda: 1 / 0
    assert loop.request([0x22, 0x01, 0x01]) == b"\x7f\x22\x10"
    assert loop.node.server.counts["internal_errors"] == 1
    assert loop.request([0x3E, 0x00]) == b"\x7e\x00"


@settings(max_examples=100, deadline=None)
@given(st.lists(st.binary(min_size=1, max_size=12), max_size=10))
def test_random_requests_get_a_response_or_nothing_never_an_exception(contract, requests):
    core = TcuCore(TcuConfig(), contract)
    node = DiagnosticTcu(core)
    for i, req in enumerate(requests):
        r = node.server.handle(req, i * 1e-3)
        assert r is None or r[0] in (0x7F, req[0] + 0x40)
        node.tick(i * 1e-3)


def test_scenario_tester_plays_the_timeline_over_uds(contract):
    """The scripted client of ``tcc-study run --uds`` against the server, frames passed by hand."""
    core = TcuCore(TcuConfig(), contract)
    node = DiagnosticTcu(core, UdsConfig(ignore_tester_request=True))
    tester = ScenarioTester(contract, lambda t: float(1.0 <= t < 3.0), lambda t: 40.0 if t < 2.0 else 30.0)
    for k in range(4000):
        now = k * 1e-3
        for f in tester.tick(now):
            node.on_frame(f, now)
        for f in node.tick(now):
            tester.on_frame(f, now)
        if k == 1500:
            assert node.server.routine.active and node.server.routine.target_rpm == 40.0
        if k == 2500:
            assert node.server.routine.target_rpm == 30.0
    assert not node.server.routine.active and node.server.session == 0x03
    assert tester.counts["negative"] == tester.counts["timeouts"] == 0
    assert tester.counts["positive"] == 4  # session, start, write, stop


def test_study_run_with_uds_drives_slip_control_over_uds():
    """``tcc-study run --uds``: the scripted tester, not TESTER_REQUEST, engages and holds the slip."""
    from tcc_tools.runner import RunSpec, run_closed_loop

    result = run_closed_loop(RunSpec(scenario="cruise", duration=3.0, uds=True), keep_nodes=True)
    m = result.metrics
    assert m["uds"]["negative"] == m["uds"]["timeouts"] == 0 and m["uds"]["positive"] >= 2
    assert 1.0 < m["engaged_at_s"] < 2.0 and m["lockup_events"] == 0 and m["failsafe_entries"] == 0


def test_tcu_cli_uds_option_runs(capsys):
    from tcu.cli import build_parser, main

    assert build_parser().parse_args(["--uds"]).uds
    assert main(["-i", "virtual", "-c", "uds-cli-test", "--uds", "--no-tester", "--duration", "0.2"]) == 0


def test_a_clutch_overload_sets_its_dtc_without_a_failsafe(contract):
    """The thermal protection opening the clutch sets P2783-4B (testFailed while the clutch is hot,
    confirmed after) and no fail-safe DTC.  A protection limit of 0.3 K makes the engagement's own heat
    trip it."""
    from tcu.thermal import ThermalConfig

    loop = Loop(
        contract,
        tcu=TcuConfig(thermal=ThermalConfig(limit_k=0.3, reset_k=0.1)),
        uds=UdsConfig(ignore_tester_request=True, s3_timeout=100.0),
    )
    loop.request([0x10, 0x03])
    loop.request([0x31, 0x01, 0x03, 0x01])
    loop.run(3.0)
    assert loop.core.counters.clutch_overloads >= 1 and loop.core.counters.failsafe_entries == 0
    code = DTCS[Fault.CLUTCH_OVERLOAD][0]
    assert code == 0x27834B
    listed = loop.request([0x19, 0x02, 0x08])  # confirmed DTCs
    assert listed[:3] == bytes([0x59, 0x02, 0x2B])
    entries = {int.from_bytes(listed[i : i + 3], "big"): listed[i + 3] for i in range(3, len(listed), 4)}
    assert set(entries) == {code}
    assert entries[code] & 0x08
