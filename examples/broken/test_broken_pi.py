"""A deliberately broken controller (:class:`examples.gain_scheduled_pi.BrokenPi`: the proportional gain
has the wrong sign).  Marked xfail: ``python -m pytest examples`` reports it as an expected failure;
``--runxfail`` shows the failure message (``examples/test_gain_scheduled_pi.py`` checks it reads well)."""

import pytest

from tcc_tools.expect import BusAssertionError


@pytest.mark.xfail(raises=BusAssertionError, strict=True, reason="deliberately broken example controller")
def test_broken_pi_holds_slip(tcc_rig):
    trace = tcc_rig(controller="examples.gain_scheduled_pi:BrokenPi", scenario="cruise", duration=4.0)
    engaged = trace.expect("TCU_STATUS", TccState="SLIP", within=2.0)
    trace.assert_slip_within(20.0, after=engaged + 1.0)
