"""Fault injection in the emulator: named fault sets (``tcc-study run --faults NAME``, ``plant-emulator
--faults NAME``) and the scenario file's ``"faults": [...]`` list, both made of the same specs
(``{"kind": ..., "start": s, "end": s, ...}``).  The :class:`~plant_emulator.service.EmulatorCore` applies
them: sensor kinds inside the plant's reluctor model (:class:`SensorFaults`), frame kinds to the frames it
is about to send (:class:`Injector`).  Both are pure and seeded, and count what they injected by kind.

Frame kinds: ``drop`` (random % of the listed messages, plus bursts of consecutive frames), ``sensor_stop``
(no speed frames in [start, end)), ``corrupt`` (one random bit flipped in a % of the TCU's inputs),
``replay`` (a speed frame from ``age`` s ago re-sent every ``every`` s), ``forge_command`` (a
TCC_COMMAND from a foreign node with a wrong CRC), ``flood_zero`` (ID 0x000, 8 bytes, every 0.3 ms),
``flood_random`` (random IDs outside the DBC with random data, every 0.5 ms), ``error_frames`` (error
frames, optionally of the CAN_ERR_BUSOFF class), ``delay`` (speed frames late by ``ms`` + jitter, hence
reordered), ``stale`` (speed values frozen behind a valid counter and CRC), ``dropout`` (a speed signal
reads 0 in valid frames), ``glitch`` (one frame reads double pump speed every ``every`` s),
``frozen_counter`` (the speed frames' alive counter stops, CRC valid), ``forge_sensor`` (a foreign
node's SPEED_SENSORS frames with a correct CRC and its own counter), ``forge_ramp`` (a foreign node copies
each speed frame just before the genuine one, keeps its counter, recomputes the CRC and ramps the turbine
speed down by ``rpm`` over ``ramp`` s; it cannot compute a SecOC MAC and copies the genuine trailer),
``flood_inputs`` (``per_ms`` well-formed frames per ms on the TCU's receive IDs: genuine values, random
counters, correct CRC, random SecOC trailer), ``bad_after`` (a copy with a broken CRC right after each
genuine frame of ``message``).

Sensor kinds (the reluctor model, see :mod:`plant_emulator.reluctor`; ``sensor`` is ``pump`` or
``turbine``): ``missing_teeth`` (``teeth``: indices of broken teeth), ``sensor_open`` (no edges: the
capture unit holds its last period, then reads 0 after its stall timeout), ``tooth_glitch`` (a spurious
edge every ``every`` s).
"""

from __future__ import annotations

import math
import random
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import can

from plant_emulator.reluctor import ReluctorSensor
from tcc_shared.contract.codec import Contract, Transmitter, e2e_p01_crc
from tcc_shared.errors import ConfigError


@dataclass(frozen=True)
class FaultSet:
    description: str
    specs: tuple[dict[str, Any], ...]
    failsafe_expected: bool = False
    """Whether the faults should drive the TCU to its safe state (else any entry is a false one)."""


FAULT_SETS: dict[str, FaultSet] = {
    "loss10": FaultSet(
        "10 % random loss of every emulator frame plus 5-frame bursts every 0.5 s",
        ({"kind": "drop", "pct": 10.0, "burst": 5, "burst_every": 0.5},),
    ),
    "sensor-stop": FaultSet(
        "speed frames stop from 6.0 s to 7.0 s (then resume: recovery)",
        ({"kind": "sensor_stop", "start": 6.0, "end": 7.0},),
        failsafe_expected=True,
    ),
    "corrupt": FaultSet(
        "one bit flipped in 2 % of the frames the TCU subscribes to", ({"kind": "corrupt", "pct": 2.0},)
    ),
    "replay": FaultSet(
        "a speed frame from 200 ms ago re-sent every 50 ms", ({"kind": "replay", "age": 0.2, "every": 0.05},)
    ),
    "forge": FaultSet(
        "a foreign node sends TCC_COMMAND (1500 kPa, wrong CRC) every 10 ms from 5 s",
        ({"kind": "forge_command", "start": 5.0, "every": 0.01},),
    ),
    "forge-sensor": FaultSet(
        "a foreign node sends SPEED_SENSORS (3000/500 RPM, correct CRC, its own counter) every 10 ms from 5 s",
        ({"kind": "forge_sensor", "start": 5.0, "every": 0.01},),
    ),
    "flood-zero": FaultSet(
        "DoS: ID 0x000 every 0.3 ms from 5 s to 7 s", ({"kind": "flood_zero", "start": 5.0, "end": 7.0},)
    ),
    "flood-random": FaultSet(
        "fuzzing: random foreign IDs and data every 0.5 ms from 5 s to 7 s",
        ({"kind": "flood_random", "start": 5.0, "end": 7.0},),
    ),
    "delay": FaultSet(
        "speed frames 3 ms late with 0-3 ms jitter (so also reordered) from 5 s",
        ({"kind": "delay", "start": 5.0, "ms": 3.0, "jitter_ms": 3.0},),
    ),
    "stale": FaultSet(
        "speed values frozen 6.0-6.5 s behind a valid counter and CRC (not detectable by E2E)",
        ({"kind": "stale", "start": 6.0, "end": 6.5},),
        failsafe_expected=True,
    ),
    "frozen-counter": FaultSet(
        "the speed frames' alive counter stops 6.0-6.5 s (values and CRC valid): no new data",
        ({"kind": "frozen_counter", "start": 6.0, "end": 6.5},),
        failsafe_expected=True,
    ),
    "dropout": FaultSet(
        "turbine speed reads 0 RPM from 6.0 s to 6.5 s (sensor dropout, valid frames)",
        ({"kind": "dropout", "start": 6.0, "end": 6.5},),
        failsafe_expected=True,
    ),
    "glitch": FaultSet(
        "one pump-speed frame reads double every 0.5 s from 5 s (tooth-count glitch, signal level)",
        ({"kind": "glitch", "start": 5.0, "every": 0.5},),
    ),
    "missing-teeth": FaultSet(
        "turbine wheel: teeth 7 and 23 of 40 broken from 5 s (reluctor model)",
        ({"kind": "missing_teeth", "sensor": "turbine", "teeth": [7, 23], "start": 5.0},),
    ),
    "sensor-open": FaultSet(
        "turbine sensor open circuit 6.0-6.5 s: last period held, then 0 RPM (reluctor model)",
        ({"kind": "sensor_open", "sensor": "turbine", "start": 6.0, "end": 6.5},),
        failsafe_expected=True,
    ),
    "tooth-glitch": FaultSet(
        "crank wheel: a spurious edge every 0.25 s from 5 s (interference, reluctor model)",
        ({"kind": "tooth_glitch", "sensor": "pump", "every": 0.25, "start": 5.0},),
    ),
    "bus-off": FaultSet(
        "bus-off indications (error frames with the CAN_ERR_BUSOFF class) every 5 ms, 6.0-6.2 s",
        ({"kind": "error_frames", "start": 6.0, "end": 6.2, "count": 1, "every": 0.005, "class": 0x40},),
        failsafe_expected=True,
    ),
    "forge-ramp": FaultSet(
        "a foreign node overwrites each speed frame (its counter kept, CRC recomputed) and ramps the turbine "
        "speed down 100 RPM over 0.5 s, from 5 s to 8 s",
        ({"kind": "forge_ramp", "start": 5.0, "end": 8.0, "rpm": 100.0, "ramp": 0.5},),
    ),
    "flood-inputs": FaultSet(
        "5 well-formed frames per ms with random counters on SPEED_SENSORS, ENGINE_TORQUE and TESTER_REQUEST, "
        "5 s to 7 s",
        ({"kind": "flood_inputs", "start": 5.0, "end": 7.0, "per_ms": 5},),
    ),
    "bad-after-good": FaultSet(
        "a TESTER_REQUEST and a SPEED_SENSORS copy with a broken CRC after each genuine one, from 0 s",
        (
            {"kind": "bad_after", "message": "TESTER_REQUEST"},
            {"kind": "bad_after", "message": "SPEED_SENSORS"},
        ),
    ),
    "error-frames": FaultSet(
        "a burst of 20 error frames at 6.0 s (bus trouble)",
        ({"kind": "error_frames", "start": 6.0, "count": 20},),
        failsafe_expected=True,
    ),
}


SENSOR_KINDS = frozenset({"missing_teeth", "sensor_open", "tooth_glitch"})
"""Faults injected inside the plant's reluctor sensors (:class:`SensorFaults`)."""

FRAME_KINDS = frozenset(
    {
        "drop",
        "sensor_stop",
        "corrupt",
        "replay",
        "forge_command",
        "flood_zero",
        "flood_random",
        "error_frames",
        "delay",
        "stale",
        "dropout",
        "glitch",
        "frozen_counter",
        "forge_sensor",
        "forge_ramp",
        "flood_inputs",
        "bad_after",
    }
)
"""Faults injected into the emulator's frames (:class:`Injector`)."""

SPEED_FRAME_REMOVERS = frozenset({"drop", "sensor_stop", "delay"})
"""Frame kinds that withhold speed frames, which clock a lockstep TCU in another process."""


def split_specs(specs: Iterable[dict[str, Any]]) -> tuple[tuple[dict[str, Any], ...], tuple[dict[str, Any], ...]]:
    """``(sensor_specs, frame_specs)``; an unknown kind or a non-numeric time is a ConfigError."""
    sensor, frame = [], []
    for s in specs:
        kind = s.get("kind") if isinstance(s, dict) else None
        if kind in SENSOR_KINDS:
            sensor.append(s)
        elif kind in FRAME_KINDS:
            frame.append(s)
        else:
            raise ConfigError(f"unknown fault kind {kind!r}; kinds: {', '.join(sorted(FRAME_KINDS | SENSOR_KINDS))}")
        for key in ("start", "end", "every", "pct", "age", "ms", "jitter_ms"):
            v = s.get(key)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ConfigError(f"fault {kind}: {key!r} must be a finite number, got {v!r}")
    return tuple(sensor), tuple(frame)


class SensorFaults:
    """Sensor fault specs applied to the plant's reluctor sensors at each tick (pure; no clock)."""

    def __init__(self, specs: Iterable[dict[str, Any]], sensors: dict[str, ReluctorSensor]) -> None:
        self.injected: Counter[str] = Counter()
        self._faults = []
        for s in specs:
            name = s.get("sensor", "turbine")
            if name not in sensors:
                raise ConfigError(f"fault {s['kind']}: sensor must be one of {sorted(sensors)}, got {name!r}")
            sensor = sensors[name]
            teeth = s.get("teeth", [0])
            if s["kind"] == "missing_teeth" and not (
                isinstance(teeth, list) and teeth and all(isinstance(k, int) and not isinstance(k, bool) for k in teeth)
            ):
                raise ConfigError(
                    f"fault missing_teeth: 'teeth' must be a non-empty list of tooth indices, got {teeth!r}"
                )
            every = float(s.get("every", 0.5))
            if s["kind"] == "tooth_glitch" and not every > 0:
                raise ConfigError(f"fault tooth_glitch: 'every' must be > 0 s, got {every}")
            missing = frozenset(teeth) if s["kind"] == "missing_teeth" else frozenset()
            sensor.set_faults(missing)  # validates the indices now, not mid-run
            sensor.set_faults()
            self._faults.append(
                (s["kind"], sensor, float(s.get("start", 0.0)), float(s.get("end", math.inf)), missing, every)
            )
        self._sensors = list(sensors.values())
        self._next: dict[int, float] = {}
        self._counts = {id(x): (x.edges_suppressed, x.edges_added) for x in self._sensors}

    def apply(self, now: float) -> None:
        """Set the faults active at ``now`` (s); count the edges the last step suppressed or added."""
        if not self._faults:
            return
        for sensor in self._sensors:
            sup, add = self._counts[id(sensor)]
            if sensor.edges_suppressed > sup:
                kind = "sensor_open" if sensor.open_circuit else "missing_teeth"
                self.injected[kind] += sensor.edges_suppressed - sup
            if sensor.edges_added > add:
                self.injected["tooth_glitch"] += sensor.edges_added - add
        active: dict[int, tuple[set[int], bool]] = {id(x): (set(), False) for x in self._sensors}
        for i, (kind, sensor, start, end, missing, every) in enumerate(self._faults):
            if not start <= now < end:
                continue
            teeth, is_open = active[id(sensor)]
            if kind == "missing_teeth":
                teeth |= missing
            elif kind == "sensor_open":
                active[id(sensor)] = (teeth, True)
            elif now >= self._next.get(i, start):
                self._next[i] = now + every
                sensor.add_spurious_edge()
        for sensor in self._sensors:
            teeth, is_open = active[id(sensor)]
            sensor.set_faults(frozenset(teeth), is_open)
            self._counts[id(sensor)] = (sensor.edges_suppressed, sensor.edges_added)


Frames = list[can.Message]
Handler = Callable[[int, dict[str, Any], Frames, Frames, float], Frames]
"""``(spec index, spec, frames, added, now) -> frames``: one fault kind's step; it may append to ``added``."""


class LinkFaults:
    """What the bus does to the emulator's own frames: loss (``drop``, ``sensor_stop``), latency
    (``delay``) and corruption (``corrupt``, ``bad_after``)."""

    def __init__(self, contract: Contract, rng: random.Random, injected: Counter[str]) -> None:
        self.contract = contract
        self.rng = rng
        self.injected = injected
        self.speed_id = contract.spec("SPEED_SENSORS").frame_id
        self.tcu_inputs = contract.rx_ids("TCU")
        self._burst_left = 0
        self._next: dict[int, float] = {}
        self._held: list[tuple[float, int, can.Message]] = []
        self.handlers: dict[str, Handler] = {
            "drop": self.drop,
            "delay": self.delay,
            "sensor_stop": self.sensor_stop,
            "corrupt": self.corrupt,
            "bad_after": self.bad_after,
        }

    def drop(self, i: int, s: dict[str, Any], frames: Frames, _: Frames, now: float) -> Frames:
        kept = []
        for m in frames:
            every = float(s.get("burst_every", 0.0))
            if every and now >= self._next.get(i, every):
                self._next[i] = now + every
                self._burst_left = int(s.get("burst", 0))
            if self._burst_left > 0 and m.arbitration_id == self.speed_id:
                self._burst_left -= 1
                self.injected["drop_burst"] += 1
            elif self.rng.random() < float(s.get("pct", 0.0)) / 100.0:
                self.injected["drop"] += 1
            else:
                kept.append(m)
        return kept

    def delay(self, i: int, s: dict[str, Any], frames: Frames, _: Frames, now: float) -> Frames:
        """Hold speed frames for ``ms`` (+ uniform jitter): late data, and reordering with jitter."""
        keep = []
        for m in frames:
            if m.arbitration_id == self.speed_id:
                lag = float(s.get("ms", 0.0)) + self.rng.uniform(0.0, float(s.get("jitter_ms", 0.0)))
                self._held.append((now + lag * 1e-3, len(self._held), m))
                self.injected["delay"] += 1
            else:
                keep.append(m)
        due = sorted((x for x in self._held if x[0] <= now + 1e-9), key=lambda x: x[0])
        self._held = [x for x in self._held if x[0] > now + 1e-9]
        return keep + [m for _t, _n, m in due]

    def sensor_stop(self, i: int, s: dict[str, Any], frames: Frames, _: Frames, now: float) -> Frames:
        n = len(frames)
        frames = [m for m in frames if m.arbitration_id != self.speed_id]
        self.injected["sensor_stop"] += n - len(frames)
        return frames

    def corrupt(self, i: int, s: dict[str, Any], frames: Frames, _: Frames, now: float) -> Frames:
        for m in frames:
            if m.arbitration_id in self.tcu_inputs and self.rng.random() < float(s.get("pct", 0.0)) / 100:
                data = bytearray(m.data)
                bit = self.rng.randrange(len(data) * 8)
                data[bit // 8] ^= 1 << (bit % 8)
                m.data = data
                self.injected["corrupt"] += 1
        return frames

    def bad_after(self, i: int, s: dict[str, Any], frames: Frames, _: Frames, now: float) -> Frames:
        fid = self.contract.spec(str(s.get("message", "TESTER_REQUEST"))).frame_id
        bad = []
        for m in frames:
            if m.arbitration_id == fid:
                data = bytearray(m.data)
                data[0] ^= 0x5A
                bad.append(
                    can.Message(arbitration_id=fid, data=data, is_extended_id=False, is_fd=m.is_fd, dlc=len(data))
                )
                self.injected["bad_after"] += 1
        return [*frames, *bad]


class SenderFaults:
    """A faulty speed sender: its frames keep a valid CRC but carry wrong content -- ``stale`` (values
    frozen), ``dropout`` (a speed reads 0), ``glitch`` (double pump speed every ``every`` s) -- or a counter
    that stopped when the fault began (``frozen_counter``)."""

    def __init__(self, contract: Contract, injected: Counter[str]) -> None:
        self.injected = injected
        self.speed_id = contract.spec("SPEED_SENSORS").frame_id
        self._spec = contract.spec("SPEED_SENSORS")
        self._tx = Transmitter(contract, ["SPEED_SENSORS"])
        self._next: dict[int, float] = {}
        self._frozen: dict[str, float] | None = None
        self._frozen_counter: int | None = None
        self.handlers: dict[str, Handler] = dict.fromkeys(("stale", "dropout", "glitch", "frozen_counter"), self.apply)

    def apply(self, i: int, s: dict[str, Any], frames: Frames, _: Frames, now: float) -> Frames:
        kind = s["kind"]
        return [self._rewrite(kind, s, i, m, now) if m.arbitration_id == self.speed_id else m for m in frames]

    def _rewrite(self, kind: str, s: dict[str, Any], i: int, m: can.Message, now: float) -> can.Message:
        values = self._spec.decode(m.data)
        counter = int(values["SPD_Counter"])
        if kind == "frozen_counter":
            counter = self._frozen_counter = counter if self._frozen_counter is None else self._frozen_counter
        elif kind == "stale":
            if self._frozen is None:
                self._frozen = {"PumpSpeed": values["PumpSpeed"], "TurbineSpeed": values["TurbineSpeed"]}
            values.update(self._frozen)
        elif kind == "dropout":
            values[str(s.get("signal", "TurbineSpeed"))] = 0.0
        else:  # glitch: one frame reads double speed every `every` s (a tooth-count error)
            if now < self._next.get(i, 0.0):
                return m
            self._next[i] = now + float(s.get("every", 0.5))
            values["PumpSpeed"] = min(values["PumpSpeed"] * 2.0, 8000.0)
        self.injected[kind] += 1
        self._tx._counters["SPEED_SENSORS"] = (counter - 1) % 15  # the sender's sequence (or frozen)
        return self._tx.frame("SPEED_SENSORS", values, m.timestamp)


class ForeignFrames:
    """Frames another node forges or replays: ``replay`` (an old speed frame re-sent), ``forge_sensor``,
    ``forge_ramp``, ``flood_inputs`` and ``forge_command``.  ``history`` holds the speed frames seen,
    ``(time, frame)``."""

    def __init__(
        self,
        contract: Contract,
        rng: random.Random,
        injected: Counter[str],
        history: deque[tuple[float, can.Message]],
    ) -> None:
        self.contract = contract
        self.rng = rng
        self.injected = injected
        self.history = history
        self.speed_id = contract.spec("SPEED_SENSORS").frame_id
        self.tcu_inputs = contract.rx_ids("TCU")
        self._next: dict[int, float] = {}
        self._last_input: dict[int, can.Message] = {}
        self._forger = Transmitter(contract, ["SPEED_SENSORS"])
        self._forger._counters["SPEED_SENSORS"] = rng.randrange(15)
        self.handlers: dict[str, Handler] = {
            "replay": self.replay,
            "forge_sensor": self.forge_sensor,
            "forge_ramp": self.forge_ramp,
            "flood_inputs": self.flood_inputs,
            "forge_command": self.forge_command,
        }

    def replay(self, i: int, s: dict[str, Any], frames: Frames, out: Frames, now: float) -> Frames:
        if now >= self._next.get(i, 0.0):
            self._next[i] = now + float(s.get("every", 0.05))
            age = float(s.get("age", 0.2))
            old = next((m for t, m in self.history if t >= now - age), None)
            if old is not None and now - age >= self.history[0][0]:
                out.append(
                    can.Message(
                        arbitration_id=old.arbitration_id, data=bytes(old.data), is_extended_id=False, timestamp=now
                    )
                )
                self.injected["replay"] += 1
        return frames

    def forge_sensor(self, i: int, s: dict[str, Any], frames: Frames, out: Frames, now: float) -> Frames:
        """A foreign node with its own alive counter and a correct CRC (E2E is not authentication) claims a
        large slip, to make the TCU apply the clutch."""
        if now >= self._next.get(i, 0.0):
            self._next[i] = now + float(s.get("every", 0.01))
            values = {
                "PumpSpeed": float(s.get("pump_rpm", 3000.0)),
                "TurbineSpeed": float(s.get("turbine_rpm", 500.0)),
            }
            values.update(PumpSpeedValid=1.0, TurbineSpeedValid=1.0)
            out.append(self._forger.frame("SPEED_SENSORS", values, now))
            self.injected["forge_sensor"] += 1
        return frames

    def forge_ramp(self, i: int, s: dict[str, Any], frames: Frames, out: Frames, now: float) -> Frames:
        """Arrives first with the genuine counter, so the genuine frame is then REPEATED."""
        ramp = max(float(s.get("ramp", 0.5)), 1e-3)
        drop = float(s.get("rpm", 100.0)) * min(1.0, (now - float(s.get("start", 0.0))) / ramp)
        for m in frames:
            if m.arbitration_id == self.speed_id:
                out.append(self._forged_copy(m, {"TurbineSpeed": -drop}))
                self.injected["forge_ramp"] += 1
        return frames

    def flood_inputs(self, i: int, s: dict[str, Any], frames: Frames, out: Frames, now: float) -> Frames:
        latest = {m.arbitration_id: m for m in frames if m.arbitration_id in self.tcu_inputs}
        latest.update((fid, m) for fid, m in self._last_input.items() if fid not in latest)
        self._last_input.update(latest)
        for _ in range(int(s.get("per_ms", 5))):
            for m in latest.values():
                out.append(self._forged_copy(m, {}, counter=self.rng.randrange(15)))
                self.injected["flood_inputs"] += 1
        return frames

    def forge_command(self, i: int, s: dict[str, Any], frames: Frames, out: Frames, now: float) -> Frames:
        if now >= self._next.get(i, 0.0):
            self._next[i] = now + float(s.get("every", 0.01))
            spec = self.contract.spec("TCC_COMMAND")
            raw = spec.encode({"CMD_CRC": 0, "CMD_Counter": 3, "TccMode": 3, "ClutchPressureCmd": 1500.0})
            out.append(can.Message(arbitration_id=spec.frame_id, data=raw, is_extended_id=False))
            self.injected["forge_command"] += 1
        return frames

    def _forged_copy(self, m: can.Message, offsets: dict[str, float], counter: int | None = None) -> can.Message:
        """A copy of ``m`` with signal offsets (physical units), its own or the given counter and a correct
        CRC -- what a node without the SecOC key can make: the trailer after the DBC payload is the genuine
        one (``forge_ramp``) or random (a counter of its own)."""
        spec = self.contract.by_id[m.arbitration_id]
        payload = bytearray(m.data[: spec.length])
        values = spec.decode(payload)
        for name, delta in offsets.items():
            lo, hi = spec.ranges[name]
            values[name] = min(max(values[name] + delta, lo), hi)
        if counter is not None and spec.counter_signal is not None:
            values[spec.counter_signal] = counter
        raw = bytearray(spec.encode(values))
        if spec.data_id is not None:
            raw[0] = e2e_p01_crc(spec.data_id, raw)
        trailer = bytes(m.data[spec.length :])
        if trailer and counter is not None:
            trailer = bytes(self.rng.randrange(256) for _ in trailer)
        data = bytes(raw) + trailer
        return can.Message(
            arbitration_id=m.arbitration_id,
            data=data,
            is_extended_id=False,
            is_fd=m.is_fd,
            dlc=len(data),
            timestamp=m.timestamp,
        )


class BusNoise:
    """Load and trouble on the bus from another node: ``flood_zero`` (ID 0x000, every 0.3 ms),
    ``flood_random`` (random IDs outside the DBC, random data, every 0.5 ms) and ``error_frames``."""

    def __init__(self, contract: Contract, rng: random.Random, injected: Counter[str]) -> None:
        self.rng = rng
        self.injected = injected
        self.known = set(contract.by_id)
        self._next: dict[int, float] = {}
        self._flood_acc: dict[int, float] = {}
        self._done: set[int] = set()
        self.handlers: dict[str, Handler] = {
            "flood_zero": self.flood,
            "flood_random": self.flood,
            "error_frames": self.error_frames,
        }

    def flood(self, i: int, s: dict[str, Any], frames: Frames, out: Frames, now: float) -> Frames:
        kind = s["kind"]
        period = 0.3e-3 if kind == "flood_zero" else 0.5e-3
        acc = self._flood_acc.get(i, 0.0) + 1e-3
        while acc >= period:
            acc -= period
            if kind == "flood_zero":
                out.append(can.Message(arbitration_id=0x000, data=bytes(8), is_extended_id=False))
            else:
                fid = self.rng.randrange(0x800)
                while fid in self.known:
                    fid = self.rng.randrange(0x800)
                n = self.rng.randrange(9)
                out.append(
                    can.Message(
                        arbitration_id=fid,
                        data=bytes(self.rng.randrange(256) for _ in range(n)),
                        is_extended_id=False,
                    )
                )
            self.injected[kind] += 1
        self._flood_acc[i] = acc
        return frames

    def error_frames(self, i: int, s: dict[str, Any], frames: Frames, out: Frames, now: float) -> Frames:
        """python-can exposes bus state only through error frames (its bus state reads ACTIVE on socketcan
        and virtual), so a bus-off indication is an error frame of class CAN_ERR_BUSOFF."""
        if i not in self._done or (s.get("every") and now >= self._next.get(i, 0)):
            self._done.add(i)
            self._next[i] = now + float(s.get("every", 0.0) or 1e9)
            for _ in range(int(s.get("count", 20))):
                out.append(
                    can.Message(
                        is_error_frame=True,
                        arbitration_id=int(s.get("class", 0)),
                        dlc=8,
                        data=bytes(8),
                        is_extended_id=False,
                    )
                )
            self.injected["error_frames"] += int(s.get("count", 20))
        return frames


@dataclass
class Injector:
    """The frame faults of ``specs`` on the emulator's frames, in spec order (:meth:`emulator`), each kind
    handled by :class:`LinkFaults`, :class:`SenderFaults`, :class:`ForeignFrames` or :class:`BusNoise`, all
    drawing from one generator seeded by ``seed``; ``injected`` counts what was injected by kind."""

    contract: Contract
    specs: tuple[dict[str, Any], ...]
    seed: int
    injected: Counter[str] = field(default_factory=Counter)

    def __post_init__(self) -> None:
        for s in self.specs:
            if s.get("kind") not in FRAME_KINDS:
                raise ConfigError(f"unknown frame fault kind {s.get('kind')!r}")
        self.rng = random.Random(self.seed * 7919 + 17)
        self.speed_id = self.contract.spec("SPEED_SENSORS").frame_id
        self.history: deque[tuple[float, can.Message]] = deque(maxlen=2000)
        self.link = LinkFaults(self.contract, self.rng, self.injected)
        self.sender = SenderFaults(self.contract, self.injected)
        self.foreign = ForeignFrames(self.contract, self.rng, self.injected, self.history)
        self.noise = BusNoise(self.contract, self.rng, self.injected)
        self._handlers = {
            **self.link.handlers,
            **self.sender.handlers,
            **self.foreign.handlers,
            **self.noise.handlers,
        }

    def emulator(self, frames: list[can.Message], now: float) -> list[can.Message]:
        """The frames to send at ``now`` (s) in place of the emulator's ``frames``: added frames first."""
        out: list[can.Message] = []
        for m in frames:
            if m.arbitration_id == self.speed_id:
                self.history.append((now, m))
        for i, s in enumerate(self.specs):
            if float(s.get("start", 0.0)) <= now < float(s.get("end", float("inf"))):
                frames = self._handlers[s["kind"]](i, s, frames, out, now)
        return out + frames


def fault_set(name: str) -> FaultSet:
    if name not in FAULT_SETS:
        raise ConfigError(f"unknown fault set {name!r}; `tcc-study faults --list` shows them")
    return FAULT_SETS[name]


ADDITIVE_KINDS = frozenset({"replay", "forge_command", "forge_sensor", "flood_zero", "flood_random"})
"""What a separate node on a real bus can do: add frames (it cannot drop or alter other nodes' frames)."""


def run_injector_node(
    name: str, bus: can.BusABC, contract: Contract, seed: int, duration: float | None
) -> Counter[str]:
    """A standalone injector node: the additive faults of set ``name`` on a live bus, in real time.

    It listens to the bus (speed frames for ``replay``) and sends what the injector produces every 1 ms;
    times in the fault specs are seconds since it started.
    """
    import time

    fs = FAULT_SETS.get(name)
    if fs is None:
        raise ConfigError(f"unknown fault set {name!r}; `tcc-study faults --list` shows them")
    kinds = {s["kind"] for s in fs.specs}
    if not kinds <= ADDITIVE_KINDS:
        raise ConfigError(
            f"fault set {name!r} needs to drop or alter other nodes' frames ({', '.join(sorted(kinds))}); "
            "a separate node can only add frames: replay, forge, forge-sensor, flood-zero, flood-random"
        )
    inj = Injector(contract, fs.specs, seed)
    t0 = time.monotonic()
    due = 0.0
    try:
        while duration is None or time.monotonic() - t0 < duration:
            msg = bus.recv(timeout=max(0.0, due - (time.monotonic() - t0)))
            if msg is not None and msg.arbitration_id == inj.speed_id:
                inj.history.append((time.monotonic() - t0, msg))  # what `replay` re-sends later
            if time.monotonic() - t0 < due:
                continue
            for out in inj.emulator([], due):
                try:
                    bus.send(out)
                except (can.CanError, OSError):
                    inj.injected["send_failures"] += 1
            due += 1e-3
    except KeyboardInterrupt:
        pass  # Ctrl-C is the documented way to end an open-ended run; what was injected is still reported
    return inj.injected
