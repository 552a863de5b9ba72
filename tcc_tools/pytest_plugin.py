"""pytest plugin of tcc-hil: bus-level test fixtures for your own controller or ECU.

Installed with the package (entry point ``pytest11``: ``tcc_hil``), so ``pip install tcc-hil`` is all a
test suite needs.  Fixtures (each is a factory: call it with the run's parameters):

``tcc_rig(controller=..., scenario=..., disturbances=..., faults=..., seed=..., plant=...)``
    The TCU and the plant emulator in one process, in lockstep on python-can's virtual bus -- the same
    services ``tcc-study run`` runs, deterministic: the same arguments give the same frames.  Returns a
    :class:`RigTrace` (a :class:`~tcc_tools.expect.BusTrace`): every raw frame, the recorder arrays,
    the metric set, and the assertions by DBC name.
``tcc_vcan_rig(...)``
    ``tcu`` and ``plant-emulator`` as two processes in lockstep on a real SocketCAN ``vcan0``.  Skips
    (with the reason) where there is no vcan0: run pytest inside ``tools/vcan-sandbox``.
``tcc_plant(interface=..., channel=..., scenario=..., mode="lockstep"|"realtime")``
    The emulator alone, as the plant of an external TCU (the HIL case: your ECU, or your controller
    process, on the other end of a python-can interface).  Defaults for the bus come from
    ``--tcc-interface`` / ``--tcc-channel`` (or ``TCC_HIL_INTERFACE`` / ``TCC_HIL_CHANNEL``).
``tcc_bus_recorder(interface=..., channel=...)``
    A sniffer: records every frame on a bus until ``.stop()`` (or the end of the test) and returns a
    :class:`~tcc_tools.expect.BusTrace`.
``tcc_contract``
    The packaged DBC (:class:`tcc_shared.contract.codec.Contract`).

Controllers are given by name (``idobc``, a registered plug-in, ``MODULE:CLASS``) or as the class itself
(:mod:`tcu.controllers.registry`).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import pytest

from tcc_shared.contract.codec import Contract
from tcc_tools.expect import BusAssertionError, BusTrace, trace_from_frames

__all__ = ["BusAssertionError", "BusRecorder", "BusTrace", "RigTrace", "controller_name", "vcan_available"]

SANDBOX_HINT = (
    "no SocketCAN vcan0 here: run pytest inside the sandbox, e.g. "
    "`tools/vcan-sandbox -- python -m pytest -m vcan` (it boots User-Mode Linux where the kernel has no CAN)"
)


def pytest_addoption(parser: pytest.Parser) -> None:
    g = parser.getgroup("tcc-hil", "tcc-hil bus-level fixtures")
    g.addoption("--tcc-interface", default=None, help="python-can interface of tcc_plant (HIL), e.g. socketcan, pcan")
    g.addoption("--tcc-channel", default=None, help="channel of tcc_plant, e.g. vcan0, can0, PCAN_USBBUS1")
    g.addoption("--tcc-bitrate", type=int, default=None, help="bit/s of tcc_plant's bus (ignored by socketcan)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "vcan: end-to-end tests on a real SocketCAN vcan0 (tools/vcan-sandbox)")
    config.addinivalue_line("markers", "hil: tests against an external TCU through tcc_plant")


def controller_name(controller: Any) -> str:
    """The name a controller is selected by: a string as is, a class as ``module:QualName``."""
    if isinstance(controller, str):
        return controller
    module, qual = getattr(controller, "__module__", None), getattr(controller, "__qualname__", None)
    if not module or not qual or "<locals>" in qual:
        raise TypeError(f"controller {controller!r}: give a name or a module-level class (importable by module:Class)")
    return f"{module}:{qual}"


def _copy(msg: can.Message, timestamp: float | None = None) -> can.Message:
    return can.Message(
        timestamp=msg.timestamp if timestamp is None else timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        dlc=msg.dlc,
        data=bytes(msg.data),
        is_fd=msg.is_fd,
        is_rx=msg.is_rx,
        channel=msg.channel,
        check=False,
    )


class _Collect(can.Listener):
    """Copies every frame it is given; with ``drop_echo`` it drops a received frame identical to one
    this node sent lately (python-can's udp_multicast hands a node its own frames back)."""

    def __init__(self, drop_echo: bool = False) -> None:
        self.frames: list[can.Message] = []
        self.drop_echo = drop_echo
        self._sent: deque[tuple[int, bytes]] = deque(maxlen=64)
        self._lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        key = (msg.arbitration_id, bytes(msg.data))
        with self._lock:
            if self.drop_echo:
                if not msg.is_rx:
                    self._sent.append(key)
                elif key in self._sent:
                    self._sent.remove(key)
                    return
            self.frames.append(_copy(msg))


# -- in-process lockstep rig ---------------------------------------------------------------------------
@dataclass
class RigTrace(BusTrace):
    """A :class:`~tcc_tools.expect.BusTrace` of one lockstep run, with the run's description and nodes.

    Attributes
    ----------
    run_spec : tcc_tools.runner.RunSpec
        What ran.
    tcu : tcu.service.TcuCore or None
        The TCU after the run (counters, state, controller).
    emulator : plant_emulator.service.EmulatorCore or None
        The emulator after the run.
    """

    run_spec: Any = None
    tcu: Any = field(default=None, repr=False)
    emulator: Any = field(default=None, repr=False)


def _fault_onsets(faults: str | None, emu: Any) -> list[float]:
    from plant_emulator.faults import fault_set

    if emu is None or not emu.fault_specs:
        return []
    if faults is not None and not fault_set(faults).failsafe_expected:
        return []
    return sorted(float(f.get("start", 0.0)) for f in emu.fault_specs)


def run_rig(
    controller: Any = "idobc",
    scenario: str = "cruise",
    duration: float | None = None,
    disturbances: str | tuple[str, ...] | list[str] = (),
    faults: str | None = None,
    seed: int = 0,
    plant: str = "nominal",
    level_pct: float = 0.0,
    log_path: str | Path | None = None,
    contract: Contract | None = None,
    **spec: Any,
) -> RigTrace:
    """One lockstep run (what the ``tcc_rig`` fixture calls); see :class:`tcc_tools.runner.RunSpec`.

    Parameters
    ----------
    controller : str or class
        Built-in, registered plug-in, ``MODULE:CLASS``, or the class.
    scenario : str
        Built-in scenario (``cruise``, ``hold``, ``step``, ``thesis``, ``tipout``) or a JSON file.
    duration : float, optional
        Simulated seconds (default: the scenario's).
    disturbances : str or sequence of str
        Physical disturbances ``NAME[:key=value,...]`` (``tcc-study disturbances --list``).
    faults : str, optional
        A named fault set (``tcc-study faults --list``).
    seed, plant, level_pct
        As ``tcc-study run``.
    log_path : path, optional
        Where to write the frames (candump ``.log``); default a temporary file.
    contract : Contract, optional
        Default: the packaged DBC.
    **spec
        Further :class:`~tcc_tools.runner.RunSpec` fields (``mismatch_pct``, ``calibration``, ``uds``, ...).

    Returns
    -------
    RigTrace
    """
    import tempfile

    from tcc_shared.node.bus import SIM_START_EPOCH
    from tcc_tools.runner import RunSpec, run_closed_loop

    if isinstance(disturbances, str):
        disturbances = (disturbances,)
    run_spec = RunSpec(
        controller=controller_name(controller),
        scenario=scenario,
        duration=duration,
        disturbances=tuple(disturbances),
        faults=faults,
        seed=seed,
        plant=plant,
        level_pct=level_pct,
        **spec,
    )
    contract = contract or Contract()
    tmp = None
    if log_path is None:
        tmp = tempfile.TemporaryDirectory(prefix="tcc-rig-")
        log_path = Path(tmp.name) / "rig.log"
    try:
        result = run_closed_loop(run_spec, trace=log_path, contract=contract, keep_nodes=True)
        with can.LogReader(str(log_path)) as reader:
            frames = list(reader)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return RigTrace(
        frames=frames,
        contract=contract,
        t0=SIM_START_EPOCH,
        data=result.data,
        metrics=result.metrics,
        fault_onsets=_fault_onsets(faults, result.emulator),
        log_path=None if tmp is not None else str(log_path),
        run_spec=run_spec,
        tcu=result.tcu,
        emulator=result.emulator,
    )


@pytest.fixture(scope="session")
def tcc_contract() -> Contract:
    """The packaged DBC, parsed once per session."""
    return Contract()


@pytest.fixture
def tcc_rig(tcc_contract: Contract, tmp_path: Path) -> Any:
    """Factory: ``tcc_rig(controller=..., scenario=..., ...) -> RigTrace`` (see :func:`run_rig`); the
    frames are also written to the test's ``tmp_path`` (``trace.log_path``)."""
    count = [0]

    def run(*args: Any, **kwargs: Any) -> RigTrace:
        count[0] += 1
        kwargs.setdefault("log_path", tmp_path / f"rig-{count[0]}.log")
        kwargs.setdefault("contract", tcc_contract)
        return run_rig(*args, **kwargs)

    return run


# -- two processes on vcan0 -----------------------------------------------------------------------------
def vcan_available(channel: str = "vcan0") -> bool:
    """Whether a SocketCAN ``channel`` can be bound here."""
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.bind((channel,))
        s.close()
        return True
    except (OSError, AttributeError):
        return False


def require_vcan(*tools: str, channel: str = "vcan0") -> None:
    """Module-level gate of a vcan test file: skip without ``channel`` (or a command in ``tools``, e.g.
    can-utils' ``candump``), fail instead where ``TCC_REQUIRE_VCAN=1`` (CI inside tools/vcan-sandbox)."""
    missing = [t for t in tools if shutil.which(t) is None]
    if vcan_available(channel) and not missing:
        return
    what = channel if not vcan_available(channel) else ", ".join(missing)
    if os.environ.get("TCC_REQUIRE_VCAN") == "1":
        pytest.fail(f"TCC_REQUIRE_VCAN=1 but {what} is missing", pytrace=False)
    pytest.skip(f"no {what} (run through tools/vcan-sandbox)", allow_module_level=True)


def wait_for_frame(frame_id: int, channel: str = "vcan0", timeout: float = 120.0) -> None:
    """Block until a frame with ``frame_id`` appears on ``channel`` (a node's Python start-up inside UML
    takes seconds: a signal sent before its handlers are installed would kill it)."""
    with can.Bus(interface="socketcan", channel=channel) as bus:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            m = bus.recv(timeout=0.5)
            if m is not None and m.arbitration_id == frame_id:
                return
    raise AssertionError(f"no frame 0x{frame_id:03X} on {channel} within {timeout:g} s")


def _skip_without_vcan(channel: str) -> None:
    if vcan_available(channel):
        return
    if os.environ.get("TCC_REQUIRE_VCAN") == "1":
        pytest.fail(f"TCC_REQUIRE_VCAN=1 but {channel} is missing", pytrace=False)
    sandbox = Path(__file__).resolve().parent.parent / "tools" / "vcan-sandbox"
    where = "" if sandbox.exists() else " (tools/vcan-sandbox is in the tcc-hil source tree)"
    pytest.skip(SANDBOX_HINT.replace("vcan0", channel) + where)


@pytest.fixture
def tcc_vcan_rig(tcc_contract: Contract, tmp_path: Path) -> Any:
    """Factory: ``tcc_vcan_rig(controller=..., scenario=..., duration=..., faults=..., seed=...,
    channel="vcan0", timeout=300) -> BusTrace``: ``tcu`` and ``plant-emulator`` as two processes in
    lockstep on SocketCAN; the trace is the emulator's log (simulated time).  Skips without vcan0."""

    def run(
        controller: Any = "idobc",
        scenario: str = "cruise",
        duration: float | None = None,
        faults: str | None = None,
        seed: int = 0,
        level_pct: float = 0.0,
        channel: str = "vcan0",
        timeout: float = 300.0,
        tcu_args: tuple[str, ...] = (),
        emulator_args: tuple[str, ...] = (),
    ) -> BusTrace:
        _skip_without_vcan(channel)
        from tcc_shared.node.bus import SIM_START_EPOCH

        bus = ["--interface", "socketcan", "--channel", channel, "--mode", "lockstep"]
        log = tmp_path / "vcan-emulator.log"
        emu_cmd = [sys.executable, "-m", "plant_emulator.cli", *bus, "--scenario", scenario, "--seed", str(seed)]
        emu_cmd += ["--level", str(level_pct), "--log", str(log), "-v", *emulator_args]
        if duration is not None:
            emu_cmd += ["--duration", str(duration)]
        if faults is not None:
            emu_cmd += ["--faults", faults]
        tcu_cmd = [sys.executable, "-m", "tcu.cli", *bus, "--controller", controller_name(controller), "-v"]
        tcu_cmd += list(tcu_args)
        pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
        tcu = subprocess.Popen(tcu_cmd, **pipes)  # type: ignore[call-overload]
        try:
            emu = subprocess.run(emu_cmd, timeout=timeout, **pipes)  # type: ignore[call-overload]
        finally:
            tcu.terminate()
            try:
                tcu_out = tcu.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                tcu.kill()
                tcu_out = tcu.communicate()
        if emu.returncode != 0:
            raise BusAssertionError(
                f"plant-emulator exited {emu.returncode}: {emu.stderr.strip()[-800:]}\ntcu: {tcu_out[1].strip()[-800:]}"
            )
        with can.LogReader(str(log)) as reader:
            frames = list(reader)
        onsets: list[float] = []
        if faults is not None:
            from plant_emulator.faults import fault_set

            fs = fault_set(faults)
            onsets = sorted(float(f.get("start", 0.0)) for f in fs.specs) if fs.failsafe_expected else []
        trace = trace_from_frames(frames, tcc_contract, t0=SIM_START_EPOCH, fault_onsets=onsets, log_path=str(log))
        trace.metrics = dict(trace.metrics or {}, tcu_stderr=tcu_out[1], emulator_stderr=emu.stderr)
        return trace

    return run


# -- the emulator alone, against an external TCU -----------------------------------------------------------
def run_plant(
    interface: str | None = None,
    channel: str | None = None,
    scenario: str = "cruise",
    duration: float | None = None,
    mode: str = "lockstep",
    seed: int = 0,
    level_pct: float = 0.0,
    faults: str | None = None,
    disturbances: str | tuple[str, ...] | list[str] = (),
    plant: str = "nominal",
    play_tester: bool = True,
    first_timeout: float = 30.0,
    lockstep_timeout: float = 2.0,
    bitrate: int | None = None,
    contract: Contract | None = None,
    stop: threading.Event | None = None,
    **bus_kwargs: Any,
) -> BusTrace:
    """Run the plant emulator alone on a python-can bus until its scenario ends (``tcc_plant``).

    Parameters
    ----------
    interface, channel : str
        The python-can bus the external TCU is on (``socketcan``/``vcan0``, ``pcan``/``PCAN_USBBUS1``,
        ``udp_multicast``/``239.74.163.2``, ``virtual``/any name for a TCU in this process).
    scenario, duration, seed, level_pct, faults, disturbances, plant
        As ``tcc-study run``.
    mode : {"lockstep", "realtime"}
        ``lockstep``: one tick per command of the TCU (the TCU runs ``--mode lockstep``; simulated time,
        deterministic); ``realtime``: a 1 ms wall-clock tick, for an ECU that runs on its own clock.
    play_tester : bool
        Send TESTER_REQUEST (the scenario's slip-control requests).
    first_timeout : float
        Lockstep: seconds to wait for the TCU's first frame.
    lockstep_timeout : float
        Lockstep: seconds without a command after which the scenario plays out without the TCU.
    stop : threading.Event, optional
        Set it to end the run early.

    Returns
    -------
    BusTrace
        Every frame the emulator sent and received; with the truth frames, the arrays and metrics.
    """
    from plant_emulator.cli import run_lockstep
    from plant_emulator.events import parse_event
    from plant_emulator.faults import fault_set
    from plant_emulator.scenario import load_scenario
    from plant_emulator.service import EmulatorConfig, EmulatorCore
    from tcc_shared.errors import ConfigError
    from tcc_shared.node.bus import open_bus
    from tcc_shared.node.scheduler import RealtimeScheduler

    if mode not in ("lockstep", "realtime"):
        raise ConfigError(f"mode must be 'lockstep' or 'realtime', got {mode!r}")
    if isinstance(disturbances, str):
        disturbances = (disturbances,)
    contract = contract or Contract()
    fs = fault_set(faults) if faults is not None else None
    emu = EmulatorCore(
        EmulatorConfig(
            scenario=load_scenario(scenario, duration),
            level_pct=level_pct,
            seed=seed,
            faults=fs.specs if fs is not None else (),
            disturbances=tuple(parse_event(d) for d in disturbances),
            plant=plant,
            play_tester=play_tester,
        ),
        contract,
    )
    collect = _Collect(drop_echo=interface == "udp_multicast")
    bus = open_bus(interface, channel, bitrate, **bus_kwargs)
    try:
        if mode == "lockstep":
            run_lockstep(bus, emu, contract, lockstep_timeout, [collect], first_timeout=first_timeout, stop=stop)
            t0 = 0.0
        else:
            sched = RealtimeScheduler(bus, emu, listeners=[collect])
            if stop is not None:
                sched.stop = stop
            sched.run(emu.config.scenario.duration)
            t0 = sched.epoch0
    finally:
        with contextlib.suppress(Exception):
            bus.shutdown()
    onsets = _fault_onsets(faults, emu)
    return trace_from_frames(collect.frames, contract, t0=t0, fault_onsets=onsets)


@pytest.fixture
def tcc_plant(request: pytest.FixtureRequest, tcc_contract: Contract) -> Any:
    """Factory: ``tcc_plant(interface=..., channel=..., scenario=..., mode=...) -> BusTrace`` (see
    :func:`run_plant`); the bus defaults to ``--tcc-interface`` / ``--tcc-channel`` / ``--tcc-bitrate``
    or ``TCC_HIL_INTERFACE`` / ``TCC_HIL_CHANNEL``, and the test skips when none is given."""
    opt = request.config.getoption

    def run(interface: str | None = None, channel: str | None = None, **kwargs: Any) -> BusTrace:
        interface = interface or opt("--tcc-interface") or os.environ.get("TCC_HIL_INTERFACE")
        channel = channel or opt("--tcc-channel") or os.environ.get("TCC_HIL_CHANNEL")
        if interface is None:
            pytest.skip("no HIL bus: give --tcc-interface/--tcc-channel (or TCC_HIL_INTERFACE/TCC_HIL_CHANNEL)")
        if interface == "socketcan":
            _skip_without_vcan(channel or "vcan0")
        kwargs.setdefault("bitrate", opt("--tcc-bitrate"))
        kwargs.setdefault("contract", tcc_contract)
        return run_plant(interface, channel, **kwargs)

    return run


# -- a sniffer ------------------------------------------------------------------------------------------
class BusRecorder:
    """Records every frame on a python-can bus in a background thread (a third participant)."""

    def __init__(self, contract: Contract, interface: str, channel: str | None, **kwargs: Any) -> None:
        from tcc_shared.node.bus import open_bus

        self.contract = contract
        self.bus = open_bus(interface, channel, **kwargs)
        self._collect = _Collect()
        self._notifier = can.Notifier(self.bus, [self._collect], timeout=0.05)
        self._trace: BusTrace | None = None

    @property
    def frames(self) -> list[can.Message]:
        """The frames recorded so far."""
        return list(self._collect.frames)

    def stop(self, t0: float | None = None) -> BusTrace:
        """Stop recording; the :class:`~tcc_tools.expect.BusTrace` (time 0: ``t0``, default the first frame)."""
        if self._trace is None:
            self._notifier.stop()
            with contextlib.suppress(Exception):
                self.bus.shutdown()
            self._trace = trace_from_frames(self._collect.frames, self.contract, t0=t0)
        return self._trace


@pytest.fixture
def tcc_bus_recorder(tcc_contract: Contract) -> Iterator[Any]:
    """Factory: ``tcc_bus_recorder(interface="virtual", channel=..., **bus_options) -> BusRecorder``;
    ``recorder.stop()`` returns the trace; every recorder still running stops at the end of the test."""
    recorders: list[BusRecorder] = []

    def start(interface: str = "virtual", channel: str | None = None, **kwargs: Any) -> BusRecorder:
        if interface == "socketcan":
            _skip_without_vcan(channel or "vcan0")
        rec = BusRecorder(tcc_contract, interface, channel, **kwargs)
        recorders.append(rec)
        return rec

    yield start
    for rec in recorders:
        rec.stop()


def tcu_command(
    interface: str, channel: str, controller: Any = "idobc", mode: str = "lockstep", extra: tuple[str, ...] = ()
) -> list[str]:
    """The command line of a ``tcu`` process on a bus (for a test that starts its own external TCU)."""
    exe = shutil.which("tcu")
    base = [exe] if exe else [sys.executable, "-m", "tcu.cli"]
    return [*base, "-i", interface, "-c", channel, "--mode", mode, "--controller", controller_name(controller), *extra]
