"""The controller cores' plain-float kernels (``step_floats``) against their numpy reference (``step`` with
``kernel=False``).

Tolerance.  The kernels sum left to right; numpy's ``@`` goes through BLAS, whose kernels reorder and fuse
(FMA) the same sums, so the two agree to rounding, not bit for bit.  Both observers are contracting, so
the rounding does not accumulate: fed the same inputs for 20 s of 1 ms steps, the outputs stay within a
relative 1e-9 (BENCHMARKS.md).  Over CAN the pressure command is quantised, so a closed-loop run
gives the same frames unless a value lands within rounding of a quantisation step: the seeded runs below
are required to give the same metrics within a relative 1e-6.
"""

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcc_shared.physics.linear_model import SLIP_ROW, physical_form, thesis_form
from tcc_tools.runner import RunSpec, run_closed_loop
from tcu.controllers.core import DDobcCore, DopcCore, IDobcCore, PiCore
from tcu.controllers.slip import CONTROLLERS, PHYSICAL_W, ControllerConfig, make_slip_controller

RPM = 2 * math.pi / 60
REL = 1e-9


def _close(a: float, b: float, scale: float = 1.0) -> bool:
    return abs(a - b) <= REL * max(abs(a), abs(b), scale)


@settings(max_examples=200, deadline=None)
@given(
    x=st.lists(st.floats(-300.0, 700.0), min_size=3, max_size=3),
    r=st.floats(-50.0, 50.0),
    d=st.lists(st.floats(-500.0, 500.0), min_size=2, max_size=2),
    w=st.floats(-100.0, 400.0),
    xi=st.floats(-5.0, 5.0),
    cancellation=st.sampled_from(["steady", "pinv"]),
)
def test_affine_law_is_the_regulator_law(x, r, d, w, xi, cancellation):
    m = physical_form()
    core = IDobcCore(
        m, PHYSICAL_W, SLIP_ROW[None, :], [-13.0, -9.7554], [100.0, 100.0], 50.0, cancellation=cancellation,
        known=m.G_w[:, 0], integral_poles=[-3.0],
    )  # fmt: skip
    reg = core.regulator
    ref = float(reg.law(np.array(x), np.array([r]), np.array(d), w, np.array([xi]))[0])
    got = reg.affine()(x, [r], d, w, [xi])[0]
    scale = sum(abs(v) for v in (*x, *d, w)) * 10.0  # the terms that cancel in the sum
    assert _close(ref, got, scale)


@settings(max_examples=300, deadline=None)
@given(
    row=st.lists(st.floats(-1e6, 1e6, allow_subnormal=False), min_size=1, max_size=6),
    data=st.data(),
)
def test_a_written_out_row_sums_like_the_loop(row, data):
    """The generated kernels write each row's products out as ``0.0 + c0 * x0 + c1 * x1 + ...``: the
    same number, to the bit and a zero's sign included, as ``sum(map(mul, row, x))``."""
    from operator import mul

    from tcu.controllers.core import _dot

    x = data.draw(st.lists(st.floats(-1e6, 1e6, allow_subnormal=False), min_size=len(row), max_size=len(row)))
    names = [f"x{i}" for i in range(len(row))]
    written = eval(_dot(row, names), {}, dict(zip(names, x, strict=True)))
    loop = sum(map(mul, row, x))
    assert written == loop and math.copysign(1.0, written) == math.copysign(1.0, loop)


def _inputs(steps: int, seed: int):
    """Speeds around a held slip with noise, target steps, an engine torque that ramps and drops out."""
    rng = random.Random(seed)
    for k in range(steps):
        target = (50.0 if (k // 1500) % 3 else 80.0) * RPM
        wp = (1550.0 + 30.0 * math.sin(k * 0.004) + rng.gauss(0.0, 2.0)) * RPM
        wt = (1500.0 + rng.gauss(0.0, 0.5)) * RPM
        te = 45.0 + 40.0 * math.sin(k * 0.0015) if k % 997 else math.nan
        yield wp, wt, target, te


@pytest.mark.parametrize("name", CONTROLLERS)
def test_shell_kernel_follows_the_reference(name):
    ref = make_slip_controller(name, config=ControllerConfig(kernels=False))
    fast = make_slip_controller(name)
    assert fast.core.kernel and not ref.core.kernel
    for c in (ref, fast):
        c.reset(1550 * RPM, 1500 * RPM, 1.2e5, 45.0)
    saturated = 0
    for wp, wt, target, te in _inputs(8000, seed=3):
        a = ref.step(wp, wt, target, te, 1e-3, learn=True)
        b = fast.step(wp, wt, target, te, 1e-3, learn=True)
        assert a.saturation == b.saturation and a.faults == b.faults
        saturated += a.saturation != 0
        assert _close(a.pressure, b.pressure, 1e5)
        assert _close(a.torque_request, b.torque_request, 10.0)
        assert _close(a.disturbance, b.disturbance, 10.0)
    assert 0 < saturated < 8000  # both clamped and free steps were compared
    np.testing.assert_allclose(fast.core.record.x_hat, ref.core.record.x_hat, rtol=REL)


def _thesis_cores(kernel: bool):
    m = thesis_form()
    eye = np.eye(3)
    poles = [-20.0, -25.0, -30.0]
    return {
        "ddobc": DDobcCore(m, eye, eye, poles, [-40.0, -44.0, -48.0, -52.0, -56.0, -60.0], "pinv", kernel=kernel),
        "idobc": IDobcCore(m, eye, eye, poles, [100.0, 110.0, 120.0], 200.0, "rls", 0.9, 0.05, "pinv", kernel=kernel),
        "idobc_lms": IDobcCore(m, eye, eye, poles, [100.0, 100.0, 100.0], 200.0, "lms", kernel=kernel),
        "dopc": DopcCore(m, eye, 3e4, 0.01, kernel=kernel),
        "pi": PiCore(m, eye, 10.0, 0.9, kernel=kernel),
    }


@pytest.mark.parametrize("name", ["ddobc", "idobc", "idobc_lms", "dopc", "pi"])
def test_multi_input_kernels_follow_the_reference(name):
    """The thesis form (three inputs, three outputs, three disturbance channels) runs every loop of the
    kernels with more than one row; saturation flags of both signs included."""
    ref, fast = _thesis_cores(False)[name], _thesis_cores(True)[name]
    m = thesis_form()
    x = np.array([157.0, 152.0, 150.0])
    u = np.zeros(3)
    for c in (ref, fast):
        c.reset(x.copy(), u.copy())
    rng = np.random.default_rng(5)
    r = np.array([150.0, 148.0, 147.0])
    for k in range(1500):
        y = x + rng.normal(0.0, 0.2, 3)
        saturated = (0, 0, 1, -1)[k % 4] if k > 500 else 0
        dt = 1e-3 if k % 50 else 2.5e-3  # a late tick: substeps
        a = ref.step(y, r, u, saturated, dt)
        b = fast.step(y, r, u, saturated, dt)
        np.testing.assert_allclose(b, a, rtol=REL, atol=REL * 1e3)
        u = np.clip(a, -500.0, 500.0)
        x = x + dt * (m.A @ x + m.B @ u + m.e + np.array([40.0, -20.0, 5.0]))
    np.testing.assert_allclose(fast.record.x_hat, ref.record.x_hat, rtol=REL)
    np.testing.assert_allclose(fast.record.d_hat, ref.record.d_hat, rtol=REL, atol=REL * 1e3)


@pytest.mark.parametrize("name", ["ddobc", "idobc", "dopc", "pi"])
@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copied_core_steps_its_own_state(name, how):
    """The generated kernel is bound to its core's filters and estimators: a copy (the margin analysis
    deep-copies controllers) must step its own state, not the original's, and give the same numbers."""
    import copy
    import pickle

    original = _thesis_cores(True)[name]
    y, r, u = np.array([157.0, 152.0, 150.0]), np.array([150.0, 148.0, 147.0]), np.zeros(3)
    original.reset(y, u)
    for _ in range(5):
        original.step(y, r, u, 0, 1e-3)
    twin = copy.deepcopy(original) if how == "deepcopy" else pickle.loads(pickle.dumps(original))
    before = original.record.x_hat.copy()
    for k in range(50):
        np.testing.assert_array_equal(twin.step(y + 0.1 * k, r, u, 0, 1e-3), original.step(y + 0.1 * k, r, u, 0, 1e-3))
    twin.step(y, r, u, 0, 1e-3)  # the copy moves on alone
    assert not np.array_equal(twin.record.x_hat, original.record.x_hat)
    assert not np.array_equal(original.record.x_hat, before)


@pytest.mark.parametrize(
    "spec",
    [
        RunSpec(controller="idobc", level_pct=25.0, seed=0, duration=3.0),
        RunSpec(controller="ddobc", level_pct=10.0, seed=1, duration=3.0, scenario="tipout"),
        RunSpec(controller="dopc", level_pct=25.0, seed=2, duration=6.0, faults="delay"),
        RunSpec(controller="pi", level_pct=25.0, seed=3, duration=3.0),
    ],
    ids=["idobc", "ddobc-tipout", "dopc-delay", "pi"],
)
def test_seeded_closed_loop_same_metrics_both_paths(spec):
    from dataclasses import replace

    fast = run_closed_loop(spec).metrics
    ref = run_closed_loop(replace(spec, kernels=False)).metrics
    compared = 0
    for key, v in ref.items():
        if key == "realtime_factor" or key.startswith("tick_us"):
            continue
        w = fast[key]
        if isinstance(v, float) and isinstance(w, float):
            if math.isnan(v):
                assert math.isnan(w), key
            else:
                assert w == pytest.approx(v, rel=1e-6, abs=1e-9), key
            compared += 1
        elif not isinstance(v, (dict, list)):
            assert w == v, key
    assert compared > 5


class _RefAdaptation:
    """:meth:`ClutchAdaptation.step` as written with a :class:`_Lp` call per filter (the reference of its
    inlined filters and cached coefficients)."""

    @staticmethod
    def step(self, omega_p, omega_t, engine_torque, pressure, dt, learn):
        if not (math.isfinite(engine_torque) and math.isfinite(pressure) and dt > 0):
            for f in self._filters:
                f.y = math.nan
            return self.calibration
        f_te, f_tp, f_wp, f_p = self._filters
        wp_prev, te_prev = f_wp.y, f_te.y
        te = f_te.step(engine_torque, dt)
        tp = f_tp.step(self.map.pump_torque(omega_p, omega_t), dt)
        wp = f_wp.step(omega_p, dt)
        p = f_p.step(pressure, dt)
        self._since_move = 0.0 if abs(te - te_prev) >= self.slope_move_rate * dt else self._since_move + dt
        if not learn or wp_prev != wp_prev or p <= self.nominal.kiss_pa:
            return self.calibration
        torque = te - tp - self.j_pump * (wp - wp_prev) / dt
        err = torque - (self.slope * p - self.offset)
        self.residual = err
        relax = dt / self.forgetting_time
        var = self.level_var + (self._level_var0 - self.level_var) * relax
        gain = min(var / (var + self.noise_var), dt / self.level_time)
        step = self.level_rate * dt
        self.offset -= min(max(gain * err, -step), step)
        self.level_var = (1.0 - gain) * var
        self._dt = math.nan  # _learn_slope's coefficient computed afresh
        self._learn_slope(p, torque, te, dt)
        self._clip()
        self.updates += 1
        from tcu.controllers.adaptation import Calibration

        self.calibration = Calibration(self.slope, self.offset / self.slope, self.updates)
        return self.calibration


def test_adaptation_bit_identical_to_its_reference():
    import struct

    from tcc_shared.physics.converter import CapacityMap
    from tcc_shared.physics.params import NominalModel
    from tcu.controllers.adaptation import Calibration, ClutchAdaptation

    nominal = NominalModel()
    cal = Calibration(1.0e-3, 0.9e5)
    fast = ClutchAdaptation(cal, CapacityMap(nominal.converter), nominal.pump_side_inertia)
    ref = ClutchAdaptation(cal, CapacityMap(nominal.converter), nominal.pump_side_inertia)
    rng = random.Random(7)
    for k in range(6000):
        te = 60.0 + 40.0 * math.sin(k * 0.002) + (math.nan if k % 1500 == 7 else 0.0)
        wp = (1550.0 + 20.0 * math.sin(k * 0.01) + rng.gauss(0.0, 1.0)) * RPM
        wt = 1500.0 * RPM
        p = 1.4e5 + 3e4 * math.sin(k * 0.002) + rng.gauss(0.0, 500.0)
        dt = 1e-3 if k % 400 else 2e-3
        a = fast.step(wp, wt, te, p, dt, learn=k > 300)
        b = _RefAdaptation.step(ref, wp, wt, te, p, dt, k > 300)
        assert struct.pack("<3d", a.torque_per_pa, a.kiss_pa, a.updates) == struct.pack(
            "<3d", b.torque_per_pa, b.kiss_pa, b.updates
        )
    assert fast.slope_updates == ref.slope_updates > 0 and fast.updates == ref.updates > 1000
    assert [f.y for f in fast._filters] == [f.y for f in ref._filters]
