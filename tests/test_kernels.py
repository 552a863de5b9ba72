"""The fast paths against the straightforward ones, number for number: the fused plant right-hand side
(and the truth's clutch torque and stator hold from it) against the converter's object composition,
and the codec generated from the DBC against cantools."""

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant_emulator.inputs import NO_INPUTS, PlantInputs
from plant_emulator.plant import Plant, PlantConfig
from plant_emulator.torque_converter import TorqueConverter
from tcc_shared.contract.codec import COUNTER_MODULO, Transmitter
from tcc_shared.physics.params import NominalModel

RPM = 2 * math.pi / 60
MODEL = NominalModel()


def _bits(values):
    """Exact bit patterns (0.0 and -0.0 differ, NaN equals itself)."""
    return [struct.pack("<d", float(v)) for v in values]


def _converter():
    m = MODEL
    j_pump = m.pump_side_inertia
    j_turbine = m.converter.i_turbine + m.driveline.i_gearbox
    return TorqueConverter(m.converter, m.clutch, j_pump, j_turbine)


def _object_rates(tc, pressure, t_pump, t_stator, k_s, c_s, grade, t_vehicle, inv_jv):
    """The plant's right-hand side as :meth:`Plant.step` composes it without the kernel."""
    road = MODEL.driveline.road_load_torque

    def f(x, t_engine):
        wp, wt, ws, q, phi, wv = x
        shaft = k_s * phi + c_s * (wt - wv)
        dwp, dwt, dws, dq = tc.derivatives((wp, wt, ws, q), t_engine + t_pump, shaft, pressure, t_stator, False)
        return (dwp, dwt, dws, dq, wt - wv, (shaft - road(wv, grade) - t_vehicle) * inv_jv)

    return f


def _kernel_rates(tc, pressure, t_pump, t_stator, k_s, c_s, grade, t_vehicle, inv_jv):
    dl = MODEL.driveline
    weight = dl.vehicle_mass * dl.gravity
    road = (
        weight * dl.rolling_coeff,
        0.5 * dl.air_density * dl.drag_area,
        weight * grade,
        dl.wheel_radius,
        dl.overall_ratio,
        dl.overall_ratio * dl.driveline_efficiency,
    )
    return tc.rates_kernel(pressure, t_pump, t_stator, k_s, c_s, road, t_vehicle, inv_jv)


speed = st.floats(-50.0, 700.0, allow_nan=False)


@settings(max_examples=400, deadline=None)
@given(
    x=st.tuples(
        speed,
        speed,
        st.one_of(st.just(0.0), st.floats(-5.0, 500.0)),  # the held stator (0) and both sides of it
        st.one_of(st.just(0.0), st.floats(-0.01, 0.12)),  # the pinned flow (0) and both sides of it
        st.floats(-0.5, 0.5),
        speed,
    ),
    t_engine=st.floats(-300.0, 600.0),
    pressure=st.one_of(st.just(0.0), st.floats(0.0, 1.5e6)),
    t_pump=st.floats(-50.0, 50.0),
    t_stator=st.floats(-20.0, 20.0),
    grade=st.floats(-0.1, 0.1),
    t_vehicle=st.floats(-200.0, 200.0),
    disturbed=st.booleans(),
    kiss=st.floats(-5e4, 5e4),
    scale=st.floats(0.5, 1.5),
    slope=st.floats(-0.3, 0.3),
)
def test_fused_plant_rates_equal_the_object_composition_bit_for_bit(
    x, t_engine, pressure, t_pump, t_stator, grade, t_vehicle, disturbed, kiss, scale, slope
):
    """Every branch: stator held or free, flow pinned or not, clutch open or applied, with and without
    the physical disturbances' clutch inputs (friction scale and slope, kiss offset)."""
    tc = _converter()
    tc.inputs = PlantInputs(friction_scale=scale, friction_slope=slope, kiss_offset=kiss) if disturbed else NO_INPUTS
    args = (tc, pressure, t_pump, t_stator, 940.0, 3.1, grade, t_vehicle, 1.0 / 7.3)
    kernel = _kernel_rates(*args)
    assert _bits(kernel(x, t_engine)) == _bits(_object_rates(*args)(x, t_engine))
    # with the truth's outputs: the same six rates, then the clutch torque and the stator's hold that
    # TorqueConverter.derivatives keeps in ``last``
    full = kernel(x, t_engine, True)
    assert _bits(full[:6]) == _bits(kernel(x, t_engine))
    wp, wt, ws, q, phi, wv = x
    dx = tc.derivatives((wp, wt, ws, q), t_engine + t_pump, 940.0 * phi + 3.1 * (wt - wv), pressure, t_stator)
    assert _bits(full[:4]) == _bits(dx)
    assert _bits(full[6:7]) == _bits([tc.last.clutch_torque])
    assert full[7] is tc.last.stator_held


@pytest.mark.parametrize("level", [0.0, 25.0])
@pytest.mark.parametrize(
    "inputs",
    [
        NO_INPUTS,
        PlantInputs(friction_scale=0.8, friction_slope=-0.2, kiss_offset=2e4, grade_delta=0.03, misfire_every=7),
    ],
    ids=["undisturbed", "disturbed"],
)
def test_a_fused_plant_run_equals_the_object_run_bit_for_bit(level, inputs):
    """The whole plant step (RK4 substeps, sensors, truth) over a pressure profile that opens, slips and
    locks the clutch, with the kernel and with the object composition."""
    plants = [Plant(PlantConfig(level_pct=level, seed=3)) for _ in range(2)]
    plants[1].fused = False
    for k in range(3000):
        pressure = 0.0 if k < 300 else min(1.2e6, 2e3 * (k - 300))
        truths = [p.step(1e-3, pressure, None, inputs) for p in plants]
        a, b = (vars(t) for t in truths)
        assert a == b, k
    assert plants[0].truth.clutch_torque > 0.0


# -- codec ------------------------------------------------------------------------------------------


def _message_values(data, spec):
    """Values of every signal: on the raw grid, off it, outside the range, non-finite, missing."""
    values = {}
    for sig in spec.message.signals:
        lo, hi = spec.ranges[sig.name]
        kind = data.draw(st.sampled_from(["grid", "off", "outside", "nan", "inf", "missing"]))
        if kind == "missing":
            continue
        raw = data.draw(st.integers(round((lo - sig.offset) / sig.scale), round((hi - sig.offset) / sig.scale)))
        v = raw * sig.scale + sig.offset
        values[sig.name] = {
            "grid": v,
            "off": v + 0.37 * sig.scale,
            "outside": (hi + 3 * sig.scale) if raw % 2 else (lo - 3 * sig.scale),
            "nan": math.nan,
            "inf": -math.inf if raw % 2 else math.inf,
        }[kind]
    return values


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_generated_pack_and_unpack_equal_cantools(contract, data):
    """The straight-line code generated per message against cantools: the same payload for values in
    range, the same values and value types for any payload."""
    spec = data.draw(st.sampled_from(sorted(contract.by_name.values(), key=lambda s: s.name)))
    layout = spec.layout
    assert layout is not None
    values = {
        k: min(max(v, spec.ranges[k][0]), spec.ranges[k][1])
        for k, v in _message_values(data, spec).items()
        if math.isfinite(v)
    }
    values = {s.name: values.get(s.name, spec.start_values[s.name]) for s in spec.message.signals}
    expected = bytes(spec.message.encode(values, scaling=True, strict=False))
    assert layout.pack(values) == expected == layout.encode(values)
    payload = data.draw(st.binary(min_size=spec.length, max_size=spec.length))
    ours = layout.unpack(payload)
    theirs = spec.message.decode(payload, decode_choices=False, scaling=True)
    assert ours == theirs == layout.decode(payload)
    assert [type(v) for v in ours.values()] == [type(v) for v in theirs.values()]
    assert list(ours) == list(theirs)


def _reference_payload(tx, spec, values, counter):
    """What :meth:`Transmitter.payload` does, written with the field-walking encoder: clamp every
    signal (counting), the counter and a zero CRC in, pack, protect."""
    from e2e import p01

    data = {}
    clamped = 0
    for sig, (lo, hi) in spec.ranges.items():
        v = values.get(sig, spec.start_values[sig])
        if not lo <= v <= hi:
            v = spec.start_values[sig] if v != v or v in (math.inf, -math.inf) else (lo if v < lo else hi)
            clamped += 1
        data[sig] = v
    if spec.e2e:
        data[spec.counter_signal] = counter
        data[spec.crc_signal] = 0
    raw = bytearray(spec.layout.encode(data))
    if spec.e2e:
        p01.e2e_p01_protect(raw, spec.data_id, increment_counter=False)
    return bytes(raw), clamped


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_generated_transmit_path_equals_the_field_walking_one(contract, data):
    """The transmitter's generated builder (clamping, counter, CRC) against the same steps done with
    the field-walking encoder: same bytes, same clamp count, for values in and out of range, non-finite
    and missing, over several counter values."""
    names = [s.name for s in contract.by_name.values() if s.message.signals]
    name = data.draw(st.sampled_from(sorted(names)))
    spec = contract.spec(name)
    tx = Transmitter(contract, [name])
    for i in range(data.draw(st.integers(1, 20))):
        values = _message_values(data, spec)
        before = tx.clamped
        expected, clamped = _reference_payload(tx, spec, values, i % COUNTER_MODULO)
        assert tx.payload(name, values) == expected
        assert tx.clamped - before == clamped
    assert tx.encode_errors == 0
