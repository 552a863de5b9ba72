#!/usr/bin/env python3
"""Benchmarks: controller step cost (physical form), codec cost, and the lockstep realtime factor.

    python tools/bench.py [--json] [--steps N]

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


def percentiles(samples_ns: list[int]) -> dict[str, float]:
    s = sorted(samples_ns)
    return {"median": statistics.median(s) / 1e3, "p99": s[min(len(s) - 1, int(0.99 * len(s)))] / 1e3}


def bench_controllers(steps: int) -> dict[str, dict[str, float]]:
    from tcu.controllers.slip import CONTROLLERS, make_slip_controller

    out = {}
    rng = random.Random(0)
    rpm = 2 * math.pi / 60
    for name in CONTROLLERS:
        ctrl = make_slip_controller(name)
        ctrl.reset(1550 * rpm, 1500 * rpm, 1.2e5, 45.0)
        samples = []
        for k in range(steps):
            wp = (1550 + 10 * math.sin(k * 0.3) + rng.gauss(0, 1)) * rpm
            wt = (1500 + rng.gauss(0, 0.5)) * rpm
            t0 = time.perf_counter_ns()
            ctrl.step(wp, wt, 50 * rpm, 45.0, 1e-3)
            samples.append(time.perf_counter_ns() - t0)
        out[name] = percentiles(samples[steps // 10 :])
    return out


def bench_codec(n: int) -> dict[str, dict[str, float]]:
    """Frame encode and receive through the codec, and the bare signal packing against cantools'."""
    from tcu.codec import Contract, Receiver, Transmitter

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
    timings: dict[str, list[int]] = {
        k: [] for k in ("packed_encode", "cantools_encode", "packed_decode", "cantools_decode")
    }
    for _ in range(n):
        t0 = time.perf_counter_ns()
        spec.layout.encode(values)
        t1 = time.perf_counter_ns()
        spec.message.encode(values, scaling=True, strict=False)
        t2 = time.perf_counter_ns()
        spec.layout.decode(payload)
        t3 = time.perf_counter_ns()
        spec.message.decode(payload, decode_choices=False, scaling=True)
        t4 = time.perf_counter_ns()
        for k, dt in zip(timings, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            timings[k].append(dt)
    out.update({k: percentiles(v) for k, v in timings.items()})
    return out


def bench_lockstep(repeats: int) -> dict[str, float]:
    from tcc_tools.runner import RunSpec, run_closed_loop

    factors, ticks = [], []
    for _ in range(repeats):
        m = run_closed_loop(RunSpec(controller="idobc", level_pct=25.0, seed=0)).metrics
        factors.append(m["realtime_factor"])
        ticks.append(m["tick_us_median"])
    return {
        "realtime_factor": statistics.median(factors),
        "tcu_tick_us_median": statistics.median(ticks),
        "runs": repeats,
    }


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
            code = (
                "import resource, sys, time; from tcc_tools.trace import inspect_file; from tcu.codec import Contract;"
                "t=time.perf_counter(); r=inspect_file(sys.argv[1], Contract());"
                "print(time.perf_counter()-t, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, r['frames'])"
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
    result = {
        "step_us": bench_controllers(args.steps),
        "codec_us": bench_codec(args.steps),
    }
    lock = bench_lockstep(args.repeats)
    result["realtime_factor"] = lock["realtime_factor"]
    codec = result["codec_us"]
    result["packed_speedup"] = {
        op: codec[f"cantools_{op}"]["median"] / codec[f"packed_{op}"]["median"] for op in ("encode", "decode")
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
        for k, v in codec.items():
            print(f"  {k:<24} median {v['median']:6.1f}   p99 {v['p99']:6.1f}")
        for op in ("encode", "decode"):
            ratio = codec[f"cantools_{op}"]["median"] / codec[f"packed_{op}"]["median"]
            print(f"  PackedLayout {op} is {ratio:.1f}x faster than cantools (medians, this run)")
        print(
            f"thesis scenario, I-DOBC, lockstep on the virtual bus: realtime factor {lock['realtime_factor']:.1f} "
            f"(median of {lock['runs']}), TCU tick median {lock['tcu_tick_us_median']:.1f} us"
        )
        for k, v in result.get("trace_inspect", {}).items():
            print(f"trace inspect {k}: {v:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
