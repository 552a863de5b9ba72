import math

import pytest

from tcc_shared.errors import ConfigError
from tcc_shared.physics.params import ClutchParams, NominalModel, TorqueConverterParams


def test_table_2_1_in_si():
    tc = TorqueConverterParams()
    assert tc.rho == 840.0 and tc.i_pump == 0.092
    assert math.isclose(math.degrees(tc.a_pump), 18.01)
    assert tc.q_linearization == 0.032
    assert all(src for _n, _v, _u, src in tc.describe())


@pytest.mark.parametrize("bad", [math.nan, math.inf, -1.0, 0.0])
def test_invalid_values_are_rejected_with_the_field_name(bad):
    with pytest.raises(ConfigError, match="i_pump"):
        TorqueConverterParams(i_pump=bad)


def test_clutch_sizing_matches_the_cited_pressures():
    c = ClutchParams()
    lock = c.torque_per_newton * (c.piston_area * 1.7e5 - c.spring_force)
    assert 60 < lock < 90  # N m at the 722.6 lock pressure
    assert c.spring_force / c.piston_area == pytest.approx(0.5e5)


def test_nominal_inertias():
    m = NominalModel()
    assert m.pump_side_inertia == pytest.approx(0.192)
    assert m.turbine_side_inertia > 10.0
