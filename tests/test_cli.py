"""Bad input gets a one-line error naming the problem, exit status 2, no traceback."""

import json
import subprocess
import sys

import pytest

CASES = [
    (["tcu", "--interface", "nosuch"], "interface"),
    (["tcu", "--interface", "socketcan"], "--channel"),
    (["tcu", "--dbc", "/nonexistent/tcc.dbc"], "DBC file not found"),
    (["tcu", "--slip-target", "nan"], "--slip-target"),
    (["tcu", "--interface", "virtual", "--log", "/nonexistent/x.log"], "folder"),
    (["plant-emulator", "--level", "nan"], "--level"),
    (["plant-emulator", "--scenario", "no-such-scenario"], "neither a built-in"),
    (["plant-emulator", "--faults", "no-such-set"], "unknown fault set"),
    (["plant-emulator", "--interface", "virtual", "--mode", "lockstep", "--faults", "loss10"], "clock a lockstep"),
    (["tcc-study", "run", "--faults", "no-such-set"], "unknown fault set"),
    (["tcc-study", "run", "--level", "inf"], "--level"),
    (["tcc-study", "run", "--mismatch", "150"], "mismatch"),
]


def run(argv):
    module = {"tcu": "tcu.cli", "plant-emulator": "plant_emulator.cli", "tcc-study": "tcc_tools.study_cli"}[argv[0]]
    return subprocess.run(
        [sys.executable, "-m", module, *argv[1:], *(["--duration", "0.1"] if argv[0] == "tcu" else [])],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize(("argv", "needle"), CASES)
def test_bad_input_is_one_line_exit_2(argv, needle):
    r = run(argv)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_malformed_scenario_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"duration": 5, "slip_target": [[0, "x"]], "slip_control": [[0, True]]}))
    r = run(["plant-emulator", "--scenario", str(bad)])
    assert r.returncode == 2 and "slip_target[0]" in r.stderr and "Traceback" not in r.stderr
    broken = tmp_path / "broken.json"
    broken.write_text("{ not json")
    r = run(["plant-emulator", "--scenario", str(broken)])
    assert r.returncode == 2 and "invalid JSON" in r.stderr


def test_study_run_prints_json_metrics():
    r = subprocess.run(
        [sys.executable, "-m", "tcc_tools.study_cli", "run", "--controller", "pi", "--duration", "5.5", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    m = json.loads(r.stdout)
    for key in (
        "controller",
        "level_pct",
        "seed",
        "duration_s",
        "lockup_events",
        "lockup_time_s",
        "coupled_time_s",
        "rms_error_rpm",
        "max_abs_error_rpm",
        "tracking_rms_rpm",
        "isolation_ratio",
        "min_slip_rpm",
        "pressure_max_kpa",
        "tick_us_median",
        "realtime_factor",
    ):
        assert key in m
    assert m["controller"] == "pi" and m["duration_s"] == 5.5
