"""UDS (ISO 14229-1) diagnostics for the TCU over ISO-TP (:mod:`tcu.isotp`), as pure objects.

* :class:`UdsServer` -- the services: request bytes and time in, response bytes out.
* :class:`DtcMemory` -- one DTC per fail-safe cause, with a snapshot (time, speeds, pressure, state).
* :class:`SlipRoutine` -- the hook through which RoutineControl and WriteDataByIdentifier command slip
  control: while the routine runs it overrides the TESTER_REQUEST receive state the
  :class:`~tcu.service.TcuCore` reads (``core.rx.state("TESTER_REQUEST")``: valid, enabled, the target),
  so the core needs no change and behaves exactly as for a tester sending that frame.
* :class:`DiagnosticTcu` -- the node the schedulers drive (``on_frame``/``tick``/``report_*``): routes
  UDS_REQUEST frames to the ISO-TP link and the server, everything else to the wrapped node.
* :class:`ScenarioTester` -- a scripted UDS client node (ISO-TP in lockstep, no threads) that plays a
  scenario's slip-control timeline over UDS: ``tcc-study run --uds``.

Time is an argument everywhere: the same code runs on the real-time and the lockstep scheduler.
Inside the 1 ms loop nothing raises: a malformed request gets a negative response (or, below ISO-TP,
is dropped and counted), and an unexpected error in a service is answered with generalReject (0x10) and
counted in :attr:`UdsServer.counts`.  IDs, sessions, DIDs, DTCs, routines: ``docs/contract.md`` section 7.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can

from tcc_shared.contract.codec import Classification, Contract, FramePayload, RxState
from tcc_shared.errors import ConfigError
from tcc_shared.units import PA_PER_KPA, RPM_PER_RAD_S
from tcu import __version__
from tcu.faults import FAILSAFE_CAUSES, Fault
from tcu.isotp import IsoTpConfig, IsoTpLink
from tcu.service import TccState, TcuCore

# -- service IDs and negative response codes (ISO 14229-1 annex A.1) ----------------------------------

SID_DSC, SID_CLEAR_DTC, SID_READ_DTC, SID_RDBI, SID_WDBI, SID_ROUTINE, SID_TESTER_PRESENT = (
    0x10,
    0x14,
    0x19,
    0x22,
    0x2E,
    0x31,
    0x3E,
)
NEGATIVE = 0x7F

NRC_GENERAL_REJECT = 0x10
NRC_SERVICE_NOT_SUPPORTED = 0x11
NRC_SUBFUNCTION_NOT_SUPPORTED = 0x12
NRC_INCORRECT_LENGTH = 0x13
NRC_RESPONSE_TOO_LONG = 0x14
NRC_CONDITIONS_NOT_CORRECT = 0x22
NRC_REQUEST_SEQUENCE_ERROR = 0x24
NRC_REQUEST_OUT_OF_RANGE = 0x31
NRC_SECURITY_ACCESS_DENIED = 0x33
NRC_SERVICE_NOT_SUPPORTED_IN_SESSION = 0x7F

SESSION_DEFAULT, SESSION_EXTENDED = 0x01, 0x03
SUPPRESS = 0x80
"""suppressPosRspMsgIndicationBit of a sub-function byte."""

# -- data identifiers ---------------------------------------------------------------------------------

DID_TIME = 0x0100
DID_SLIP = 0x0101
DID_SLIP_TARGET = 0x0102
DID_PRESSURE = 0x0103
DID_STATE = 0x0104
DID_DISTURBANCE = 0x0105
DID_PUMP_SPEED = 0x0106
DID_TURBINE_SPEED = 0x0107
DID_FAULTS = 0x0108
DID_TARGET_IN_FORCE = 0x0109
DID_CALIBRATION = 0x0110
DID_REFERENCE_LAG = 0x0111
DID_ACTIVE_SESSION = 0xF186
DID_SOFTWARE_VERSION = 0xF195

RID_SLIP_CONTROL = 0x0301
"""RoutineControl identifier of slip control (vehicle-manufacturer-specific range 0x0200..0xDFFF)."""

INT16_NA, UINT16_NA, UINT32_NA = 0x7FFF, 0xFFFF, 0xFFFFFFFF
"""Raw values that mean "not available" (a non-finite quantity)."""

DTC_STATUS_AVAILABILITY = 0x2B
"""Status bits this server supports: testFailed (0x01), testFailedThisOperationCycle (0x02),
confirmedDTC (0x08), testFailedSinceLastClear (0x20)."""
TEST_FAILED, TEST_FAILED_THIS_CYCLE, CONFIRMED, FAILED_SINCE_CLEAR = 0x01, 0x02, 0x08, 0x20

DTCS: dict[Fault, tuple[int, str]] = {
    Fault.SENSOR_INVALID: (0xC10087, "U0100-87 lost communication with ECM: SPEED_SENSORS missing (timeout/E2E)"),
    Fault.CONTROLLER_NONFINITE: (0x060604, "P0606-04 control module processor: non-finite controller value"),
    Fault.BUS_ERROR: (0xC00188, "U0001-88 high-speed CAN bus: error frames / send failures (bus off)"),
    Fault.IMPLAUSIBLE_SENSOR: (0x071629, "P0716-29 input/turbine speed sensor range/performance: signal invalid"),
    Fault.CLUTCH_OVERLOAD: (
        0x27834B,
        "P2783-4B torque converter temperature too high: lock-up clutch over temperature",
    ),
}
"""One DTC (3-byte, SAE J2012 code + failure type byte) per fail-safe cause of :data:`FAILSAFE_CAUSES`, and
one for the clutch thermal protection (set when it opens the clutch, not a fail-safe)."""
assert sum(DTCS) == FAILSAFE_CAUSES | Fault.CLUTCH_OVERLOAD  # one DTC per fail-safe cause, and the overload

SNAPSHOT_RECORD = 0x01
SNAPSHOT_DIDS = (DID_TIME, DID_PUMP_SPEED, DID_TURBINE_SPEED, DID_PRESSURE, DID_STATE)
"""DIDs of snapshot record 0x01, captured at the fail-safe entry (the most recent one)."""


def _u16(x: float) -> bytes:
    return struct.pack(">H", min(max(round(x), 0), 0xFFFE) if math.isfinite(x) else UINT16_NA)


def _i16(x: float) -> bytes:
    return struct.pack(">h", min(max(round(x), -0x8000), 0x7FFE) if math.isfinite(x) else INT16_NA)


def _u32(x: float) -> bytes:
    return struct.pack(">I", min(max(round(x), 0), 0xFFFFFFFE) if math.isfinite(x) else UINT32_NA)


@dataclass(frozen=True)
class UdsConfig:
    """The UDS server's settings, validated at construction.  Times in seconds."""

    software_version: str = __version__
    """DID 0xF195, ASCII (the CLI passes the installed distribution's version)."""
    s3_timeout: float = 5.0
    """S3_server: a non-default session without a request for this long falls back to the default session
    (ISO 14229-2 default 5 s), which also stops the slip-control routine."""
    p2: float = 0.05
    """P2_server announced in the DiagnosticSessionControl response (the server answers in the tick the
    request completes, i.e. within 1 ms of simulated time)."""
    p2_star: float = 5.0
    """P2*_server announced in the DiagnosticSessionControl response."""
    default_target_rpm: float = 50.0
    """Slip target of the routine until the tester gives one, RPM."""
    ignore_tester_request: bool = False
    """Drop TESTER_REQUEST frames: slip control is commanded over UDS only (``tcc-study run --uds``)."""
    isotp: IsoTpConfig = field(default_factory=IsoTpConfig)

    def __post_init__(self) -> None:
        for name in ("s3_timeout", "p2", "p2_star"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"UDS {name} must be a positive number of seconds, got {v!r}")
        if not (0 < self.default_target_rpm <= 500):
            raise ConfigError(f"UDS default slip target must be in (0, 500] RPM, got {self.default_target_rpm}")
        if not self.software_version.isascii():
            raise ConfigError("UDS software version must be ASCII")


# -- DTC memory ---------------------------------------------------------------------------------------


@dataclass
class DtcRecord:
    """One DTC: its 3-byte code, status byte, occurrence count and last snapshot (DID/data pairs)."""

    code: int
    flag: Fault
    text: str
    status: int = 0
    occurrences: int = 0
    snapshot: bytes | None = None


class DtcMemory:
    """DTCs of the fail-safe causes and of the clutch overload.  :meth:`update` after every TCU tick records
    a fail-safe entry (a counter step of ``core.counters.failsafe_entries``) with its causes, an overload
    (a step of ``core.counters.clutch_overloads``), and keeps testFailed in step with the active fault
    flags."""

    def __init__(self) -> None:
        self.records = {flag: DtcRecord(code, flag, text) for flag, (code, text) in DTCS.items()}
        self.by_code = {r.code: r for r in self.records.values()}

    def update(
        self,
        core: TcuCore,
        entries_before: int,
        pressure_before: float,
        state_before: TccState,
        now: float,
        overloads_before: int | None = None,
    ) -> None:
        active = core.faults
        entered = core.counters.failsafe_entries > entries_before
        overloaded = overloads_before is not None and core.counters.clutch_overloads > overloads_before
        snapshot = None
        for flag, rec in self.records.items():
            hit = overloaded if flag is Fault.CLUTCH_OVERLOAD else entered
            if hit and active & flag:
                if snapshot is None:
                    snapshot = self._snapshot(core, pressure_before, state_before, now)
                rec.status |= TEST_FAILED | TEST_FAILED_THIS_CYCLE | CONFIRMED | FAILED_SINCE_CLEAR
                rec.occurrences += 1
                rec.snapshot = snapshot
            elif rec.status & TEST_FAILED and not active & flag:
                rec.status &= ~TEST_FAILED

    @staticmethod
    def _snapshot(core: TcuCore, pressure: float, state: TccState, now: float) -> bytes:
        values = {
            DID_TIME: _u32(now * 1e3),
            DID_PUMP_SPEED: _u16(core.omega_p * RPM_PER_RAD_S * 4),
            DID_TURBINE_SPEED: _u16(core.omega_t * RPM_PER_RAD_S * 4),
            DID_PRESSURE: _u16(pressure / PA_PER_KPA * 10),
            DID_STATE: bytes([int(state)]),
        }
        return b"".join(struct.pack(">H", did) + values[did] for did in SNAPSHOT_DIDS)

    def clear(self, group: int) -> bool:
        """ClearDiagnosticInformation of ``group`` (0xFFFFFF: all); False for an unknown group."""
        if group == 0xFFFFFF:
            targets = list(self.records.values())
        elif group in self.by_code:
            targets = [self.by_code[group]]
        else:
            return False
        for rec in targets:
            rec.status = 0
            rec.occurrences = 0
            rec.snapshot = None
        return True


# -- the slip-control routine (the hook into the TCU core) --------------------------------------------


class SlipRoutine:
    """RoutineControl 0x0301: slip control at a target, commanded through the TESTER_REQUEST receive state.

    While :attr:`active`, :meth:`apply` (called before every TCU tick) marks that state valid and fresh
    with ``SlipControlEnable`` = 1 and ``SlipTargetRequest`` = :attr:`target_rpm`, received now -- what the
    core would hold after a tester's frames, so it runs its own state machine unchanged (engagement still
    needs healthy inputs for 100 ms).  On stop the state is made invalid once: the core sees no request
    and opens the clutch, as when a tester's frames lapse.  ``tcu --slip-target`` still overrides the
    target, and ``--no-tester`` makes the routine irrelevant (start is refused).
    """

    def __init__(self, target_rpm: float) -> None:
        self.active = False
        self.target_rpm = target_rpm
        self.starts = 0
        self._release = False

    def start(self, target_rpm: float | None) -> None:
        if target_rpm is not None:
            self.target_rpm = target_rpm
        self.active = True
        self.starts += 1

    def stop(self) -> None:
        if self.active:
            self.active = False
            self._release = True

    def apply(self, st: RxState, now: float) -> None:
        if self.active:
            st.valid = True
            st.fresh = True
            st.last_ok_time = now
            st.bad_in_row = 0
            st.values = {"SlipControlEnable": 1.0, "SlipTargetRequest": self.target_rpm}
        elif self._release:
            self._release = False
            st.valid = False
            st.good_in_row = 0
            st.values = {}


# -- the server ---------------------------------------------------------------------------------------


def negative(sid: int, nrc: int) -> bytes:
    """A negative response: 0x7F, the request's SID, the NRC."""
    return bytes([NEGATIVE, sid, nrc])


class UdsServer:
    """The UDS services of the TCU over one :class:`~tcu.service.TcuCore`.

    :meth:`handle` answers one complete request (bytes) at ``now``; None means no response
    (suppressed positive response).  :meth:`poll` applies the S3 session timeout.
    """

    COUNT_NAMES = ("requests", "positive", "negative", "suppressed", "internal_errors", "session_timeouts")

    def __init__(self, core: TcuCore, config: UdsConfig | None = None) -> None:
        self.core = core
        self.config = config or UdsConfig()
        self.dtcs = DtcMemory()
        target = core.config.slip_target
        self.routine = SlipRoutine(target * RPM_PER_RAD_S if target is not None else self.config.default_target_rpm)
        self.session = SESSION_DEFAULT
        self._last_request = 0.0
        self.counts: dict[str, int] = dict.fromkeys(self.COUNT_NAMES, 0)
        self._handlers: dict[int, Callable[[bytes, float], bytes | None]] = {
            SID_DSC: self._session_control,
            SID_TESTER_PRESENT: self._tester_present,
            SID_RDBI: self._read_data,
            SID_WDBI: self._write_data,
            SID_READ_DTC: self._read_dtc,
            SID_CLEAR_DTC: self._clear_dtc,
            SID_ROUTINE: self._routine_control,
        }
        p2 = round(self.config.p2 * 1e3)
        p2s = round(self.config.p2_star * 100)
        self._timing = struct.pack(">HH", min(p2, 0xFFFF), min(p2s, 0xFFFF))
        self._dids = self._did_table()

    # -- entry points ----------------------------------------------------------------------------------
    def handle(self, request: bytes, now: float) -> bytes | None:
        """Answer ``request`` received complete at ``now`` (s).  Never raises."""
        if not request:
            return None
        self.counts["requests"] += 1
        self._last_request = now
        sid = request[0]
        handler = self._handlers.get(sid)
        try:
            response = negative(sid, NRC_SERVICE_NOT_SUPPORTED) if handler is None else handler(request, now)
        except Exception:  # defensive: a bug in a service must not take the 1 ms loop down
            self.counts["internal_errors"] += 1
            response = negative(sid, NRC_GENERAL_REJECT)
        if response is None:
            self.counts["suppressed"] += 1
        elif response[0] == NEGATIVE:
            self.counts["negative"] += 1
        else:
            self.counts["positive"] += 1
        return response

    def poll(self, now: float) -> None:
        """S3: fall back to the default session after ``s3_timeout`` without a request."""
        if self.session != SESSION_DEFAULT and now - self._last_request > self.config.s3_timeout:
            self.counts["session_timeouts"] += 1
            self._enter_session(SESSION_DEFAULT)

    def _enter_session(self, session: int) -> None:
        if session == SESSION_DEFAULT:
            self.routine.stop()  # leaving a non-default session stops what it started (ISO 14229-1 9.2)
        self.session = session

    # -- 0x10 DiagnosticSessionControl, 0x3E TesterPresent --------------------------------------------
    def _session_control(self, req: bytes, now: float) -> bytes | None:
        if len(req) != 2:
            return negative(req[0], NRC_INCORRECT_LENGTH)
        sub = req[1] & ~SUPPRESS
        if sub not in (SESSION_DEFAULT, SESSION_EXTENDED):
            return negative(req[0], NRC_SUBFUNCTION_NOT_SUPPORTED)
        self._enter_session(sub)
        return None if req[1] & SUPPRESS else bytes([0x50, sub]) + self._timing

    def _tester_present(self, req: bytes, now: float) -> bytes | None:
        if len(req) != 2:
            return negative(req[0], NRC_INCORRECT_LENGTH)
        if req[1] & ~SUPPRESS != 0:
            return negative(req[0], NRC_SUBFUNCTION_NOT_SUPPORTED)
        return None if req[1] & SUPPRESS else b"\x7e\x00"

    # -- 0x22 ReadDataByIdentifier, 0x2E WriteDataByIdentifier ----------------------------------------
    def _did_table(self) -> dict[int, Callable[[], bytes]]:
        core = self.core

        def disturbance() -> float:
            return core.controller.record.disturbance if core.state == TccState.SLIP else 0.0

        def calibration() -> bytes:
            cal = core.calibration
            return struct.pack(">ffH", cal.torque_per_pa, cal.kiss_pa, min(cal.updates, 0xFFFF))

        def reference_lag() -> bytes:
            lag = core.controller.reference_lag
            return b"\xff\xff" if lag is None else _u16(lag * 1e4)

        return {
            DID_TIME: lambda: _u32((core.last_time or 0.0) * 1e3),
            DID_SLIP: lambda: _i16((core.omega_p - core.omega_t) * RPM_PER_RAD_S * 10),
            DID_SLIP_TARGET: lambda: _u16(self.routine.target_rpm * 10),
            DID_PRESSURE: lambda: _u16(core.pressure / PA_PER_KPA * 10),
            DID_STATE: lambda: bytes([int(core.state)]),
            DID_DISTURBANCE: lambda: _i16(disturbance() * 10),
            DID_PUMP_SPEED: lambda: _u16(core.omega_p * RPM_PER_RAD_S * 4),
            DID_TURBINE_SPEED: lambda: _u16(core.omega_t * RPM_PER_RAD_S * 4),
            DID_FAULTS: lambda: bytes([int(core.faults) & 0xFF]),
            DID_TARGET_IN_FORCE: lambda: _u16(core.slip_target * RPM_PER_RAD_S * 10),
            DID_CALIBRATION: calibration,
            DID_REFERENCE_LAG: reference_lag,
            DID_ACTIVE_SESSION: lambda: bytes([self.session]),
            DID_SOFTWARE_VERSION: lambda: self.config.software_version.encode("ascii"),
        }

    def _read_data(self, req: bytes, now: float) -> bytes | None:
        if len(req) < 3 or len(req) % 2 != 1:
            return negative(req[0], NRC_INCORRECT_LENGTH)
        out = bytearray(b"\x62")
        for i in range(1, len(req), 2):
            did = (req[i] << 8) | req[i + 1]
            read = self._dids.get(did)
            if read is None:
                return negative(req[0], NRC_REQUEST_OUT_OF_RANGE)
            out += req[i : i + 2] + read()
        if len(out) > self.config.isotp.max_rx:
            return negative(req[0], NRC_RESPONSE_TOO_LONG)
        return bytes(out)

    def _write_data(self, req: bytes, now: float) -> bytes | None:
        if self.session == SESSION_DEFAULT:
            return negative(req[0], NRC_SERVICE_NOT_SUPPORTED_IN_SESSION)
        if len(req) < 4:
            return negative(req[0], NRC_INCORRECT_LENGTH)
        did = (req[1] << 8) | req[2]
        if did != DID_SLIP_TARGET:
            return negative(req[0], NRC_REQUEST_OUT_OF_RANGE)  # unknown, or read-only
        if len(req) != 5:
            return negative(req[0], NRC_INCORRECT_LENGTH)
        target = self._target(req[3:5])
        if target is None:
            return negative(req[0], NRC_REQUEST_OUT_OF_RANGE)
        if self.core.config.slip_target is not None:
            return negative(req[0], NRC_CONDITIONS_NOT_CORRECT)  # tcu --slip-target fixes it
        self.routine.target_rpm = target
        return bytes([0x6E, req[1], req[2]])

    @staticmethod
    def _target(raw: bytes) -> float | None:
        """A slip target (uint16, 0.1 RPM) in (0, 500] RPM, or None."""
        value = struct.unpack(">H", raw)[0]
        return value / 10.0 if 0 < value <= 5000 else None

    # -- 0x31 RoutineControl ----------------------------------------------------------------------------
    def _routine_control(self, req: bytes, now: float) -> bytes | None:
        if self.session == SESSION_DEFAULT:
            return negative(req[0], NRC_SERVICE_NOT_SUPPORTED_IN_SESSION)
        if len(req) < 4:
            return negative(req[0], NRC_INCORRECT_LENGTH)
        sub, suppress = req[1] & ~SUPPRESS, req[1] & SUPPRESS
        if sub not in (1, 2, 3):
            return negative(req[0], NRC_SUBFUNCTION_NOT_SUPPORTED)
        if (req[2] << 8) | req[3] != RID_SLIP_CONTROL:
            return negative(req[0], NRC_REQUEST_OUT_OF_RANGE)
        routine = self.routine
        head = bytes([0x71, sub, req[2], req[3]])
        if sub == 1:  # start, optional option record: slip target uint16 0.1 RPM
            option = req[4:]
            if len(option) not in (0, 2):
                return negative(req[0], NRC_INCORRECT_LENGTH)
            target = self._target(option) if option else routine.target_rpm
            if target is None:
                return negative(req[0], NRC_REQUEST_OUT_OF_RANGE)
            if self.core.config.always_enabled:
                return negative(req[0], NRC_CONDITIONS_NOT_CORRECT)  # tcu --no-tester: nothing to command
            routine.start(target)
            return None if suppress else head + b"\x01"
        if len(req) != 4:
            return negative(req[0], NRC_INCORRECT_LENGTH)
        if sub == 2:  # stop
            if not routine.active:
                return negative(req[0], NRC_REQUEST_SEQUENCE_ERROR)
            routine.stop()
            return None if suppress else head + b"\x00"
        core = self.core
        results = (
            bytes([1 if routine.active else 0, int(core.state)])
            + _i16((core.omega_p - core.omega_t) * RPM_PER_RAD_S * 10)
            + _u16(core.slip_target * RPM_PER_RAD_S * 10)
        )
        return None if suppress else head + results

    # -- 0x19 ReadDTCInformation, 0x14 ClearDiagnosticInformation --------------------------------------
    def _read_dtc(self, req: bytes, now: float) -> bytes | None:
        if len(req) < 2:
            return negative(req[0], NRC_INCORRECT_LENGTH)
        sub = req[1]
        records = self.dtcs.records.values()
        if sub in (0x01, 0x02):  # reportNumberOfDTCByStatusMask, reportDTCByStatusMask
            if len(req) != 3:
                return negative(req[0], NRC_INCORRECT_LENGTH)
            mask = req[2] & DTC_STATUS_AVAILABILITY
            hits = [r for r in records if r.status & mask]
            if sub == 0x01:
                return bytes([0x59, 0x01, DTC_STATUS_AVAILABILITY, 0x01]) + struct.pack(">H", len(hits))
            body = b"".join(r.code.to_bytes(3, "big") + bytes([r.status]) for r in hits)
            return bytes([0x59, 0x02, DTC_STATUS_AVAILABILITY]) + body
        if sub == 0x0A:  # reportSupportedDTCs
            if len(req) != 2:
                return negative(req[0], NRC_INCORRECT_LENGTH)
            body = b"".join(r.code.to_bytes(3, "big") + bytes([r.status]) for r in records)
            return bytes([0x59, 0x0A, DTC_STATUS_AVAILABILITY]) + body
        if sub == 0x04:  # reportDTCSnapshotRecordByDTCNumber
            if len(req) != 6:
                return negative(req[0], NRC_INCORRECT_LENGTH)
            rec = self.dtcs.by_code.get(int.from_bytes(req[2:5], "big"))
            number = req[5]
            if rec is None or number not in (SNAPSHOT_RECORD, 0xFF):
                return negative(req[0], NRC_REQUEST_OUT_OF_RANGE)
            out = bytes([0x59, 0x04]) + req[2:5] + bytes([rec.status])
            if rec.snapshot is not None:
                out += bytes([SNAPSHOT_RECORD, len(SNAPSHOT_DIDS)]) + rec.snapshot
            return out
        return negative(req[0], NRC_SUBFUNCTION_NOT_SUPPORTED)

    def _clear_dtc(self, req: bytes, now: float) -> bytes | None:
        if len(req) != 4:
            return negative(req[0], NRC_INCORRECT_LENGTH)
        if not self.dtcs.clear(int.from_bytes(req[1:4], "big")):
            return negative(req[0], NRC_REQUEST_OUT_OF_RANGE)
        return b"\x54"


# -- the node -----------------------------------------------------------------------------------------


def _frame(frame_id: int, data: bytes, now: float) -> can.Message:
    return can.Message(
        arbitration_id=frame_id, data=FramePayload(data), is_extended_id=False, dlc=len(data), timestamp=now
    )


class DiagnosticTcu:
    """A TCU node with the UDS server: what the schedulers drive instead of the bare core.

    ``core`` is the :class:`~tcu.service.TcuCore` the services read and the routine commands; ``inner`` is
    the node frames and ticks go to (default: the core; the CLI passes its logging wrapper).  UDS_REQUEST
    frames go to the ISO-TP link, never to ``inner``; with ``ignore_tester_request`` TESTER_REQUEST frames
    are dropped (counted in :attr:`dropped_tester_frames`).  Per tick: answer the requests completed since
    the last tick, apply the S3 timeout and the routine hook, tick ``inner``, update the DTCs, append the
    ISO-TP frames due.  The extra work without a session is one dictionary of checks per tick.
    """

    def __init__(self, core: TcuCore, config: UdsConfig | None = None, inner: Any = None) -> None:
        self.core = core
        self.inner = core if inner is None else inner
        self.config = config or UdsConfig()
        contract: Contract = core.contract
        self.request_id = contract.spec("UDS_REQUEST").frame_id
        self.response_id = contract.spec("UDS_RESPONSE").frame_id
        self._tester_id = contract.spec("TESTER_REQUEST").frame_id
        self.link = IsoTpLink(self.config.isotp)
        self.server = UdsServer(core, self.config)
        self._tester_state = core.rx.state("TESTER_REQUEST")
        self.dropped_tester_frames = 0

    # the scheduler's node interface
    def on_frame(self, msg: can.Message, now: float) -> Any:
        fid = msg.arbitration_id
        if fid == self.request_id and not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id):
            self.link.on_frame(msg.data, now)
            return Classification.OK
        if fid == self._tester_id and self.config.ignore_tester_request and not msg.is_extended_id:
            self.dropped_tester_frames += 1
            return Classification.NOT_SUBSCRIBED
        return self.inner.on_frame(msg, now)

    def report_bus_error(self, now: float) -> None:
        self.inner.report_bus_error(now)

    def report_overruns(self, missed: int) -> None:
        self.inner.report_overruns(missed)

    def set_frame_epoch(self, epoch0: float) -> None:
        """Passed on to the wrapped node when it has it (the real-time scheduler's frame time base)."""
        forward = getattr(self.inner, "set_frame_epoch", None)
        if forward is not None:
            forward(epoch0)

    def tick(self, now: float) -> list[can.Message]:
        link, server, core = self.link, self.server, self.core
        request = link.recv()
        while request is not None:
            response = server.handle(request, now)
            if response is not None:
                link.send(response, now)
            request = link.recv()
        server.poll(now)
        server.routine.apply(self._tester_state, now)
        entries, pressure, state = core.counters.failsafe_entries, core.pressure, core.state
        overloads = core.counters.clutch_overloads
        frames: list[can.Message] = self.inner.tick(now)
        server.dtcs.update(core, entries, pressure, state, now, overloads)
        for data in link.poll(now):
            frames.append(_frame(self.response_id, data, now))
        return frames

    # what the CLI and the runner use besides the node interface
    def shutdown_frames(self, now: float) -> list[can.Message]:
        return self.core.shutdown_frames(now)

    def status_frame(self, now: float) -> can.Message:
        return self.core.status_frame(now)


# -- a scripted tester (client) for lockstep runs -----------------------------------------------------


class ScenarioTester:
    """A UDS client node that plays a slip-control timeline over UDS, without threads (lockstep).

    ``enabled(t)`` and ``target_rpm(t)`` give the wanted request at time ``t`` (a scenario's
    ``slip_control`` and ``slip_target`` profiles).  It opens the extended session, starts and stops
    routine 0x0301 when ``enabled`` changes, writes DID 0x0102 when the target changes (at most every
    ``target_every`` s, as the emulator sends TESTER_REQUEST changes), and sends TesterPresent
    (suppressed response) every ``keepalive`` s of silence.  One request at a time; a request without a
    response for ``timeout`` s, or a negative response, is counted and retried after ``retry`` s.
    """

    def __init__(
        self,
        contract: Contract,
        enabled: Callable[[float], float],
        target_rpm: Callable[[float], float],
        keepalive: float = 2.0,
        target_every: float = 0.01,
        timeout: float = 0.1,
        retry: float = 0.1,
    ) -> None:
        self.request_id = contract.spec("UDS_REQUEST").frame_id
        self.response_id = contract.spec("UDS_RESPONSE").frame_id
        self.enabled, self.target_rpm = enabled, target_rpm
        self.keepalive, self.target_every, self.timeout, self.retry = keepalive, target_every, timeout, retry
        self.link = IsoTpLink()
        self.extended = False
        self.running = False
        self.sent_target: float | None = None
        self._pending: tuple[bytes, float] | None = None
        self._last_tx = -math.inf
        self._last_target_tx = -math.inf
        self._hold_until = -math.inf
        self.counts: dict[str, int] = {"requests": 0, "positive": 0, "negative": 0, "timeouts": 0}
        self.log: list[tuple[float, str, str]] = []
        """(time, request hex, response hex) of every exchange."""

    def on_frame(self, msg: can.Message, now: float) -> None:
        if msg.arbitration_id == self.response_id and not msg.is_error_frame and not msg.is_extended_id:
            self.link.on_frame(msg.data, now)

    def report_bus_error(self, now: float) -> None:
        pass

    def report_overruns(self, missed: int) -> None:
        pass

    def _request(self, data: bytes, now: float, expect: bool = True) -> None:
        if self.link.send(data, now):
            self.counts["requests"] += 1
            self._last_tx = now
            if expect:
                self._pending = (data, now)

    def _on_response(self, req: bytes, resp: bytes, now: float) -> None:
        self.log.append((now, req.hex(), resp.hex()))
        if resp[:1] == bytes([NEGATIVE]):
            self.counts["negative"] += 1
            self._hold_until = now + self.retry
            return
        self.counts["positive"] += 1
        if req[0] == SID_DSC:
            self.extended = req[1] == SESSION_EXTENDED
        elif req[0] == SID_ROUTINE and req[1] == 1:
            self.running = True
            self.sent_target = struct.unpack(">H", req[4:6])[0] / 10.0
        elif req[0] == SID_ROUTINE and req[1] == 2:
            self.running = False
        elif req[0] == SID_WDBI:
            self.sent_target = struct.unpack(">H", req[3:5])[0] / 10.0

    def tick(self, now: float) -> list[can.Message]:
        resp = self.link.recv()
        if resp is not None and self._pending is not None:
            self._on_response(self._pending[0], resp, now)
            self._pending = None
        if self._pending is not None and now - self._pending[1] > self.timeout:
            self.counts["timeouts"] += 1
            self._pending = None
            self._hold_until = now + self.retry
        if self._pending is None and not self.link.busy and now >= self._hold_until:
            want = self.enabled(now) > 0.5
            target = min(max(self.target_rpm(now), 0.1), 500.0)
            raw = struct.pack(">H", round(target * 10))
            if not self.extended:
                self._request(bytes([SID_DSC, SESSION_EXTENDED]), now)
            elif want and not self.running:
                self._request(bytes([SID_ROUTINE, 0x01]) + RID_SLIP_CONTROL.to_bytes(2, "big") + raw, now)
            elif not want and self.running:
                self._request(bytes([SID_ROUTINE, 0x02]) + RID_SLIP_CONTROL.to_bytes(2, "big"), now)
            elif (
                self.running
                and self.sent_target is not None
                and abs(target - self.sent_target) >= 0.05
                and now - self._last_target_tx >= self.target_every - 1e-9
            ):
                self._last_target_tx = now
                self._request(bytes([SID_WDBI]) + DID_SLIP_TARGET.to_bytes(2, "big") + raw, now)
            elif now - self._last_tx >= self.keepalive:
                self._request(bytes([SID_TESTER_PRESENT, SUPPRESS]), now, expect=False)
        return [_frame(self.request_id, data, now) for data in self.link.poll(now)]

    def summary(self) -> dict[str, Any]:
        """Counts of the session, for a run's metrics."""
        return {**self.counts, "isotp": {k: v for k, v in self.link.counts.items() if v}}
