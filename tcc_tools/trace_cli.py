"""``tcc-trace`` -- record, inspect and plot CAN traces.

tcc-trace record [bus options] [-o FILE] [--duration S]     # any python-can bus -> any log format
tcc-trace inspect FILE [--bitrate B] [--json]               # per-ID statistics, E2E, bus load, metrics
tcc-trace plot FILE -o out.png                               # report figure of a run
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from typing import Any

from tcu.errors import ConfigError, TccError


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.{nd}f}"
    return str(v)


def cmd_record(args: argparse.Namespace) -> int:
    from tcu.bus import check_log_path, open_bus, open_logger

    check_log_path(args.output)
    bus = open_bus(args.interface, args.channel, args.bitrate)
    writer = open_logger(args.output)
    n = 0
    t_end = None if args.duration is None else time.monotonic() + args.duration
    try:
        while t_end is None or time.monotonic() < t_end:
            msg = bus.recv(timeout=0.2)
            if msg is not None:
                writer.on_message_received(msg)
                n += 1
    except KeyboardInterrupt:
        pass
    finally:
        writer.stop()
        bus.shutdown()
    print(f"tcc-trace: recorded {n} frames to {args.output}", file=sys.stderr)
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from tcc_tools.trace import inspect_file
    from tcu.codec import Contract

    report = inspect_file(args.file, Contract(args.dbc), args.bitrate, progress=not args.json and sys.stderr.isatty())
    if args.json:
        print(json.dumps(report, default=float))
        return 0
    print(
        f"{args.file}: {report['frames']} frames over {_fmt(report['duration_s'], 3)} s, "
        f"bus load {_fmt(report['bus_load'] * 100, 1)} % at {report['bitrate']} bit/s (exact stuff bits; "
        f"without the DEBUG node's frames {_fmt(report['bus_load_production'] * 100, 1)} %), "
        f"error frames {report['error_frames']}"
    )
    print(
        f"{'ID':>10} {'name':<20} {'count':>8} {'rate Hz':>8} {'cycle ms':>8} {'period p50/p99/max ms':>22} "
        f"{'jitter p99 ms':>13} {'gaps':>5} {'CRC':>5}"
    )
    for r in report["ids"]:
        p = r["period_ms"]
        j = r["jitter_ms"]
        print(
            f"{r['id']:>10} {(r['name'] or '?'):<20} {r['count']:>8} {_fmt(r['rate_hz'], 1):>8} "
            f"{_fmt(r['cycle_ms'], 0):>8} {_fmt(p['p50'], 2):>7}/{_fmt(p['p99'], 2)}/{_fmt(p['max'], 2):<8} "
            f"{_fmt(j['p99'] if j else None, 3):>13} {r['counter_gaps']:>5} {r['crc_failures']:>5}"
        )
        other = {k: v for k, v in r["classifications"].items() if k not in ("OK_SOME_LOST", "WRONG_CRC")}
        if other:
            print(f"{'':>10} {'':<20} other classifications: {other}")
    print(f"metrics from {report['metrics_source']}:")
    for k, v in report["metrics"].items():
        print(f"  {k:<20} {_fmt(v)}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from tcc_tools.plots import plot_run
    from tcc_tools.recorder import Recorder
    from tcc_tools.trace import read_log
    from tcu.codec import Contract

    rec = Recorder(Contract(args.dbc), max_rows=200_000)
    for msg in read_log(args.file):
        rec.feed(msg)
    if not rec.rows:
        raise ConfigError(f"{args.file}: no speed or truth frames to plot")
    out = plot_run(rec.arrays(), args.output, title=args.title or str(args.file))
    print(out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from tcu.cli import add_bus_options

    p = argparse.ArgumentParser(prog="tcc-trace", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record", help="record a bus to a log file")
    add_bus_options(r)
    r.add_argument("-o", "--output", default="trace.log", help="file; format by extension (default candump -L)")
    r.add_argument("--duration", type=float)
    r.set_defaults(func=cmd_record)
    i = sub.add_parser("inspect", help="statistics of a log file")
    i.add_argument("file")
    i.add_argument("--bitrate", type=int, default=500_000)
    i.add_argument("--dbc")
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=cmd_inspect)
    g = sub.add_parser("plot", help="figure of a run from a log file")
    g.add_argument("file")
    g.add_argument("-o", "--output", required=True)
    g.add_argument("--title")
    g.add_argument("--dbc")
    g.set_defaults(func=cmd_plot)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except TccError as exc:
        print(f"tcc-trace: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `tcc-trace inspect ... | head`
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
