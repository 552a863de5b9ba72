"""The TCU's transmit side: the frames it sends (TCC_COMMAND, TCU_STATUS, TCU_DIAG, TCU_DIAG2) and their
schedule, from the values the core hands in.  Pure -- the cycle times come from the DBC, ``now`` (s) from
the caller; SI in, the DBC's units (RPM, kPa) out.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import can

from tcc_shared.contract.codec import Classification, Contract, Receiver, Transmitter
from tcc_shared.contract.secoc import KeyRing
from tcc_shared.units import PA_PER_KPA, RPM_PER_RAD_S
from tcu.faults import Fault, fault_signals
from tcu.modes import TccState

if TYPE_CHECKING:
    from tcu.config import TcuCounters
    from tcu.controllers.slip import SlipController


class TcuFrames:
    """Frame assembly and schedule of one TCU with control period ``tick`` (s), reporting on its
    ``controller`` and its receiver ``rx``.  TCU_DIAG2 is sent only when the DBC has it (a DBC from before
    it: not sent)."""

    DIAG2_ROLLING: tuple[tuple[str, int], ...] = (
        ("OutputGaps", 16),
        ("TxFailures", 4096),
        ("StaleFrames", 4096),
        ("FloodWindows", 256),
        ("ResidualAlarms", 256),
        ("StaleSamples", 256),
    )
    """TCU_DIAG2's signals and their modulus (2^length)."""

    def __init__(
        self, contract: Contract, tick: float, controller: SlipController, rx: Receiver, keys: KeyRing | None = None
    ) -> None:
        self.controller = controller
        self.rx = rx
        has_diag2 = "TCU_DIAG2" in contract.by_name
        sent = ("TCC_COMMAND", "TCU_STATUS", "TCU_DIAG") + (("TCU_DIAG2",) if has_diag2 else ())
        self.tx = Transmitter(contract, sent, keys)
        spec = contract.spec
        self.command_every = max(1, round(spec("TCC_COMMAND").cycle_time / tick))
        self.status_every = max(1, round(spec("TCU_STATUS").cycle_time / tick))
        self.diag_every = max(1, round(spec("TCU_DIAG").cycle_time / tick))
        self.diag2_every = max(1, round(spec("TCU_DIAG2").cycle_time / tick)) if has_diag2 else 0

    def due(
        self,
        k: int,
        now: float,
        state: TccState,
        pressure: float,
        faults: Fault,
        slip_target: float,
        slip: float,
        counters: TcuCounters,
    ) -> list[can.Message]:
        """The frames due in tick ``k`` (from 0): each message on its DBC cycle, TCU_DIAG2 half a cycle after
        TCU_DIAG."""
        frames = []
        if k % self.command_every == 0:
            frames.append(self.command(state, pressure, now))
        if k % self.status_every == 0:
            frames.append(self.status(state, faults, slip_target, slip, now))
        if k % self.diag_every == 0:
            frames.append(self.diag(counters, now))
        if self.diag2_every and k % self.diag2_every == self.diag2_every // 2:
            frames.append(self.diag2(counters, now))
        return frames

    def command(self, state: TccState, pressure: float, now: float) -> can.Message:
        """TCC_COMMAND: the mode and the clutch pressure command (``pressure`` in Pa)."""
        return self.tx.frame("TCC_COMMAND", {"TccMode": float(state), "ClutchPressureCmd": pressure / PA_PER_KPA}, now)

    def status(self, state: TccState, faults: Fault, slip_target: float, slip: float, now: float) -> can.Message:
        """TCU_STATUS: mode, active controller, one bit per fault flag, slip target and measured slip
        (rad/s in, RPM out), and the controller's disturbance estimate while in SLIP."""
        controller = self.controller
        return self.tx.frame(
            "TCU_STATUS",
            {
                "TccState": float(state),
                "ActiveController": float(controller.code),
                **fault_signals(faults),
                "SlipTarget": slip_target * RPM_PER_RAD_S,
                "MeasuredSlip": slip * RPM_PER_RAD_S,
                "EstDisturbance": controller.record.disturbance if state == TccState.SLIP else 0.0,
            },
            now,
        )

    def diag(self, counters: TcuCounters, now: float) -> can.Message:
        """TCU_DIAG: counters saturate at their signal's maximum and ``CounterSaturated`` then says so (a
        reader cannot mistake a stopped counter for a quiet bus); ``RxFlood`` while an ID is flooded."""
        c, rx = counters, self.rx
        raw = {
            "OverrunCount": (c.overruns, 65535),
            "RejectedFrames": (rx.rejected_total, 65535),
            "FailSafeEntries": (c.failsafe_entries, 255),
            "ForeignCommandFrames": (c.foreign_commands, 255),
        }
        values = {name: float(min(v, top)) for name, (v, top) in raw.items()}
        values["CounterSaturated"] = float(any(v >= top for v, top in raw.values()))
        values["RxFlood"] = float(rx.flooded(now))
        return self.tx.frame("TCU_DIAG", values, now)

    def diag2_counts(self, counters: TcuCounters) -> dict[str, int]:
        """The full counts TCU_DIAG2 reports (before the modulus), by signal name."""
        c, rx = counters, self.rx
        return {
            "OutputGaps": c.output_gaps,
            "TxFailures": c.tx_failures,
            "StaleFrames": rx.counts[Classification.STALE],
            "FloodWindows": rx.floods,
            "ResidualAlarms": c.residual_alarms,
            "StaleSamples": c.stale_samples,
        }

    def diag2(self, counters: TcuCounters, now: float) -> can.Message:
        """TCU_DIAG2: the counters TCU_DIAG has no room for, as rolling counters (count modulo 2^length: they
        never stop; a reader takes the difference of consecutive frames modulo 2^length)."""
        counts = self.diag2_counts(counters)
        return self.tx.frame("TCU_DIAG2", {n: float(counts[n] % m) for n, m in self.DIAG2_ROLLING}, now)
