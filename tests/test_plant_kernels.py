"""The plant's sensor, engine and hydraulics steps against their straightforward forms, bit for bit.

The references below are those steps as written before they were sped up (an edge at a time through
``_next_edge_angle``, the angle sum rebuilt from the deque, the crank phase from the property, the lag's
coefficient computed every step); the fast forms must give the same floats, the same random draws and the
same counters.
"""

import math
import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from plant_emulator.engine import Engine, EngineParams
from plant_emulator.hydraulics import HydraulicParams, Hydraulics
from plant_emulator.plant import Plant, PlantConfig
from plant_emulator.reluctor import TWO_PI, ReluctorParams, ReluctorSensor, prime_sensors


def _bits(v: float) -> bytes:
    return struct.pack("<d", v)


class RefReluctor(ReluctorSensor):
    def advance(self, t0, theta0, omega0, t1, theta1, omega1):
        h = t1 - t0
        if h <= 0.0:
            return
        p = self.params
        acc = (omega1 - omega0) / h
        if not (math.isfinite(theta0) and math.isfinite(theta1)) or theta1 - theta0 > 1e3:
            return
        while True:
            target = self._rev * TWO_PI + self._edges[self._idx]
            if not target <= theta1:
                break
            dtheta = target - theta0
            if abs(acc) < 1e-9 or omega0 <= 0.0:
                tau = dtheta / max(omega0, 1e-9) if omega0 > 0.0 else h * dtheta / max(theta1 - theta0, 1e-12)
            else:
                disc = omega0 * omega0 + 2.0 * acc * dtheta
                tau = (-omega0 + math.sqrt(max(disc, 0.0))) / acc
            tau = min(max(tau, 0.0), h)
            t_edge = t0 + tau
            if p.timer_resolution > 0.0:
                t_edge = math.floor(t_edge / p.timer_resolution) * p.timer_resolution
            pitches = self._pitches[self._idx] if p.handle_gap else 1
            if self.open_circuit or self._idx in self.missing_teeth:
                self.edges_suppressed += 1
            else:
                if self._spurious_pending and self.edges_seen:
                    self._spurious_pending = False
                    self.edges_added += 1
                    self._record(0.5 * (self._last_edge_time + t_edge), pitches)
                self._record(t_edge, pitches)
            self._idx += 1
            if self._idx == len(self._edges):
                self._idx = 0
                self._rev += 1

    def _record(self, t_edge, pitches):
        self._times.append(t_edge)
        self._angles.append(pitches * TWO_PI / self.params.teeth)
        self._last_edge_time = t_edge
        self.edges_seen += 1
        if len(self._times) >= 2:
            span = self._times[-1] - self._times[0]
            angle = sum(list(self._angles)[1:])
            if span > 0.0:
                self.speed = angle / span


class RefEngine(Engine):
    def torque(self, crank_angle, mean_torque, misfire_every=0):
        p = self.params
        phase = self.params.cylinders / 2.0 * crank_angle
        event = math.floor(phase / (2.0 * math.pi))
        if event != self._event:
            self._event = event
            self._gain = 1.0 + p.cycle_cov * float(self._rng.standard_normal())
        if misfire_every > 0 and event % misfire_every == misfire_every - 1:
            return min(mean_torque, 0.0) + p.pulse_offset * self._gain * math.cos(phase)
        amplitude = (p.gas_pulse_ratio * max(mean_torque, 0.0) + p.pulse_offset) * self._gain
        return mean_torque + amplitude * math.cos(phase)


class RefHydraulics(Hydraulics):
    def step(self, command, dt):
        if not math.isfinite(command):
            command = 0.0
        command = min(max(command, 0.0), self.params.p_max)
        if self._n_delay:
            self._line.append(command)
            command = self._line.popleft()
        a = math.exp(-dt / self.params.time_constant)
        self.pressure = a * self.pressure + (1.0 - a) * command
        return self.pressure


def _sensor_state(s: ReluctorSensor):
    return (
        _bits(s.speed),
        _bits(s._last_edge_time),
        [_bits(v) for v in s._times],
        [_bits(v) for v in s._angles],
        s._idx,
        s._rev,
        s.edges_seen,
        s.edges_suppressed,
        s.edges_added,
    )


wheels = st.sampled_from(
    [
        ReluctorParams(teeth=60, missing=2),
        ReluctorParams(teeth=40),
        ReluctorParams(teeth=12, average_teeth=3),
        ReluctorParams(teeth=60, missing=2, handle_gap=False, timer_resolution=0.0),
        ReluctorParams(teeth=36, missing=1, average_teeth=4, timer_resolution=5e-6),
    ]
)


@settings(max_examples=60, deadline=None)
@given(
    params=wheels,
    seed=st.integers(0, 1000),
    speeds=st.lists(st.floats(-20.0, 700.0), min_size=5, max_size=60),
    dts=st.lists(st.sampled_from([1e-3, 1e-3, 5e-4, 2.5e-3, 0.0]), min_size=5, max_size=60),
    faults=st.lists(st.integers(0, 4), min_size=5, max_size=60),
)
def test_reluctor_advance_is_the_reference(params, seed, speeds, dts, faults):
    fast, ref = ReluctorSensor(params, seed), RefReluctor(params, seed)
    t, theta, omega = 0.0, 0.3, speeds[0]
    for s in (fast, ref):
        s.reset(theta, t)
    for w1, dt, fault in zip(speeds, dts, faults, strict=False):
        if fault == 1:
            for s in (fast, ref):
                s.add_spurious_edge()
        elif fault == 2:
            for s in (fast, ref):
                s.set_faults(frozenset({0, 3}), False)
        elif fault == 3:
            for s in (fast, ref):
                s.set_faults(frozenset(), True)
        elif fault == 4:
            for s in (fast, ref):
                s.set_faults()
        theta1 = theta + 0.5 * dt * (omega + w1)
        for s in (fast, ref):
            s.advance(t, theta, omega, t + dt, theta1, w1)
        t, theta, omega = t + dt, theta1, w1
        assert _bits(fast.sample(t)) == _bits(ref.sample(t))
        assert _sensor_state(fast) == _sensor_state(ref)


@settings(max_examples=100, deadline=None)
@given(
    seed=st.integers(0, 1000),
    angles=st.lists(st.floats(-10.0, 5000.0), min_size=1, max_size=50),
    mean=st.floats(-50.0, 400.0),
    misfire=st.integers(0, 5),
)
def test_engine_torque_is_the_reference(seed, angles, mean, misfire):
    fast, ref = Engine(EngineParams(), seed), RefEngine(EngineParams(), seed)
    for a in sorted(angles):
        assert _bits(fast.torque(a, mean, misfire)) == _bits(ref.torque(a, mean, misfire))
    assert fast.firings_per_rev == EngineParams().cylinders / 2.0


@settings(max_examples=100, deadline=None)
@given(
    commands=st.lists(st.one_of(st.floats(-1e5, 3e6), st.just(math.nan)), min_size=1, max_size=40),
    dts=st.lists(st.sampled_from([1e-3, 2e-3, 5e-4]), min_size=1, max_size=40),
)
def test_hydraulics_step_is_the_reference(commands, dts):
    fast, ref = Hydraulics(HydraulicParams(), 1e-3), RefHydraulics(HydraulicParams(), 1e-3)
    for c, dt in zip(commands, dts, strict=False):
        assert _bits(fast.step(c, dt)) == _bits(ref.step(c, dt))


def test_whole_plant_same_truth_as_with_the_reference_parts():
    """A plant whose sensors, engine and hydraulics are the references gives the same truth, bit for bit,
    through the converter opening and closing, the thesis disturbance and a misfire."""
    from plant_emulator.inputs import PlantInputs

    cfg = PlantConfig(level_pct=25.0, seed=3)
    fast, ref = Plant(cfg), Plant(cfg)
    ref.engine = RefEngine(cfg.engine, cfg.seed)
    ref.hydraulics = RefHydraulics(cfg.hydraulics, cfg.tick)
    ref.pump_sensor = RefReluctor(cfg.pump_sensor, cfg.seed * 2 + 1)
    ref.turbine_sensor = RefReluctor(cfg.turbine_sensor, cfg.seed * 2 + 2)
    ref.reset()
    prime_sensors(ref.pump_sensor, ref.turbine_sensor, ref.state.omega_p, ref.state.omega_t)
    fast.reset()
    misfire = PlantInputs(misfire_every=4)
    for k in range(3000):
        p_cmd = 0.0 if k < 300 else min(2.5e5, 400.0 * (k - 300))
        inputs = misfire if 1500 <= k < 2000 else PlantInputs()
        a = fast.step(1e-3, p_cmd, inputs=inputs)
        b = ref.step(1e-3, p_cmd, inputs=inputs)
        assert [_bits(float(v)) for v in vars(a).values()] == [_bits(float(v)) for v in vars(b).values()], k
