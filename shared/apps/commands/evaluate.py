"""The commands that measure: `d3f eval` (closed-loop episodes, the paper's Fig. 5), `d3f train-dynamics` (the
learned push dynamics) and `d3f bench` (benchmarks against in-process baselines)."""

from __future__ import annotations

import json


def register(sub) -> None:
    """Add this group's subcommands to `sub` (argparse subparsers), each with its handler."""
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
    for name, handler in HANDLERS.items():
        sub.choices[name].set_defaults(handler=handler)


def _evaluate(args) -> int:
    """`d3f eval`: closed-loop episodes, a table per task and goal style, results.json and fig5.png."""
    from pathlib import Path

    from shared.apps import evaluation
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


def _train_dynamics(args) -> int:
    """`d3f train-dynamics`: simulated pushes, the GNN trained on them, its held-out rollout error."""
    from shared.core.gnn import GnnConfig
    from shared.apps.training import train_dynamics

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
    return 0


def _bench(args) -> int:
    """`d3f bench SUITE`: figures and ratios against the baselines run in the same process."""
    from shared.apps import bench
    from shared.apps.bench import contention

    results = bench.run(args.suite, quick=args.quick, reference=args.reference, data=args.data,
                        variants=args.variants.split(",") if args.variants else None)
    if args.suite in ("contention", "all"):  # its own module: it builds on bench's pipeline probe
        results["contention"] = contention.bench_contention(args.quick)
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        bench.print_results(results)
        if "contention" in results:
            contention.print_contention(results["contention"])
    return 0


HANDLERS = {"eval": _evaluate, "train-dynamics": _train_dynamics, "bench": _bench}
