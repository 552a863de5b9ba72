"""Decode a stream of frames (live from a bus or from a log file) into per-sample signal arrays.

One recorder serves the runner (live), ``tcc-trace inspect`` and ``plot`` (from files): it keeps the
latest decoded value of every signal it cares about and appends one row per truth (or, without truth
frames, per sensor) sample.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from operator import itemgetter
from typing import Any

import can
import numpy as np

from tcc_shared.contract.codec import Contract

COLUMNS = (
    "t",
    "pump_rpm",
    "turbine_rpm",
    "stator_rpm",
    "meas_pump_rpm",
    "meas_turbine_rpm",
    "target_rpm",
    "enabled",
    "mode",
    "pressure_cmd_kpa",
    "clutch_torque_nm",
    "disturbance_nm",
    "est_disturbance_nm",
    "engine_torque_nm",
    "clutch_pressure_kpa",
)


@dataclass
class Recorder:
    """Rows of the signals above, one per truth sample (per sensor sample when there is no truth:
    ``has_truth`` says which).  Time ``t`` is the emulator's simulated time from the truth frames, or
    seconds since the first sensor frame without them.  ``max_rows`` bounds memory for long logs: when
    reached, every other row is dropped and only rows at least twice as far apart are kept from then on."""

    contract: Contract
    rows: list[tuple[float, ...]] = field(default_factory=list)
    has_truth: bool = False
    keep_rows: bool = True
    max_rows: int = 0

    def __post_init__(self) -> None:
        self._latest = dict.fromkeys(COLUMNS, float("nan"))
        self._latest["mode"] = 0.0
        self._latest["enabled"] = 0.0
        ids = self.contract.by_name
        self._ids = {name: spec.frame_id for name, spec in ids.items()}
        self._decoders = {spec.frame_id: spec for spec in ids.values()}
        self._truth_id = self._ids.get("PLANT_TRUTH_SPEEDS")
        self._sensor_id = self._ids.get("SPEED_SENSORS")
        self._map = {
            "PLANT_TRUTH_SPEEDS": (
                ("TruthPumpSpeed", "pump_rpm"),
                ("TruthTurbineSpeed", "turbine_rpm"),
                ("TruthStatorSpeed", "stator_rpm"),
                ("TruthSimTime", "_sim_ms"),
            ),
            "PLANT_TRUTH_TORQUES": (
                ("TruthClutchTorque", "clutch_torque_nm"),
                ("TruthDisturbance", "disturbance_nm"),
                ("TruthClutchPressure", "clutch_pressure_kpa"),
                ("TruthEngineTorque", "engine_torque_nm"),
            ),
            "SPEED_SENSORS": (("PumpSpeed", "meas_pump_rpm"), ("TurbineSpeed", "meas_turbine_rpm")),
            "TESTER_REQUEST": (("SlipTargetRequest", "target_rpm"), ("SlipControlEnable", "enabled")),
            "TCC_COMMAND": (("TccMode", "mode"), ("ClutchPressureCmd", "pressure_cmd_kpa")),
            "TCU_STATUS": (("EstDisturbance", "est_disturbance_nm"),),
        }
        self._by_id = {self._ids[n]: m for n, m in self._map.items() if n in self._ids}
        # per ID with a packed layout: (read the mapped signals as a tuple, payload length, their columns)
        self._readers: dict[int, tuple[Any, int, tuple[str, ...]]] = {}
        for fid, mapping in self._by_id.items():
            layout = self._decoders[fid].layout
            if layout is not None:
                names = [sig for sig, _ in mapping]
                self._readers[fid] = (layout.reader(names), layout.length, tuple(col for _, col in mapping))
        self._row = itemgetter(*COLUMNS)
        self._min_spacing = 0.0
        self._last_kept = -float("inf")
        self._latest["_sim_ms"] = float("nan")
        self._sim_wraps = 0
        self._sim_prev = -1.0
        self._t_first: float | None = None

    @property
    def latest(self) -> dict[str, float]:
        return self._latest

    def feed(self, msg: can.Message) -> bool:
        """Take one frame; True when it completed a sample.  Frames that do not decode are skipped
        (``tcc-trace inspect`` counts them through the codec)."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return False
        fid = msg.arbitration_id
        mapping = self._by_id.get(fid)
        if mapping is None:
            return False
        latest = self._latest
        reader = self._readers.get(fid)
        if reader is not None:  # the generated reader: every mapped signal, a number
            read, length, columns = reader
            data = msg.data
            if len(data) != length:
                return False
            try:
                values_read = read(data)
            except Exception:
                return False
            for col, v in zip(columns, values_read, strict=True):
                latest[col] = float(v)
        else:
            try:
                values = self._decoders[fid].decode(msg.data)
            except Exception:
                return False
            for sig, col in mapping:
                v = values.get(sig)
                if isinstance(v, (int, float)):
                    latest[col] = float(v)
        if fid == self._truth_id:
            self.has_truth = True
        if fid == self._truth_id or (fid == self._sensor_id and not self.has_truth):
            t = float(msg.timestamp)
            if fid == self._sensor_id:
                # measured speeds only: time from the first sensor sample (a log's frames carry epoch time)
                if self._t_first is None:
                    self._t_first = t
                t -= self._t_first
            if fid == self._truth_id:
                # the emulator's own clock (ms, modulo 65.536 s): exact in lockstep, where a capture's
                # wall-clock timestamps are not the simulated time
                ms = latest["_sim_ms"]
                if ms < self._sim_prev - 30000.0:
                    self._sim_wraps += 1
                self._sim_prev = ms
                t = (ms + 1.0 + 65536.0 * self._sim_wraps) / 1000.0
            latest["t"] = t
            if not self.has_truth:
                latest["pump_rpm"] = latest["meas_pump_rpm"]
                latest["turbine_rpm"] = latest["meas_turbine_rpm"]
            if self.keep_rows and t - self._last_kept >= self._min_spacing:
                self.rows.append(self._row(latest))
                self._last_kept = t
                if self.max_rows and len(self.rows) >= self.max_rows:
                    self.rows = self.rows[::2]
                    span = self.rows[-1][0] - self.rows[0][0]
                    self._min_spacing = 2.0 * span / max(len(self.rows) - 1, 1)
            return True
        return False

    def feed_all(self, frames: Iterable[can.Message]) -> None:
        """:meth:`feed` every frame of ``frames`` in order (a run's frames, kept and decoded after it)."""
        feed = self.feed
        for msg in frames:
            feed(msg)

    def arrays(self) -> dict[str, np.ndarray]:
        data = np.array(self.rows, dtype=float) if self.rows else np.zeros((0, len(COLUMNS)))
        return {c: data[:, i] for i, c in enumerate(COLUMNS)}
