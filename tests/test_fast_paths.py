"""The speed-ups of the lockstep loop against the straightforward code they replace, number for number
(the pattern of ``tests/test_kernels.py``, which also holds the plant kernel's truth outputs): the
receiver's generated range check, the fault flags' combination table, the recorder's generated readers."""

import math
import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from tcc_shared.contract.codec import _generate_range_check


def _loop_in_range(spec, values):
    """The range check as a plain loop over the DBC's ranges: the reference the generated check must match."""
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


def _bits(values):
    """Exact bit patterns (0.0 and -0.0 differ, NaN equals itself)."""
    return [struct.pack("<d", float(v)) for v in values]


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
    decoding every frame (the reference its generated readers must match): the same rows."""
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
