"""Controller plug-in API: every slip-control law the TCU can run, by name.

A name is one of

* a built-in law (``idobc``, ``ddobc``, ``dopc``, ``pi``);
* a name registered in the entry-point group ``tcc_hil.controllers`` by any installed distribution
  (the four built-ins are registered there too, by this package's ``pyproject.toml``);
* ``MODULE:ATTRIBUTE``, e.g. ``mypkg.laws:MyController``: imported directly (the current directory is
  tried as well, as ``uvicorn`` and ``flask --app`` do, so a module next to the command line works).

A plugged controller is a *core*: the pure law only.  :class:`~tcu.controllers.slip.SlipController`
wraps it exactly as it wraps the built-in cores -- the actuator lead on the request, the output stage
(pressure limits, rate limit, stroke floor, calibration), the actuator prediction the next step sees as
``applied_torque``, the clutch adaptation, and the fail-safe: a non-finite request, or any exception the
plug-in raises, releases the clutch (0 Pa) and sets ``FaultControllerNonfinite``, which drives the TCU to
FAIL_SAFE.  The TCU's state machine decides when the law runs: it is reset bumplessly on every entry
into SLIP and stepped once per control tick while in SLIP.

The protocol (:class:`PluginController`)::

    class MyController:
        name = "my-pi"          # shown in logs and study tables (default: the class name)
        code = 15               # TCU_STATUS.ActiveController (default PLUGIN_CODE; 0..3 are the built-ins')

        def __init__(self, context):          # optional: a ControllerContext (nominal model, tuning)
            ...

        def reset(self, omega_p, omega_t, torque, engine_torque):
            '''Bumpless start: measured speeds (rad/s), clutch torque in force (N·m), engine torque (N·m).'''

        def step(self, omega_p, omega_t, slip_target, engine_torque, dt, applied_torque, saturated):
            '''One tick -> clutch torque request, N·m (>= 0 closes the clutch).'''

``engine_torque`` is ENGINE_TORQUE as the shell holds it (the last valid value; 0 before any, or with
``ControllerConfig(feedforward=False)``): a plugged law does its own feed-forward.  ``applied_torque``
is the clutch torque the actuator model predicts for the last command and ``saturated`` is +1 / -1 /
0 when the output stage clamped it from above / below / not at all (use them for anti-windup).
``TCU_STATUS.EstDisturbance`` reads 0 for a plugged law.

Register a controller in your own distribution's ``pyproject.toml``::

    [project.entry-points."tcc_hil.controllers"]
    my-pi = "mypkg.laws:MyController"

then ``tcu --controller my-pi``, ``tcc-study run --controller my-pi`` and
``tcc-study sweep --controllers idobc,my-pi`` all run it.
"""

from __future__ import annotations

import importlib
import inspect
import logging
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, Protocol, runtime_checkable

import numpy as np

from tcc_shared.errors import ConfigError
from tcu.controllers.core import CoreRecord

log = logging.getLogger(__name__)

GROUP = "tcc_hil.controllers"
"""The entry-point group controllers register in."""
BUILTIN = ("idobc", "ddobc", "dopc", "pi")
"""The built-in laws, in their documented order (``tcu.controllers.slip.CONTROLLERS``)."""
BUILTIN_CODES = {"pi": 0, "dopc": 1, "ddobc": 2, "idobc": 3}
"""``TCU_STATUS.ActiveController`` of the built-ins (the DBC's VAL_ table)."""
PLUGIN_CODE = 15
"""``TCU_STATUS.ActiveController`` of a plugged controller that states no code: the largest value of
the 4-bit signal, outside the DBC's value table of the built-ins (a decoder shows the number)."""


@runtime_checkable
class PluginController(Protocol):
    """What a plugged slip controller provides (see the module documentation)."""

    def reset(self, omega_p: float, omega_t: float, torque: float, engine_torque: float) -> None: ...

    def step(
        self,
        omega_p: float,
        omega_t: float,
        slip_target: float,
        engine_torque: float,
        dt: float,
        applied_torque: float,
        saturated: int,
    ) -> float: ...


@dataclass(frozen=True)
class ControllerContext:
    """What a plug-in's factory may design from: the TCU's nominal model, never the plant's.

    Attributes
    ----------
    nominal : tcc_shared.physics.params.NominalModel
        The TCU's nominal driveline (converter, clutch, inertias, actuator).
    model : tcc_shared.physics.linear_model.LinearModel
        Its physical-form linearisation (states pump, turbine, stator speed; input clutch torque).
    config : tcu.controllers.slip.ControllerConfig
        The shell's tuning (e.g. ``pi_bandwidth``, ``feedforward``).
    name : str
        The name the controller was selected by.
    """

    nominal: Any
    model: Any
    config: Any
    name: str


@dataclass(frozen=True)
class ControllerEntry:
    """One resolvable controller.

    Attributes
    ----------
    name : str
        The name it was selected by (``idobc``, ``my-pi``, ``mypkg.laws:MyController``).
    builtin : bool
        True for the four laws of :mod:`tcu.controllers.slip`.
    factory : callable or None
        The plug-in's class or factory (None for a built-in).
    """

    name: str
    builtin: bool
    factory: Callable[..., Any] | None = field(default=None, compare=False)

    @property
    def code(self) -> int:
        """``TCU_STATUS.ActiveController`` for this controller."""
        if self.builtin:
            return BUILTIN_CODES[self.name]
        code = getattr(self.factory, "code", PLUGIN_CODE)
        return int(code)

    @property
    def label(self) -> str:
        """Human-readable name (the plug-in's ``name`` attribute, else the selected name)."""
        return self.name if self.builtin else str(getattr(self.factory, "name", self.name))


@dataclass(frozen=True)
class BuiltinController:
    """Entry-point target of a built-in law (the name is all :func:`tcu.controllers.slip.make_slip_controller`
    needs; the built-ins are constructed there, unchanged)."""

    name: str


idobc = BuiltinController("idobc")
ddobc = BuiltinController("ddobc")
dopc = BuiltinController("dopc")
pi = BuiltinController("pi")


def registered() -> dict[str, Any]:
    """Entry points of the group ``tcc_hil.controllers``, by name (not loaded)."""
    try:
        eps = entry_points(group=GROUP)
    except Exception:  # a broken distribution's metadata must not stop the TCU
        return {}
    return {ep.name: ep for ep in eps}


def available() -> list[str]:
    """Every name that resolves without ``MODULE:ATTRIBUTE``: the built-ins, then registered plug-ins."""
    return [*BUILTIN, *sorted(n for n in registered() if n not in BUILTIN)]


def _choices() -> str:
    return f"choose one of {', '.join(available())}, or MODULE:CLASS (a plug-in, see tcu.controllers.registry)"


def _import(module: str) -> Any:
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        cwd = os.getcwd()
        if exc.name is not None and module.startswith(exc.name) and cwd not in sys.path and "" not in sys.path:
            sys.path.insert(0, cwd)  # a module next to the command line (console scripts lack the cwd)
            try:
                return importlib.import_module(module)
            except ModuleNotFoundError:
                sys.path.remove(cwd)
        raise


def _load_target(name: str, target: str) -> Any:
    module, _, attr = target.partition(":")
    if not module or not attr:
        raise ConfigError(f"controller {name!r}: expected MODULE:CLASS, got {target!r}")
    try:
        obj: Any = _import(module)
    except Exception as exc:
        raise ConfigError(f"controller {name!r}: cannot import {module!r}: {type(exc).__name__}: {exc}") from None
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ConfigError(f"controller {name!r}: module {module!r} has no attribute {attr!r}") from None
    return obj


def _entry(name: str, obj: Any) -> ControllerEntry:
    if isinstance(obj, BuiltinController):
        return ControllerEntry(obj.name, True)
    if not callable(obj):
        raise ConfigError(f"controller {name!r}: {obj!r} is not a class or factory")
    code = getattr(obj, "code", PLUGIN_CODE)
    if not (isinstance(code, int) and 4 <= code <= 15):
        raise ConfigError(
            f"controller {name!r}: code must be a whole number in 4..15 (TCU_STATUS.ActiveController; 0..3 are "
            f"the built-ins'), got {code!r}"
        )
    return ControllerEntry(name, False, obj)


def resolve(name: str) -> ControllerEntry:
    """The controller selected by ``name``.

    Parameters
    ----------
    name : str
        A built-in, a registered name or ``MODULE:ATTRIBUTE``.

    Returns
    -------
    ControllerEntry

    Raises
    ------
    tcc_shared.errors.ConfigError
        One line naming the choices (unknown name) or the import problem (``MODULE:ATTRIBUTE``).
    """
    if not isinstance(name, str) or not name:
        raise ConfigError(f"unknown controller {name!r}; {_choices()}")
    if name in BUILTIN:
        return ControllerEntry(name, True)
    eps = registered()
    if name in eps:
        try:
            obj = eps[name].load()
        except Exception as exc:
            raise ConfigError(f"controller {name!r}: entry point {eps[name].value!r} failed to load: {exc}") from None
        return _entry(name, obj)
    if ":" in name:
        return _entry(name, _load_target(name, name))
    raise ConfigError(f"unknown controller {name!r}; {_choices()}")


class PluginCoreError(ArithmeticError):
    """A plugged controller raised: the shell treats it as a non-finite output (clutch released)."""


class PluggedCore:
    """A :class:`PluginController` in the shape of the built-in cores (``reset(y, u0, w)``,
    ``step(y, r, u_applied, saturated, dt, w=...) -> u``, ``record``), for
    :class:`~tcu.controllers.slip.SlipController`.

    Any exception from the plug-in becomes :class:`PluginCoreError` (an ``ArithmeticError``), which the
    shell handles like a non-finite output; the first one of each kind is logged with its traceback and
    the last is kept in :attr:`last_error`.
    """

    def __init__(self, entry: ControllerEntry, context: ControllerContext) -> None:
        self.entry = entry
        self.name = entry.label
        factory = entry.factory
        assert factory is not None
        try:
            takes_context = _takes_argument(factory)
            self.law = factory(context) if takes_context else factory()
        except ConfigError:
            raise
        except Exception as exc:
            raise ConfigError(f"controller {entry.name!r}: construction failed: {type(exc).__name__}: {exc}") from exc
        for method in ("reset", "step"):
            if not callable(getattr(self.law, method, None)):
                raise ConfigError(f"controller {entry.name!r}: {type(self.law).__name__} has no {method}() method")
        self.integral = np.zeros(0)  # the shell's EstDisturbance reads 0 for a plug-in
        self.record = CoreRecord(np.zeros(0), np.zeros(0))
        self.last_error: BaseException | None = None
        self._logged: set[type] = set()

    def _fail(self, exc: BaseException, where: str) -> PluginCoreError:
        self.last_error = exc
        if type(exc) not in self._logged:
            self._logged.add(type(exc))
            log.error("controller %s: %s raised %s: %s (clutch released)", self.name, where, type(exc).__name__, exc)
        return PluginCoreError(f"{self.name}.{where}: {type(exc).__name__}: {exc}")

    def reset(self, y: np.ndarray, u0: np.ndarray, w: float = 0.0) -> None:
        try:
            self.law.reset(float(y[0]), float(y[1]), float(u0[0]), float(w))
        except Exception as exc:
            raise self._fail(exc, "reset") from exc

    def step(
        self, y: np.ndarray, r: np.ndarray, u_applied: np.ndarray, saturated: int, dt: float, w: float = 0.0
    ) -> np.ndarray:
        try:
            u = float(
                self.law.step(float(y[0]), float(y[1]), float(r[0]), float(w), dt, float(u_applied[0]), saturated)
            )
        except Exception as exc:
            raise self._fail(exc, "step") from exc
        if not math.isfinite(u):
            self.last_error = FloatingPointError(f"step returned {u}")
        return np.array([u])


def _takes_argument(factory: Callable[..., Any]) -> bool:
    try:
        sig = inspect.signature(factory)
    except (TypeError, ValueError):
        return False
    for p in sig.parameters.values():
        if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) and p.default is p.empty:
            return True
        if p.kind == p.VAR_POSITIONAL:
            return True
    return False


def plugged_core(name: str, model: Any, config: Any, nominal: Any) -> PluggedCore:
    """The core of plug-in ``name`` built from the TCU's nominal model (called by
    :func:`tcu.controllers.slip.physical_core`)."""
    entry = resolve(name)
    if entry.builtin:
        raise ConfigError(f"controller {name!r} is built in")
    return PluggedCore(entry, ControllerContext(nominal=nominal, model=model, config=config, name=name))
