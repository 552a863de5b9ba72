"""End-to-end tests on a real SocketCAN vcan0, with can-utils as the independent client.

Run them through the sandbox where the kernel has no CAN:  tools/vcan-sandbox -- python -m pytest -m vcan
They skip without vcan0, unless TCC_REQUIRE_VCAN=1 (CI), where a missing vcan0 is a failure.
"""

import ast
import itertools
import json
import re
import signal
import subprocess
import sys
import time

import can
import pytest

from tcc_tools.pytest_plugin import require_vcan, wait_for_frame
from tcc_tools.trace import inspect_file, read_log

pytestmark = pytest.mark.vcan


require_vcan("candump")

BUS = ["--interface", "socketcan", "--channel", "vcan0"]


def wait_for_tcu(contract, timeout=120.0):
    """Block until the TCU sends its first command frame (Python start-up inside UML takes seconds)."""
    wait_for_frame(contract.spec("TCC_COMMAND").frame_id, timeout=timeout)


def spawn(module, *args, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", module, *BUS, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw
    )


@pytest.fixture(scope="module")
def lockstep_capture(tmp_path_factory):
    """tcu and plant-emulator as two processes in lockstep, candump -L recording."""
    d = tmp_path_factory.mktemp("vcan")
    log = d / "candump.log"
    with log.open("w") as fh:
        dump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=fh)
        time.sleep(0.3)
        tcu = spawn("tcu.cli", "--mode", "lockstep", "--controller", "idobc", "-v")
        emu = spawn("plant_emulator.cli", "--mode", "lockstep", "--scenario", "cruise", "--duration", "4", "-v")
        t0 = time.monotonic()
        emu_out = emu.communicate(timeout=600)
        tcu_out = tcu.communicate(timeout=60)
        wall = time.monotonic() - t0
        time.sleep(0.3)
        dump.send_signal(signal.SIGINT)
        dump.wait(timeout=10)
    print(f"vcan lockstep: 4 s simulated in {wall:.1f} s wall\n{emu_out[1]}{tcu_out[1]}")
    assert emu.returncode == 0, emu_out[1]
    assert tcu.returncode == 0, tcu_out[1]
    return log


def test_two_processes_hold_slip_over_vcan0(contract, lockstep_capture):
    report = inspect_file(lockstep_capture, contract)
    m = report["metrics"]
    print({k: m[k] for k in ("engaged_at_s", "lockup_events", "tracking_rms_rpm", "min_slip_rpm")})
    assert report["metrics_source"] == "truth frames"
    assert m["engaged_at_s"] < 1.5 and m["lockup_events"] == 0 and m["tracking_rms_rpm"] < 6.0
    assert all(r["crc_failures"] == 0 for r in report["ids"])


def test_canplayer_replay_into_a_tcu_then_safe_state(contract, lockstep_capture, tmp_path):
    """canplayer replays the emulator's half of a recorded run into a real-time TCU with no emulator.

    Pass: the TCU follows the replay into SLIP; its last state change before the orderly stop is into
    FAIL_SAFE, where the pressure never rises and reaches zero; every replayed frame is received and
    passes E2E; every fail-safe entry is a sensor timeout (nothing is misclassified as implausible or a
    bus error).  The time from the last sensor frame on the bus to that entry is printed, not asserted.
    """
    names_kept = ("SPEED_SENSORS", "ENGINE_TORQUE", "TESTER_REQUEST")
    keep = {f"{contract.spec(n).frame_id:03X}" for n in names_kept}
    lines = [ln for ln in lockstep_capture.read_text().splitlines() if ln.split()[2].split("#")[0] in keep]
    t0 = float(lines[0].split()[0].strip("()"))
    # the capture's timestamps are lockstep wall time; canplayer honours timestamps, so re-time every
    # frame: one SPEED_SENSORS frame per 3 ms, a third of the simulated pace.  Inside User-Mode Linux a
    # system call costs ~60 us (measured: getppid 50-67 us, socketcan send+recv ~0.9 ms), so a real-time
    # python TCU there already spends most of each 1 ms tick in the kernel; at full pace it falls behind.
    speed_id = contract.spec("SPEED_SENSORS").frame_id
    retimed, ms = [], 0
    for ln in lines:
        retimed.append(f"({t0 + ms * 3e-3:.6f}) {ln.split(maxsplit=1)[1]}")
        ms += ln.split()[2].startswith(f"{speed_id:03X}#")
    replay = tmp_path / "replay.log"
    replay.write_text("\n".join(retimed) + "\n")
    out = tmp_path / "tcu.log"
    cmd = contract.spec("TCC_COMMAND")
    # the TCU's commands are captured by candump (a C client), not by the TCU's own --log: inside UML
    # every python write to the host filesystem costs enough to make the TCU drop input frames
    with out.open("w") as fh:
        dump = subprocess.Popen(["candump", "-L", f"vcan0,{cmd.frame_id:03X}:7FF,{speed_id:03X}:7FF"], stdout=fh)
        tcu = spawn("tcu.cli", "--controller", "pi", "-v")
        wait_for_tcu(contract)
        subprocess.run(["canplayer", "-I", str(replay)], check=True, timeout=120)
        time.sleep(0.5)
        tcu.send_signal(signal.SIGTERM)
        _o, err = tcu.communicate(timeout=30)
        time.sleep(0.2)
        dump.send_signal(signal.SIGINT)
        dump.wait(timeout=10)
    assert tcu.returncode == 0, err
    frames = list(read_log(out))
    last_sensor = max(m.timestamp for m in frames if m.arbitration_id == speed_id)
    commands = [
        (m.timestamp, str(d["TccMode"]), d["ClutchPressureCmd"])
        for m in frames
        if m.arbitration_id == cmd.frame_id
        for d in [cmd.message.decode(m.data)]
    ]
    names = [mode for _t, mode, _p in commands]
    runs = [(k, len(list(g))) for k, g in itertools.groupby(names)]
    print(f"replay: {len(lines)} frames replayed; TCU command frames by mode, in order: {runs}; {err.strip()}")
    assert "SLIP" in names, "the TCU never followed the replay into slip control"
    assert commands[-1][1:] == ("OPEN", 0.0), "the orderly stop did not end in OPEN at zero pressure"
    # the final fail-safe episode: the last transition into FAIL_SAFE.  Measured from it, not from the first
    # FAIL_SAFE frame after the last sensor frame: a TCU that overruns (inside UML it does, by design of the
    # test) still works through queued samples after the last one appeared on the bus, and may be leaving
    # an earlier gap's fail-safe at that moment
    entries = [i for i in range(1, len(names)) if names[i] == "FAIL_SAFE" and names[i - 1] != "FAIL_SAFE"]
    assert entries, "the TCU never went to its safe state"
    final_entry = entries[-1]
    tail = commands[final_entry:-1]
    reaction = tail[0][0] - last_sensor
    # reported, not asserted: it is wall-clock time on a machine that stalls up to ~100 ms at random; the
    # 80 ms budget is asserted in lockstep (tests/test_faults.py, sensor-stop)
    print(f"replay: final safe state entered {reaction * 1e3:.1f} ms after the last sensor frame on the bus")
    # after it, nothing but FAIL_SAFE until the orderly stop 0.5 s after canplayer ended, the pressure
    # never rising and at zero by then
    assert {mode for _t, mode, _p in tail} == {"FAIL_SAFE"}, "the TCU left its safe state after the replay"
    pressures = [p for _t, _m, p in tail]
    assert all(b <= a for a, b in itertools.pairwise(pressures)), "pressure rose in the safe state"
    assert pressures[-1] == 0.0
    # every replayed frame reached the TCU and passed its E2E checks (single implausible samples, held
    # and counted, are not asserted on: inside UML the TCU can take up several queued samples at once; a
    # frame that waited in the queue longer than its timeout behind such a stall is STALE, not an E2E error)
    summary = re.search(r"frames received (\d+), rejected (\d+)(?: \{([^}]*)\})?", err)
    assert summary is not None and int(summary.group(1)) == len(lines), err
    classes = dict(re.findall(r"'(\w+)': (\d+)", summary.group(3) or ""))
    assert set(classes) <= {"STALE"}, err
    # every fail-safe entry was a sensor timeout: the end of the replay, and -- inside UML, where one CPU
    # with HZ=100 serves canplayer, candump and the TCU -- gaps of over 10 ms in canplayer's own output
    # (measured: 41 gaps > 10 ms among 4000 sensor frames in one run)
    causes = re.search(r"fail-safe entries \d+ (\{[^}]*\})", err)
    assert causes is not None and set(ast.literal_eval(causes.group(1))) == {"SENSOR_INVALID"}, err


def test_cansend_malformed_and_forged_frames_are_rejected_and_counted(contract):
    tcu = spawn("tcu.cli", "--no-tester")
    wait_for_tcu(contract)
    frames = ["0C8#000070170016", "0C8#0102", "100#00000000", "123#DEADBEEF"]
    for f in frames:
        subprocess.run(["cansend", "vcan0", f], check=True)
        time.sleep(0.05)
    diag = contract.spec("TCU_DIAG")
    status = contract.spec("TCU_STATUS")
    seen = {}
    with can.Bus(interface="socketcan", channel="vcan0") as bus:
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end and not ("diag" in seen and "status" in seen):
            m = bus.recv(timeout=0.5)
            if m is None:
                continue
            if m.arbitration_id == diag.frame_id:
                seen["diag"] = diag.message.decode(m.data, decode_choices=False)
            elif m.arbitration_id == status.frame_id and "diag" in seen:
                seen["status"] = status.message.decode(m.data, decode_choices=False)
    tcu.send_signal(signal.SIGTERM)
    tcu.communicate(timeout=30)
    # the unknown ID 0x123 never reaches the TCU: the kernel's acceptance filter (from the DBC) drops it
    assert seen["diag"]["RejectedFrames"] == len(frames) - 1
    assert seen["diag"]["ForeignCommandFrames"] == 1
    assert seen["status"]["FaultForeignCommand"] == 1


def test_standalone_injector_node_floods_and_forges_on_vcan0(contract):
    """`tcc-study inject` as its own process: the TCU rejects and counts what it sends."""
    tcu = spawn("tcu.cli", "--no-tester")
    wait_for_tcu(contract)
    inj = subprocess.run(
        [sys.executable, "-m", "tcc_tools.study_cli", "inject", *BUS, "--faults", "forge", "--duration", "8"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert inj.returncode == 0, inj.stderr
    sent = json.loads(inj.stdout.strip().splitlines()[-1])
    diag = contract.spec("TCU_DIAG")
    last = None
    with can.Bus(interface="socketcan", channel="vcan0") as bus:
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            m = bus.recv(timeout=0.5)
            if m is not None and m.arbitration_id == diag.frame_id:
                last = diag.message.decode(m.data, decode_choices=False)
    tcu.send_signal(signal.SIGTERM)
    tcu.communicate(timeout=30)
    assert sent.get("forge_command", 0) > 0
    # every forged frame the TCU received was rejected and flagged as foreign: RejectedFrames counts
    # nothing else here (ForeignCommandFrames saturates at 255).  How many arrive is the platform's
    # business: inside UML the TCU shares one CPU with the injector and loses some (measured 292 of 301).
    assert last is not None and 0 < last["RejectedFrames"] <= sent["forge_command"]
    assert last["ForeignCommandFrames"] == min(last["RejectedFrames"], 255)
    print(f"injector: sent {sent['forge_command']} forged commands, the TCU rejected {last['RejectedFrames']}")
    bad = subprocess.run(
        [sys.executable, "-m", "tcc_tools.study_cli", "inject", *BUS, "--faults", "loss10", "--duration", "1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "can only add frames" in bad.stderr
