"""`d3f`: the command line of the project. Each command group registers its subcommands with their handlers
(`shared/apps/commands/`, and `shared/apps/operations.py` for the operator's bus and credential commands); this module
only assembles them, sets up logging and the headless renderer, and turns a bad input into exit status 2."""

from __future__ import annotations

import argparse
import logging
import sys

from shared.apps import operations
from shared.apps.commands import deploy, evaluate, field, recording

# In the order `d3f --help` lists them.
GROUPS = (field, deploy, evaluate, recording, operations)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="d3f", description="D³Fields: dynamic 3D descriptor fields")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for group in GROUPS:
        group.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from shared.sim.gl import choose_gl_backend

    choose_gl_backend()  # every command that renders (bench, eval, sim render, demo, service sim) runs headless
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)  # MuJoCo's EGL set-up announces optional modules
    try:
        return int(args.handler(args) or 0)
    # A bad input (a DatasetError is a ValueError) or an --out that cannot be written (OSError): a message.
    except (ValueError, OSError, RuntimeError) as exc:
        print(f"d3f {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
