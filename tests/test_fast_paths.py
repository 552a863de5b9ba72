"""The speed-ups of the lockstep loop against the straightforward code they replace, number for number
(the pattern of ``tests/test_kernels.py``): the receiver's generated range check, ..."""

import math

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
