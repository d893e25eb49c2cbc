"""`tvf agent`, `tvf agents`, `tvf leader`, `tvf record`, `tvf router`, `tvf swarm`: the networked
processes, one at a time or as a local swarm."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tvf_mesh.cli.args import (
    _check_followers,
    _check_run_inputs,
    _id_list,
    _log_level,
    _net,
    _net_args,
    _net_priority_arg,
    _net_priority_given,
    _out_file,
    _positive,
    _run_args,
    _settings,
    _skew,
)
from tvf_mesh.cli.reports import _report_run
from tvf_mesh.errors import TvfError
from tvf_mesh.net.sched import DEFAULT_NET_PRIORITY


def cmd_agents(args: argparse.Namespace) -> int:
    """`tvf agents`: several followers in this process."""
    from tvf_mesh.agents import launch as _launch
    from tvf_mesh.model.topology import load_scenario

    _place(args)
    ids = _id_list("--ids", args.ids)
    if not ids:
        raise TvfError(f"--ids: expected at least one follower id, got {args.ids!r}")
    sc = load_scenario(args.file)
    _check_followers("--ids", ids, sc)
    st = _settings(args)
    _check_run_inputs(args, st, sc)
    return _launch.cmd_agents(args.file, ids, args.gains, st)


def cmd_router(args: argparse.Namespace) -> int:
    """`tvf router`: a Zenoh router."""
    from tvf_mesh.net.router import run_router  # light: nothing of the agents' (a restart's start-up)

    return run_router(_net(args, "router"), _net_priority_given(args).get("net_priority", DEFAULT_NET_PRIORITY))


def _place(args: argparse.Namespace) -> None:
    """--cpu: this process (and every thread it starts later) on that CPU alone."""
    from tvf_mesh.net.sched import cpu_problem, pin_to_cpu

    if args.cpu is None:
        return
    bad = cpu_problem(args.cpu)
    if bad:
        raise TvfError(bad)
    pin_to_cpu(args.cpu)


def cmd_process(args: argparse.Namespace) -> int:
    """`tvf agent`, `tvf leader`, `tvf record`: one process of a swarm."""
    from tvf_mesh.agents import launch
    from tvf_mesh.model.topology import load_scenario

    _place(args)
    st = _settings(args)
    sc = load_scenario(args.file)
    _check_run_inputs(args, st, sc)
    members = [m for m in st.await_members if m != "recorder"]
    known = {str(i) for i in sc.graph.followers}
    if any(m not in known for m in members):
        raise TvfError(f"--await: expected follower ids among {sorted(sc.graph.followers)} or 'recorder', "
                       f"got {','.join(st.await_members)}")
    if args.cmd == "record":
        _out_file("--out", args.out)
    if args.cmd == "agent":
        return launch.cmd_agent(args.file, args.agent_id, args.gains, st)
    if args.cmd == "leader":
        return launch.cmd_leader(args.file, args.gains, st)
    return launch.cmd_record(args.file, args.out, args.gains, st, args.impairment_json,
                             args.launched_ns if args.launched_ns is not None else _launched_from_env())


def _launched_from_env() -> int | None:
    """TVF_LAUNCHED_NS (a deployment's launcher sets it: the compose check before `up`), empty = unset."""
    import os

    v = os.environ.get("TVF_LAUNCHED_NS", "").strip()
    if not v:
        return None
    try:
        return int(v)
    except ValueError:
        raise TvfError(f"TVF_LAUNCHED_NS: expected wall-clock nanoseconds (an integer), got {v!r}") from None


def cmd_swarm_args(args: argparse.Namespace) -> int:
    """`tvf swarm`: the checks of its arguments, then :func:`cmd_swarm`."""
    from tvf_mesh.model.topology import load_scenario

    sc = load_scenario(args.file)
    out = str(_out_file("--out", args.out or str(Path("runs") / sc.name / "run.mcap")))
    ids = _id_list("--row-only", args.row_only) if args.row_only else []
    _check_followers("--row-only", ids, sc)
    st = _settings(args)
    _check_run_inputs(args, st, sc)
    if args.per_process < 1:
        raise TvfError(f"--per-process: expected an integer >= 1, got {args.per_process}")
    if args.restart < 0:
        raise TvfError(f"--restart: expected an integer >= 0, got {args.restart}")
    skews = dict(args.skew)
    bad = [i for i in skews if i not in sc.graph.followers and i != sc.graph.leader]
    if bad:
        raise TvfError(f"--skew: expected agent ids of the topology, got {bad}")
    from tvf_mesh.agents.launch import command_time_ns

    return cmd_swarm(args.file, out, st, args.compare_sim, args.json, ids, args.per_process,
                     args.restart, args.gains, skews, command_time_ns(), args.cpus)


def cmd_swarm(
    path: str, out: str, settings: Any, compare: bool, as_json: bool, row_ids: Sequence[int], per_process: int = 1,
    restarts: int = 0, gains_path: str | None = None, skews: dict[int, float] | None = None,
    launched_ns: int | None = None, cpus: str = "off",
) -> int:
    from tvf_mesh.agents.launch import run_swarm
    from tvf_mesh.model.local import row_toml
    from tvf_mesh.model.topology import load_scenario

    rows: dict[int, str] = {}
    if row_ids:
        sc = load_scenario(path)
        d = Path(out).parent / f"{Path(out).stem}.rows"
        d.mkdir(parents=True, exist_ok=True)
        for i in row_ids:
            f = d / f"follower-{i}.toml"
            f.write_text(row_toml(sc, i))
            rows[i] = str(f)
    res = run_swarm(path, out, settings, rows=rows, per_process=per_process, restarts=restarts, gains_file=gains_path,
                    skews=skews, launched_ns=launched_ns, cpus=cpus)
    # with --json, standard output carries the report alone
    say = sys.stderr if as_json else sys.stdout
    print(f"swarm: {len(res.codes)} processes exited {sorted(set(res.codes.values()), key=str)} in {res.wall_s:.1f} s",
          file=say)
    for name, codes in res.restarted.items():
        print(f"swarm: {name} died {len(codes)} time(s) (exit {', '.join(map(str, codes))}) and was restarted", file=say)
    return _report_run("swarm", res.out, compare, as_json, res.interrupted)


def _live_arg(p: Any) -> None:
    from tvf_mesh.agents.live import DEFAULT_LIVE

    p.add_argument("--live", nargs="?", const=DEFAULT_LIVE, default=None, metavar="HOST:PORT",
                   help=f"serve the recorded channels to Foxglove over its WebSocket protocol, from the recorder "
                        f"(default {DEFAULT_LIVE}; Foxglove: Open connection, Foxglove WebSocket)")


def _cpu_arg(p: Any) -> None:
    p.add_argument("--cpu", type=int, default=None, metavar="CPU",
                   help="run this process on CPU alone (tvf swarm --cpus spread sets one per process; default: any)")


def add_parsers(sub: Any) -> None:
    """agent, agents, leader, record, router, swarm"""
    p = sub.add_parser("agent", help="run one follower (or the leader) as this process")
    p.add_argument("file")
    p.add_argument("--id", type=int, required=True, dest="agent_id")
    _run_args(p)
    _cpu_arg(p)
    p = sub.add_parser("agents", help="run several followers in this process (one shared Zenoh session)")
    p.add_argument("file")
    p.add_argument("--ids", required=True, help="comma-separated follower ids")
    _run_args(p)
    _cpu_arg(p)
    p = sub.add_parser("leader", help="run the leader: x0 under u0(t), observer w0; fixes the epoch")
    p.add_argument("file")
    p.add_argument("--await", dest="await_members", metavar="IDS",
                   help="comma-separated members (ids, 'recorder') whose tokens to await before t = 0")
    p.add_argument("--start-lead", type=_positive("--start-lead"), default=1.0,
                   help="seconds between fixing the epoch and t = 0")
    _run_args(p)
    _cpu_arg(p)
    p = sub.add_parser("record", help="record every message of the swarm to MCAP")
    p.add_argument("file")
    p.add_argument("--out", required=True)
    p.add_argument("--impairment-json", metavar="PATH",
                   help="a JSON object stored as the manifest's 'impairment' (e.g. the lab's netem profile)")
    p.add_argument("--launched-ns", type=int, metavar="NS",
                   help="wall-clock ns of the command that launched the run (tvf swarm passes it: startup_s; "
                        "default: $TVF_LAUNCHED_NS)")
    _run_args(p, timed=False)
    _cpu_arg(p)
    _live_arg(p)
    p = sub.add_parser("router", help="run a Zenoh router (for deployments without zenohd)")
    p.add_argument("--log-level", type=_log_level, default="INFO", help="DEBUG, INFO, WARNING, ERROR or CRITICAL")
    _net_priority_arg(p, "when permitted")
    _net_args(p)
    p = sub.add_parser("swarm", help="local multi-process swarm: recorder, leader, one process per follower")
    p.add_argument("file")
    p.add_argument("--out", default=None, help="run file (default runs/<scenario>/run.mcap)")
    p.add_argument("--compare-sim", action="store_true", help="report against the digital twin")
    p.add_argument("--json", action="store_true")
    p.add_argument("--row-only", default="", metavar="IDS",
                   help="comma-separated followers started from their single-agent file (tvf export-row)")
    p.add_argument("--start-lead", type=_positive("--start-lead"), default=1.0)
    p.add_argument("--per-process", type=int, default=1, metavar="K",
                   help="followers per OS process (default 1; K > 1 packs K followers into one process)")
    p.add_argument("--skew", type=_skew, action="append", default=[], metavar="ID:S",
                   help="inject a clock skew into agent ID (repeatable; testing the clock-offset check)")
    p.add_argument("--restart", type=int, default=0, metavar="N",
                   help="restart a follower process or the recorder that dies, up to N times each (a follower "
                        "takes its plant over, a recorder writes the run's next part); default 0: a death stops "
                        "the swarm")
    p.add_argument("--cpus", choices=["off", "spread"], default="off",
                   help="spread: each process on one CPU of its own, round-robin in start order (less CPU per "
                        "tick in most runs measured, but more late ticks when a CPU fills: docs/network.md); "
                        "default off")
    _live_arg(p)
    _run_args(p)
