"""Scenario files: what the emulator plays -- slip-target profile, slip-control requests, engine torque,
initial operating point and faults.  JSON, documented in the README::

    {
      "name": "thesis",
      "duration": 10.0,                          # s
      "initial_pump_rpm": 1500, "initial_slip_rpm": 300,
      "slip_control": [[0.0, false], [4.0, true]],        # [t, on] steps
      "slip_target": [[0.0, 50], [6.0, 40], [7.0, 40], [8.0, 25, "ramp"]],   # [t, RPM, kind]
      "engine_torque": null,                     # null: a driver holds vehicle speed; else [t, N·m, kind]
      "faults": []                               # fault injections (see tcc-study faults --list)
    }

A profile is a list of points ``[t, value]`` or ``[t, value, "step"|"ramp"]``: the value holds from each
point; a point marked ``"ramp"`` is reached linearly from the previous point instead of stepped to.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from plant_emulator.events import Event, events_from_json
from tcc_shared.errors import ScenarioError


@dataclass(frozen=True)
class Profile:
    """Piecewise step/ramp signal."""

    points: tuple[tuple[float, float, str], ...]

    @classmethod
    def parse(cls, raw: Any, what: str) -> Profile:
        if not isinstance(raw, list) or not raw:
            raise ScenarioError(f"{what}: expected a non-empty list of [t, value] points")
        pts: list[tuple[float, float, str]] = []
        for i, p in enumerate(raw):
            if not isinstance(p, list) or len(p) not in (2, 3):
                raise ScenarioError(f"{what}[{i}]: expected [t, value] or [t, value, kind], got {p!r}")
            t, v = p[0], p[1]
            kind = p[2] if len(p) == 3 else "step"
            if isinstance(v, bool):
                v = 1.0 if v else 0.0
            if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in (t, v)):
                raise ScenarioError(f"{what}[{i}]: time and value must be finite numbers, got {p!r}")
            if kind not in ("step", "ramp"):
                raise ScenarioError(f"{what}[{i}]: kind must be 'step' or 'ramp', got {kind!r}")
            if pts and t < pts[-1][0]:
                raise ScenarioError(f"{what}[{i}]: times must not decrease ({t} after {pts[-1][0]})")
            pts.append((float(t), float(v), kind))
        return cls(tuple(pts))

    def __call__(self, t: float) -> float:
        pts = self.points
        if t <= pts[0][0]:
            return pts[0][1]
        for (t0, v0, _k0), (t1, v1, k1) in itertools.pairwise(pts):
            if t < t1:
                if k1 == "ramp" and t1 > t0:
                    return v0 + (v1 - v0) * (t - t0) / (t1 - t0)
                return v0
        return pts[-1][1]


@dataclass(frozen=True)
class Scenario:
    name: str
    duration: float
    slip_target: Profile
    slip_control: Profile
    engine_torque: Profile | None = None
    initial_pump_rpm: float = 1500.0
    initial_slip_rpm: float = 300.0
    faults: tuple[dict[str, Any], ...] = field(default_factory=tuple)
    disturbances: tuple[Event, ...] = field(default_factory=tuple)
    """Physical disturbances (:mod:`plant_emulator.events`)."""

    @classmethod
    def from_dict(cls, raw: Any, source: str = "scenario") -> Scenario:
        if not isinstance(raw, dict):
            raise ScenarioError(f"{source}: expected a JSON object")
        known = {
            "name",
            "duration",
            "slip_target",
            "slip_control",
            "engine_torque",
            "initial_pump_rpm",
            "initial_slip_rpm",
            "faults",
            "disturbances",
            "description",
        }
        unknown = set(raw) - known
        if unknown:
            raise ScenarioError(f"{source}: unknown keys {sorted(unknown)}")
        try:
            duration = float(raw["duration"])
        except (KeyError, TypeError, ValueError):
            raise ScenarioError(f"{source}: 'duration' (s) is required and must be a number") from None
        if not (math.isfinite(duration) and 0 < duration <= 3600):
            raise ScenarioError(f"{source}: duration must be in (0, 3600] s, got {duration}")
        for key in ("slip_target", "slip_control"):
            if key not in raw:
                raise ScenarioError(f"{source}: '{key}' is required")
        target = Profile.parse(raw["slip_target"], f"{source}: slip_target")
        if any(not 0 <= v <= 500 for _t, v, _k in target.points):
            raise ScenarioError(f"{source}: slip_target values must be within 0..500 RPM")
        torque = raw.get("engine_torque")
        torque_profile = None if torque is None else Profile.parse(torque, f"{source}: engine_torque")
        lo, hi = ENGINE_TORQUE_RANGE
        if torque_profile is not None and any(not lo <= v <= hi for _t, v, _k in torque_profile.points):
            raise ScenarioError(f"{source}: engine_torque values must be within {lo:.0f}..{hi:.0f} N·m")
        control = Profile.parse(raw["slip_control"], f"{source}: slip_control")
        if any(v not in (0.0, 1.0) for _t, v, _k in control.points):
            raise ScenarioError(f"{source}: slip_control values must be true/false (or 0/1)")
        for name, prof in (("slip_target", target), ("slip_control", control), ("engine_torque", torque_profile)):
            if prof is not None and any(not 0.0 <= t <= duration for t, _v, _k in prof.points):
                raise ScenarioError(f"{source}: {name} times must be within 0..duration ({duration} s)")
        faults = raw.get("faults", [])
        if not isinstance(faults, list) or not all(isinstance(f, dict) for f in faults):
            raise ScenarioError(f"{source}: 'faults' must be a list of objects")
        vals = {}
        for key, default in (("initial_pump_rpm", 1500.0), ("initial_slip_rpm", 300.0)):
            v = raw.get(key, default)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)):
                raise ScenarioError(f"{source}: {key} must be a finite number")
            vals[key] = float(v)
        p_lo, p_hi = INITIAL_PUMP_RANGE
        if not p_lo <= vals["initial_pump_rpm"] <= p_hi:
            raise ScenarioError(f"{source}: initial_pump_rpm must be within {p_lo:.0f}..{p_hi:.0f} RPM")
        if not 0.0 < vals["initial_slip_rpm"] < vals["initial_pump_rpm"]:
            raise ScenarioError(f"{source}: initial_slip_rpm must be above 0 and below initial_pump_rpm")
        return cls(
            name=str(raw.get("name", source)),
            duration=duration,
            slip_target=target,
            slip_control=control,
            engine_torque=torque_profile,
            faults=tuple(faults),
            disturbances=events_from_json(raw.get("disturbances"), source),
            **vals,
        )


BUILTIN = ("thesis", "cruise", "step", "tipout", "hold", "low_rpm")

ENGINE_TORQUE_RANGE = (-300.0, 800.0)
"""N·m: an engine's mean torque in a scenario, from overrun drag to well above a passenger-car peak (the
engine model accepts far less than the ENGINE_TORQUE signal's range)."""
INITIAL_PUMP_RANGE = (300.0, 6000.0)
"""RPM: the plants' accepted initial pump speeds."""
MAX_SCENARIO_BYTES = 1_000_000
"""A scenario file is a few kB; anything larger is not one (and is not read into memory whole)."""


def load_scenario(name_or_path: str, duration: float | None = None) -> Scenario:
    """A built-in scenario by name or a JSON file; ``duration`` overrides the file's."""
    if name_or_path in BUILTIN:
        text = (resources.files("plant_emulator") / "scenarios" / f"{name_or_path}.json").read_text()
        source = name_or_path
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ScenarioError(f"scenario {name_or_path!r} is neither a built-in ({', '.join(BUILTIN)}) nor a file")
        try:
            with path.open("rb") as fh:
                blob = fh.read(MAX_SCENARIO_BYTES + 1)
        except OSError as exc:
            raise ScenarioError(f"cannot read scenario {path}: {exc.strerror or exc}") from None
        if len(blob) > MAX_SCENARIO_BYTES:
            raise ScenarioError(f"scenario {path}: larger than {MAX_SCENARIO_BYTES} bytes, not a scenario file")
        try:
            text = blob.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ScenarioError(f"scenario {path}: not a UTF-8 text (JSON) file (byte {exc.start})") from None
        source = str(path)
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"scenario {source}: invalid JSON at line {exc.lineno}: {exc.msg}") from None
    except RecursionError:
        raise ScenarioError(f"scenario {source}: JSON nested too deeply") from None
    sc = Scenario.from_dict(raw, source)
    if duration is not None:
        if not (math.isfinite(duration) and duration > 0):
            raise ScenarioError(f"duration must be a positive number of seconds, got {duration}")
        sc = replace(sc, duration=duration)
    return sc
