"""`tvf compose`, `tvf experiment`, `tvf lab`: the deployment, its grid of experiments and the
namespace lab."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from tvf_mesh.cli.args import (
    _accepts,
    _at_least_one,
    _check_run_inputs,
    _cut,
    _fraction,
    _lab_skew,
    _link,
    _list,
    _net,
    _net_args,
    _out_file,
    _positive,
    _seconds,
    _seed,
)
from tvf_mesh.cli.reports import _report_run
from tvf_mesh.deploy.plan import LINKS, Links
from tvf_mesh.errors import TvfError


def cmd_compose(args: argparse.Namespace) -> int:
    """`tvf compose`: the docker-compose file and its Zenoh configurations."""
    from tvf_mesh.deploy.plan import write_compose

    _out_file("--out", args.out)
    try:
        written = write_compose(args.file, args.out, args.duration, secure=not args.insecure)
    except OSError as e:
        raise TvfError(f"--out {args.out}: expected a writable place for the compose file and deploy/, "
                       f"got: {e}") from e
    for f in written:
        print(f"wrote {f}")
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    import os

    from tvf_mesh.agents.launch import load_gains
    from tvf_mesh.deploy import experiment as ex
    from tvf_mesh.model.topology import load_scenario
    from tvf_mesh.runfile.progress import Progress

    sc = load_scenario(args.file)
    comps = [c.strip() for c in args.compensation.split(",") if c.strip()]
    for c in comps:
        if c not in ("none", "derivative", "align"):
            raise TvfError(f"--compensation: expected a list of none, derivative, align; got {c!r}")
    if args.lab and os.geteuid() != 0:
        raise TvfError(f"--lab: expected to run as root (network namespaces), got uid {os.geteuid()}")
    cells = ex.grid(args.delay, args.loss, args.jitter, comps, args.repeat)
    out_dir = Path(args.out or str(Path("runs") / sc.name / "experiment"))
    gains = load_gains(sc, None)
    runners: dict[str, ex.Runner] = {"sim": ex.sim_runner(sc, gains, args.duration, args.rate, "continuous",
                                                          args.seed, args.burst, args.tolerance)}
    if not args.sim_only:
        if args.lab:
            runners["net"] = ex.lab_runner(args.file, args.duration, args.seed, args.tolerance,
                                           secure=not args.insecure, data_links=_data_links(args))
        else:
            from tvf_mesh.agents.runtime import RunSettings

            st = RunSettings(rate=args.rate, variant="continuous", duration=args.duration, wait=args.wait,
                             net=_net(args))
            _check_run_inputs(args, st, sc)  # before the grid starts, not at its first networked run
            runners["net"] = ex.swarm_runner(args.file, st, args.seed, args.burst, args.tolerance)
    print(f"experiment: {len(cells)} cells x {sorted(runners)} -> {out_dir / 'results.csv'}")
    bar = Progress(len(cells) * len(runners), "experiment")

    def progress(done: int, total: int, note: str) -> None:
        bar.set(done)
        if note:
            print(f"[{done}/{total}] {note}", flush=True)

    try:
        rows = ex.run_grid(cells, out_dir, runners, args.seed, progress)
    finally:
        bar.close()
    outs = ex.write_outputs(rows, out_dir)
    print(Path(outs["table"]).read_text(), end="")
    print(f"results: {outs['csv']}\ntable: {outs['table']}\nplot: {outs['plot']}")
    return 0


def cmd_lab(args: argparse.Namespace, ap: argparse.ArgumentParser) -> int:
    from tvf_mesh.deploy.lab import Netem, cleanup_leftovers, run_lab
    from tvf_mesh.model.topology import load_scenario

    if args.cleanup:
        deleted, kept = cleanup_leftovers()
        print(f"lab cleanup: deleted {len(deleted)} namespaces {deleted}" + (
            f"; kept {kept} (their lab is still running)" if kept else ""))
        return 0
    if args.file is None or args.duration is None:
        raise TvfError(f"tvf lab: expected a topology FILE and --duration T (or --cleanup), got file "
                       f"{args.file!r}, duration {args.duration!r}")
    if args.compensation is not None and not _accepts(ap, "agent", "--compensation"):
        raise TvfError(f"--compensation {args.compensation}: expected `tvf agent` to accept --compensation, got an "
                       f"agent without it")
    out = _out_file("--out", args.out or str(Path("runs") / load_scenario(args.file).name / "lab.mcap"))
    links = {n: Netem(d, j, loss) for n, d, loss, j in args.link}
    res = run_lab(args.file, str(out), args.duration, default=Netem(args.delay, args.jitter, args.loss),
                  links=links, compensation=args.compensation, backend=args.backend, seed=args.seed,
                  record_impairment=_accepts(ap, "record", "--impairment-json"), secure=not args.insecure,
                  cuts=args.cut, skews=dict(args.skew), data_links=_data_links(args))
    say = sys.stderr if args.json else sys.stdout  # with --json, standard output carries the report alone
    print(f"lab: {len(res.codes)} processes in namespaces {res.prefix}-* exited "
          f"{sorted(set(res.codes.values()), key=str)} in {res.wall_s:.1f} s; impairment ({res.backend}): "
          f"{json.dumps(res.impairment['hosts'])}", file=say)
    if res.packets:
        sent = sum(c["packets"] for c in res.packets.values())
        lost = sum(c["dropped"] for c in res.packets.values())
        print(f"lab: impaired links carried {sent} packets, dropped {lost} ({lost / max(sent, 1):.2%})", file=say)
        kernel = {h: c["kernel_dropped"] for h, c in res.packets.items() if c.get("kernel_dropped", 0) != 0}
        if kernel:
            print("lab: WARNING: dropped in the kernel without a verdict (the queue full, or netqueue behind "
                  "its messages; -1: not read), loss the profile did not ask for: "
                  + ", ".join(f"{h} {n}" for h, n in sorted(kernel.items())), file=say)
    overflow = {h: c for h, c in res.udp_errors.items() if any(c.values())}
    if overflow:
        print("lab: WARNING: UDP errors in the hosts (a receive buffer full: its process did not read in time): "
              + "; ".join(f"{h} " + ", ".join(f"{k} {v}" for k, v in c.items() if v) for h, c in sorted(overflow.items())),
              file=say)
    if res.protocols:
        udp = sum(c["udp"] for c in res.protocols.values())
        tcp = sum(c["tcp"] for c in res.protocols.values())
        what = "plain datagrams" if _data_links(args) == "udp" else "QUIC: streams and datagrams"
        print(f"lab: on the wire {udp} UDP packets ({what}), {tcp} TCP", file=say)
    extra = {"lab_packets": res.packets, "lab_wire_packets": res.protocols, "lab_udp_errors": res.udp_errors}
    return _report_run("lab", res.out, args.compare_sim, args.json, res.interrupted, extra)


def _data_links(args: argparse.Namespace) -> Links:
    """--links, or its default: plain UDP datagrams without TLS, QUIC's with it."""
    links: Links = args.links or ("udp" if args.insecure else "quic")
    if links == "udp" and not args.insecure:
        raise TvfError("--links udp: expected --insecure with it (plain UDP carries no certificate; the secure "
                       "deployment runs on QUIC), got the secure lab")
    return links


def _links_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--insecure", action="store_true",
                   help="no TLS, no certificates, no access control (default: QUIC with mutual TLS + an ACL from the "
                        "topology)")
    p.add_argument("--links", choices=list(LINKS), default=None,
                   help="the data plane: quic (observer outputs as QUIC datagrams) or udp (--insecure only: a QUIC link "
                        "for reliable traffic and a plain UDP link for observer outputs, no congestion control); "
                        "default udp with --insecure, else quic")


def add_parsers(sub: Any) -> None:
    """compose, experiment, lab"""
    p = sub.add_parser("compose", help="docker-compose file of the deployment (router, recorder, leader, followers)")
    p.add_argument("file")
    p.add_argument("--out", default="docker-compose.yml", help="compose file (Zenoh configs go to deploy/ beside it)")
    p.add_argument("--duration", type=_positive("--duration"), help="agents' run time in s (default: until stopped)")
    p.add_argument("--insecure", action="store_true",
                   help="QUIC without TLS, no certificates, no access control (default: QUIC with mutual TLS + an ACL "
                        "from the topology)")
    p = sub.add_parser("experiment", help="grid of runs over delay x loss (x jitter x compensation), networked "
                                          "and simulated; CSV, plot, table; resumable")
    p.add_argument("file")
    p.add_argument("--delay", type=_list("--delay", _seconds), default=[0.0, 0.005, 0.02, 0.05],
                   help="delays, e.g. 0,5,20,50ms (default)")
    p.add_argument("--loss", type=_list("--loss", _fraction), default=[0.0, 0.1, 0.3], help="e.g. 0,10,30%% (default)")
    p.add_argument("--jitter", type=_list("--jitter", _seconds), default=[0.0], help="e.g. 0,2ms (default 0)")
    p.add_argument("--compensation", default="none,derivative", help="list (default none,derivative)")
    p.add_argument("--repeat", type=int, default=1, metavar="K", help="runs per cell, seeds seed..seed+K-1")
    p.add_argument("--burst", type=_at_least_one("--burst"), default=1.0, help="mean loss burst (1: Bernoulli)")
    p.add_argument("--duration", type=_positive("--duration"), default=40.0, help="seconds per run (default 40)")
    p.add_argument("--tolerance", type=_positive("--tolerance"), default=1.0,
                   help="convergence time: when the error stays below this (default 1.0)")
    p.add_argument("--out", help="experiment folder (default runs/<scenario>/experiment); reused to resume")
    p.add_argument("--sim-only", action="store_true", help="only the simulator predictions")
    p.add_argument("--lab", action="store_true", help="networked runs in the netns lab (root) instead of locally")
    _links_args(p)  # the lab's
    p.add_argument("--gains", help=argparse.SUPPRESS)
    p.add_argument("--rate", type=_positive("--rate"), default=200.0)
    p.add_argument("--variant", default="continuous", help=argparse.SUPPRESS)
    p.add_argument("--wait", type=_positive("--wait"), default=30.0, help=argparse.SUPPRESS)
    p.add_argument("--seed", type=_seed("--seed"), default=0)
    p.add_argument("--log-level", default="WARNING", help=argparse.SUPPRESS)
    _net_args(p)
    p = sub.add_parser("lab", help="the deployment in network namespaces with delay/loss on the links (root only)")
    p.add_argument("file", nargs="?")
    p.add_argument("--duration", type=_positive("--duration"), help="swarm seconds to run")
    p.add_argument("--out", default=None, help="run file (default runs/<scenario>/lab.mcap)")
    p.add_argument("--delay", type=_seconds("--delay"), default=0.0, help="egress delay of every host but the router")
    p.add_argument("--jitter", type=_seconds("--jitter"), default=0.0, help="uniform jitter around the delay")
    p.add_argument("--loss", type=_fraction("--loss"), default=0.0, help="Bernoulli packet loss, e.g. 5%%")
    p.add_argument("--link", type=_link, action="append", default=[], metavar="NAME=DELAY[/LOSS[/JITTER]]",
                   help="one host's own impairment (overrides the default; the router's too)")
    p.add_argument("--compensation", choices=["none", "derivative", "align"], help="passed to every follower")
    p.add_argument("--backend", choices=["auto", "netem", "queue"], default="auto",
                   help="tc netem, or NFQUEUE + tvf_mesh.deploy.netqueue where the kernel lacks netem (auto)")
    p.add_argument("--seed", type=_seed("--seed"), default=0, help="seed of the queue backend's jitter and loss")
    _links_args(p)
    p.add_argument("--cut", type=_cut, action="append", default=[], metavar="HOST:T0:DURATION",
                   help="cut HOST's link at swarm time T0 for DURATION s (100%% loss on its egress; queue backend)")
    p.add_argument("--skew", type=_lab_skew, action="append", default=[], metavar="SERVICE:S",
                   help="inject a clock skew into an agent's service, e.g. follower-3:200ms (testing)")
    p.add_argument("--compare-sim", action="store_true", help="report against the digital twin")
    p.add_argument("--json", action="store_true")
    p.add_argument("--cleanup", action="store_true",
                   help="delete leftover tvflab-* namespaces of labs that no longer run, then exit")
