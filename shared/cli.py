"""`d3f`: the command line of the project (one subcommand per job)."""

from __future__ import annotations

import argparse
import json
import logging
import sys

from shared import operations
from shared.core.constants import DEFAULT_MU_M
from shared.deployment import manifests



def _add_frame_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="dataset folder in the D³Fields layout (camera_<i>/...)")
    p.add_argument("--time", type=int, required=True, help="time index t of the frame files <t>.png")
    p.add_argument("--mu", type=float, default=DEFAULT_MU_M, help="truncation μ in metres (default 0.02)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="d3f", description="D³Fields: dynamic 3D descriptor fields")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("query", help="evaluate the fused field of one frame at given world points")
    _add_frame_args(p)
    p.add_argument("--points", required=True, help=".npy file with (N, 3) world points in metres")
    p.add_argument("--out", required=True, help="output .npz with dist (N,), valid (N,) [, feats (N, C)]")
    p.add_argument("--features", choices=["rgb"], default=None, help="also fuse these features")

    p = sub.add_parser("keypoints", help="per-instance surface keypoints inside a box")
    _add_frame_args(p)
    p.add_argument("--bounds", type=float, nargs=6, required=True, metavar=("X0", "X1", "Y0", "Y1", "Z0", "Z1"))
    p.add_argument("--per-instance", type=int, default=100)
    p.add_argument("--masks", choices=["seg", "geometry"], default="seg",
                   help="instance masks: the dataset's seg/ maps (simulated data) or the geometry backend")
    p.add_argument("--out", required=True, help="output .npz with points (n, 3), instance (n,), feats (n, 3)")

    p = sub.add_parser("mesh", help="marching-cubes mesh of the fused distance, as PLY")
    _add_frame_args(p)
    p.add_argument("--bounds", type=float, nargs=6, required=True, metavar=("X0", "X1", "Y0", "Y1", "Z0", "Z1"))
    p.add_argument("--voxel", type=float, default=0.004, help="grid spacing in metres")
    p.add_argument("--color", choices=["instance", "color", "pca"], default="instance",
                   help="vertex colours: instance masks, fused colour, or a PCA of fused features")
    p.add_argument("--features", choices=["daisy", "classical", "dinov2"], default="daisy", help="for --color pca")
    p.add_argument("--weights", default=None, help="model directory for --features dinov2")
    p.add_argument("--pca", default=None, help="a saved PCA (d3f pca fit) to colour with; else fitted and saved "
                                               "next to the mesh as <out>.pca.npz")
    p.add_argument("--out", required=True)

    p = sub.add_parser("pca", help="fit a feature-to-RGB PCA on images, to reuse across meshes and views")
    pcasub = p.add_subparsers(dest="pca_command", required=True)
    f = pcasub.add_parser("fit")
    f.add_argument("--images", nargs="+", required=True)
    f.add_argument("--features", choices=["daisy", "classical", "dinov2"], default="daisy")
    f.add_argument("--weights", default=None)
    f.add_argument("--out", required=True, help="output .npz")

    p = sub.add_parser("features", help="dense descriptors of one image")
    p.add_argument("--backend", choices=["daisy", "classical", "dinov2"], default="daisy")
    p.add_argument("--weights", default=None, help="local Hugging Face-format model directory (dinov2)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--image", required=True)
    p.add_argument("--out", required=True, help="output .npz with feats (h, w, C) and scale")

    p = sub.add_parser("masks", help="instance masks of one frame, consistent across views")
    p.add_argument("--backend", choices=["geometry", "grounded-sam", "sim-oracle"], default="geometry")
    p.add_argument("--weights", default=None,
                   help="grounded-sam: DIR holding grounding-dino/ and sam/ model directories")
    p.add_argument("--queries", default="", help="comma-separated text queries, e.g. mug,fork")
    p.add_argument("--device", default="cpu")
    p.add_argument("--data", required=True)
    p.add_argument("--time", type=int, required=True)
    p.add_argument("--out", required=True, help="output .npz: label_maps (K, H, W), labels, scores")

    p = sub.add_parser("synth", help="write a synthetic 4-camera tabletop scene in the D³Fields layout")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--objects", type=int, default=3)

    p = sub.add_parser("demo", help="the whole pipeline on the built-in scene")
    p.add_argument("--out", default="outputs/demo")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scene", choices=["sim", "synth"], default="sim",
                   help="sim: a MuJoCo task episode (default); synth: the ray-cast synthetic scene")
    p.add_argument("--task", default="rearrange", choices=["rearrange", "push", "debris", "mug-upright"])

    p = sub.add_parser("sim", help="simulated tabletop: render task episodes")
    simsub = p.add_subparsers(dest="sim_command", required=True)
    r = simsub.add_parser("render", help="write an episode's frames (D³Fields layout) and its goal")
    r.add_argument("--task", required=True, choices=["rearrange", "push", "debris", "mug-upright"])
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--steps", type=int, default=1, help="frames to write, one per --step-s of physics")
    r.add_argument("--step-s", type=float, default=0.1)
    r.add_argument("--style", default="same", choices=["same", "other-instances", "color-shift", "sketch",
                                                       "painterly"])
    r.add_argument("--depth-noise", type=float, default=0.0, help="depth noise std at 1 m (metres)")
    r.add_argument("--holes", type=float, default=0.0, help="fraction of pixels without depth")
    r.add_argument("--out", required=True)

    p = sub.add_parser("up", help="run a deployment's processes on this machine, supervised (Ctrl-C stops all)")
    p.add_argument("--config", default="deploy/sim.yaml", help="deployment file (default deploy/sim.yaml)")
    p.add_argument("--logs", default=None, help="folder for one log per process (default: the file's log_dir)")
    p.add_argument("--port", type=int, default=None, help="router port (default: the file's; 0 = a free one)")
    p.add_argument("--set", action="append", default=[], metavar="PROCESS.KEY=VALUE",
                   help="override one process's config value, e.g. sim.seed=3")
    p.add_argument("--episode", action="store_true",
                   help="show the episode's progress; stop and exit 0 when the simulator reports its end")
    p.add_argument("--timeout", type=float, default=0.0, help="give up after this many seconds (exit 1)")

    p = sub.add_parser("service", help="run one service process (d3f service NAME --config FILE)")
    p.add_argument("name", choices=sorted(manifests()))
    p.add_argument("args", nargs=argparse.REMAINDER, help="--config FILE and --set key=value overrides")

    p = sub.add_parser("eval", help="closed-loop episodes in the simulator, scored like the paper's Fig. 5")
    p.add_argument("--task", action="append", choices=["rearrange", "push", "debris", "mug-upright"],
                   help="repeat for several tasks (default rearrange and push)")
    p.add_argument("--style", action="append", choices=["same", "other-instances", "color-shift", "sketch",
                                                        "painterly"], help="goal styles (default same)")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--methods", default="d3fields,2d", help="comma-separated: d3fields (fused), 2d (baseline)")
    p.add_argument("--config", default="deploy/sim.yaml",
                   help="the deployment whose stages and configs the episodes run (default deploy/sim.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="PROCESS.KEY=VALUE",
                   help="override a process's config as `d3f up --set` does, e.g. planner.max_actions=4 or "
                        "'fusion.masks={type: geometry}' (repeatable)")
    p.add_argument("--services", action="store_true",
                   help="run each episode as the deployment's processes over Zenoh (d3f up), not in process")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per episode with --services")
    p.add_argument("--out", default="outputs/eval", help="folder for results.json and the bar chart fig5.png")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--record", default="", metavar="DIR",
                   help="write each in-process episode as a recording into DIR (the bus messages its stages make, "
                        "with Foxglove's schemas beside them): d3f replay, d3f view or Foxglove open it")
    p.add_argument("--turns", action="store_true",
                   help="instead of episodes: goal correspondence (corr@20, reg@20) with every object of the goal "
                        "turned in place by 0/45/90/180°, over --episodes seeds of the first --task")

    p = sub.add_parser("arm", help="operator commands to the arm service on this host (local socket only)")
    p.add_argument("arm_command", choices=["clear-estop", "estop", "status"],
                   help="clear-estop re-arms the arm (it does not move it); estop engages; status reports")
    p.add_argument("--socket", default=None, help="the arm service's operator socket (default: from --config)")
    p.add_argument("--config", default=None, help="the arm service's YAML (rig, arm_id, operator_socket)")
    p.add_argument("--rig", default=None)
    p.add_argument("--arm-id", default=None)

    p = sub.add_parser("train-dynamics", help="learn push dynamics (a GNN over keypoints) from simulated pushes")
    p.add_argument("--task", choices=["push", "debris"], default="push")
    p.add_argument("--episodes", type=int, default=40, help="simulated training episodes")
    p.add_argument("--pushes", type=int, default=3, help="random pushes per episode")
    p.add_argument("--held-out", type=int, default=5, help="held-out episodes for the rollout evaluation")
    p.add_argument("--steps", type=int, default=2000, help="training steps")
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="folder for dynamics.pt and loss.png")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")

    _add_recording_commands(sub)

    p = sub.add_parser("bench", help="benchmarks (figures and ratios against in-process baselines)")
    p.add_argument("suite", choices=["fusion", "sim", "perception", "descriptor", "tracking", "planning", "recording",
                                     "pipeline", "contention", "gpu", "all"])
    p.add_argument("--json", action="store_true", help="print results as JSON")
    p.add_argument("--quick", action="store_true", help="fewer repetitions")
    p.add_argument("--reference", action="store_true",
                   help="descriptor: add dense RootSIFT (OpenCV) as a reference, ~3 s per image")
    p.add_argument("--data", default=None,
                   help="descriptor: a 7-Scenes folder (default: ../shared/data/7scenes beside the repository)")
    p.add_argument("--variants", default=None,
                   help="pipeline: comma-separated variants (tracker-daisy, tracker-bus, tracker-daisy-stride8, "
                        "tracker-bus-stride8; default: tracker-daisy,tracker-bus-stride8 with --quick, all without)")
    operations.add_commands(sub)  # certs, zenoh-config, health, estop
    return parser


def _evaluate(args) -> int:
    """`d3f eval`: closed-loop episodes, a table per task and goal style, results.json and fig5.png."""
    from pathlib import Path

    from shared import evaluation
    from shared.files import write_text

    methods = [m for m in args.methods.split(",") if m]
    bad = [m for m in methods if m not in evaluation.METHODS]
    if bad or args.episodes < 1:
        raise ValueError(f"methods must be among {evaluation.METHODS} and --episodes ≥ 1 (got {bad}, {args.episodes})")
    cfg = evaluation.EvalConfig(deployment=args.config, sets=list(args.set), services=args.services,
                                timeout_s=args.timeout, log_dir=str(Path(args.out) / "logs"), record=args.record)
    cfg.validate()
    if args.turns:
        rows = evaluation.turned_correspondence(range(args.seed, args.seed + args.episodes),
                                                task=(args.task or ["rearrange"])[0], cfg=cfg)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        write_text(out / "turns.json", json.dumps(rows, indent=1))
        print(json.dumps(rows, indent=1) if args.json else evaluation.format_turn_table(rows))
        return 0
    results = evaluation.evaluate(args.task or ["rearrange", "push"], args.style or ["same"], args.episodes,
                                  args.seed, methods, cfg)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = evaluation.results_json(results)
    write_text(out / "results.json", json.dumps(report, indent=1))
    rows = report["summary"]
    evaluation.bar_chart(rows, out / "fig5.png")
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(evaluation.format_table(rows))
        aside = [f"{r.task} seed {r.seed}: {name} (IoU {iou:.2f})" for r in results for name, iou in r.set_aside.items()]
        if aside:
            print("left where they were (set aside): " + "; ".join(aside))
        print(f"results: {out / 'results.json'}, chart: {out / 'fig5.png'}")
    return 0


def _arm_operator(args) -> int:
    """`d3f arm clear-estop|estop|status`: one request over the arm service's local Unix socket."""
    from pathlib import Path

    import yaml

    from shared.robot.operator import OperatorError, default_socket_path, operator_request

    path = args.socket
    if path is None:
        cfg = yaml.safe_load(Path(args.config).read_text()) or {} if args.config else {}
        rig = args.rig or cfg.get("rig", "default")
        arm_id = args.arm_id or cfg.get("arm_id", "gen3")
        path = cfg.get("operator_socket") or default_socket_path(rig, arm_id)
    try:
        reply = operator_request(path, args.arm_command)
    except OperatorError as exc:
        print(f"d3f arm {args.arm_command}: error: {exc}", file=sys.stderr)
        return 2
    print(reply.get("message", reply))
    return 0 if reply.get("ok") else 1


# -- recording, replay, viewing ---------------------------------------------------------------------------
def _add_recording_commands(sub) -> None:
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


def _recording_command(args) -> int:
    from pathlib import Path

    from shared.config import BusConfig

    def bus_cfg():
        return BusConfig(mode=args.mode, listen=args.listen or ["tcp/127.0.0.1:0"], connect=args.connect)

    if args.command == "record":
        from shared.node import stop_on_signals
        from shared.recording.mcapio import WriterConfig
        from shared.recording.stage import RecorderConfig, run_recorder

        mb = 1 << 20
        cfg = RecorderConfig(rig=args.rig, keys=args.keys or ["d3f/{rig}/**"], out=args.out, foxglove=args.foxglove,
                             duration_s=args.duration, queryable=not args.no_queryable, bus=bus_cfg(),
                             writer=WriterConfig(flush_period_s=args.flush, max_file_bytes=int(args.max_file_mb * mb),
                                                 max_file_s=args.max_file_s, max_total_bytes=int(args.quota_mb * mb)))
        cfg.validate()
        s = run_recorder(cfg, stop_on_signals(), end_on_failure=True)
        print(f"{args.out}: {s.written} samples recorded of {s.received} received ({s.dropped} dropped), "
              f"{s.queries} queries answered{'; stopped: ' + s.failed if s.failed else ''}")
        return 0 if not (s.dropped or s.failed) else 1
    if args.command == "replay":
        from shared.bus import open_session
        from shared.recording.replay import SessionPublisher, count, replay, select

        def wait_enter(n, frame):
            print(f"frame set {n} (capture stamp {frame.publish_time_ns}): Enter to publish, q to quit",
                  file=sys.stderr)
            return sys.stdin.readline().strip().lower() != "q"

        session = open_session(bus_cfg())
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
    if args.command == "inspect":
        from shared.recording.replay import format_inspect, inspect

        report = inspect(args.file)
        print(json.dumps(report, indent=1) if args.json else format_inspect(report))
        if args.repair:
            from shared.recording.mcapio import repair

            info = repair(args.file, args.repair)
            print(f"{args.repair}: {info.messages} messages from {args.file}")
        return 0
    if args.command == "import":
        from shared.recording.importer import import_d3fields

        c = import_d3fields(args.dir, args.out, args.rig, args.rate, progress=True)
        print(f"{args.out}: {c['frame_sets']} frame sets ({c['frames']} frames, {c['masks']} masks, "
              f"{c['goal']} goal)")
        return 0
    if args.command == "export":
        from shared.recording.foxglove_view import export

        counts = export(args.file, args.out, progress=True)
        shown = {k: v for k, v in counts.items() if k.startswith("/")}
        print(f"{args.out}: {counts['project']} samples of {args.file} and {sum(shown.values())} Foxglove messages "
              f"({', '.join(f'{k} {v}' for k, v in sorted(shown.items()))})"
              f"{'; undecodable ' + str(counts['undecodable']) if counts.get('undecodable') else ''}")
        return 0
    if args.command == "view" and args.foxglove:
        argv = ["--config", args.config] + [
            x for kv in ["foxglove=true", f"foxglove_port={args.port}", f"foxglove_host={args.host}", *args.set]
            for x in ("--set", kv)]
        return manifests()["viewer"].main()(argv)  # the viewer service, as `d3f service viewer` runs it
    if args.command == "view":
        from shared.viewer import view_recording

        if args.file is None:
            raise ValueError("d3f view: give a recording, or --foxglove for the live bus")

        out = args.out or (None if args.connect_viewer else str(Path(args.file).with_suffix(".rrd")))
        counts = view_recording(args.file, out, args.connect_viewer)
        print(f"{out or args.connect_viewer}: {sum(counts.values())} messages logged "
              f"({', '.join(f'{k} {v}' for k, v in sorted(counts.items()))})")
        if args.screenshot and out:
            from shared.viewer import screenshot

            print(f"{screenshot(out, args.screenshot)}: the default layout")
        return 0
    raise AssertionError(args.command)


def main(argv: list[str] | None = None) -> int:
    from shared.sim.gl import choose_gl_backend

    choose_gl_backend()  # every command that renders (bench, eval, sim render, demo, service sim) runs headless
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)  # MuJoCo's EGL set-up announces optional modules
    try:
        if args.command == "service":
            return manifests()[args.name].main()(args.args)
        if args.command in ("record", "replay", "inspect", "import", "view", "export"):
            return _recording_command(args)
        if args.command == "up":
            from shared.deployment import up

            return up(args.config, args.logs, args.port, args.set, args.episode, args.timeout)
        if args.command in operations.COMMANDS:
            return operations.run(args)
        # Imported here, not above: a service process (every `d3f service`) has no use for torch unless its
        # own stage needs it, and importing it costs each process 2 s of CPU.
        from shared import workflows

        if args.command == "query":
            out = workflows.query(args.data, args.time, args.points, args.out, args.mu, args.features)
            print(f"{args.out}: {len(out['dist'])} points, {int(out['valid'].sum())} valid")
        elif args.command == "keypoints":
            res = workflows.keypoints(args.data, args.time, args.bounds, args.per_instance, args.out, args.mu,
                                      args.masks)
            counts = {int(k): int((res.instance == k).sum()) for k in res.candidates_per_instance}
            print(f"{args.out}: {len(res.points)} keypoints, per instance {counts}")
        elif args.command == "mesh":
            verts, faces = workflows.mesh(args.data, args.time, args.bounds, args.out, args.voxel, args.color,
                                          args.mu, args.features, args.weights, args.pca)
            print(f"{args.out}: {len(verts)} vertices, {len(faces)} faces")
        elif args.command == "features":
            out = workflows.features(args.backend, args.image, args.out, args.weights, args.device)
            print(f"{args.out}: feats {out['feats'].shape} {out['feats'].dtype}, scale {out['scale']:.3f}")
        elif args.command == "masks":
            out = workflows.masks(args.backend, args.data, args.time, args.out, args.queries, args.weights,
                                  args.device)
            print(f"{args.out}: {len(out['labels'])} instances {[str(x) for x in out['labels']]} over "
                  f"{out['label_maps'].shape[0]} cameras")
        elif args.command == "pca":
            pca = workflows.fit_pca(args.images, args.out, args.features, args.weights)
            print(f"{args.out}: PCA of {pca.mean.shape[0]}-channel {args.features} features over "
                  f"{len(args.images)} images")
        elif args.command == "synth":
            from shared.core.synth import SynthScene

            scene = SynthScene.random(args.seed, args.objects)
            scene.write(args.out)
            print(f"{args.out}: {len(scene.cameras)} cameras, {scene.num_instances} objects, "
                  f"ground truth in {args.out}/scene.json")
        elif args.command == "demo":
            res = workflows.demo(args.out, args.seed, args.scene, args.task)
            print("demo outputs:")
            for k, v in res.items():
                print(f"  {k}: {v}")
        elif args.command == "sim":
            from shared.sim.episode import render_episode
            from shared.sim.world import SimConfig

            cfg = SimConfig(seed=args.seed, depth_noise_std_m=args.depth_noise, depth_hole_fraction=args.holes)
            out = render_episode(args.task, args.seed, args.steps, args.out, args.style, args.step_s, cfg)
            print(f"{out}: {args.steps} frame sets of task {args.task} (seed {args.seed}), goal in {out}/goal")
        elif args.command == "arm":
            return _arm_operator(args)
        elif args.command == "eval":
            return _evaluate(args)
        elif args.command == "train-dynamics":
            from shared.core.gnn import GnnConfig
            from shared.training import train_dynamics

            m = train_dynamics(args.task, args.out, args.episodes, args.held_out, args.steps, args.seed, args.pushes,
                               GnnConfig(hidden=args.hidden))
            if args.json:
                print(json.dumps(m, indent=1))
            else:
                print(f"{m['checkpoint']}: {m['train_pushes']} pushes ({m['train_transitions']} steps) of {m['task']}, "
                      f"final loss {m['final_loss']:.4f}; loss curve {m['loss_curve']}")
                print(f"held-out rollouts ({m['held_out_pushes']} pushes), mean keypoint error: GNN "
                      f"{m['gnn_mean_error_m'] * 1000:.1f} mm, constant position {m['constant_mean_error_m'] * 1000:.1f} "
                      f"mm, rigid push model {m['rigid_mean_error_m'] * 1000:.1f} mm (at the end: "
                      f"{m['gnn_final_error_m'] * 1000:.1f} / {m['constant_final_error_m'] * 1000:.1f} / "
                      f"{m['rigid_final_error_m'] * 1000:.1f} mm)")
        elif args.command == "bench":
            from shared import bench, bench_contention

            results = bench.run(args.suite, quick=args.quick, reference=args.reference, data=args.data,
                                variants=args.variants.split(",") if args.variants else None)
            if args.suite in ("contention", "all"):  # its own module: it builds on bench's pipeline probe
                results["contention"] = bench_contention.bench_contention(args.quick)
            if args.json:
                print(json.dumps(results, indent=1))
            else:
                bench.print_results(results)
                if "contention" in results:
                    bench_contention.print_contention(results["contention"])
    except (ValueError, OSError, RuntimeError) as exc:  # a DatasetError is a ValueError; OSError: e.g. an --out that cannot be written
        print(f"d3f {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
