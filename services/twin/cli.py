"""The twin's commands: `twin` (live, or --from LOG offline), `replay` and `export` (need the [twin] extra)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_config
    from .viewer import SERVER_MEMORY

    p = sub.add_parser("twin", help="the live twin: a 3D Rerun scene of the bench in any browser, and the bus log",
                       description="Serves Rerun's web viewer and gRPC stream (loopback unless --bind says "
                       "otherwise), records bench.rrd and every bus sample in OUT/buslog. With --from LOG it "
                       "renders a bus log to --out FILE.rrd instead and exits.")
    add_config(p)
    p.add_argument("--out", default="twin", help="folder for bench.rrd and buslog/ (with --from: the .rrd to write)")
    p.add_argument("--web-port", type=int, default=9090, help="the web viewer's HTTP port")
    p.add_argument("--grpc-port", type=int, default=9876, help="the Rerun gRPC stream's port (native viewers)")
    p.add_argument("--bind", default="127.0.0.1", help="address to serve on (0.0.0.0: every interface)")
    p.add_argument("--memory-limit", default=SERVER_MEMORY, help="what the server buffers for late viewers "
                   f"(default {SERVER_MEMORY}: a viewer opened late starts this far back)")
    p.add_argument("--no-serve", action="store_true", help="record only (no viewer server)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--cell", help="watch this cell instead of the config's (e.g. 'replay')")
    g.add_argument("--cells", help="a fleet: watch these cells, comma-separated (an overview and a tab each)")
    g.add_argument("--all-cells", action="store_true", help="a fleet: every cell on the network, as each appears")
    p.add_argument("--rotate-mb", type=float, default=256.0, help="start a new log file past this size")
    p.add_argument("--from", dest="from_log", metavar="LOG", help="render this bus log (file or folder) offline")
    p.set_defaults(func=cmd_twin)

    r = sub.add_parser("replay", help="republish a bus log under a replay cell, with its original spacing")
    add_config(r)
    r.add_argument("log", help="a bus log file, or a folder of them")
    r.add_argument("--speed", type=float, default=1.0, help="x real time (default 1)")
    r.add_argument("--cell", default="replay", help="the cell to replay into (default 'replay')")
    r.set_defaults(func=cmd_replay)

    e = sub.add_parser("export", help="a bus log as one table per stream (CSV or Parquet), for pandas")
    e.add_argument("log", help="a bus log file, or a folder of them")
    e.add_argument("--to", required=True, help="the folder for the tables")
    e.add_argument("--format", choices=["csv", "parquet"], default="csv")
    e.set_defaults(func=cmd_export)


def _need_rerun() -> None:
    from ...shared.errors import DeviceError

    try:
        import rerun  # noqa: F401
    except ImportError as exc:
        raise DeviceError("the twin needs rerun-sdk: pip install 'rainbot[twin]'") from exc


def _config(args: argparse.Namespace):  # -> BenchConfig
    from ...shared.config import load_config
    from ...shared.keys import check_name

    cfg = load_config(args.config)
    if getattr(args, "cell", None):
        cfg = cfg.model_copy(update={"cell": check_name("cell", args.cell)})
    return cfg


def _reader(log: str):  # -> LogReader
    from ...shared.errors import BadInput
    from .buslog import LogReader

    try:
        return LogReader(log)
    except FileNotFoundError as exc:
        raise BadInput(str(exc), field="log") from exc


def cmd_twin(args: argparse.Namespace) -> int:
    _need_rerun()
    cfg = _config(args)
    if args.from_log:
        return _render_offline(cfg, args)
    from ...cli import fleet_cells
    from .service import TwinService
    from .viewer import ServeOptions

    serve = None if args.no_serve else ServeOptions(args.bind, args.grpc_port, args.web_port, args.memory_limit)
    return TwinService(cfg, args.out, serve, max_log_bytes=int(args.rotate_mb * (1 << 20)),
                       cells=fleet_cells(args)).run()


def _render_offline(cfg, args: argparse.Namespace) -> int:
    from .service import decoded, make_scene, open_recording

    reader = _reader(args.from_log)
    out = Path(args.out if args.out.endswith(".rrd") else f"{args.out}.rrd")
    rec = open_recording(cfg.cell, out, None)
    scene = make_scene(rec, cfg)
    for r in reader:
        scene.draw(r.key, r.t_ns, decoded(r))
    scene.flush()
    rec.flush()
    rec.disconnect()
    print(f"twin: {reader.records} samples rendered to {out} ({scene.unknown} of unknown shape, drawn as text)")
    return _finish(reader)


def _finish(reader) -> int:  # reader: LogReader
    """What reading the log met (partial last records, damage) on stderr; exit 1 when it stopped at damage."""
    if reader.report():
        print(reader.report(), file=sys.stderr)
    return 1 if reader.damage else 0


def cmd_replay(args: argparse.Namespace) -> int:
    import zenoh

    from ...lab import Lab
    from .replay import replay

    reader = _reader(args.log)
    with Lab.connect(args.config) as lab:  # blocking, never dropping, when a burst of the past fills the queue
        n = replay(lambda key, payload, enc: lab.session.put(key, payload, encoding=enc,
                                                             congestion_control=zenoh.CongestionControl.BLOCK),
                   reader, args.cell, args.speed)
    print(f"replayed {n} samples of {reader.records} into rainbot/{args.cell}/")
    return _finish(reader)


def cmd_export(args: argparse.Namespace) -> int:
    from .export import tables, write

    reader = _reader(args.log)
    tabs = tables(reader)
    for path in write(tabs, Path(args.to), args.format):
        print(f"{path}: {len(tabs[path.stem])} rows")
    return _finish(reader)
