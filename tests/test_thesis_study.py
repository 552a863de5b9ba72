"""The thesis study's own metrics, statistics and CLI (the runs themselves: test_thesis_controllers)."""

import argparse

import numpy as np
import pytest

from tcc_shared.errors import ConfigError
from tcc_tools.thesis_study import add_thesis_parser, ci95, cmd_thesis, paired_test, window_metrics


def _data(slip):
    n = len(slip)
    t = np.arange(1, n + 1) * 1e-3
    target = np.where(t >= 4.0, 25.0, np.nan)
    pump = 1600.0 + slip / 2
    return {
        "t": t,
        "pump_rpm": pump,
        "turbine_rpm": pump - slip,
        "stator_rpm": np.full(n, 1600.0),
        "target_rpm": target,
        "d": np.ones((n, 3)),
        "d_hat": np.ones((n, 3)) * 0.9,
    }


def test_window_metrics_count_engagement_and_steady_lockups():
    slip = np.full(10000, 25.0)
    slip[4200:4250] = 2.0  # engagement transient
    slip[7000:7010] = 3.0  # steady
    slip[8000:8010] = 1.0
    m = window_metrics(_data(slip))
    assert m["lockups_whole"] == 3 and m["lockups_engage"] == 1 and m["lockups_steady"] == 2
    assert m["min_slip_whole"] == 1.0
    assert m["rejection_pct"] == pytest.approx(90.0)


def test_statistics():
    m, h, n = ci95([1.0, 2.0, 3.0, float("nan")])
    assert (m, n) == (2.0, 3) and h == pytest.approx(2.484, rel=1e-3)
    assert paired_test([1.0, 2.0], [1.0, 2.0])[2] == "identical"
    p, n, _ = paired_test(list(range(10)), [x + 1.0 for x in range(10)])
    assert n == 10 and p < 0.01


def test_cli_parses_and_rejects_a_bad_reading(tmp_path):
    p = argparse.ArgumentParser()
    add_thesis_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(["thesis", "--quick", "--out", str(tmp_path), "--disturbance-reading", "volts"])
    assert args.quick and args.variant == "both" and args.workers == 2
    with pytest.raises(ConfigError):
        cmd_thesis(args)
