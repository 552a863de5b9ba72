"""``tcc-trace`` -- record, inspect and plot CAN traces.

tcc-trace record [bus options] [-o FILE] [--duration S]     # any python-can bus -> any log format
tcc-trace inspect FILE [--bitrate B] [--json] [--channel C] [--id 0x0C8,...] [--start S] [--end S]
                                                             # per channel/ID statistics, E2E, bus load, metrics
tcc-trace plot FILE -o out.png                               # report figure of a run

Exit status 2 with one line on stderr for every unusable input (missing, empty or corrupted files,
bad options, an output path that cannot be written), checked before any work.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from typing import Any

from tcc_shared.errors import ConfigError, TccError


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.{nd}f}"
    return str(v)


def cmd_record(args: argparse.Namespace) -> int:
    from tcc_shared.node.bus import check_log_path, open_bus, open_logger

    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(f"--duration must be a positive number of seconds, got {args.duration}")
    check_log_path(args.output)
    writer = open_logger(args.output)  # before the bus: a writer that cannot open leaves nothing behind
    try:
        bus = open_bus(args.interface, args.channel, args.bitrate)
    except BaseException:
        writer.stop()
        raise
    n = 0
    t_end = None if args.duration is None else time.monotonic() + args.duration
    try:
        while t_end is None or time.monotonic() < t_end:
            msg = bus.recv(timeout=0.2)
            if msg is not None:
                msg.is_rx = True  # received by the recorder (SocketCAN marks frames from this host as sent)
                writer.on_message_received(msg)
                n += 1
    except KeyboardInterrupt:
        pass
    finally:
        writer.stop()
        bus.shutdown()
    print(f"tcc-trace: recorded {n} frames to {args.output}", file=sys.stderr)
    return 0


def _selection(args: argparse.Namespace) -> Any:
    from tcc_tools.trace import TraceFilter, parse_ids

    channels = None
    if args.channel:
        channels = frozenset(c.strip() for arg in args.channel for c in arg.split(",") if c.strip())
    ids = frozenset(parse_ids(",".join(args.id))) if args.id else None
    return TraceFilter(channels=channels, ids=ids, start=args.start, end=args.end)


def cmd_inspect(args: argparse.Namespace) -> int:
    from tcc_shared.contract.codec import Contract
    from tcc_tools.trace import inspect_file, strict_json

    selection = _selection(args)
    contract = Contract(args.dbc)
    report = inspect_file(
        args.file,
        contract,
        args.bitrate,
        progress=not args.json and sys.stderr.isatty(),
        selection=selection,
        data_bitrate=args.data_bitrate,
    )
    for w in report["warnings"]:
        print(f"tcc-trace: warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(strict_json(report), allow_nan=False))
        return 0
    print(
        f"{args.file}: {report['frames']} frames"
        + (f" selected of {report['frames_in_file']}" if report["frames"] != report["frames_in_file"] else "")
        + f" over {_fmt(report['duration_s'], 3)} s, error frames {report['error_frames']}"
    )
    for c in report["channels"]:
        fd = f", CAN FD frames {c['fd_frames']} (data phase {report['data_bitrate']} bit/s)" if c["fd_frames"] else ""
        print(
            f"  channel {c['channel']}: {c['frames']} frames, bus load {_fmt(c['bus_load'] * 100, 1)} % at "
            f"{report['bitrate']} bit/s (exact stuff bits; without the DEBUG node's frames "
            f"{_fmt(c['bus_load_production'] * 100, 1)} %), error frames {c['error_frames']}" + fd
        )
    print(
        f"{'chan':>6} {'ID':>10} {'name':<20} {'count':>8} {'rate Hz':>8} {'cycle ms':>8} "
        f"{'period p50/p99/max ms':>22} {'jitter p99 ms':>13} {'gaps':>5} {'CRC':>5}"
    )
    for r in report["ids"]:
        p = r["period_ms"]
        j = r["jitter_ms"]
        name = (r["name"] or "?") + (" [FD]" if r["fd_frames"] else "")
        print(
            f"{r['channel']:>6} {r['id']:>10} {name:<20} {r['count']:>8} {_fmt(r['rate_hz'], 1):>8} "
            f"{_fmt(r['cycle_ms'], 0):>8} {_fmt(p['p50'], 2):>7}/{_fmt(p['p99'], 2)}/{_fmt(p['max'], 2):<8} "
            f"{_fmt(j['p99'] if j else None, 3):>13} {r['counter_gaps']:>5} {r['crc_failures']:>5}"
        )
        other = {k: v for k, v in r["classifications"].items() if k not in ("OK_SOME_LOST", "WRONG_CRC")}
        if other:
            print(f"{'':>6} {'':>10} {'':<20} other classifications: {other}")
    where = f", channel {report['metrics_channel']}" if report["metrics_channel"] else ""
    print(f"metrics from {report['metrics_source']}{where}:")
    for k, v in report["metrics"].items():
        print(f"  {k:<20} {_fmt(v)}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from tcc_shared.contract.codec import Contract
    from tcc_tools.recorder import Recorder
    from tcc_tools.trace import check_figure_path, plot_trace, read_log

    out = check_figure_path(args.output)  # before reading a possibly long trace
    rec = Recorder(Contract(args.dbc), max_rows=200_000)
    for msg in read_log(args.file):
        rec.feed(msg)
    if not rec.rows:
        raise ConfigError(f"{args.file}: no speed or truth frames to plot")
    print(plot_trace(rec.arrays(), out, title=args.title or str(args.file)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from tcc_shared.node.cli import add_bus_options, add_version_option

    p = argparse.ArgumentParser(prog="tcc-trace", description=__doc__.split("\n\n")[0])
    add_version_option(p)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record", help="record a bus to a log file")
    add_bus_options(r)
    r.add_argument("-o", "--output", default="trace.log", help="file; format by extension (default candump -L)")
    r.add_argument("--duration", type=float, help="seconds (default: until Ctrl-C)")
    r.set_defaults(func=cmd_record)
    i = sub.add_parser("inspect", help="statistics of a log file")
    i.add_argument("file")
    i.add_argument("--bitrate", type=int, default=500_000, help="nominal bit/s (default 500000)")
    i.add_argument("--data-bitrate", type=int, default=2_000_000, help="CAN FD data phase bit/s (default 2000000)")
    i.add_argument("--channel", action="append", help="only this channel, as the log names it (repeat or comma list)")
    i.add_argument("--id", action="append", help="only these IDs: 0x0C8,0x100 or decimal (repeat or comma list)")
    i.add_argument("--start", type=float, metavar="S", help="skip frames before S s from the trace's first frame")
    i.add_argument("--end", type=float, metavar="S", help="skip frames after S s from the trace's first frame")
    i.add_argument("--dbc")
    i.add_argument("--json", action="store_true", help="the report as strict JSON (null for undefined values)")
    i.set_defaults(func=cmd_inspect)
    g = sub.add_parser("plot", help="figure of a run from a log file")
    g.add_argument("file")
    g.add_argument("-o", "--output", required=True, help="figure file (.png, .pdf, .svg, ...) in an existing folder")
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
