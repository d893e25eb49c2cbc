"""`tvf` command line: argument parsing only; every command is a typed function over the library.

One module per command family (model, sim, reports, run, deploy, demo), each only argument parsing
and a call; ``args`` holds the argument types and option groups they share.

May import: every package (the top of the layers, docs/design.md).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from tvf_mesh.cli import demo, deploy, model, reports, run, sim
from tvf_mesh.cli.demo import cmd_demo
from tvf_mesh.cli.deploy import cmd_compose, cmd_experiment, cmd_lab
from tvf_mesh.cli.model import cmd_check, cmd_design, cmd_export_row
from tvf_mesh.cli.reports import cmd_layout, cmd_recover, cmd_report, report_metrics
from tvf_mesh.cli.run import cmd_agents, cmd_process, cmd_router, cmd_swarm, cmd_swarm_args
from tvf_mesh.cli.sim import cmd_simulate
from tvf_mesh.errors import TvfError

DESCRIPTION = "`tvf` command line: argument parsing only; every command is a typed function over the library."
# The command families, in the order `tvf --help` lists them; LAYERS (tests/unit/test_layers.py)
# puts this package at the top: it may import every other.
FAMILIES = (model, sim, reports, run, deploy, demo)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tvf", description=DESCRIPTION)
    sub = ap.add_subparsers(dest="cmd", required=True)
    for family in FAMILIES:
        family.add_parsers(sub)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()  # looked up here at each call: tests put their own parser in its place
    args = ap.parse_args(argv)
    try:
        if args.cmd == "check":
            return cmd_check(args.file)
        if args.cmd == "design":
            return cmd_design(args.file, args.json)
        if args.cmd == "simulate":
            return cmd_simulate(args)
        if args.cmd == "report":
            return cmd_report(args.file, args.json, args.plots, args.compare_sim)
        if args.cmd == "recover":
            return cmd_recover(args)
        if args.cmd == "layout":
            return cmd_layout(args.file, args.out)
        if args.cmd == "agents":
            return cmd_agents(args)
        if args.cmd == "router":
            return cmd_router(args)
        if args.cmd in ("agent", "leader", "record"):
            return cmd_process(args)
        if args.cmd == "swarm":
            return cmd_swarm_args(args)
        if args.cmd == "export-row":
            return cmd_export_row(args)
        if args.cmd == "demo":
            return cmd_demo(args.out_dir, args.duration)
        if args.cmd == "compose":
            return cmd_compose(args)
        if args.cmd == "experiment":
            return cmd_experiment(args)
        if args.cmd == "lab":
            return cmd_lab(args, ap)
    except TvfError as exc:
        print(f"tvf {args.cmd}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"tvf {args.cmd}: error: {exc}", file=sys.stderr)
        return 2
    return 2


__all__ = ["build_parser", "cmd_demo", "cmd_swarm", "main", "report_metrics"]
