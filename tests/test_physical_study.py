"""The physical-disturbance study (`tcc-study sweep`) end to end on a reduced grid, and its CLI errors."""

import csv

import pytest

from tcc_shared.errors import ConfigError
from tcc_tools.physical_study import STUDY_SET, StudySpec, run_study
from tcc_tools.study_cli import main


def test_reduced_study_writes_rows_table_and_figures(tmp_path):
    spec = StudySpec(
        controllers=("idobc", "pi"), disturbances=("tipin",), conditions=("nominal",), seeds=1, duration=6.0
    )
    rows = run_study(spec, tmp_path, workers=2, progress=False, command="tcc-study sweep (test)")
    assert len(rows) == 2
    with (tmp_path / "results.csv").open() as fh:
        csv_rows = list(csv.DictReader(fh))
    assert {r["controller"] for r in csv_rows} == {"idobc", "pi"}
    for r in rows:
        # a 30 N·m tip-in moves the slip: the per-event metrics see it, the run holds slip control
        assert r["event_peak_dev_lp_rpm"] > 2.0
        assert r["lockup_events"] == 0 and r["failsafe_entries"] == 0
        assert 0.0 <= r["event_recovery_s"] <= 2.5
    table = (tmp_path / "table.md").read_text()
    assert "| nominal | tipin | idobc | 1 |" in table and "tcc-study sweep (test)" in table
    assert (tmp_path / "event_tipin.png").stat().st_size > 10_000


def test_every_study_disturbance_parses():
    from plant_emulator.events import parse_event

    for name, specs in STUDY_SET.items():
        for text in specs:
            assert parse_event(text).kind in text, name


def test_unknown_cells_are_config_errors():
    with pytest.raises(ConfigError, match="unknown"):
        StudySpec(disturbances=("earthquake",))
    with pytest.raises(ConfigError, match="unknown"):
        StudySpec(conditions=("mars",))


def test_cli_rejects_bad_sweep_arguments(tmp_path, capsys):
    assert main(["sweep", "--controllers", "lqr", "--out", str(tmp_path)]) == 2
    assert "unknown" in capsys.readouterr().err
    assert main(["sweep", "--seeds", "0", "--out", str(tmp_path)]) == 2
    assert (
        main(
            [
                "sweep",
                "--workers",
                "-1",
                "--seeds",
                "1",
                "--disturbances",
                "none",
                "--conditions",
                "nominal",
                "--controllers",
                "pi",
                "--out",
                str(tmp_path),
            ]
        )
        == 2
    )


def test_figures_only_runs_just_the_seed_0_nominal_cases(tmp_path):
    from tcc_tools.physical_study import write_study_figures

    spec = StudySpec(controllers=("idobc",), disturbances=("accessory",), conditions=("nominal", "kfactor"), seeds=3)
    paths = write_study_figures(spec, tmp_path, workers=1)
    assert [p.name for p in paths] == ["event_accessory.png"]
    assert not (tmp_path / "results.csv").exists()
