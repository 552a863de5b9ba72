"""The thesis-form controllers: the printed variants carry the printed structure and values, the tuned
variant is the study's former design, and the calibration separates cancelled from uncancelled runs."""

import numpy as np
import pytest

from plant_emulator.disturbance import ThesisDisturbance
from tcc_shared.errors import ConfigError
from tcc_tools.thesis_plant import run_thesis
from tcc_tools.thesis_study import CHOSEN_READING, window_metrics
from tcu.controllers.thesis import (
    PrintedDDobc,
    PrintedDopc,
    PrintedIDobc,
    PrintedLms,
    PrintedRls,
    ThesisConfig,
    make_thesis_controller,
    printed_rls_overflow_step,
    thesis_model,
)


def test_printed_ddobc_observer_gain_is_L_over_zero():
    cfg = ThesisConfig()
    core = make_thesis_controller("ddobc", variant="printed")
    assert isinstance(core, PrintedDDobc)
    n = 3
    assert np.array_equal(core.L0[n:], np.zeros((n, n)))  # (4.5): L0 = [L; 0]
    assert np.array_equal(core.L0[:n], core.L)
    m = thesis_model()
    eig = np.sort(np.linalg.eigvals(m.A - core.L @ m.C).real)
    assert np.allclose(eig, np.sort(cfg.printed_state_observer_poles))
    # nothing drives the disturbance estimate
    y = np.array([170.0, 160.0, 165.0])
    core.reset(y, np.zeros(3))
    for _ in range(50):
        core.step(y + 5.0, y, np.zeros(3), 0, 1e-3)
    assert np.array_equal(core.record.d_hat, np.zeros(3))


def test_printed_idobc_rls_has_no_forgetting_and_lms_its_own_step():
    cfg = ThesisConfig()
    rls = make_thesis_controller("idobc", variant="printed")
    lms = make_thesis_controller("idobc_lms", variant="printed")
    assert isinstance(rls, PrintedIDobc) and isinstance(lms, PrintedIDobc)
    assert all(isinstance(e, PrintedRls) and e.lam == 1.0 and e.sign == -1 for e in rls.estimators)
    assert all(isinstance(e, PrintedLms) and e.mu == cfg.printed_lms_mu for e in lms.estimators)
    assert cfg.printed_lms_mu != 1.0 - cfg.printed_rls_forgetting
    # the thesis-form UIO is degenerate: C = I gives Y = I - G C = 0 and x_bar = y
    assert np.allclose(rls.uio.Y, 0.0) and np.allclose(rls.uio.G, np.eye(3))


def test_printed_rls_covariance_as_printed_overflows():
    n = printed_rls_overflow_step()
    assert 100 < n < 2000


def test_printed_dopc_runs_both_q_over_r_with_full_cancellation():
    slow = make_thesis_controller("dopc", variant="printed")
    fast = make_thesis_controller("dopc_fast", variant="printed")
    assert isinstance(slow, PrintedDopc) and isinstance(fast, PrintedDopc)
    assert slow.q_over_r == 3.0e4 and fast.q_over_r == 15.0e15
    y = np.array([170.0, 160.0, 165.0])
    fast.reset(y, np.zeros(3))
    u0 = fast.step(y, y, np.zeros(3), 0, 1e-3)
    fast.d_hat = np.array([0.01, -0.02, 0.0])  # rad/s per step
    fast._last_r = None
    u1 = fast.step(y, y, np.zeros(3), 0, 1e-3)
    assert np.allclose(u0 - u1, fast.d_hat / 1e-3)  # (3.15) with B_bar^+ = B^+ / dt


def test_bad_names_are_config_errors():
    with pytest.raises(ConfigError):
        make_thesis_controller("lqr")
    with pytest.raises(ConfigError):
        make_thesis_controller("ddobc", variant="literal")
    with pytest.raises(ConfigError):
        make_thesis_controller("pi", cancel=False)


def _lockups(controller: str, variant: str, cancel: bool, seed: int) -> float:
    _m, data = run_thesis(
        controller, 10.0, seed, keep_trace=True, variant=variant, reading=CHOSEN_READING, cancel=cancel
    )
    assert data is not None
    return window_metrics(data)["lockups_whole"]


@pytest.mark.parametrize("seed", [0, 1])
def test_calibration_no_cancellation_loses_10_pct_and_cancellation_keeps_it(seed):
    assert _lockups("ddobc", "printed", False, seed) >= 1  # Fig. 4.14a, L775
    assert _lockups("idobc", "printed", False, seed) >= 1  # Fig. 5.7, L1034 (10 % here)
    assert _lockups("idobc", "tuned", True, seed) == 0  # a cancelling I-DOBC keeps it


def test_printed_idobc_with_lambda_one_does_not_beat_no_cancellation():
    """Measured, and the reason the brief's 'printed I-DOBC keeps 10 %' cannot hold: the RLS without
    forgetting converges to the mean of d, so the printed I-DOBC locks up like its baseline."""
    assert _lockups("idobc", "printed", True, 0) >= 1


def test_disturbance_default_reading_unchanged():
    op = (157.0, 152.0, 150.0)
    a, b = ThesisDisturbance(25, op, 3), ThesisDisturbance(25, op, 3, reading="accel")
    assert [a.step(1e-3) for _ in range(50)] == [b.step(1e-3) for _ in range(50)]
