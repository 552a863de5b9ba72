"""The emulator core: plant + ECM sensor frames + (optionally) the tester + the debug truth frames.

Pure object with the same node interface as the TCU (``on_frame(msg, now)``, ``tick(now)``).  It holds
the last valid pressure command for ``command_timeout`` and then releases the clutch on its own, as a
real TCC hydraulic circuit does when the solenoid is no longer driven.

Faults (the scenario's ``faults`` list plus ``EmulatorConfig.faults``) are applied here, where a HIL
rig injects them: sensor kinds inside the reluctor model, frame kinds to the frames this node sends
(:mod:`plant_emulator.faults`).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import can

from plant_emulator.events import ECM_LAG, Disturbances, Event
from plant_emulator.faults import Injector, SensorFaults, split_specs
from plant_emulator.kfactor import KFactorConfig, KFactorPlant
from plant_emulator.plant import Plant, PlantConfig, perturbed
from plant_emulator.scenario import Scenario, load_scenario
from tcc_shared.contract.codec import Classification, Contract, Receiver, Transmitter
from tcc_shared.contract.secoc import KeyRing
from tcc_shared.errors import ConfigError
from tcc_shared.physics.params import NominalModel
from tcc_shared.units import PA_PER_KPA, RPM_PER_RAD_S, rpm_to_rad_s

PLANTS = ("nominal", "kfactor")


@dataclass(frozen=True)
class EmulatorConfig:
    scenario: Scenario = field(default_factory=lambda: load_scenario("thesis"))
    level_pct: float = 0.0
    seed: int = 0
    mismatch_pct: float = 0.0
    torque_signal_error_pct: float = 0.0
    play_tester: bool = True
    send_truth: bool = True
    command_timeout: float = 0.05
    tick: float = 1e-3
    nominal: NominalModel = field(default_factory=NominalModel)
    faults: tuple[dict[str, Any], ...] = ()
    """Fault specs applied in addition to the scenario's (e.g. a named fault set's)."""
    disturbances: tuple[Event, ...] = ()
    """Physical disturbances applied in addition to the scenario's (``--disturbance``)."""
    ecm_lag: float = ECM_LAG
    """s, lag of the ECM's torque model behind the engine's actual mean torque (ENGINE_TORQUE)."""
    secoc_keys: KeyRing | None = field(default=None, repr=False)
    """SecOC keys (``--secoc-keys FILE``): authenticate the frames the DBC marks; None: E2E only."""
    plant: str = "nominal"
    """``nominal``: the thesis' converter (2.6)-(2.9) from the (perturbed) nominal parameters;
    ``kfactor``: a quasi-static K-factor driveline the TCU's model did not come from."""

    def __post_init__(self) -> None:
        for name in ("level_pct", "mismatch_pct", "torque_signal_error_pct", "command_timeout", "tick"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ConfigError(f"emulator: {name} must be finite, got {v!r}")
        if not 0 <= self.level_pct <= 1000:
            raise ConfigError(f"emulator: disturbance level must be 0..1000 %, got {self.level_pct}")
        if not -100 < self.torque_signal_error_pct < 100:
            raise ConfigError("emulator: torque signal error must be within (-100, 100) %")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"emulator: seed must be a non-negative integer, got {self.seed!r}")
        if self.plant not in PLANTS:
            raise ConfigError(f"emulator: unknown plant {self.plant!r}; choose one of {', '.join(PLANTS)}")
        if self.plant == "kfactor" and (self.level_pct > 0 or self.mismatch_pct > 0):
            raise ConfigError(
                "emulator: the kfactor plant takes physical disturbances (--disturbance) only; the thesis "
                "level and --mismatch perturb the thesis' converter model"
            )

    def make_plant(self) -> Plant | KFactorPlant:
        """The emulated driveline this configuration describes."""
        if self.plant == "kfactor":
            sc = self.scenario
            cfg = KFactorConfig(
                initial_pump_rpm=sc.initial_pump_rpm,
                initial_slip_rpm=sc.initial_slip_rpm,
                seed=self.seed,
                tick=self.tick,
            )
            return KFactorPlant(cfg, nominal=self.nominal)
        return Plant(self.plant_config(), nominal=self.nominal)

    def plant_config(self) -> PlantConfig:
        sc = self.scenario
        return PlantConfig(
            model=perturbed(
                self.nominal,
                self.mismatch_pct,
                self.seed,
                operating_point=(
                    rpm_to_rad_s(sc.initial_pump_rpm),
                    rpm_to_rad_s(sc.initial_pump_rpm - sc.initial_slip_rpm),
                ),
            ),
            initial_pump_rpm=sc.initial_pump_rpm,
            initial_slip_rpm=sc.initial_slip_rpm,
            level_pct=self.level_pct,
            seed=self.seed,
            tick=self.tick,
        )


class EmulatorCore:
    """The ECM/sensor side, the tester and the debug node, around one :class:`Plant`."""

    def __init__(self, config: EmulatorConfig, contract: Contract) -> None:
        self.config = config
        self.contract = contract
        self.plant = config.make_plant()
        keys = config.secoc_keys
        self.rx = Receiver(contract, "ECM", keys=keys)
        self.tx = Transmitter(contract, ("SPEED_SENSORS", "ENGINE_TORQUE"), keys)
        self.tester_tx = Transmitter(contract, ("TESTER_REQUEST",), keys)
        self.debug_tx = Transmitter(contract, ("PLANT_TRUTH_SPEEDS", "PLANT_TRUTH_TORQUES"))
        self._command = self.rx.state("TCC_COMMAND")
        spec = contract.spec
        self._torque_every = max(1, round(spec("ENGINE_TORQUE").cycle_time / config.tick))
        self._tester_every = max(1, round(spec("TESTER_REQUEST").cycle_time / config.tick))
        self.events = (*config.scenario.disturbances, *config.disturbances)
        self.disturbances = Disturbances(self.events, config.ecm_lag, config.torque_signal_error_pct)
        self.fault_specs = (*config.scenario.faults, *config.faults)
        self._sensor_specs, self._frame_specs = split_specs(self.fault_specs)
        self.reset()

    def reset(self) -> None:
        self.plant.reset()
        self.disturbances.reset()
        self.rx.reset()
        self.k = 0
        self.last_time: float | None = None
        self.pressure_command = 0.0
        self.command_timeouts = 0
        self._timed_out = False
        self._last_request: tuple[float, float] | None = None
        self._tester_sent = -(10**9)
        sensors = {"pump": self.plant.pump_sensor, "turbine": self.plant.turbine_sensor}
        self.sensor_faults = SensorFaults(self._sensor_specs, sensors)
        self.injector = Injector(self.contract, self._frame_specs, self.config.seed) if self._frame_specs else None

    @property
    def injected(self) -> Counter[str]:
        """Faults injected so far, by kind."""
        total = Counter(self.sensor_faults.injected)
        if self.injector is not None:
            total.update(self.injector.injected)
        return total

    @property
    def finished(self) -> bool:
        return self.k * self.config.tick >= self.config.scenario.duration - 1e-9

    def on_frame(self, msg: can.Message, now: float) -> Classification:
        return self.rx.receive(msg, now)

    def report_bus_error(self, now: float) -> None:
        pass

    def report_overruns(self, missed: int) -> None:
        pass

    def _hydraulic_command(self, now: float) -> float:
        st = self._command
        if st.fresh:
            st.fresh = False
            kpa = st.values.get("ClutchPressureCmd", 0.0)
            self.pressure_command = kpa * PA_PER_KPA
        if now - st.last_ok_time > self.config.command_timeout:
            if not self._timed_out and math.isfinite(st.last_ok_time):
                self.command_timeouts += 1
            self._timed_out = math.isfinite(st.last_ok_time)
            return 0.0
        self._timed_out = False
        return self.pressure_command

    def tick(self, now: float) -> list[can.Message]:
        cfg = self.config
        dt = cfg.tick if self.last_time is None else now - self.last_time
        if dt <= 0:
            dt = cfg.tick
        self.last_time = now
        self.rx.update(now)
        sc = cfg.scenario
        pressure = self._hydraulic_command(now)
        torque_override = sc.engine_torque(now) if sc.engine_torque is not None else None
        self.sensor_faults.apply(now)
        truth = self.plant.step(dt, pressure, torque_override, self.disturbances.inputs(now))
        t_sim = truth.time
        frames: list[can.Message] = []
        k = self.k
        broadcast, valid = self.disturbances.torque_report(t_sim, truth.engine_mean_torque)
        if k % self._torque_every == 0:
            frames.append(
                self.tx.frame(
                    "ENGINE_TORQUE", {"EngineTorqueValid": 1.0 if valid else 0.0, "EngineTorque": broadcast}, now
                )
            )
        if cfg.play_tester:
            request = (1.0 if sc.slip_control(t_sim) > 0.5 else 0.0, sc.slip_target(t_sim))
            last = self._last_request
            # cyclic, plus on change: at once for the enable bit, at most every 10 ms for the target
            changed = last is None or request[0] != last[0] or (request[1] != last[1] and k - self._tester_sent >= 10)
            if k % self._tester_every == 0 or changed:
                self._last_request = request
                self._tester_sent = k
                frames.append(
                    self.tester_tx.frame(
                        "TESTER_REQUEST", {"SlipControlEnable": request[0], "SlipTargetRequest": request[1]}, now
                    )
                )
        if cfg.send_truth:
            frames.append(
                self.debug_tx.frame(
                    "PLANT_TRUTH_SPEEDS",
                    {
                        "TruthPumpSpeed": truth.omega_p * RPM_PER_RAD_S,
                        "TruthTurbineSpeed": truth.omega_t * RPM_PER_RAD_S,
                        "TruthStatorSpeed": truth.omega_s * RPM_PER_RAD_S,
                        "TruthSimTime": (k % 65536) * 1.0,
                    },
                    now,
                )
            )
            frames.append(
                self.debug_tx.frame(
                    "PLANT_TRUTH_TORQUES",
                    {
                        "TruthClutchTorque": truth.clutch_torque,
                        "TruthDisturbance": truth.slip_disturbance,
                        "TruthClutchPressure": truth.clutch_pressure / PA_PER_KPA,
                        "TruthEngineTorque": truth.engine_torque,
                    },
                    now,
                )
            )
        wp, wt = truth.measured_pump, truth.measured_turbine
        frames.append(
            self.tx.frame(
                "SPEED_SENSORS",
                {  # last: it triggers the TCU's lockstep tick
                    "PumpSpeedValid": 1.0 if wp > 0 else 0.0,
                    "TurbineSpeedValid": 1.0 if wt > 0 else 0.0,
                    "PumpSpeed": wp * RPM_PER_RAD_S,
                    "TurbineSpeed": wt * RPM_PER_RAD_S,
                },
                now,
            )
        )
        self.k += 1
        return frames if self.injector is None else self.injector.emulator(frames, now)
