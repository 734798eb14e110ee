"""The commands that run the system on this machine: `d3f service` (one process), `d3f up` (a deployment,
supervised) and `d3f arm` (the operator's local channel to the arm service)."""

from __future__ import annotations

import argparse
import sys

from shared.apps.manifests import manifests


def register(sub) -> None:
    """Add this group's subcommands to `sub` (argparse subparsers), each with its handler."""
    p = sub.add_parser("service", help="run one service process (d3f service NAME --config FILE)")
    p.add_argument("name", choices=sorted(manifests()))
    p.add_argument("args", nargs=argparse.REMAINDER, help="--config FILE and --set key=value overrides")

    p = sub.add_parser("up", help="run a deployment's processes on this machine, supervised (Ctrl-C stops all)")
    p.add_argument("--config", default="deploy/sim.yaml", help="deployment file (default deploy/sim.yaml)")
    p.add_argument("--logs", default=None, help="folder for one log per process (default: the file's log_dir)")
    p.add_argument("--port", type=int, default=None, help="router port (default: the file's; 0 = a free one)")
    p.add_argument("--set", action="append", default=[], metavar="PROCESS.KEY=VALUE",
                   help="override one process's config value, e.g. sim.seed=3")
    p.add_argument("--episode", action="store_true",
                   help="show the episode's progress; stop and exit 0 when the simulator reports its end")
    p.add_argument("--timeout", type=float, default=0.0, help="give up after this many seconds (exit 1)")

    p = sub.add_parser("arm", help="operator commands to the arm service on this host (local socket only)")
    p.add_argument("arm_command", choices=["clear-estop", "estop", "status"],
                   help="clear-estop re-arms the arm (it does not move it); estop engages; status reports")
    p.add_argument("--socket", default=None, help="the arm service's operator socket (default: from --config)")
    p.add_argument("--config", default=None, help="the arm service's YAML (rig, arm_id, operator_socket)")
    p.add_argument("--rig", default=None)
    p.add_argument("--arm-id", default=None)

    for name, handler in HANDLERS.items():
        sub.choices[name].set_defaults(handler=handler)


def _service(args) -> int:
    """`d3f service NAME [--config FILE] [--set …]`: the service's own entry point (shared.node.service_main)."""
    return manifests()[args.name].main()(args.args)


def _up(args) -> int:
    """`d3f up`: a deployment's processes, supervised (shared/apps/deployment.py)."""
    from shared.apps.deployment import up

    return up(args.config, args.logs, args.port, args.set, args.episode, args.timeout)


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


HANDLERS = {"service": _service, "up": _up, "arm": _arm_operator}
