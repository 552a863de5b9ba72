#!/usr/bin/env python3
"""Benchmarks: controller step cost (physical form), codec cost, and the lockstep realtime factor.

    python tools/bench.py [--json] [--steps N] [--repeats N] [--trace-frames N]

The lockstep figures: ``run_closed_loop`` on the ``tcc-lockstep`` and the ``virtual`` bus, alternated in
one run, and the same loop written out with each stage timed (emulator, TCU, deliveries, sends,
recorder) for the run loop before the in-process path and for both buses (:data:`STAGE_PATHS`).

Every figure is measured in this run (median and p99 of per-call wall time via perf_counter_ns).
These machines stall at random; p99 shows it, the median is robust to it.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import statistics
import sys
import time
from typing import Any


def percentiles(samples_ns: list[int]) -> dict[str, float]:
    s = sorted(samples_ns)
    return {"median": statistics.median(s) / 1e3, "p99": s[min(len(s) - 1, int(0.99 * len(s)))] / 1e3}


def bench_controllers(steps: int) -> dict[str, dict[str, float]]:
    """Each controller's physical-form step, the plain-float kernels (the default) and the numpy reference
    path (``ControllerConfig(kernels=False)``) stepped alternately on the same inputs in one loop."""
    from tcu.controllers.slip import CONTROLLERS, ControllerConfig, make_slip_controller

    out: dict[str, dict[str, float]] = {}
    rpm = 2 * math.pi / 60
    clock = time.perf_counter_ns
    for name in CONTROLLERS:
        fast = make_slip_controller(name)
        ref = make_slip_controller(name, config=ControllerConfig(kernels=False))
        samples: dict[bool, list[int]] = {True: [], False: []}
        for ctrl in (fast, ref):
            ctrl.reset(1550 * rpm, 1500 * rpm, 1.2e5, 45.0)
        rng = random.Random(0)
        for k in range(steps):
            wp = (1550 + 10 * math.sin(k * 0.3) + rng.gauss(0, 1)) * rpm
            wt = (1500 + rng.gauss(0, 0.5)) * rpm
            for kernel, ctrl in ((True, fast), (False, ref)) if k % 2 else ((False, ref), (True, fast)):
                t0 = clock()
                ctrl.step(wp, wt, 50 * rpm, 45.0, 1e-3)
                samples[kernel].append(clock() - t0)
        kern, refp = percentiles(samples[True][steps // 10 :]), percentiles(samples[False][steps // 10 :])
        out[name] = {
            **kern,
            "reference_median": refp["median"],
            "reference_p99": refp["p99"],
            "speedup": refp["median"] / kern["median"],
        }
    return out


def bench_codec(n: int) -> dict[str, dict[str, float]]:
    """Frame encode and receive through the codec, and the bare signal packing against cantools'."""
    from tcc_shared.contract.codec import Contract, Receiver, Transmitter

    c = Contract()
    tx = Transmitter(c, ["SPEED_SENSORS"])
    rx = Receiver(c, "TCU")
    enc, dec = [], []
    for i in range(n):
        t0 = time.perf_counter_ns()
        f = tx.frame("SPEED_SENSORS", {"PumpSpeed": 1500.0 + (i % 7), "TurbineSpeed": 1450.0})
        t1 = time.perf_counter_ns()
        rx.receive(f, i * 1e-3)
        t2 = time.perf_counter_ns()
        enc.append(t1 - t0)
        dec.append(t2 - t1)
    out = {"encode_with_e2e": percentiles(enc), "receive_classify_decode": percentiles(dec)}
    # the 8-byte truth frame, four signals: PackedLayout vs cantools on the same values and payload
    spec = c.spec("PLANT_TRUTH_SPEEDS")
    assert spec.layout is not None
    values = {s.name: spec.start_values[s.name] for s in spec.message.signals}
    values.update(TruthPumpSpeed=1500.25, TruthTurbineSpeed=1450.5)
    payload = spec.layout.encode(values)
    names = (
        "packed_encode",
        "generated_encode",
        "cantools_encode",
        "packed_decode",
        "generated_decode",
        "cantools_decode",
    )
    timings: dict[str, list[int]] = {k: [] for k in names}
    layout = spec.layout
    for _ in range(n):
        t0 = time.perf_counter_ns()
        layout.encode(values)
        t1 = time.perf_counter_ns()
        layout.pack(values)
        t2 = time.perf_counter_ns()
        spec.message.encode(values, scaling=True, strict=False)
        t3 = time.perf_counter_ns()
        layout.decode(payload)
        t4 = time.perf_counter_ns()
        layout.unpack(payload)
        t5 = time.perf_counter_ns()
        spec.message.decode(payload, decode_choices=False, scaling=True)
        t6 = time.perf_counter_ns()
        for k, dt in zip(timings, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5), strict=True):
            timings[k].append(dt)
    out.update({k: percentiles(v) for k, v in timings.items()})
    return out


LOCKSTEP_SPEC = {"controller": "idobc", "level_pct": 25.0, "seed": 0}
"""The thesis scenario, I-DOBC, 25 % disturbance."""


LOCKSTEP_PATHS = ("tcc-lockstep", "virtual", "reference-cores")
"""``run_closed_loop`` on each in-process bus, and on ``tcc-lockstep`` with the controller cores' numpy
reference path (``RunSpec(kernels=False)``)."""


def bench_lockstep(repeats: int) -> dict[str, object]:
    """``run_closed_loop`` for each of :data:`LOCKSTEP_PATHS`, alternated ``repeats`` times in this run."""
    from tcc_tools.runner import RunSpec, run_closed_loop

    runs: dict[str, dict[str, list[float]]] = {p: {"rtf": [], "tick": [], "tick_p99": []} for p in LOCKSTEP_PATHS}
    for _ in range(repeats):
        for path in LOCKSTEP_PATHS:
            kernels = path != "reference-cores"
            bus = "virtual" if path == "virtual" else "tcc-lockstep"
            spec = RunSpec(**LOCKSTEP_SPEC, kernels=kernels)  # type: ignore[arg-type]
            m = run_closed_loop(spec, bus=bus).metrics
            runs[path]["rtf"].append(m["realtime_factor"])
            runs[path]["tick"].append(m["tick_us_median"])
            runs[path]["tick_p99"].append(m["tick_us_p99"])
    out: dict[str, object] = {
        path: {
            "realtime_factor": statistics.median(r["rtf"]),
            "realtime_factors": r["rtf"],
            "tcu_tick_us_median": statistics.median(r["tick"]),
            "tcu_tick_us_p99": statistics.median(r["tick_p99"]),
        }
        for path, r in runs.items()
    }
    out["runs"] = repeats
    rtf = {p: statistics.median(r["rtf"]) for p, r in runs.items()}
    out["speedup"] = rtf["tcc-lockstep"] / rtf["virtual"]
    out["kernel_speedup"] = rtf["tcc-lockstep"] / rtf["reference-cores"]
    return out


STAGE_PATHS = ("generic-virtual", "virtual", "tcc-lockstep-reference", "tcc-lockstep")
"""``generic-virtual``: python-can's virtual bus with the scheduler's general ``deliver``/``send_all`` (a
clock read and an exception handler per call, listeners per frame), the recorder decoding each frame as
it is sent, the plant's object right-hand side and the controller cores' numpy reference path -- the run
loop before the in-process path; ``virtual`` / ``tcc-lockstep``: the run loop of
:func:`tcc_tools.runner.run_closed_loop` on each bus; ``tcc-lockstep-reference``: the same with the cores'
numpy reference path (``RunSpec(kernels=False)``)."""


def _stage_run(path: str) -> dict[str, float]:
    """One lockstep run with the loop of ``run_closed_loop`` written out and each stage timed: µs per
    tick (mean) for the emulator's tick, the TCU's tick, the two deliveries, the sends and the recorder;
    the full TCU tick per tick (its frames received, then its tick: median and p99, µs); and the realtime
    factor of the whole (timers included)."""
    import gc
    import os

    import can

    from plant_emulator.plant import Plant
    from tcc_shared.contract.codec import Contract
    from tcc_shared.node.scheduler import deliver, deliver_in_process, send_all, send_in_process
    from tcc_tools.recorder import Recorder
    from tcc_tools.runner import RunSpec, build_nodes

    contract = Contract()
    generic = path == "generic-virtual"
    kernels = path in ("virtual", "tcc-lockstep")
    tcu, emu = build_nodes(RunSpec(**LOCKSTEP_SPEC, kernels=kernels), contract)  # type: ignore[arg-type]
    if generic and isinstance(emu.plant, Plant):
        emu.plant.fused = False
    interface = "virtual" if generic else path.removesuffix("-reference")
    channel = f"bench-{os.getpid()}-{time.monotonic_ns()}"
    tcu_bus, emu_bus = (can.Bus(interface=interface, channel=channel, preserve_timestamps=True) for _ in range(2))
    recorder = Recorder(contract)
    sent: list[can.Message] = []

    clock = time.perf_counter_ns
    t = dict.fromkeys(("emulator", "tcu", "deliver", "send", "recorder"), 0)
    full_tcu: list[int] = []  # per tick: the TCU's reception (E2E, decode, checks) and its tick, ns
    add_full = full_tcu.append

    class Feed(can.Listener):
        """The recorder fed as each frame is sent, its own time counted apart from the send's."""

        def on_message_received(self, msg: can.Message) -> None:
            c0 = clock()
            recorder.feed(msg)
            t["recorder"] += clock() - c0

    listeners = [Feed()]
    period = emu.config.tick
    n = round(emu.config.scenario.duration / period)
    if not generic:
        gc.freeze()
    w0 = clock()
    for k in range(n):
        now = k * period
        c0 = clock()
        if generic:
            deliver(emu_bus, emu, now, timestamp=now)
        else:
            deliver_in_process(emu_bus, emu, now)
        c1 = clock()
        frames = emu.tick(now)
        c2 = clock()
        if generic:
            send_all(emu_bus, emu, frames, now, listeners)
        else:
            send_in_process(emu_bus, frames, now, sent.append)
        c3 = clock()
        if generic:
            deliver(tcu_bus, tcu, now, timestamp=now)
        else:
            deliver_in_process(tcu_bus, tcu, now)
        c4 = clock()
        out = tcu.tick(now)
        c5 = clock()
        if generic:
            send_all(tcu_bus, tcu, out, now, listeners)
        else:
            send_in_process(tcu_bus, out, now, sent.append)
        c6 = clock()
        t["deliver"] += c1 - c0 + c4 - c3
        t["emulator"] += c2 - c1
        t["send"] += c3 - c2 + c6 - c5
        t["tcu"] += c5 - c4
        add_full(c5 - c3)
    c0 = clock()
    recorder.feed_all(sent)
    t["recorder"] += clock() - c0
    wall = (clock() - w0) / 1e9
    if not generic:
        gc.unfreeze()
    tcu_bus.shutdown()
    emu_bus.shutdown()
    if generic:
        t["send"] -= t["recorder"]  # the recorder ran inside the sends
    out_us = {k: v / n / 1e3 for k, v in t.items()}
    full = percentiles(full_tcu)
    out_us["tcu_full_median"], out_us["tcu_full_p99"] = full["median"], full["p99"]
    out_us["realtime_factor"] = n * period / wall
    return out_us


def bench_stages(repeats: int) -> dict[str, dict[str, float]]:
    """:func:`_stage_run` for each of :data:`STAGE_PATHS`, alternated ``repeats`` times; medians."""
    runs: dict[str, list[dict[str, float]]] = {p: [] for p in STAGE_PATHS}
    for _ in range(repeats):
        for path in STAGE_PATHS:
            runs[path].append(_stage_run(path))
    return {p: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for p, rs in runs.items()}


def bench_trace(frames: int) -> dict[str, float]:
    """Write a candump -L log of ``frames`` frames (a closed-loop run repeated with shifted timestamps),
    then inspect it in a child process; report wall time and the child's peak RSS."""
    import resource
    import subprocess
    import tempfile
    from pathlib import Path

    import can

    from tcc_tools.runner import RunSpec, run_closed_loop
    from tcc_tools.trace import read_log

    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base.log"
        run_closed_loop(RunSpec(controller="idobc", level_pct=25.0, seed=0), trace=base)
        src = list(read_log(base))
        span = src[-1].timestamp + 1e-3
        for n in (frames // 10, frames):
            log = Path(tmp) / f"big{n}.log"
            writer = can.CanutilsLogWriter(str(log), channel="vcan0")
            for k in range(n):
                m = src[k % len(src)]
                m.timestamp = (k // len(src)) * span + src[k % len(src)].timestamp % span
                writer.on_message_received(m)
            writer.stop()
            # the child's own peak: VmHWM of its address space (ru_maxrss would keep the parent's pages
            # counted at the fork, a mark Linux carries across exec)
            code = (
                "import re, resource, sys, time; from tcc_tools.trace import inspect_file;"
                "from tcc_shared.contract.codec import Contract; t=time.perf_counter();"
                "r=inspect_file(sys.argv[1], Contract()); t=time.perf_counter()-t;"
                "m=re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read());"
                "print(t, int(m.group(1)) if m else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, r['frames'])"
            )
            res = subprocess.run([sys.executable, "-c", code, str(log)], capture_output=True, text=True, check=True)
            wall, rss_kb, counted = res.stdout.split()
            assert int(counted) == n
            out[f"frames_{n}_s"] = float(wall)
            out[f"frames_{n}_peak_rss_mb"] = int(rss_kb) / 1024
            out[f"frames_{n}_us_per_frame"] = float(wall) / n * 1e6
    del resource
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true")
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--trace-frames", type=int, default=0, help="also write and inspect a log of this many frames (e.g. 1000000)"
    )
    args = p.parse_args()
    for name in ("steps", "repeats"):
        if getattr(args, name) < 1:
            p.exit(2, f"bench: error: --{name} must be at least 1, got {getattr(args, name)}\n")
    if args.trace_frames < 0:
        p.exit(2, f"bench: error: --trace-frames must be 0 (off) or more, got {args.trace_frames}\n")
    result: dict[str, Any] = {
        "step_us": bench_controllers(args.steps),
        "codec_us": bench_codec(args.steps),
    }
    lock: dict[str, Any] = bench_lockstep(args.repeats)
    result["realtime_factor"] = lock["tcc-lockstep"]["realtime_factor"]
    result["stages_us_per_tick"] = bench_stages(args.repeats)
    codec = result["codec_us"]
    result["packed_speedup"] = {
        f"{kind}_{op}": codec[f"cantools_{op}"]["median"] / codec[f"{kind}_{op}"]["median"]
        for op in ("encode", "decode")
        for kind in ("packed", "generated")
    }
    result["lockstep"] = lock
    result["python"] = sys.version.split()[0]
    if args.trace_frames:
        result["trace_inspect"] = bench_trace(args.trace_frames)
    if args.json:
        print(json.dumps(result, indent=None))
    else:
        print("controller step (physical form), us:")
        for k, v in result["step_us"].items():
            print(f"  {k:<6} median {v['median']:6.1f}   p99 {v['p99']:6.1f}")
        codec = result["codec_us"]
        print("  reference (numpy cores, ControllerConfig(kernels=False)), same loop:")
        for k, v in result["step_us"].items():
            print(
                f"  {k:<6} median {v['reference_median']:6.1f}   p99 {v['reference_p99']:6.1f}   "
                f"kernel speedup {v['speedup']:.2f}x"
            )
        for k, v in codec.items():
            print(f"  {k:<24} median {v['median']:6.1f}   p99 {v['p99']:6.1f}")
        for key, ratio in result["packed_speedup"].items():
            kind, op = key.split("_")
            print(f"  {kind} {op} is {ratio:.2f}x faster than cantools (medians, this run)")
        print(f"thesis scenario, I-DOBC, 25 %, lockstep (run_closed_loop, buses alternated, median of {args.repeats}):")
        for path in LOCKSTEP_PATHS:
            b = lock[path]
            print(
                f"  {path:<15} realtime factor {b['realtime_factor']:5.2f}   "
                f"TCU tick median {b['tcu_tick_us_median']:5.1f} us   p99 {b['tcu_tick_us_p99']:5.1f} us"
            )
        print(f"  tcc-lockstep / virtual: {lock['speedup']:.2f}x")
        print(f"  kernels / reference cores: {lock['kernel_speedup']:.2f}x")
        print("per stage, us per simulated ms (mean over the run), median of the runs:")
        for path, st in result["stages_us_per_tick"].items():
            parts = "  ".join(f"{k} {st[k]:5.1f}" for k in ("emulator", "tcu", "deliver", "send", "recorder"))
            print(f"  {path:<22} {parts}   realtime factor {st['realtime_factor']:5.2f}")
        print("full TCU tick (its frames received: E2E, decode, checks; then its tick: control, frames built), us:")
        for path, st in result["stages_us_per_tick"].items():
            print(f"  {path:<22} median {st['tcu_full_median']:5.1f}   p99 {st['tcu_full_p99']:5.1f}")
        for k, v in result.get("trace_inspect", {}).items():
            print(f"trace inspect {k}: {v:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
