import math

import numpy as np
import pytest

from plant_emulator.disturbance import ThesisDisturbance
from plant_emulator.engine import Engine, EngineParams
from plant_emulator.plant import Plant, PlantConfig
from plant_emulator.reluctor import ReluctorParams, ReluctorSensor

RPM = 2 * math.pi / 60


def spin(params: ReluctorParams, rpm: float, seconds: float = 0.5, seed: int = 0, dt: float = 1e-4):
    s = ReluctorSensor(params, seed)
    w = rpm * RPM
    s.reset(0.0, 0.0)
    out = []
    n = round(seconds / dt)
    for k in range(n):
        t0, t1 = k * dt, (k + 1) * dt
        s.advance(t0, w * t0, w, t1, w * t1, w)
        out.append((t1, s.sample(t1)))
    return np.array(out)


def test_ideal_wheel_reads_true_within_quantization():
    p = ReluctorParams(teeth=60, pitch_error_std=0.0, timer_resolution=1e-6)
    out = spin(p, 1500)
    err = np.abs(out[out[:, 0] > 0.05, 1] / RPM - 1500)
    bound = 1500**2 * 60 * 1e-6 / 60  # dn = n^2 N dt / 60
    assert err.max() <= 1.05 * bound


@pytest.mark.parametrize("rpm", [750, 1500, 3000])
def test_quantization_error_grows_with_speed_squared(rpm):
    p = ReluctorParams(teeth=60, pitch_error_std=0.0, timer_resolution=10e-6)
    out = spin(p, rpm, seconds=0.3)
    err = np.abs(out[out[:, 0] > 0.05, 1] / RPM - rpm)
    predicted = rpm**2 * 60 * 10e-6 / 60
    assert 0.3 * predicted < err.max() <= 1.05 * predicted


def test_pitch_error_repeats_once_per_revolution():
    p = ReluctorParams(teeth=60, pitch_error_std=0.003, timer_resolution=0.0)
    out = spin(p, 1500, seconds=0.4, dt=2e-5)
    rev = 60 / 1500
    t, v = out[:, 0], out[:, 1]
    grid = 0.05 + np.arange(400) * 1e-4
    a = np.interp(grid, t, v)
    b = np.interp(grid + rev, t, v)
    assert np.std(a - 1500 * RPM) > 0.5 * RPM  # the error is there
    # and periodic in revolutions (up to the sampling grid's phase within one tooth)
    assert np.mean(np.abs(a - b)) < 0.1 * np.mean(np.abs(a - 1500 * RPM))


def test_missing_tooth_gap_is_handled():
    handled = spin(ReluctorParams(teeth=60, missing=2, pitch_error_std=0.0), 1500)
    naive = spin(ReluctorParams(teeth=60, missing=2, pitch_error_std=0.0, handle_gap=False), 1500)
    ok = handled[handled[:, 0] > 0.05, 1] / RPM
    bad = naive[naive[:, 0] > 0.05, 1] / RPM
    assert np.max(np.abs(ok - 1500)) < 3.0
    assert np.min(bad) < 600  # a naive capture unit reads the gap as a third of the speed


def spin_with(sensor: ReluctorSensor, rpm: float, t0: float, seconds: float, dt: float = 1e-4) -> np.ndarray:
    w = rpm * RPM
    out = []
    for k in range(round(seconds / dt)):
        a, b = t0 + k * dt, t0 + (k + 1) * dt
        sensor.advance(a, w * a, w, b, w * b, w)
        out.append((b, sensor.sample(b)))
    return np.array(out)


def test_a_missing_tooth_reads_half_speed_once_per_revolution():
    s = ReluctorSensor(ReluctorParams(teeth=40, pitch_error_std=0.0), seed=0)
    s.reset(0.0, 0.0)
    clean = spin_with(s, 1200, 0.0, 0.1)
    s.set_faults(missing_teeth=frozenset({5}))
    faulty = spin_with(s, 1200, 0.1, 0.5)  # 10 revolutions at 1200 RPM
    assert np.max(np.abs(clean[clean[:, 0] > 0.01, 1] / RPM - 1200)) < 2.0
    low = faulty[:, 1] / RPM < 700
    starts = np.flatnonzero(low[1:] & ~low[:-1])
    assert s.edges_suppressed == 10 and len(starts) == 10  # one dip per revolution
    assert np.allclose(faulty[low, 1] / RPM, 600, atol=2.0)  # one pitch credited over two periods


def test_an_open_circuit_holds_the_last_period_then_reads_zero():
    p = ReluctorParams(teeth=40, pitch_error_std=0.0, timeout=0.05)
    s = ReluctorSensor(p, seed=0)
    s.reset(0.0, 0.0)
    spin_with(s, 1200, 0.0, 0.1)
    s.set_faults(open_circuit=True)
    out = spin_with(s, 1200, 0.1, 0.1)
    held = out[out[:, 0] < 0.1 + p.timeout - 1e-3, 1] / RPM
    assert np.allclose(held, 1200, atol=2.0)  # the capture unit still reports its last period
    assert np.all(out[out[:, 0] > 0.1 + p.timeout + 1.25e-3, 1] == 0.0)
    s.set_faults()
    back = spin_with(s, 1200, 0.2, 0.05)
    assert abs(back[-1, 1] / RPM - 1200) < 2.0


def test_a_spurious_edge_reads_as_a_speed_spike():
    s = ReluctorSensor(ReluctorParams(teeth=60, pitch_error_std=0.0), seed=0)
    s.reset(0.0, 0.0)
    spin_with(s, 1500, 0.0, 0.05)
    s.add_spurious_edge()
    out = spin_with(s, 1500, 0.05, 0.01)
    assert s.edges_added == 1
    assert np.max(out[:, 1]) / RPM == pytest.approx(3000, abs=10)  # half a period counted as a tooth
    assert abs(out[-1, 1] / RPM - 1500) < 3.0


def test_firing_frequency_in_the_pump_speed_spectrum():
    plant = Plant(PlantConfig(initial_pump_rpm=1500, seed=2))
    wp = []
    for _ in range(2000):
        plant.step(1e-3, 0.0)
        wp.append(plant.state.omega_p)
    x = np.array(wp[500:]) - np.mean(wp[500:])
    f = np.fft.rfftfreq(len(x), 1e-3)
    peak = f[np.argmax(np.abs(np.fft.rfft(x)))]
    expected = 2 * np.mean(wp[500:]) / RPM / 60  # (cylinders/2) n / 60
    assert peak == pytest.approx(expected, abs=1.5)


def test_engine_pulse_count_follows_cylinders():
    e = Engine(EngineParams(cylinders=6, cycle_cov=0.0), seed=0)
    angles = 0.1 + np.linspace(0, 2 * np.pi, 3601)
    t = np.array([e.torque(a, 50.0) for a in angles])
    assert np.sum((t[1:-1] > t[:-2]) & (t[1:-1] > t[2:])) == 3


def test_disturbance_is_seeded_and_scales_with_level():
    op = (157.0, 152.0, 150.0)
    a = [ThesisDisturbance(25, op, 7).step(1e-3) for _ in range(1)]
    d1 = ThesisDisturbance(25, op, 7)
    d2 = ThesisDisturbance(25, op, 7)
    s1 = np.array([d1.step(1e-3) for _ in range(20000)])
    s2 = np.array([d2.step(1e-3) for _ in range(20000)])
    assert a and np.array_equal(s1, s2)
    d3 = ThesisDisturbance(50, op, 7)
    s3 = np.array([d3.step(1e-3) for _ in range(20000)])
    assert np.allclose(s3, 2 * s1)
    sigma = s1.std(axis=0)
    expected = 0.25 * np.array(op) / 3
    assert np.allclose(sigma, expected, rtol=0.12)


def test_sensor_signals_are_bit_identical_for_a_seed():
    def run(seed):
        p = Plant(PlantConfig(seed=seed, level_pct=25))
        return [(p.step(1e-3, 1e5).measured_pump, p.truth.measured_turbine) for _ in range(500)]

    assert run(4) == run(4)
    assert run(4) != run(5)


def test_disturbance_readings_scale_and_shape():
    import math

    import pytest

    from tcc_shared.errors import ConfigError

    op = (157.0, 152.0, 150.0)

    def series(reading, n=3000):
        d = ThesisDisturbance(10, op, 4, reading=reading)
        return np.array([d.step(1e-3) for _ in range(n)])

    base = series("accel")
    assert np.allclose(series("rpm-number"), base * 60.0 / (2.0 * math.pi))
    assert np.allclose(series("per-sample"), base / 1e-3)
    assert np.allclose(series("accel-x6"), 6.0 * base)
    # speed: the state is offset by the filtered impulse train itself (3 sigma = L % of the state)
    speed = series("speed", 20000)
    offset = np.cumsum(speed, axis=0) * 1e-3
    assert np.allclose(offset.std(axis=0), 0.10 * np.array(op) / 3, rtol=0.15)
    with pytest.raises(ConfigError):
        ThesisDisturbance(10, op, 4, reading="volts")
