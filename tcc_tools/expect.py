"""Bus traces and assertions by DBC name, in the spirit of cantools' ``Tester`` and CANoe test modules.

A :class:`BusTrace` is what a rig recorded: every raw frame with its time, the DBC they decode with,
and -- when the emulator's truth frames are on the bus -- the recorder's per-sample arrays and the
metric set of ``tcc-study run``.  Its assertions name messages and signals as the DBC does::

    trace.expect("TCU_STATUS", TccState="SLIP", within=1.5)          # value-table name or number
    trace.expect("TCU_STATUS", MeasuredSlip=(30, 70), after=3.0)      # a band (inclusive)
    trace.assert_cycle_time("TCC_COMMAND", tolerance=0.1)             # within 10 % of GenMsgCycleTime
    trace.assert_e2e("SPEED_SENSORS")                                 # counters and CRCs over a window
    trace.assert_slip_within(20.0, after=3.0)                         # +-20 RPM of the target from 3 s
    trace.assert_no_lockup()
    trace.assert_failsafe_within(0.080)                               # after the injected fault

Each raises :class:`BusAssertionError` (an ``AssertionError``) whose message says what was expected,
what came instead and when, so a failing test reads without a debugger.  Times are seconds from the
start of the trace (for the lockstep rigs: simulated time, so they are exact and repeatable).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from tcc_shared.contract.codec import COUNTER_MODULO, Contract, MessageSpec, e2e_p01_crc
from tcc_tools.metrics import LOCKUP_RPM

FAILSAFE_BUDGET_S = 0.080
"""Fault to zero clutch pressure: the detection-plus-reaction budget (docs/contract.md, tcu/modes.py)."""
SETTLE_S = 1.0
"""Seconds after the entry into SLIP that :meth:`BusTrace.assert_no_lockup` leaves out by default."""

Condition = Any  # a number, a value-table name, a (low, high) band, or a predicate


class BusAssertionError(AssertionError):
    """A bus-level expectation that did not hold; the message says what was expected, what came, when."""


def _fmt_t(t: float) -> str:
    return f"{t:.3f} s" if math.isfinite(t) else "never"


@dataclass
class BusTrace:
    """Frames recorded on a bus, with what they decode to.

    Parameters
    ----------
    frames : list of can.Message
        Raw frames in arrival order, each with its ``timestamp``.
    contract : tcc_shared.contract.codec.Contract
        The DBC the assertions read names, value tables, cycle times and E2E data IDs from.
    t0 : float
        Timestamp of trace time 0 (the frames' ``timestamp - t0`` is the time every message reports).
    data : dict of numpy arrays, optional
        The recorder's arrays (``tcc_tools.recorder.COLUMNS``), from the emulator's truth frames.
    metrics : dict, optional
        The metric set (``tcc-study run --json``).
    fault_onsets : list of float
        Trace times at which injected faults start that should drive the TCU to FAIL_SAFE.
    log_path : str, optional
        Where the frames were also written (a candump ``.log``), to attach to a report.
    """

    frames: list[can.Message]
    contract: Contract
    t0: float = 0.0
    data: dict[str, np.ndarray] | None = None
    metrics: dict[str, Any] | None = None
    fault_onsets: list[float] = field(default_factory=list)
    log_path: str | None = None
    _decoded: dict[str, tuple[np.ndarray, list[dict[str, float]], list[can.Message]]] = field(
        default_factory=dict, repr=False
    )

    # -- access --------------------------------------------------------------------------------------
    def spec(self, message: str) -> MessageSpec:
        """The DBC's spec of ``message``; :class:`BusAssertionError` naming the DBC's messages otherwise."""
        try:
            return self.contract.by_name[message]
        except KeyError:
            names = ", ".join(sorted(self.contract.by_name))
            raise BusAssertionError(f"the DBC defines no message {message!r}; it has {names}") from None

    @property
    def duration(self) -> float:
        """Trace time of the last frame, s."""
        return (self.frames[-1].timestamp - self.t0) if self.frames else 0.0

    def decoded(self, message: str) -> tuple[np.ndarray, list[dict[str, float]], list[can.Message]]:
        """``(times, decoded values, raw frames)`` of every frame of ``message`` that decodes."""
        if message not in self._decoded:
            spec = self.spec(message)
            times, values, raws = [], [], []
            for m in self.frames:
                if m.arbitration_id != spec.frame_id or m.is_error_frame or m.is_remote_frame or m.is_extended_id:
                    continue
                try:
                    values.append(spec.decode(bytes(m.data)[: spec.length]))
                except Exception:
                    continue
                times.append(m.timestamp - self.t0)
                raws.append(m)
            self._decoded[message] = (np.asarray(times, dtype=float), values, raws)
        return self._decoded[message]

    def signal(self, message: str, signal: str) -> tuple[np.ndarray, np.ndarray]:
        """``(times, values)`` of ``message.signal`` (physical units, value tables as numbers)."""
        spec = self.spec(message)
        if signal not in spec.ranges:
            raise BusAssertionError(f"message {message} has no signal {signal!r}; it has {', '.join(spec.ranges)}")
        t, values, _ = self.decoded(message)
        return t, np.asarray([v[signal] for v in values], dtype=float)

    def _choices(self, message: str, signal: str) -> dict[int, str]:
        sig = self.spec(message).message.get_signal_by_name(signal)
        return {int(k): str(v) for k, v in (sig.choices or {}).items()}

    def _show(self, message: str, signal: str, value: float) -> str:
        name = self._choices(message, signal).get(int(value)) if float(value).is_integer() else None
        return f"{name} ({value:g})" if name is not None else f"{value:g}"

    def _predicate(self, message: str, signal: str, cond: Condition) -> tuple[Callable[[float], bool], str]:
        spec = self.spec(message)
        if signal not in spec.ranges:
            raise BusAssertionError(f"message {message} has no signal {signal!r}; it has {', '.join(spec.ranges)}")
        sig = spec.message.get_signal_by_name(signal)
        half = abs(float(sig.scale)) / 2.0
        if callable(cond):
            return (lambda v: bool(cond(v))), f"{signal} satisfies {getattr(cond, '__name__', 'the predicate')}"
        if isinstance(cond, str):
            by_name = {v: k for k, v in self._choices(message, signal).items()}
            if cond not in by_name:
                known = ", ".join(f"{n} ({k})" for k, n in sorted(self._choices(message, signal).items()))
                raise BusAssertionError(
                    f"{message}.{signal} has no value {cond!r} in the DBC's value table"
                    + (f" ({known})" if known else " (it has no value table)")
                )
            code = by_name[cond]
            return (lambda v: abs(v - code) <= half), f"{signal} == {cond} ({code})"
        if isinstance(cond, (tuple, list)) and len(cond) == 2:
            lo, hi = float(cond[0]), float(cond[1])
            return (lambda v: lo - half <= v <= hi + half), f"{signal} in [{lo:g}, {hi:g}]"
        num = float(cond)
        return (lambda v: abs(v - num) <= half), f"{signal} == {self._show(message, signal, num)}"

    def _history(self, message: str, signal: str, t: np.ndarray, v: np.ndarray, limit: int = 8) -> str:
        if not t.size:
            return "no frame"
        changes: list[int] = [0, *(int(i) + 1 for i in np.flatnonzero(np.diff(v) != 0))]
        parts = [f"{self._show(message, signal, float(v[i]))} from {_fmt_t(float(t[i]))}" for i in changes[:limit]]
        more = f", ... ({len(changes) - limit} more changes)" if len(changes) > limit else ""
        return ", ".join(parts) + more + f"; last {self._show(message, signal, float(v[-1]))} at {_fmt_t(float(t[-1]))}"

    # -- assertions ----------------------------------------------------------------------------------
    def expect(self, message: str, within: float | None = None, after: float = 0.0, **conditions: Condition) -> float:
        """Assert that a frame of ``message`` with every ``SIGNAL=condition`` comes within ``within`` s.

        Parameters
        ----------
        message : str
            DBC message name, e.g. ``"TCU_STATUS"``.
        within : float, optional
            Seconds after ``after`` by which the frame must have come (default: any time in the trace).
        after : float
            Trace time the window starts at, s.
        **conditions
            ``Signal=value``: a number, a value-table name (``TccState="SLIP"``), a band ``(low, high)``
            or a predicate ``lambda v: ...``.  Numbers match within half the signal's resolution.

        Returns
        -------
        float
            Trace time of the first matching frame.
        """
        __tracebackhide__ = True
        if not conditions:
            raise BusAssertionError("expect() needs at least one SIGNAL=condition")
        t, values, _ = self.decoded(message)
        preds = {s: self._predicate(message, s, c) for s, c in conditions.items()}
        end = after + within if within is not None else math.inf
        want = " and ".join(text for _, text in preds.values())
        window = f"within {within:g} s after {_fmt_t(after)}" if within is not None else f"after {_fmt_t(after)}"
        first_late = math.nan
        for i, ti in enumerate(t):
            if ti < after - 1e-9:
                continue
            if all(p(values[i][s]) for s, (p, _) in preds.items()):
                if ti <= end + 1e-9:
                    return float(ti)
                first_late = float(ti)
                break
        in_window = (t >= after - 1e-9) & (t <= end + 1e-9)
        lines = [f"expected {message} with {want} {window} (by {_fmt_t(end)}); it did not come."]
        lines.append(f"  came: {int(in_window.sum())} {message} frames in that window")
        for s in conditions:
            tv, vv = self.signal(message, s)
            sel = (tv >= after - 1e-9) & (tv <= end + 1e-9)
            lines.append(f"  {s}: {self._history(message, s, tv[sel], vv[sel])}")
        if math.isfinite(first_late):
            lines.append(f"  first match at {_fmt_t(first_late)}: {first_late - end:.3f} s late")
        elif t.size:
            lines.append(f"  no matching frame at all up to the end of the trace ({_fmt_t(float(t[-1]))})")
        raise BusAssertionError("\n".join(lines))

    def assert_cycle_time(
        self,
        message: str,
        tolerance: float = 0.1,
        window: tuple[float, float] | None = None,
        max_outliers: int = 0,
    ) -> dict[str, float]:
        """Assert that ``message`` repeats at its DBC ``GenMsgCycleTime`` within ``tolerance``.

        Parameters
        ----------
        message : str
            DBC message name.
        tolerance : float
            Allowed deviation of each interval, as a fraction of the cycle time (0.1: +-10 %).
        window : (float, float), optional
            Trace times to judge (default: the whole trace).
        max_outliers : int
            Intervals allowed outside the band (jitter of a non-real-time host).

        Returns
        -------
        dict
            ``cycle_ms``, ``mean_ms``, ``min_ms``, ``max_ms``, ``outliers``.
        """
        __tracebackhide__ = True
        spec = self.spec(message)
        if not spec.cycle_time:
            raise BusAssertionError(f"{message} has no GenMsgCycleTime in the DBC (it is sent on events)")
        t = self._window(self.decoded(message)[0], window)
        cyc = spec.cycle_time
        lo, hi = cyc * (1 - tolerance), cyc * (1 + tolerance)
        head = f"expected {message} every {cyc * 1e3:g} ms +-{tolerance * 100:g} % (GenMsgCycleTime)"
        send_type = getattr(spec.message, "send_type", None)
        if send_type not in (None, "cyclic", "Cyclic"):
            head += f" -- note: its GenMsgSendType is {send_type}, so it may also come on events"
        where = f" in [{_fmt_t(window[0])}, {_fmt_t(window[1])}]" if window else ""
        if t.size < 2:
            raise BusAssertionError(f"{head}{where}; came: {t.size} frame(s), no interval to judge")
        dt = np.diff(t)
        bad = np.flatnonzero((dt < lo - 1e-9) | (dt > hi + 1e-9))
        stats = {
            "cycle_ms": cyc * 1e3,
            "mean_ms": float(dt.mean() * 1e3),
            "min_ms": float(dt.min() * 1e3),
            "max_ms": float(dt.max() * 1e3),
            "outliers": int(bad.size),
        }
        if bad.size > max_outliers:
            worst = int(bad[np.argmax(np.abs(dt[bad] - cyc))])
            shown = ", ".join(f"{dt[i] * 1e3:.2f} ms at {_fmt_t(float(t[i + 1]))}" for i in bad[:5])
            raise BusAssertionError(
                f"{head}{where}: {bad.size} of {dt.size} intervals outside [{lo * 1e3:.2f}, {hi * 1e3:.2f}] ms "
                f"(allowed {max_outliers}).\n"
                f"  came: mean {stats['mean_ms']:.3f} ms, min {stats['min_ms']:.3f} ms, max {stats['max_ms']:.3f} ms\n"
                f"  worst: {dt[worst] * 1e3:.2f} ms, the frame at {_fmt_t(float(t[worst + 1]))} after the one at "
                f"{_fmt_t(float(t[worst]))}\n"
                f"  first outliers: {shown}"
            )
        return stats

    def assert_e2e(self, message: str, window: tuple[float, float] | None = None, max_errors: int = 0) -> int:
        """Assert that every frame of ``message`` carries a valid E2E Profile 1 CRC and an alive counter
        one ahead of the previous frame's (modulo 15).

        Parameters
        ----------
        message : str
            DBC message with an ``E2EDataId``.
        window : (float, float), optional
            Trace times to judge (default: the whole trace).
        max_errors : int
            Frames allowed to fail (e.g. under an injected fault).

        Returns
        -------
        int
            Number of frames checked.
        """
        __tracebackhide__ = True
        spec = self.spec(message)
        if spec.data_id is None or spec.counter_signal is None:
            raise BusAssertionError(f"{message} is not E2E protected in the DBC (no E2EDataId)")
        t, values, raws = self.decoded(message)
        idx = [i for i in range(len(t)) if window is None or window[0] - 1e-9 <= t[i] <= window[1] + 1e-9]
        errors: list[str] = []
        prev: int | None = None
        for i in idx:
            raw = bytes(raws[i].data)[: spec.length]
            crc = e2e_p01_crc(spec.data_id, raw)
            counter = int(values[i][spec.counter_signal])
            if raw[0] != crc:
                errors.append(f"CRC 0x{raw[0]:02X} (expected 0x{crc:02X}) at {_fmt_t(float(t[i]))}, counter {counter}")
            if prev is not None and counter != (prev + 1) % COUNTER_MODULO:
                errors.append(f"counter {prev} -> {counter} at {_fmt_t(float(t[i]))}")
            prev = counter
        where = f" in [{_fmt_t(window[0])}, {_fmt_t(window[1])}]" if window else ""
        if not idx:
            raise BusAssertionError(f"expected E2E-protected {message} frames{where}; came: none")
        if len(errors) > max_errors:
            shown = "\n    ".join(errors[:6]) + (f"\n    ... {len(errors) - 6} more" if len(errors) > 6 else "")
            raise BusAssertionError(
                f"expected valid E2E (Profile 1, data ID 0x{spec.data_id:04X}) on every {message} frame{where}: "
                f"{len(errors)} errors in {len(idx)} frames (allowed {max_errors}).\n    {shown}"
            )
        return len(idx)

    def _slip(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, str]:
        """``(t, slip, target, in_slip_mode, source)``, RPM: the emulator's truth when present, else the
        TCU's own TCU_STATUS (MeasuredSlip, SlipTarget, TccState)."""
        d = self.data
        if d is not None and d["t"].size and np.isfinite(d["pump_rpm"]).any():
            return (d["t"], d["pump_rpm"] - d["turbine_rpm"], d["target_rpm"], d["mode"] == 2, "true slip")
        t, slip = self.signal("TCU_STATUS", "MeasuredSlip")
        _, target = self.signal("TCU_STATUS", "SlipTarget")
        _, state = self.signal("TCU_STATUS", "TccState")
        return t, slip, target, state == 2, "TCU_STATUS.MeasuredSlip"

    def assert_slip_within(
        self, rpm: float, after: float, until: float | None = None, mean_over: float = 0.05, max_violations: int = 0
    ) -> float:
        """Assert that the slip stays within ``+-rpm`` of its target from ``after`` on.

        Parameters
        ----------
        rpm : float
            Allowed deviation from the target, RPM.
        after : float
            Trace time from which the band applies, s.
        until : float, optional
            End of the judged window (default: the end of the trace).
        mean_over : float
            Moving mean over this many seconds first (the engine's firing ripple is ~+-15 RPM); 0: raw.
        max_violations : int
            Samples allowed outside the band.

        Returns
        -------
        float
            The largest deviation seen, RPM.
        """
        __tracebackhide__ = True
        t, slip, target, _, source = self._slip()
        if t.size > 1 and mean_over > 0:
            n = max(1, round(mean_over / float(np.median(np.diff(t)))))
            kernel = np.ones(n) / n
            err_full = np.convolve(slip - target, kernel, mode="full")[: t.size]
            err = np.where(np.arange(t.size) >= n - 1, err_full, np.nan)
        else:
            err = slip - target
        end = until if until is not None else math.inf
        sel = (t >= after - 1e-9) & (t <= end + 1e-9) & np.isfinite(err)
        what = f"slip within +-{rpm:g} RPM of its target from {_fmt_t(after)}" + (
            f" to {_fmt_t(end)}" if until is not None else ""
        )
        smooth = f", {mean_over * 1e3:g} ms mean" if mean_over > 0 else ""
        if not sel.any():
            raise BusAssertionError(f"expected {what}; came: no {source} sample in that window")
        out = np.flatnonzero(sel & (np.abs(err) > rpm))
        worst = float(np.nanmax(np.abs(err[sel])))
        if out.size > max_violations:
            w = out[int(np.argmax(np.abs(err[out])))]
            raise BusAssertionError(
                f"expected {what} ({source}{smooth}): {out.size} of {int(sel.sum())} samples outside "
                f"(allowed {max_violations}).\n"
                f"  first outside at {_fmt_t(float(t[out[0]]))}: error {err[out[0]]:+.1f} RPM "
                f"(slip {slip[out[0]]:.1f} RPM at that instant, target {target[out[0]]:.1f})\n"
                f"  worst at {_fmt_t(float(t[w]))}: error {err[w]:+.1f} RPM (slip {slip[w]:.1f} RPM at that instant, "
                f"target {target[w]:.1f})\n"
                f"  last outside at {_fmt_t(float(t[out[-1]]))}"
            )
        return worst

    def assert_no_lockup(self, after: float | None = None, threshold_rpm: float = LOCKUP_RPM) -> None:
        """Assert that the slip never enters the lock-up band ``|slip| < threshold_rpm`` while the TCU is in
        SLIP (a slip below it is the converter overrunning, as in :mod:`tcc_tools.metrics`).

        Parameters
        ----------
        after : float, optional
            Trace time from which to judge, s.  Default: 1 s after the first entry into SLIP, the
            settling time :mod:`tcc_tools.metrics` leaves out of ``lockup_events`` too.
        threshold_rpm : float
            Half-width of the lock-up band (default 5 RPM, as :mod:`tcc_tools.metrics`).
        """
        __tracebackhide__ = True
        t, slip, _, in_slip, source = self._slip()
        if after is None:
            after = (float(t[in_slip][0]) + SETTLE_S) if in_slip.any() else 0.0
        low = in_slip & (np.abs(slip) < threshold_rpm) & (t >= after - 1e-9)
        if low.any():
            starts = np.flatnonzero(low & ~np.concatenate(([False], low[:-1])))
            shown = ", ".join(f"{_fmt_t(float(t[i]))} ({slip[i]:.1f} RPM)" for i in starts[:6])
            closest = int(np.flatnonzero(low)[np.argmin(np.abs(slip[low]))])
            raise BusAssertionError(
                f"expected no lock-up (|{source}| >= {threshold_rpm:g} RPM while in SLIP) from {_fmt_t(after)}: "
                f"{starts.size} lock-up(s), {int(low.sum())} samples; closest to 0: {float(slip[closest]):.1f} RPM "
                f"at {_fmt_t(float(t[closest]))}.\n  entries at {shown}"
            )

    def assert_failsafe_within(
        self, budget: float = FAILSAFE_BUDGET_S, fault_at: float | None = None, state: bool = True
    ) -> float:
        """Assert that the TCU commands zero clutch pressure within ``budget`` s of a fault.

        Parameters
        ----------
        budget : float
            Detection-plus-reaction budget, s (default 80 ms).
        fault_at : float, optional
            Trace time of the fault (default: the first injected fault's onset the rig reports).
        state : bool
            Also require ``TCU_STATUS.TccState == FAIL_SAFE`` (at any time after the fault).

        Returns
        -------
        float
            The reaction time, s (fault to the first ``TCC_COMMAND.ClutchPressureCmd == 0``).
        """
        __tracebackhide__ = True
        if fault_at is None:
            if not self.fault_onsets:
                raise BusAssertionError(
                    "assert_failsafe_within: no injected fault known to the trace; pass fault_at=<trace time>"
                )
            fault_at = min(self.fault_onsets)
        t, p = self.signal("TCC_COMMAND", "ClutchPressureCmd")
        after = t >= fault_at - 1e-9
        zero = np.flatnonzero(after & (p == 0.0))
        before = p[(t < fault_at)][-1] if (t < fault_at).any() else math.nan
        ts, st = self.signal("TCU_STATUS", "TccState")
        fs = np.flatnonzero((ts >= fault_at - 1e-9) & (st == 4))
        fs_at = float(ts[fs[0]]) if fs.size else math.nan
        reaction = float(t[zero[0]] - fault_at) if zero.size else math.inf
        state_line = (
            f"TccState FAIL_SAFE at {_fmt_t(fs_at)} (+{(fs_at - fault_at) * 1e3:.0f} ms)"
            if fs.size
            else "TccState never FAIL_SAFE after it: "
            + self._history("TCU_STATUS", "TccState", ts[ts >= fault_at], st[ts >= fault_at])
        )
        if reaction > budget + 1e-9 or (state and not fs.size):
            pt = t[after]
            pv = p[after]
            sel = pt <= fault_at + max(2 * budget, 0.2)
            came = (
                f"first 0 kPa at {_fmt_t(float(t[zero[0]]))} (+{reaction * 1e3:.0f} ms)"
                if zero.size
                else "never 0 kPa after the fault"
            )
            raise BusAssertionError(
                f"expected fail-safe (ClutchPressureCmd 0 kPa) within {budget * 1e3:g} ms of the fault at "
                f"{_fmt_t(fault_at)}"
                + (" and TccState FAIL_SAFE" if state else "")
                + f".\n  came: {came}; {state_line}\n"
                f"  pressure command: {before:g} kPa before the fault; "
                + self._history("TCC_COMMAND", "ClutchPressureCmd", pt[sel], pv[sel], limit=6)
            )
        return reaction

    @staticmethod
    def _window(t: np.ndarray, window: tuple[float, float] | None) -> np.ndarray:
        if window is None:
            return t
        return t[(t >= window[0] - 1e-9) & (t <= window[1] + 1e-9)]


def trace_from_frames(
    frames: Sequence[can.Message] | Iterable[can.Message],
    contract: Contract | None = None,
    t0: float | None = None,
    metrics: bool = True,
    **extra: Any,
) -> BusTrace:
    """A :class:`BusTrace` of recorded frames, with the recorder's arrays and (with truth frames) the
    slip metric set computed as ``tcc-study run`` does.

    Parameters
    ----------
    frames : iterable of can.Message
        In arrival order.
    contract : Contract, optional
        Default: the packaged DBC.
    t0 : float, optional
        Timestamp of trace time 0 (default: the first frame's).
    metrics : bool
        Compute the recorder arrays and slip metrics.
    **extra
        Passed on to :class:`BusTrace` (``fault_onsets``, ``log_path``).
    """
    from tcc_tools.metrics import slip_metrics
    from tcc_tools.recorder import Recorder

    contract = contract or Contract()
    frames = list(frames)
    if t0 is None:
        t0 = frames[0].timestamp if frames else 0.0
    data = None
    m = None
    if metrics:
        rec = Recorder(contract)
        for f in frames:
            rec.feed(f)
        data = rec.arrays()
        if rec.has_truth and data["t"].size:  # t: the emulator's simulated time (TruthSimTime)
            m = slip_metrics(data)
        else:
            data = None
    return BusTrace(frames, contract, t0, data, m, **extra)
