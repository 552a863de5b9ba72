#!/usr/bin/env python3
"""bench_uds -- does the 1 ms TCU tick hold while a UDS diagnostic session runs?

    .venv/bin/python tools/bench_uds.py [--seconds S] [--repeat N]

Runs the TCU closed loop with the plant emulator in lockstep (frames passed directly, no bus, so only the
TCU's own compute is timed) three ways and reports the TCU tick time (median and p99, us):

* ``core``: the bare :class:`~tcu.service.TcuCore`;
* ``uds idle``: :class:`~tcu.uds.DiagnosticTcu` around it, no tester talking;
* ``uds session``: the same with a busy tester -- extended session, the slip-control routine, and a
  request every 10 ms cycling through a multi-DID ReadDataByIdentifier (a multi-frame request and
  response), ReadDTCInformation by status mask, a snapshot read and TesterPresent.

Only ``DiagnosticTcu.tick`` / ``TcuCore.tick`` and the frames' ``on_frame`` are timed (``--clock wall``:
perf_counter, what the 1 ms budget sees; ``--clock cpu``: the thread's CPU time, the compute without the
preemption by other processes); the tester and the emulator are not.  Figures vary with the machine's load (design.md
section 4): compare the rows of one run, not runs of different days.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import can

from plant_emulator.scenario import load_scenario
from plant_emulator.service import EmulatorConfig, EmulatorCore
from tcc_shared.contract.codec import Contract
from tcu.isotp import IsoTpLink
from tcu.service import TcuConfig, TcuCore
from tcu.uds import DiagnosticTcu, UdsConfig

REQUESTS = [
    bytes.fromhex("2201010102010301040105010601070110f195"),  # 9 DIDs: FF + CF request, multi-frame response
    bytes.fromhex("1902ff"),
    bytes.fromhex("1904c1008701"),
    bytes.fromhex("3e00"),
    bytes.fromhex("31030301"),
]


def run(contract: Contract, mode: str, seconds: float, clock: str = "wall") -> list[float]:
    """Tick times (s) of one lockstep run of ``seconds`` simulated time in ``mode``."""
    core = TcuCore(TcuConfig(), contract)
    node = core if mode == "core" else DiagnosticTcu(core, UdsConfig(ignore_tester_request=mode == "uds session"))
    emu = EmulatorCore(EmulatorConfig(scenario=load_scenario("hold")), contract)
    client = IsoTpLink()
    session = mode == "uds session"
    script = [bytes.fromhex("1003"), bytes.fromhex("310103010190")] if session else []
    times: list[float] = []
    perf = time.perf_counter if clock == "wall" else time.thread_time
    k_next, i = 0, 0
    for k in range(round(seconds / 1e-3)):
        now = k * 1e-3
        inbound = list(emu.tick(now))
        if session:
            if not client.busy and k >= k_next:
                req = script.pop(0) if script else REQUESTS[i % len(REQUESTS)]
                i += 0 if script else 1
                client.send(req, now)
                k_next = k + 10  # one request every 10 ms
            inbound += [
                can.Message(arbitration_id=0x7E1, data=d, is_extended_id=False, dlc=8) for d in client.poll(now)
            ]
        t0 = perf()
        for f in inbound:
            node.on_frame(f, now)
        out = node.tick(now)
        times.append(perf() - t0)
        for f in out:
            if f.arbitration_id == 0x7E9:
                client.on_frame(f.data, now)
            else:
                emu.on_frame(f, now)
        while client.recv() is not None:
            pass
    if session:
        assert isinstance(node, DiagnosticTcu)
        c = node.server.counts
        print(
            f"  session: {c['requests']} requests, {c['positive']} positive, {c['negative']} negative, "
            f"routine active {node.server.routine.active}, TCU state {core.state.name}",
            file=sys.stderr,
        )
    return times


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=8.0, help="simulated seconds per run (default 8)")
    p.add_argument("--repeat", type=int, default=3, help="runs per mode, interleaved (default 3)")
    p.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="wall: perf_counter (what the 1 ms budget sees, preemption included); cpu: this thread's CPU "
        "time (the compute alone, without the other processes of a loaded machine)",
    )
    args = p.parse_args(argv)
    if not (args.seconds > 0 and args.repeat >= 1):
        print("bench_uds: error: --seconds must be > 0 and --repeat >= 1", file=sys.stderr)
        return 2
    contract = Contract()
    modes = ("core", "uds idle", "uds session")
    samples: dict[str, list[float]] = {m: [] for m in modes}
    for _ in range(args.repeat):
        for m in modes:  # interleaved, so a slow phase of the machine hits every mode alike
            samples[m] += run(contract, m, args.seconds, args.clock)
    print(f"TCU tick time ({args.clock} clock), lockstep, {args.repeat} x {args.seconds:g} s per mode (1 ms budget):")
    print(f"  {'mode':<12} {'ticks':>7} {'median us':>10} {'p99 us':>8} {'max us':>8} {'> 1 ms':>7}")
    for m in modes:
        s = sorted(samples[m])
        med = statistics.median(s) * 1e6
        p99 = s[min(len(s) - 1, int(0.99 * len(s)))] * 1e6
        over = sum(1 for x in s if x > 1e-3)
        print(f"  {m:<12} {len(s):>7} {med:>10.1f} {p99:>8.1f} {s[-1] * 1e6:>8.0f} {over:>7}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
