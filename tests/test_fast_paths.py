"""The speed-ups of the lockstep loop against the straightforward code they replace, number for number
(the pattern of ``tests/test_kernels.py``): the receiver's generated range check, ..."""

import math
import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from tcc_shared.contract.codec import _generate_range_check


def _loop_in_range(spec, values):
    """The range check as a loop over the DBC's ranges (what the receiver did before it was generated)."""
    for sig, (lo, hi) in spec.ranges.items():
        v = values[sig]
        if not (lo <= v <= hi):
            return False
    return True


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_generated_range_check_equals_the_loop(contract, data):
    """Values inside, on and outside each signal's range, and non-finite ones."""
    spec = data.draw(st.sampled_from(sorted(contract.by_name.values(), key=lambda s: s.name)))
    values = {}
    for sig, (lo, hi) in spec.ranges.items():
        kind = data.draw(st.sampled_from(["inside", "lo", "hi", "below", "above", "nan", "inf"]))
        span = (hi - lo) if math.isfinite(hi - lo) else 1e3
        values[sig] = {
            "inside": lo + span * data.draw(st.floats(0.0, 1.0)) if math.isfinite(lo) else 0.0,
            "lo": lo,
            "hi": hi,
            "below": lo - 1.0,
            "above": hi + 1.0,
            "nan": math.nan,
            "inf": data.draw(st.sampled_from([math.inf, -math.inf])),
        }[kind]
    assert _generate_range_check(spec)(values) is _loop_in_range(spec, values)


# -- plant -------------------------------------------------------------------------------------------


def _bits(values):
    """Exact bit patterns (0.0 and -0.0 differ, NaN equals itself)."""
    return [struct.pack("<d", float(v)) for v in values]


speed = st.floats(-50.0, 700.0, allow_nan=False)


def _converter():
    from plant_emulator.torque_converter import TorqueConverter
    from tcc_shared.physics.params import NominalModel

    m = NominalModel()
    return TorqueConverter(m.converter, m.clutch, m.pump_side_inertia, m.converter.i_turbine + m.driveline.i_gearbox)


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
    disturbed=st.booleans(),
    kiss=st.floats(-5e4, 5e4),
    scale=st.floats(0.5, 1.5),
    slope=st.floats(-0.3, 0.3),
)
def test_kernel_outputs_equal_the_converters_last_evaluation(
    x, t_engine, pressure, t_pump, t_stator, disturbed, kiss, scale, slope
):
    """``rates(x, t_engine, True)``: the same six rates, then the clutch torque and the stator's hold that
    :meth:`TorqueConverter.derivatives` keeps in ``last`` -- what the plant's truth reports."""
    from plant_emulator.inputs import NO_INPUTS, PlantInputs

    tc = _converter()
    tc.inputs = PlantInputs(friction_scale=scale, friction_slope=slope, kiss_offset=kiss) if disturbed else NO_INPUTS
    road = (1e3, 0.4, 50.0, 0.3, 3.5, 3.3)
    k_s, c_s = 940.0, 3.1
    rates = tc.rates_kernel(pressure, t_pump, t_stator, k_s, c_s, road, 10.0, 1.0 / 7.3)
    full = rates(x, t_engine, True)
    assert _bits(full[:6]) == _bits(rates(x, t_engine))
    wp, wt, ws, q, phi, wv = x
    dx = tc.derivatives((wp, wt, ws, q), t_engine + t_pump, k_s * phi + c_s * (wt - wv), pressure, t_stator)
    assert _bits(full[:4]) == _bits(dx)
    assert _bits(full[6:7]) == _bits([tc.last.clutch_torque])
    assert full[7] is tc.last.stator_held


# -- TCU fault flags ---------------------------------------------------------------------------------


def test_fault_or_and_and_are_enum_flags_own_members():
    """``|`` and ``&`` of every pair of fault combinations: the very members :class:`enum.Flag` returns,
    and with plain ints as enum.IntFlag does."""
    import enum

    from tcu.faults import Fault

    for a in range(1 << len(Fault)):
        for b in range(1 << len(Fault)):
            fa, fb = Fault(a), Fault(b)
            assert fa | fb is enum.Flag.__or__(fa, fb)
            assert fa & fb is enum.Flag.__and__(fa, fb)
        assert repr(fa | 3) == repr(enum.IntFlag.__or__(fa, 3)) and repr(3 & fa) == repr(enum.IntFlag.__and__(fa, 3))


# -- recorder ----------------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_generated_reader_equals_unpack(contract, data):
    """``PackedLayout.reader(names)`` on any payload: the values (and their types) that ``unpack`` gives
    for those signals, in the order asked."""
    spec = data.draw(st.sampled_from(sorted(contract.by_name.values(), key=lambda s: s.name)))
    layout = spec.layout
    names = [f[0] for f in layout.fields]
    chosen = data.draw(st.lists(st.sampled_from(names), unique=True)) if names else []
    payload = data.draw(st.binary(min_size=spec.length, max_size=spec.length))
    full = layout.unpack(payload)
    got = layout.reader(chosen)(payload)
    assert got == tuple(full[n] for n in chosen)
    assert [type(v) for v in got] == [type(full[n]) for n in chosen]


def test_recorder_rows_equal_a_field_walking_decode(contract, tmp_path):
    """A closed-loop run's frames through the recorder, and through its general path with cantools
    decoding every frame (the recorder's code before its generated readers): the same rows."""
    from tcc_tools.recorder import Recorder
    from tcc_tools.runner import RunSpec, run_closed_loop
    from tcc_tools.trace import read_log

    log = tmp_path / "run.log"
    run_closed_loop(RunSpec(controller="pi", level_pct=25.0, duration=1.5), trace=log)
    general = Recorder(contract)
    general._readers = {}
    general._decoders = {fid: _CantoolsSpec(spec) for fid, spec in general._decoders.items()}
    fast = Recorder(contract)
    for msg in read_log(log):
        assert general.feed(msg) == fast.feed(msg)
    assert [_bits(r) for r in general.rows] == [_bits(r) for r in fast.rows] and len(fast.rows) == 1500


class _CantoolsSpec:
    """A message spec whose decode is cantools'."""

    def __init__(self, spec):
        self.spec = spec

    def decode(self, data):
        return self.spec.message.decode(bytes(data), decode_choices=False, scaling=True)
