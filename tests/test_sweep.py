"""A reduced level sweep (`tcc-study levels`) end to end, and the same sweep on a local Dask cluster giving the
same results."""

import csv
import math

import pytest

from tcc_tools.sweep import SweepSpec, run_sweep

TIMING = {"tick_us_median", "realtime_factor"}


def _rows(path):
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_reduced_sweep_writes_every_output(tmp_path):
    spec = SweepSpec(
        controllers=("idobc", "pi"), levels=(0.0, 100.0), seeds=1, plants=("thesis", "nonlinear"), duration=5.5
    )
    rows = run_sweep(spec, tmp_path, workers=2, progress=False, command="tcc-study levels (test)")
    assert len(rows) == 8
    csv_rows = _rows(tmp_path / "results.csv")
    assert len(csv_rows) == 8 and {r["plant"] for r in csv_rows} == {"thesis", "nonlinear"}
    assert all(r["mismatch_pct"] == "0.0" for r in csv_rows)
    table = (tmp_path / "table.md").read_text()
    assert table.count("| thesis | idobc |") == 2 and "tcc-study levels (test)" in table
    for name in ("summary.png", "slip_level_0.png", "slip_level_100.png"):
        assert (tmp_path / name).stat().st_size > 10_000


def test_mismatch_and_torque_signal_error_axes(tmp_path):
    spec = SweepSpec(
        controllers=("pi",),
        levels=(0.0,),
        seeds=1,
        plants=("nonlinear",),
        mismatch_pct=20.0,
        torque_signal_errors=(0.0, 30.0),
        duration=5.5,
    )
    rows = run_sweep(spec, tmp_path, workers=1, progress=False)
    assert sorted(r["torque_signal_error_pct"] for r in rows) == [0.0, 30.0]
    assert all(r["mismatch_pct"] == 20.0 for r in rows)
    assert rows[0]["rms_error_rpm"] != rows[1]["rms_error_rpm"]  # the PI leans on the torque signal


def test_dask_cluster_gives_the_same_results(tmp_path):
    distributed = pytest.importorskip("distributed")
    spec = SweepSpec(controllers=("ddobc",), levels=(25.0,), seeds=2, plants=("thesis", "nonlinear"), duration=5.2)
    local = run_sweep(spec, tmp_path / "local", workers=2, progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        remote = run_sweep(spec, tmp_path / "dask", scheduler=cl.scheduler_address, progress=False)
    assert len(local) == len(remote) == 4
    for a, b in zip(local, remote, strict=True):
        for k, v in a.items():
            if k in TIMING:
                continue
            assert (isinstance(v, float) and math.isnan(v) and math.isnan(b[k])) or v == b[k], k
