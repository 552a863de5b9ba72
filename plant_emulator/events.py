"""Physical disturbances: engine tip-in/out, unknown torques, road load, drift, ENGINE_TORQUE faults.

Each disturbance is an :class:`Event` of a catalogued kind (:data:`KINDS`) with SI parameters and a
stated physical size.  They compose: a scenario file's ``"disturbances": [...]`` list and the CLIs'
repeatable ``--disturbance NAME[:key=value,...]`` both give events, and :class:`Disturbances` (a pure
object: time in, :class:`~plant_emulator.inputs.PlantInputs` and the ECM's torque report out) sums them
for each plant step.  ``tcc-study disturbances --list`` prints the catalogue.

The ECM's torque report.  ENGINE_TORQUE carries the engine's mean torque as the ECM's torque model
estimates it: the actual mean torque (tip-ins included; an accessory load and a misfire are not)
through a first-order lag ``ecm_lag`` (10-30 ms in production torque structures) times ``1 + error``;
the ``torque_*`` kinds add a bias, a transport delay, a missing (invalid) signal or a frozen value.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from plant_emulator.inputs import NO_INPUTS, PlantInputs
from tcc_shared.errors import ConfigError
from tcc_shared.units import PA_PER_KPA

INF = math.inf


@dataclass(frozen=True)
class Param:
    """One parameter of a disturbance kind: default, unit, physical range and meaning."""

    default: float
    unit: str
    lo: float
    hi: float
    help: str


@dataclass(frozen=True)
class Kind:
    name: str
    family: str
    """``engine`` (the ECM knows it), ``unknown`` (no signal reports it), ``road``, ``drift``, ``signal``."""
    summary: str
    params: Mapping[str, Param]


def _p(default: float, unit: str, lo: float, hi: float, help: str) -> Param:
    return Param(default, unit, lo, hi, help)


_AT = _p(4.0, "s", 0.0, 3600.0, "onset time")
_START = _p(4.0, "s", 0.0, 3600.0, "start of the change")
_END = _p(INF, "s", 0.0, INF, "end (inf: to the end of the run)")

KINDS: dict[str, Kind] = {
    k.name: k
    for k in (
        Kind(
            "tipin",
            "engine",
            "engine torque step/ramp (driver's pedal); ENGINE_TORQUE follows through the ECM's lag",
            {
                "at": _AT,
                "delta": _p(30.0, "N m", -200.0, 200.0, "torque change"),
                "rise": _p(0.2, "s", 0.0, 5.0, "ramp time"),
            },
        ),
        Kind(
            "tipout",
            "engine",
            "engine torque reduction (pedal lift); ENGINE_TORQUE follows through the ECM's lag",
            {
                "at": _AT,
                "delta": _p(-30.0, "N m", -200.0, 200.0, "torque change"),
                "rise": _p(0.2, "s", 0.0, 5.0, "ramp time"),
            },
        ),
        Kind(
            "accessory",
            "unknown",
            "A/C compressor clutch-in on the crank shaft; no CAN signal reports it",
            {
                "at": _AT,
                "torque": _p(15.0, "N m", -60.0, 60.0, "load on the pump shaft"),
                "rise": _p(0.02, "s", 0.0, 2.0, "engagement time"),
                "end": _END,
            },
        ),
        Kind(
            "misfire",
            "unknown",
            "one missing firing pulse every N firings (N = cylinders: once per engine cycle)",
            {"start": _START, "end": _END, "every": _p(4.0, "firings", 2.0, 1000.0, "firings per misfire")},
        ),
        Kind(
            "grade",
            "road",
            "road grade step (rise over run) reached over a ramp",
            {
                "at": _AT,
                "grade": _p(0.05, "-", -0.3, 0.3, "grade change"),
                "rise": _p(0.5, "s", 0.0, 30.0, "ramp time"),
            },
        ),
        Kind(
            "pothole",
            "road",
            "half-sine torque impulse on the output, referred to the turbine shaft",
            {
                "at": _AT,
                "torque": _p(100.0, "N m", -1000.0, 1000.0, "peak torque at the turbine shaft"),
                "width": _p(0.05, "s", 0.005, 1.0, "impulse duration"),
            },
        ),
        Kind(
            "friction",
            "drift",
            "clutch friction coefficient drifts linearly to `scale` over [start, end] (temperature, ageing); "
            "`slope` sets the mu(slip) gradient (negative: judder-prone)",
            {
                "start": _START,
                "end": _p(6.0, "s", 0.0, 3600.0, "end of the drift (then held)"),
                "scale": _p(0.7, "-", 0.3, 2.0, "final mu relative to the plant's"),
                "slope": _p(0.0, "1/(100 RPM)", -0.5, 0.5, "relative mu change per 100 RPM of slip"),
            },
        ),
        Kind(
            "hydraulic_gain",
            "drift",
            "apply pressure per commanded pressure drifts linearly to `gain` over [start, end]",
            {
                "start": _START,
                "end": _p(6.0, "s", 0.0, 3600.0, "end of the drift"),
                "gain": _p(0.8, "-", 0.3, 2.0, "final gain"),
            },
        ),
        Kind(
            "kiss_point",
            "drift",
            "clutch kiss (stroke) pressure shifts linearly by `offset` over [start, end]",
            {
                "start": _START,
                "end": _p(6.0, "s", 0.0, 3600.0, "end of the drift"),
                "offset": _p(10.0, "kPa", -40.0, 100.0, "kiss pressure change"),
            },
        ),
        Kind(
            "torque_bias",
            "signal",
            "ENGINE_TORQUE reads `pct` % off from `start` on",
            {"start": _START, "end": _END, "pct": _p(30.0, "%", -90.0, 200.0, "error of the broadcast value")},
        ),
        Kind(
            "torque_late",
            "signal",
            "ENGINE_TORQUE arrives `ms` late (a slower ECM task, gateway delay) from `start` on",
            {"start": _START, "end": _END, "ms": _p(30.0, "ms", 0.0, 500.0, "extra delay")},
        ),
        Kind(
            "torque_missing",
            "signal",
            "ENGINE_TORQUE flagged invalid (EngineTorqueValid = 0) in [start, end)",
            {"start": _START, "end": _END},
        ),
        Kind(
            "torque_frozen",
            "signal",
            "ENGINE_TORQUE keeps its value at `start`, still flagged valid, in [start, end)",
            {"start": _START, "end": _END},
        ),
    )
}


@dataclass(frozen=True)
class Event:
    """One disturbance: a catalogued kind with every parameter resolved (SI but kPa/ms/% as catalogued)."""

    kind: str
    params: Mapping[str, float]

    @property
    def onset(self) -> float:
        """When the disturbance starts to act, s."""
        p = self.params
        return float(p.get("at", p.get("start", 0.0)))

    @property
    def family(self) -> str:
        return KINDS[self.kind].family

    def label(self) -> str:
        return self.kind + "".join(
            f":{k}={v:g}" for k, v in self.params.items() if v != KINDS[self.kind].params[k].default
        )

    def describe(self) -> str:
        """The event in words, with its physical size."""
        p = self.params
        k = self.kind
        if k in ("tipin", "tipout"):
            return f"engine torque {p['delta']:+g} N m at {p['at']:g} s over {p['rise'] * 1e3:g} ms (ECM knows it)"
        if k == "accessory":
            rise = p["rise"] * 1e3
            return f"{p['torque']:g} N m unreported load on the pump shaft from {p['at']:g} s ({rise:g} ms rise)"
        if k == "misfire":
            return f"one firing pulse in {p['every']:g} missing, {p['start']:g}-{p['end']:g} s (not reported)"
        if k == "grade":
            return f"road grade {p['grade'] * 100:+g} % at {p['at']:g} s over {p['rise']:g} s"
        if k == "pothole":
            impulse = p["torque"] * p["width"] * 2.0 / math.pi
            return (
                f"{p['torque']:g} N m half-sine on the output (turbine-shaft equivalent), {p['width'] * 1e3:g} ms "
                f"at {p['at']:g} s: {impulse:.2f} N m s"
            )
        if k == "friction":
            return f"clutch mu x{p['scale']:g} over {p['start']:g}-{p['end']:g} s, slope {p['slope']:+g} per 100 RPM"
        if k == "hydraulic_gain":
            return f"apply pressure gain x{p['gain']:g} over {p['start']:g}-{p['end']:g} s"
        if k == "kiss_point":
            return f"kiss pressure {p['offset']:+g} kPa over {p['start']:g}-{p['end']:g} s"
        if k == "torque_bias":
            return f"ENGINE_TORQUE {p['pct']:+g} % from {p['start']:g} s"
        if k == "torque_late":
            return f"ENGINE_TORQUE {p['ms']:g} ms late from {p['start']:g} s"
        if k == "torque_missing":
            return f"ENGINE_TORQUE invalid {p['start']:g}-{p['end']:g} s"
        return f"ENGINE_TORQUE frozen {p['start']:g}-{p['end']:g} s"


def make_event(kind: str, params: Mapping[str, Any] | None = None, source: str = "disturbance") -> Event:
    """Validate ``params`` against the catalogue entry ``kind`` and fill in the defaults."""
    if kind not in KINDS:
        raise ConfigError(f"{source}: unknown disturbance {kind!r}; known: {', '.join(KINDS)}")
    spec = KINDS[kind].params
    raw = dict(params or {})
    unknown = set(raw) - set(spec)
    if unknown:
        raise ConfigError(f"{source}: {kind} has no parameter {sorted(unknown)[0]!r}; it takes {', '.join(spec)}")
    out: dict[str, float] = {}
    for name, prm in spec.items():
        v = raw.get(name, prm.default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{source}: {kind}.{name} must be a number ({prm.unit}), got {v!r}")
        v = float(v)
        if math.isnan(v) or not prm.lo <= v <= prm.hi:
            raise ConfigError(f"{source}: {kind}.{name} = {v:g} {prm.unit} is outside {prm.lo:g}..{prm.hi:g}")
        out[name] = v
    if "start" in out and "end" in out and out["end"] <= out["start"]:
        raise ConfigError(f"{source}: {kind} must end after it starts ({out['start']:g} .. {out['end']:g} s)")
    return Event(kind, out)


def parse_event(text: str) -> Event:
    """``NAME[:key=value,...]`` (the CLI form), e.g. ``tipin:delta=40,rise=0.1``."""
    name, _, rest = text.strip().partition(":")
    params: dict[str, float] = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise ConfigError(f"--disturbance {text!r}: expected key=value, got {item!r}")
        try:
            params[key.strip()] = float(value)
        except ValueError:
            raise ConfigError(f"--disturbance {text!r}: {key.strip()} must be a number, got {value!r}") from None
    return make_event(name.strip(), params, f"--disturbance {text!r}")


def events_from_json(raw: Any, source: str) -> tuple[Event, ...]:
    """A scenario file's ``"disturbances"``: a list of ``{"kind": NAME, key: value, ...}`` objects."""
    if raw is None:
        return ()
    if not isinstance(raw, list) or not all(isinstance(d, dict) for d in raw):
        raise ConfigError(f"{source}: 'disturbances' must be a list of objects with a 'kind'")
    out = []
    for i, d in enumerate(raw):
        params = {k: v for k, v in d.items() if k != "kind"}
        kind = d.get("kind")
        if not isinstance(kind, str):
            raise ConfigError(f"{source}: disturbances[{i}] needs a 'kind' (one of {', '.join(KINDS)})")
        out.append(make_event(kind, params, f"{source}: disturbances[{i}]"))
    return tuple(out)


def _ramp(t: float, t0: float, rise: float) -> float:
    """0 before ``t0``, 1 after ``t0 + rise``, linear between."""
    if t <= t0:
        return 0.0
    if rise <= 0.0 or t >= t0 + rise:
        return 1.0
    return (t - t0) / rise


def _drift(t: float, start: float, end: float) -> float:
    return _ramp(t, start, end - start)


ECM_LAG = 0.02
"""s, the ECM torque model's lag behind the actual mean torque (10-30 ms in production)."""


@dataclass
class Disturbances:
    """All events of a run, summed per step.  Pure object: :meth:`inputs` and :meth:`torque_report`
    take the time; :meth:`reset` restarts it."""

    events: tuple[Event, ...] = ()
    ecm_lag: float = ECM_LAG
    torque_error_pct: float = 0.0
    """The ECM torque model's standing error, % (``--torque-signal-error``)."""
    _inputs: PlantInputs = field(default_factory=PlantInputs, init=False)
    _lagged: float = field(default=math.nan, init=False)
    _last_t: float = field(default=math.nan, init=False)
    _lag_dt: float = field(default=math.nan, init=False)
    _lag_of: float = field(default=math.nan, init=False)
    _lag_a: float = field(default=0.0, init=False)
    """The lag's coefficient ``exp(-dt / ecm_lag)``, kept for the ``dt`` and ``ecm_lag`` it was computed for."""
    _history: deque[tuple[float, float]] = field(default_factory=deque, init=False)
    _frozen: float = field(default=math.nan, init=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.ecm_lag) and 0.0 <= self.ecm_lag <= 1.0):
            raise ConfigError(f"ECM torque lag must be within 0..1 s, got {self.ecm_lag!r}")
        self._plant_events = tuple(e for e in self.events if e.family != "signal")
        self._signal_events = tuple(e for e in self.events if e.family == "signal")
        self.reset()

    def reset(self) -> None:
        self._lagged = math.nan
        self._last_t = math.nan
        self._history = deque()
        self._frozen = math.nan

    def inputs(self, t: float) -> PlantInputs:
        """The plant inputs at time ``t`` (s).  Returns :data:`NO_INPUTS` when nothing acts."""
        if not self._plant_events:
            return NO_INPUTS
        x = self._inputs
        x.engine_torque_delta = x.pump_load = x.output_torque = x.grade_delta = x.kiss_offset = 0.0
        x.friction_scale = x.hydraulic_gain = 1.0
        x.friction_slope = 0.0
        x.misfire_every = 0
        for e in self._plant_events:
            p = e.params
            k = e.kind
            if k in ("tipin", "tipout"):
                x.engine_torque_delta += p["delta"] * _ramp(t, p["at"], p["rise"])
            elif k == "accessory":
                if t < p["end"]:
                    x.pump_load += p["torque"] * _ramp(t, p["at"], p["rise"])
            elif k == "misfire":
                if p["start"] <= t < p["end"]:
                    x.misfire_every = round(p["every"])
            elif k == "grade":
                x.grade_delta += p["grade"] * _ramp(t, p["at"], p["rise"])
            elif k == "pothole":
                if p["at"] <= t < p["at"] + p["width"]:
                    x.output_torque += p["torque"] * math.sin(math.pi * (t - p["at"]) / p["width"])
            elif k == "friction":
                a = _drift(t, p["start"], p["end"])
                x.friction_scale *= 1.0 + (p["scale"] - 1.0) * a
                x.friction_slope += p["slope"] * a
            elif k == "hydraulic_gain":
                x.hydraulic_gain *= 1.0 + (p["gain"] - 1.0) * _drift(t, p["start"], p["end"])
            elif k == "kiss_point":
                x.kiss_offset += p["offset"] * PA_PER_KPA * _drift(t, p["start"], p["end"])
        return x

    def torque_report(self, t: float, mean_torque: float) -> tuple[float, bool]:
        """What the ECM broadcasts at ``t`` for the engine's actual mean torque (N·m): value and validity."""
        dt = 0.0 if self._last_t != self._last_t else t - self._last_t
        self._last_t = t
        if self._lagged != self._lagged or self.ecm_lag <= 0.0:
            self._lagged = mean_torque
        else:
            if dt != self._lag_dt or self.ecm_lag != self._lag_of:  # computed again only when they change
                self._lag_a = math.exp(-dt / self.ecm_lag)
                self._lag_dt, self._lag_of = dt, self.ecm_lag
            a = self._lag_a
            self._lagged = a * self._lagged + (1.0 - a) * mean_torque
        value = self._lagged * (1.0 + self.torque_error_pct / 100.0)
        if not self._signal_events:
            return value, True
        delay = 0.0
        for e in self._signal_events:
            p = e.params
            if e.kind == "torque_late" and p["start"] <= t < p["end"]:
                delay = max(delay, p["ms"] * 1e-3)
        hist = self._history
        hist.append((t, value))
        while len(hist) > 1 and hist[1][0] <= t - delay + 1e-12:
            hist.popleft()
        if delay > 0.0:
            value = hist[0][1]
        valid = True
        frozen_now = False
        for e in self._signal_events:
            p = e.params
            active = p["start"] <= t < p["end"]
            if e.kind == "torque_bias" and active:
                value *= 1.0 + p["pct"] / 100.0
            elif e.kind == "torque_missing" and active:
                valid = False
            elif e.kind == "torque_frozen" and active:
                frozen_now = True
        if frozen_now:
            if self._frozen != self._frozen:
                self._frozen = value
            value = self._frozen
        else:
            self._frozen = math.nan
        return value, valid


def catalogue_lines() -> Iterable[str]:
    """``tcc-study disturbances --list``: every kind with its parameters, units, defaults and ranges."""
    for kind in KINDS.values():
        yield f"{kind.name:<15} [{kind.family}] {kind.summary}"
        for name, p in kind.params.items():
            yield f"    {name:<8} {p.default:<8g} {p.unit:<12} {p.lo:g}..{p.hi:g}  {p.help}"
