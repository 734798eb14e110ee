"""The recording commands: record (bus → MCAP, answering storage queries), replay, inspect (and repair), import
(a D³Fields-layout folder), export (Foxglove's schemas beside the project's channels), view (rerun, or the live
bus in Foxglove)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from shared.config import BusConfig
from shared.apps.manifests import manifests


def register(sub) -> None:
    """Add this group's subcommands to `sub` (argparse subparsers), each with its handler."""
    def bus_args(p):
        p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/10.0.0.2:7447")
        p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="default tcp/127.0.0.1:0")
        p.add_argument("--mode", choices=["peer", "client"], default="peer")

    p = sub.add_parser("record", help="record bus samples into MCAP and answer storage queries while recording")
    p.add_argument("--keys", action="append", default=[], help="key expression (repeatable; default d3f/<rig>/**)")
    p.add_argument("--rig", default="default")
    p.add_argument("--out", required=True, help="FILE.mcap (rotation adds FILE.1.mcap, …)")
    p.add_argument("--duration", type=float, default=0.0, help="seconds (default: until Ctrl-C)")
    p.add_argument("--flush", type=float, default=1.0, help="flush period in seconds (what a crash can lose)")
    p.add_argument("--max-file-mb", type=float, default=0.0, help="rotate beyond this size")
    p.add_argument("--max-file-s", type=float, default=0.0, help="rotate beyond this duration")
    p.add_argument("--quota-mb", type=float, default=0.0, help="stop recording (with an error) at this total")
    p.add_argument("--no-queryable", action="store_true", help="do not answer storage queries")
    p.add_argument("--foxglove", action="store_true",
                   help="also write Foxglove's schemas (images, depth, calibration, transforms, point clouds, joint "
                        "states, logs) beside the project's channels")
    bus_args(p)
    p = sub.add_parser("replay", help="republish a recording with its timing (or step by step)")
    p.add_argument("file")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--speed", type=float, default=1.0, help="time scale (2: twice as fast; 0: no waiting)")
    g.add_argument("--step", action="store_true", help="one frame set per Enter")
    p.add_argument("--keys", action="append", default=[], help="only these key expressions (repeatable)")
    p.add_argument("--rig", default=None, help="publish under this rig instead of the recorded one")
    bus_args(p)
    p = sub.add_parser("inspect", help="keys, types, counts, rates and time span of a recording")
    p.add_argument("file")
    p.add_argument("--json", action="store_true")
    p.add_argument("--repair", default=None, metavar="OUT.mcap",
                   help="copy what an unfinished (crashed) file holds into a closed, indexed one")
    p = sub.add_parser("import", help="turn a dataset into a recording")
    p.add_argument("--from", dest="source", choices=["d3fields"], required=True,
                   help="d3fields: a D³Fields-layout folder, e.g. one written by `d3f sim render`")
    p.add_argument("dir")
    p.add_argument("--out", required=True)
    p.add_argument("--rig", default="default")
    p.add_argument("--rate", type=float, default=None, help="frame sets per second (default: task.json, or 10)")
    p = sub.add_parser("export", help="a recording with Foxglove's well-known schemas beside its own channels")
    p.add_argument("file")
    p.add_argument("--foxglove", action="store_true", required=True,
                   help="the format to add (Foxglove's protobuf schemas; the only one so far)")
    p.add_argument("--out", required=True, help="VIEW.mcap: every sample of FILE byte for byte, plus the Foxglove topics")
    p = sub.add_parser("view", help="a recording in rerun (a .rrd file or a running viewer), or the live bus in "
                                    "Foxglove (--foxglove)")
    p.add_argument("file", nargs="?", default=None, help="the recording (not with --foxglove: that one is live)")
    p.add_argument("--foxglove", action="store_true",
                   help="serve the live bus to Foxglove over a WebSocket (read-only, the viewer's identity); "
                        "bus and identity from --config, e.g. deploy/sim.yaml")
    p.add_argument("--port", type=int, default=8765, help="the Foxglove WebSocket port (with --foxglove)")
    p.add_argument("--host", default="127.0.0.1", help="the address it listens on (with --foxglove; loopback)")
    p.add_argument("--config", default="deploy/services/viewer.yaml",
                   help="the viewer's YAML (rig, bus, identity, the arm's mount) with --foxglove")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="viewer config override")
    p.add_argument("--out", default=None, help="FILE.rrd (default: next to the recording)")
    p.add_argument("--connect-viewer", default=None, metavar="URL",
                   help="stream to a running viewer instead, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--screenshot", default=None, metavar="PNG",
                   help="also save what a headless viewer shows of the .rrd (needs a GPU or Mesa lavapipe)")
    for name, handler in HANDLERS.items():
        sub.choices[name].set_defaults(handler=handler)


def _bus_config(args) -> BusConfig:
    return BusConfig(mode=args.mode, listen=args.listen or ["tcp/127.0.0.1:0"], connect=args.connect)


def _record(args) -> int:
    """`d3f record`: bus samples into MCAP until the duration or Ctrl-C."""
    from shared.node import stop_on_signals
    from shared.recording.mcapio import WriterConfig
    from shared.recording.stage import RecorderServiceConfig, run_recorder

    mb = 1 << 20
    cfg = RecorderServiceConfig(rig=args.rig, keys=args.keys or ["d3f/{rig}/**"], out=args.out, foxglove=args.foxglove,
                         duration_s=args.duration, queryable=not args.no_queryable, bus=_bus_config(args),
                         writer=WriterConfig(flush_period_s=args.flush, max_file_bytes=int(args.max_file_mb * mb),
                                             max_file_s=args.max_file_s, max_total_bytes=int(args.quota_mb * mb)))
    cfg.validate()
    s = run_recorder(cfg, stop_on_signals(), end_on_failure=True)
    print(f"{args.out}: {s.written} samples recorded of {s.received} received ({s.dropped} dropped), "
          f"{s.queries} queries answered{'; stopped: ' + s.failed if s.failed else ''}")
    return 0 if not (s.dropped or s.failed) else 1


def _replay(args) -> int:
    """`d3f replay`: a recording republished with its timing, or one frame set per Enter."""
    from shared.bus import open_session
    from shared.recording.replay import SessionPublisher, count, replay, select

    def wait_enter(n, frame):
        print(f"frame set {n} (capture stamp {frame.publish_time_ns}): Enter to publish, q to quit",
              file=sys.stderr)
        return sys.stdin.readline().strip().lower() != "q"

    session = open_session(_bus_config(args))
    pub = SessionPublisher(session)
    try:
        import time

        time.sleep(0.5)  # let subscribers' declarations reach this new session before the first put
        st = replay(select(args.file, args.keys or None), pub, speed=args.speed,
                    step=wait_enter if args.step else None, rig=args.rig, progress=True,
                    total=count(args.file, args.keys or None))
    finally:
        pub.close()
        session.close()
    print(f"{args.file}: {st.published} samples ({st.bytes / 1e6:.1f} MB) replayed in {st.wall_s:.2f} s "
          f"(recorded span {st.recorded_s:.2f} s)")
    return 0


def _inspect(args) -> int:
    """`d3f inspect`: what a recording holds; --repair copies an unfinished one."""
    from shared.recording.replay import format_inspect, inspect

    report = inspect(args.file)
    print(json.dumps(report, indent=1) if args.json else format_inspect(report))
    if args.repair:
        from shared.recording.mcapio import repair

        info = repair(args.file, args.repair)
        print(f"{args.repair}: {info.messages} messages from {args.file}")
    return 0


def _import(args) -> int:
    """`d3f import --from d3fields`: a dataset folder as a recording."""
    from shared.recording.importer import import_d3fields

    c = import_d3fields(args.dir, args.out, args.rig, args.rate, progress=True)
    print(f"{args.out}: {c['frame_sets']} frame sets ({c['frames']} frames, {c['masks']} masks, "
          f"{c['goal']} goal)")
    return 0


def _export(args) -> int:
    """`d3f export --foxglove`: the recording with Foxglove's schemas beside its channels."""
    from shared.recording.foxglove_view import export

    counts = export(args.file, args.out, progress=True)
    shown = {k: v for k, v in counts.items() if k.startswith("/")}
    print(f"{args.out}: {counts['project']} samples of {args.file} and {sum(shown.values())} Foxglove messages "
          f"({', '.join(f'{k} {v}' for k, v in sorted(shown.items()))})"
          f"{'; undecodable ' + str(counts['undecodable']) if counts.get('undecodable') else ''}")
    return 0


def _view(args) -> int:
    """`d3f view`: a recording in rerun, or with --foxglove the live bus as a Foxglove WebSocket."""
    if args.foxglove:
        argv = ["--config", args.config] + [
            x for kv in ["foxglove=true", f"foxglove_port={args.port}", f"foxglove_host={args.host}", *args.set]
            for x in ("--set", kv)]
        return manifests()["viewer"].main()(argv)  # the viewer service, as `d3f service viewer` runs it
    from shared.apps.viewer import view_recording

    if args.file is None:
        raise ValueError("d3f view: give a recording, or --foxglove for the live bus")

    out = args.out or (None if args.connect_viewer else str(Path(args.file).with_suffix(".rrd")))
    counts = view_recording(args.file, out, args.connect_viewer)
    print(f"{out or args.connect_viewer}: {sum(counts.values())} messages logged "
          f"({', '.join(f'{k} {v}' for k, v in sorted(counts.items()))})")
    if args.screenshot and out:
        from shared.apps.viewer import screenshot

        print(f"{screenshot(out, args.screenshot)}: the default layout")
    return 0


HANDLERS = {"record": _record, "replay": _replay, "inspect": _inspect, "import": _import, "export": _export,
            "view": _view}
