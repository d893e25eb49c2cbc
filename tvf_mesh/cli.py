"""`tvf` command line: argument parsing only; every command is a typed function over the library."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from tvf_mesh.errors import TvfError
from tvf_mesh.sched import DEFAULT_NET_PRIORITY, TICK_PRIORITY, net_priority_problem


def _jsonable(x: Any) -> Any:
    if isinstance(x, complex):
        return [x.real, x.imag]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return _jsonable(x.tolist())
    return x


def _dump(obj: Any) -> str:
    return json.dumps(_jsonable(obj), indent=2, sort_keys=False)


def _number(name: str, ok: Any, want: str) -> Any:
    """An argparse type: a finite float for which ok(v) holds, else "<name>: expected <want>"."""
    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected {want}, got {s!r}") from None
        if not (math.isfinite(v) and ok(v)):
            raise argparse.ArgumentTypeError(f"{name}: expected {want}, got {s!r}")
        return v

    return parse


def _positive(name: str) -> Any:
    return _number(name, lambda v: v > 0, "a positive number")


def _net_priority(s: str) -> int:
    try:
        v: object = int(s)
    except ValueError:
        v = s
    if (problem := net_priority_problem(v)) is not None:
        raise argparse.ArgumentTypeError(problem)
    assert isinstance(v, int)
    return v


def _net_priority_arg(p: argparse.ArgumentParser, when: str) -> None:
    p.add_argument("--net-priority", type=_net_priority, default=None, metavar="P",
                   help=f"SCHED_FIFO priority of Zenoh's threads {when}, below the tick's {TICK_PRIORITY} "
                        f"(default {DEFAULT_NET_PRIORITY}; 0: the normal policy, which on a saturated host "
                        "lets the ticks wait for the GIL behind starved network threads)")


def _net_priority_given(args: argparse.Namespace) -> dict[str, Any]:
    """--net-priority as a RunSettings keyword when given (else the settings' default applies)."""
    prio = getattr(args, "net_priority", None)
    return {} if prio is None else {"net_priority": prio}


def _fraction(name: str) -> Any:
    def parse(s: str) -> float:
        try:
            v = float(s.rstrip("%")) / (100.0 if s.endswith("%") else 1.0)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a probability in [0, 1) or a percentage, got {s!r}") from None
        if not (0.0 <= v < 1.0):
            raise argparse.ArgumentTypeError(f"{name}: expected a probability in [0, 1) or a percentage, got {s!r}")
        return v

    return parse


def _seconds(name: str) -> Any:
    def parse(s: str) -> float:
        txt = s.strip()
        scale = 1.0
        for suffix, f in (("ms", 1e-3), ("us", 1e-6), ("s", 1.0)):
            if txt.endswith(suffix):
                txt, scale = txt[: -len(suffix)], f
                break
        try:
            v = float(txt) * scale
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a duration like 20ms or 0.02, got {s!r}") from None
        if not (math.isfinite(v) and v >= 0):
            raise argparse.ArgumentTypeError(f"{name}: expected a duration >= 0, got {s!r}")
        return v

    return parse


def cmd_check(path: str) -> int:
    from tvf_mesh.checks import check_assumptions
    from tvf_mesh.design import design
    from tvf_mesh.topology import load_scenario

    sc = load_scenario(path)
    K1 = design(sc).K1
    failed = 0
    for c in check_assumptions(sc, K1):
        print(f"{'ok  ' if c.ok else 'FAIL'} {c.name}: {c.detail}")
        failed += 0 if c.ok else 1
    return 1 if failed else 0


def design_json(path: str) -> dict[str, Any]:
    from tvf_mesh.checks import check_assumptions, require_assumptions
    from tvf_mesh.design import design, gains_to_json
    from tvf_mesh.topology import load_scenario

    sc = load_scenario(path)
    g = design(sc)
    require_assumptions(sc, g.K1)
    out = gains_to_json(g)
    out["scenario"] = sc.name
    out["protocol"] = sc.protocol.name
    out["assumptions"] = [{"name": c.name, "ok": c.ok, "detail": c.detail} for c in check_assumptions(sc, g.K1)]
    return out


def cmd_design(path: str, as_json: bool) -> int:
    out = design_json(path)
    if as_json:
        print(_dump(out))
        return 0
    cert = out["certificate"]
    print(f"{out['scenario']}: {out['protocol']}  (gains: {out['source']})")
    for a in out["assumptions"]:
        print(f"  assumption ok: {a['name']} — {a['detail']}")
    for key in ("max_re_eig_A_BK2", "max_re_eig_A_FC", "max_re_eig_A_BFt", "max_eig_Q_lmi", "max_eig_Qt_lmi",
                "max_eig_S_lmi", "F_residual"):
        if key in cert:
            print(f"  {key:18s} {cert[key]: .6g}")
    for key in ("eig_Q", "eig_Qt", "eig_S"):
        if key in cert:
            print(f"  {key:18s} min {min(cert[key]):.6g}  max {max(cert[key]):.6g}")
    print(f"  conditions of the theorem hold: {cert['conditions_hold']}")
    return 0 if cert["conditions_hold"] else 1


def simulate_cmd(
    path: str, duration: float | None, dt: float | None, variant: str | None, out: str | None,
    link: Any = None, record_rate: float | None = None, compensation: str = "none", stale: float = 0.5,
) -> dict[str, Any]:
    from tvf_mesh.checks import require_assumptions
    from tvf_mesh.design import design
    from tvf_mesh.sim import simulate
    from tvf_mesh.topology import load_scenario

    sc = load_scenario(path)
    g = design(sc)
    require_assumptions(sc, g.K1)
    res = simulate(sc, g, duration=duration, dt=dt, variant=variant, out=out, record_rate=record_rate,
                   link=link, compensation=compensation, stale=stale)
    return res.summary


def cmd_report(path: str, as_json: bool, plots: str | None, compare: bool = False) -> int:
    m = report_metrics(path, compare, plots)
    if as_json:
        print(_dump(m))
    else:
        _print_metrics(m)
        _print_network(m)
    return 0


def _print_metrics(m: dict[str, Any]) -> None:
    def f(x: Any) -> str:
        return "n/a" if x is None else f"{x:.4g}"

    print(f"tracking error: final {f(m.get('tracking_error_final'))}, "
          f"max over the last 10 s {f(m.get('tracking_error_max_last_10s'))}")
    for s in m.get("segments", []):
        print(f"  segment [{s['start']:g}, {s['end']:g}): max over its last 10 s {f(s['max_last_10s'])}")
    print(f"c_i bounded: {m.get('c_bounded')}  (max c {f(m.get('c_max'))})")
    print(f"leader estimation error final: {f(m.get('leader_estimation_error_final'))}")
    for p in m.get("plots", []):
        print(f"plot: {p}")


def cmd_demo(out_dir: str, duration: float | None) -> int:
    """The main job: Example 1 as a networked swarm (leader, six followers, recorder as separate
    processes over Zenoh) with its report against the digital twin; then the paper's 200 s figures
    from the simulator."""
    from tvf_mesh.agents.runtime import RunSettings
    from tvf_mesh.recording import read_run
    from tvf_mesh.report import make_plots, run_metrics

    here = Path(__file__).resolve().parent.parent / "topologies" / "example1.toml"
    topo = str(here) if here.exists() else "topologies/example1.toml"
    od = Path(out_dir)
    od.mkdir(parents=True, exist_ok=True)
    print(f"design: {topo}")
    cmd_design(topo, as_json=False)
    swarm_s = duration if duration is not None else 40.0
    print(f"\n== networked swarm: 8 processes over Zenoh, {swarm_s:g} s at 200 Hz (continuous z)")
    code = cmd_swarm(topo, str(od / "swarm.mcap"), RunSettings(duration=swarm_s), True, False, [])
    plots = make_plots(read_run(od / "swarm.mcap"), od / "swarm_plots")
    print(f"swarm figures: {od / 'swarm_plots'} ({len(plots)} files)")
    print("\n== simulator: the paper's Example 1, 200 s (figures of the paper)")
    mcap = od / "example1.mcap"
    summary = simulate_cmd(topo, None, None, None, str(mcap))
    print(f"simulated {summary['duration']:g} s at dt {summary['dt']:g} in {summary['wall_s']:.2f} s wall -> {mcap}")
    run = read_run(mcap)
    m = run_metrics(run)
    m["plots"] = [str(p) for p in make_plots(run, od)]
    _print_metrics(m)
    (od / "report.json").write_text(_dump({"simulator": summary, "report": m}) + "\n")
    print(f"report: {od / 'swarm.report.json'} (network), {od / 'report.json'} (simulator)")
    return code


def _net_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("zenoh transport")
    g.add_argument("--mode", choices=["peer", "client", "router"], default="peer",
                   help="Zenoh session mode (default peer: loopback, multicast scouting, no router)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="e.g. 'udp/10.0.0.1:7447?rel=1;mixed_rel=1' (QUIC, observer outputs as datagrams) or tcp/10.0.0.1:7447")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    g.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config file (flags override it)")
    g.add_argument("--no-scouting", action="store_true", help="disable multicast scouting")


def _impair_args(p: argparse.ArgumentParser, compensation_default: str) -> None:
    g = p.add_argument_group("delay compensation and in-process link impairment (seeded, receive path)")
    g.add_argument("--compensation", choices=["none", "derivative", "align"], default=compensation_default,
                   help=f"predict late neighbour samples to the tick (default {compensation_default}; docs/delay.md)")
    g.add_argument("--stale", type=_positive("--stale"), default=0.5, metavar="S",
                   help="samples older than this are left out, as lost (default 0.5 s)")
    g.add_argument("--delay", type=_seconds("--delay"), default=0.0, help="constant delay on every link, e.g. 20ms")
    g.add_argument("--jitter", type=_seconds("--jitter"), default=0.0, help="uniform +-jitter around the delay")
    g.add_argument("--loss", type=_fraction("--loss"), default=0.0, help="loss probability, e.g. 10%%")
    g.add_argument("--burst", type=_at_least_one("--burst"), default=1.0, metavar="SAMPLES",
                   help="mean loss burst length (1: Bernoulli; > 1: Gilbert-Elliott)")
    g.add_argument("--reorder", type=_fraction("--reorder"), default=0.0,
                   help="fraction of samples held back by --reorder-delay (later ones overtake them)")
    g.add_argument("--reorder-delay", type=_seconds("--reorder-delay"), default=0.01)
    g.add_argument("--exchange-period", type=_seconds("--exchange-period"), default=0.0, metavar="S",
                   help="neighbour data refreshed every period and held between (0: every tick)")
    g.add_argument("--impair-link", action="append", default=[], metavar="SRC:DST", type=_edge,
                   help="apply the impairment only on these links (repeatable; default: every link)")
    g.add_argument("--seed", type=_seed("--seed"), default=0, help="seed of the impairments")


LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def _log_level(s: str) -> str:
    if s.upper() not in LOG_LEVELS:
        raise argparse.ArgumentTypeError(f"--log-level: expected one of {', '.join(LOG_LEVELS)}, got {s!r}")
    return s.upper()


def _seed(name: str) -> Any:
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a non-negative integer, got {s!r}") from None
        if not 0 <= v < 2**63:
            raise argparse.ArgumentTypeError(f"{name}: expected a non-negative integer below 2**63, got {s}")
        return v

    return parse


def _id_list(flag: str, text: str) -> list[int]:
    """Comma-separated agent ids, each once."""
    try:
        ids = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise TvfError(f"{flag}: expected comma-separated integer ids, got {text!r}") from None
    if len(set(ids)) != len(ids):
        raise TvfError(f"{flag}: expected each id once, got {text!r}")
    return ids


def _check_followers(flag: str, ids: Sequence[int], sc: Any) -> None:
    fol = list(sc.graph.followers)
    bad = [i for i in ids if i not in fol]
    if bad:
        raise TvfError(f"{flag}: expected followers among {fol}, got {bad}")


def _check_run_inputs(args: argparse.Namespace, settings: Any, sc: Any) -> None:
    """What the networked commands would otherwise refuse only in their processes (or never):
    settings, link impairments on edges of the graph, the Zenoh configuration, the state folder."""
    from tvf_mesh.agents.runtime import check_settings
    from tvf_mesh.transport import zenoh_config

    check_settings(settings)
    edges = {(e.src, e.dst) for e in sc.graph.edges}
    for a, b in settings.impairment.links:
        if (a, b) not in edges:
            raise TvfError(f"--impair-link {a}:{b}: expected an edge SRC:DST of the graph, got {a} -> {b}")
    zenoh_config(settings.net)
    sd = getattr(args, "state_dir", None)
    if sd:
        _writable_dir("--state-dir", Path(sd))


def _writable_dir(flag: str, d: Path) -> None:
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / f".tvf-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise TvfError(f"{flag} {d}: expected a writable folder, got: {e.strerror or e}") from e


def _out_file(flag: str, path: str | Path) -> Path:
    """An output file path: not a folder, and its folder can be made."""
    p = Path(path)
    if p.is_dir():
        raise TvfError(f"{flag} {p}: expected a file path, got a folder")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TvfError(f"{flag} {p}: expected a file path in a folder that can be made, got: {e.strerror or e}") from e
    return p


def _seconds_signed(name: str) -> Any:
    def parse(s: str) -> float:
        neg = s.startswith("-")
        v: float = _seconds(name)(s[1:] if neg else s)
        return -v if neg else v

    return parse


def _offset_of(s: str, name: Callable[[str], Any], example: str) -> tuple[Any, float]:
    """`WHO:OFFSET` of --skew: (name(WHO), signed seconds)."""
    a, sep, b = s.partition(":")
    try:
        if not sep or not a:
            raise ValueError
        return name(a), float(_seconds_signed("--skew")(b))
    except (ValueError, argparse.ArgumentTypeError):
        raise argparse.ArgumentTypeError(f"--skew: expected {example}, got {s!r}") from None


def _skew(s: str) -> tuple[int, float]:
    who, off = _offset_of(s, int, "ID:OFFSET like 3:200ms or 3:-0.1")
    return int(who), off


def _cut(s: str) -> Any:
    from tvf_mesh.lab import parse_cut

    try:
        return parse_cut(s)
    except TvfError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _lab_skew(s: str) -> tuple[str, float]:
    who, off = _offset_of(s, str, "SERVICE:OFFSET like follower-3:200ms")
    return str(who), off


def _at_least_one(name: str) -> Any:
    return _number(name, lambda v: v >= 1, "a number >= 1")


def _edge(s: str) -> tuple[int, int]:
    a, sep, b = s.partition(":")
    try:
        if not sep:
            raise ValueError
        return int(a), int(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--impair-link: expected SRC:DST agent ids like 0:1, got {s!r}") from None


def _impairment(args: argparse.Namespace) -> Any:
    from tvf_mesh.impair import Impairment

    return Impairment(
        delay=args.delay, jitter=args.jitter, loss=args.loss, burst=args.burst, reorder=args.reorder,
        reorder_delay=args.reorder_delay, exchange_period=args.exchange_period, seed=args.seed,
        links=tuple(args.impair_link),
    )


def _run_args(p: argparse.ArgumentParser, timed: bool = True) -> None:
    p.add_argument("--gains", metavar="JSON", help="gains file (tvf design --json); default: design locally")
    p.add_argument("--rate", type=_positive("--rate"), default=200.0, help="tick rate in Hz (default 200)")
    p.add_argument("--variant", choices=["discontinuous", "continuous"], default="continuous",
                   help="z(.) variant (default continuous: the discontinuous one chatters at 1/rate)")
    p.add_argument("--wait", type=_positive("--wait"), default=30.0,
                   help="seconds to wait for in-neighbours / the epoch / awaited members")
    if timed:
        p.add_argument("--duration", type=_positive("--duration"), help="swarm seconds to run (default: until SIGINT)")
        p.add_argument("--telemetry-rate", type=_positive("--telemetry-rate"), default=50.0, metavar="HZ",
                       help="telemetry samples per second (default 50; every tick at most)")
        p.add_argument("--realtime", choices=["auto", "on", "off"], default="auto",
                       help="run the tick thread SCHED_FIFO (auto: when permitted)")
        _net_priority_arg(p, "when the tick is real-time")
        p.add_argument("--phase", type=float, default=None, metavar="F",
                       help="tick phase as a fraction of the period in [0, 0.9) (default: spread by id)")
        p.add_argument("--leader-timeout", type=_positive("--leader-timeout"), default=0.2, metavar="S",
                       help="a follower hearing the leader declares it lost when its newest sample is older than "
                            "this, and tracks the leader's model meanwhile (default 0.2 s)")
        p.add_argument("--max-clock-offset", type=_seconds("--max-clock-offset"), default=0.05, metavar="S",
                       help="a follower refuses to close the loop when its clock and the leader's differ by more "
                            "(measured from the epoch beacon; default 0.05 s)")
        p.add_argument("--clock-offset", type=_seconds_signed("--clock-offset"), default=0.0, metavar="S",
                       help="inject a clock skew: this agent's wall clock runs S ahead (testing; default 0)")
        p.add_argument("--state-dir", metavar="DIR", default=None,
                       help="keep each follower's plant state in DIR, so a restarted follower takes its plant "
                            "over (tvf swarm sets one per run)")
    p.add_argument("--log-level", type=_log_level, default="INFO", help="DEBUG, INFO, WARNING, ERROR or CRITICAL")
    _net_args(p)
    _impair_args(p, "derivative")


def _net(args: argparse.Namespace, mode: str | None = None) -> Any:
    from tvf_mesh.transport import NetConfig

    return NetConfig(mode=mode or args.mode, connect=tuple(args.connect), listen=tuple(args.listen),
                     config_file=args.zenoh_config, scouting=not args.no_scouting)


def _settings(args: argparse.Namespace) -> Any:
    from tvf_mesh.agents.runtime import RunSettings

    net = _net(args)
    members: tuple[str, ...] = ()
    if getattr(args, "await_members", None):
        members = tuple(m.strip() for m in args.await_members.split(",") if m.strip())
    return RunSettings(
        **_net_priority_given(args),
        rate=args.rate, variant=args.variant, duration=getattr(args, "duration", None), wait=args.wait,
        telemetry_rate=getattr(args, "telemetry_rate", 50.0), realtime=getattr(args, "realtime", "auto"),
        start_lead=getattr(args, "start_lead", 1.0),
        await_members=members, net=net, phase=getattr(args, "phase", None),
        compensation=args.compensation, stale=args.stale, impairment=_impairment(args),
        state_dir=getattr(args, "state_dir", None), leader_timeout=getattr(args, "leader_timeout", 0.2),
        clock_offset=getattr(args, "clock_offset", 0.0), max_clock_offset=getattr(args, "max_clock_offset", 0.05),
    )


def cmd_swarm(
    path: str, out: str, settings: Any, compare: bool, as_json: bool, row_ids: Sequence[int], per_process: int = 1,
    restarts: int = 0, gains_path: str | None = None, skews: dict[int, float] | None = None,
    launched_ns: int | None = None,
) -> int:
    from tvf_mesh.agents.launch import run_swarm
    from tvf_mesh.local import row_toml
    from tvf_mesh.topology import load_scenario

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
                    skews=skews, launched_ns=launched_ns)
    # with --json, standard output carries the report alone
    say = sys.stderr if as_json else sys.stdout
    print(f"swarm: {len(res.codes)} processes exited {sorted(set(res.codes.values()), key=str)} in {res.wall_s:.1f} s",
          file=say)
    for name, codes in res.restarted.items():
        print(f"swarm: {name} died {len(codes)} time(s) (exit {', '.join(map(str, codes))}) and was restarted", file=say)
    return _report_run("swarm", res.out, compare, as_json, res.interrupted)


def _report_run(what: str, out: Path, compare: bool, as_json: bool, interrupted: bool,
                extra: dict[str, Any] | None = None) -> int:
    """Print and write `<out>.report.json` of a finished networked run (swarm or lab); `extra`:
    what only the launcher knows (the lab's packets on the wire)."""
    say = sys.stderr if as_json else sys.stdout  # with --json, standard output carries the report alone
    print(f"run: {out}   logs: {out.parent / (out.stem + '.logs')}", file=say)
    report = out.parent / f"{out.stem}.report.json"
    try:
        m = report_metrics(str(out), compare, None)
        m.update(extra or {})
    except TvfError as e:
        if not interrupted:
            raise
        print(f"{what}: interrupted before the run had anything to report ({e})", file=sys.stderr)
        return 130
    report.write_text(_dump(m) + "\n")
    if as_json:
        print(_dump(m))
    else:
        _print_metrics(m)
        _print_network(m)
    print(f"report: {report}", file=say)
    if interrupted:
        print(f"{what}: interrupted (SIGINT/SIGTERM); every process stopped cleanly", file=sys.stderr)
        return 130
    return 0


def _accepts(ap: argparse.ArgumentParser, cmd: str, flag: str) -> bool:
    """Whether subcommand `cmd` of this CLI has option `flag` (features added by other issues)."""
    for a in ap._actions:
        if isinstance(a, argparse._SubParsersAction) and cmd in a.choices:
            return flag in a.choices[cmd]._option_string_actions
    return False


def _link(s: str) -> tuple[str, float, float, float]:
    """`NAME=DELAY[/LOSS[/JITTER]]` -> (name, delay s, loss, jitter s)."""
    name, sep, spec = s.partition("=")
    parts = spec.split("/") if sep else []
    if not name or not 1 <= len(parts) <= 3:
        raise argparse.ArgumentTypeError(f"--link: expected NAME=DELAY[/LOSS[/JITTER]] like follower-3=20ms/5%, got {s!r}")
    delay = _seconds("--link delay")(parts[0])
    loss = _fraction("--link loss")(parts[1]) if len(parts) > 1 else 0.0
    jitter = _seconds("--link jitter")(parts[2]) if len(parts) > 2 else 0.0
    return name, delay, loss, jitter


def cmd_lab(args: argparse.Namespace, ap: argparse.ArgumentParser) -> int:
    from tvf_mesh.lab import Netem, cleanup_leftovers, run_lab
    from tvf_mesh.topology import load_scenario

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
                  cuts=args.cut, skews=dict(args.skew))
    say = sys.stderr if args.json else sys.stdout  # with --json, standard output carries the report alone
    print(f"lab: {len(res.codes)} processes in namespaces {res.prefix}-* exited "
          f"{sorted(set(res.codes.values()), key=str)} in {res.wall_s:.1f} s; impairment ({res.backend}): "
          f"{json.dumps(res.impairment['hosts'])}", file=say)
    if res.packets:
        sent = sum(c["packets"] for c in res.packets.values())
        lost = sum(c["dropped"] for c in res.packets.values())
        print(f"lab: impaired links carried {sent} packets, dropped {lost} ({lost / max(sent, 1):.2%})", file=say)
    if res.protocols:
        udp = sum(c["udp"] for c in res.protocols.values())
        tcp = sum(c["tcp"] for c in res.protocols.values())
        print(f"lab: on the wire {udp} UDP packets (QUIC: streams and datagrams), {tcp} TCP", file=say)
    extra = {"lab_packets": res.packets, "lab_wire_packets": res.protocols}
    return _report_run("lab", res.out, args.compare_sim, args.json, res.interrupted, extra)


def report_metrics(path: str, compare: bool, plots: str | None) -> dict[str, Any]:
    from tvf_mesh.netreport import compare_sim, network_metrics
    from tvf_mesh.recording import read_run
    from tvf_mesh.report import make_plots, run_metrics

    run = read_run(path)
    m = run_metrics(run)
    if run.manifest.get("source") == "network":
        m.update(network_metrics(run))
        if compare:
            m.update(compare_sim(run, m))
    elif compare:
        raise TvfError(f"{path}: --compare-sim: expected a networked run (manifest source 'network'), "
                       f"got source {run.manifest.get('source')!r}")
    if plots:
        m["plots"] = [str(p) for p in make_plots(run, plots)]
    return m


def _print_network(m: dict[str, Any]) -> None:
    def f(x: Any, unit: str = "") -> str:
        return "n/a" if x is None else f"{x:.4g}{unit}"

    if "processes" not in m:
        return
    age = m.get("link_age_ms") or {}
    print(f"processes: {m['processes']}   observer delivery (lowest link): {f(m.get('observer_delivery_min'))}"
          f"   recorded fraction: {f(m.get('recorded_fraction'))}")
    print(f"start-up (command -> t = 0): {f(m.get('startup_s'), ' s')}")
    print(f"link age (receive - send): median {f(age.get('median'), ' ms')}, p99 {f(age.get('p99'), ' ms')};"
          f" tick jitter p99 {f(m.get('tick_jitter_p99_ms'), ' ms')}; deadline misses {f(m.get('deadline_miss_fraction'))}")
    if m.get("recorder_lag_max_s") is not None:  # netreport.recorder_metrics
        dropped = {k: v for k, v in (m.get("recorder_dropped") or {}).items() if v}
        print(f"recorder: worst lag {f(m['recorder_lag_max_s'], ' s')} (bound {f(m.get('recorder_lag_bound_s'), ' s')}),"
              f" queue max {m.get('recorder_queue_max')}, {f(m.get('recorder_cost_us'), ' us')} per message,"
              f" CPU {f(m.get('recorder_cpu_share'))} of a core, dropped {dropped or 'nothing'}"
              + (f"; raised while behind {m['recorder_boosts']} time(s), {f(m.get('recorder_boosted_s'), ' s')}"
                 if m.get("recorder_boosts") else ""))
        if m.get("recorder_lag_exceeded") or dropped:
            print(f"WARNING: the recorder fell behind: its lag reached {f(m['recorder_lag_max_s'], ' s')}, over the "
                  f"{f(m.get('recorder_lag_bound_s'), ' s')} a kill -9 may lose" if m.get("recorder_lag_exceeded") else
                  f"WARNING: the recorder dropped samples over its queue cap: {dropped}")
    for ln in m.get("links", []):
        a = ln.get("age_rx_ms") or {}
        t = ln.get("age_tick_ms") or {}
        print(f"  link {ln.get('src')} -> {ln.get('dst')}: received {ln.get('received')}, lost {ln.get('lost')}, "
              f"reordered {ln.get('reordered')}, delivery {f(ln.get('delivery'))}; age rx-send p50 "
              f"{f(a.get('p50'), ' ms')} p99 {f(a.get('p99'), ' ms')}; tick-sample p99 {f(t.get('p99'), ' ms')}")
    timing = m.get("agent_timing") or {}
    cpu = {a: t["tick_cpu_us"] for a, t in timing.items() if t.get("tick_cpu_us")}
    if cpu:
        worst = max(cpu, key=lambda a: cpu[a]["median"])
        print(f"tick CPU (thread time per tick): median {f(min(c['median'] for c in cpu.values()), ' us')}"
              f"-{f(cpu[worst]['median'], ' us')} over agents (highest: {worst}), p99 up to "
              f"{f(max(c['p99'] for c in cpu.values()), ' us')}; longest put "
              f"{f(max((t.get('put_max_ms') or 0.0) for t in timing.values()), ' ms')}")
    for host, b in (m.get("host_busy") or {}).items():
        print(f"host {host}: CPUs busy {100 * b['mean']:.0f} % over the run, {100 * b['max_1s']:.0f} % in its busiest second")
    ww = m.get("worst_window")
    if ww:
        why = ("the host: " + ", ".join(x for x in (
            f"steal {ww['host_steal_ms']:.0f} ms" if ww["host_steal_ms"] > 0 else "",
            f"a common stall of {ww['common_stall_ms']:.0f} ms" if ww["common_stall_ms"] > 0 else "") if x)
            if ww.get("host_explains") else "not the host (no steal, no common stall): the swarm's own")
        print(f"worst second: t = {ww['from_t']:g}-{ww['to_t']:g} s, lateness up to {f(ww['late_max_ms'], ' ms')}, "
              f"{ww['deadline_misses']} deadline misses"
              + (f", host busy {100 * ww['host_busy_fraction']:.0f} %" if ww.get("host_busy_fraction") is not None else "")
              + (f", recorder lag {f(ww.get('recorder_lag_max_s'), ' s')}" if ww.get("recorder_lag_max_s") is not None else "")
              + f"; cause: {why}")
    stalls = m.get("common_stalls") or []
    if stalls:
        print(f"common stalls (every agent behind its ticks at once, a pause of the host): {len(stalls)}, at t = "
              + ", ".join(f"{x['from_t']:.2f} s ({x['ms']:.0f} ms)" for x in stalls[:8])
              + (", ..." if len(stalls) > 8 else ""))
    clock = m.get("clock_offset_ms") or {}
    if clock:
        print("clock offset against the recorder (delay included): " + ", ".join(
            f"{a} {v:+.2f} ms" for a, v in clock.items()) + f"; spread {f(m.get('clock_offset_spread_ms'), ' ms')}")
    if m.get("rejected"):
        print(f"rejected messages by reason: {m['rejected']}")
    if "sim_tracking_error_max_last_10s" in m:
        print(f"digital twin: network {f(m.get('tracking_error_max_last_10s'))} vs simulator "
              f"{f(m.get('sim_tracking_error_max_last_10s'))} over the last 10 s (ratio {f(m.get('ratio_to_sim'))})")


def _list(name: str, unit: Any) -> Any:
    """`0,5,20,50ms` -> values; a unit written once at the end applies to every entry."""
    def parse(s: str) -> list[float]:
        parts = [x.strip() for x in s.split(",") if x.strip()]
        if not parts:
            raise argparse.ArgumentTypeError(f"{name}: expected a comma-separated list like 0,5,20ms, got {s!r}")
        tail = next((u for u in ("ms", "us", "s", "%") if parts[-1].endswith(u)
                     and parts[-1][: -len(u)].replace(".", "", 1).isdigit()), "")
        return [unit(name)(x + tail if x.replace(".", "", 1).isdigit() else x) for x in parts]

    return parse


def cmd_experiment(args: argparse.Namespace) -> int:
    import os

    from tvf_mesh import experiment as ex
    from tvf_mesh.agents.launch import load_gains
    from tvf_mesh.progress import Progress
    from tvf_mesh.topology import load_scenario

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
            runners["net"] = ex.lab_runner(args.file, args.duration, args.seed, args.tolerance)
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


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tvf", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("check", help="check the assumptions of the scenario's theorem")
    p.add_argument("file")

    p = sub.add_parser("design", help="design every gain and print the certificate")
    p.add_argument("file")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("simulate", help="centralised simulation (the digital twin)")
    p.add_argument("file")
    p.add_argument("--duration", type=_positive("--duration"))
    p.add_argument("--dt", type=_positive("--dt"))
    p.add_argument("--variant", choices=["discontinuous", "continuous"])
    p.add_argument("--out", help="write the run as MCAP")
    p.add_argument("--json", action="store_true")
    p.add_argument("--record-rate", type=_positive("--record-rate"), help="Hz of MCAP samples")
    _impair_args(p, "none")

    p = sub.add_parser("report", help="metrics and the paper's figures from a run MCAP")
    p.add_argument("file")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plots", metavar="DIR")
    p.add_argument("--compare-sim", action="store_true",
                   help="re-run the simulator with the run's settings and measured link ages/losses")

    p = sub.add_parser("recover", help="rewrite a run (truncated by a crash, or in parts written by restarted "
                                       "recorders) as one finished MCAP file")
    p.add_argument("file")
    p.add_argument("--out", default=None, help="the finished file (default <stem>.recovered.mcap beside it)")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("agent", help="run one follower (or the leader) as this process")
    p.add_argument("file")
    p.add_argument("--id", type=int, required=True, dest="agent_id")
    _run_args(p)

    p = sub.add_parser("agents", help="run several followers in this process (one shared Zenoh session)")
    p.add_argument("file")
    p.add_argument("--ids", required=True, help="comma-separated follower ids")
    _run_args(p)

    p = sub.add_parser("leader", help="run the leader: x0 under u0(t), observer w0; fixes the epoch")
    p.add_argument("file")
    p.add_argument("--await", dest="await_members", metavar="IDS",
                   help="comma-separated members (ids, 'recorder') whose tokens to await before t = 0")
    p.add_argument("--start-lead", type=_positive("--start-lead"), default=1.0,
                   help="seconds between fixing the epoch and t = 0")
    _run_args(p)

    p = sub.add_parser("record", help="record every message of the swarm to MCAP")
    p.add_argument("file")
    p.add_argument("--out", required=True)
    p.add_argument("--impairment-json", metavar="PATH",
                   help="a JSON object stored as the manifest's 'impairment' (e.g. the lab's netem profile)")
    p.add_argument("--launched-ns", type=int, metavar="NS",
                   help="wall-clock ns of the command that launched the run (tvf swarm passes it: startup_s)")
    _run_args(p, timed=False)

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
    _run_args(p)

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
                   help="tc netem, or NFQUEUE + tvf_mesh.netqueue where the kernel lacks netem (auto)")
    p.add_argument("--seed", type=_seed("--seed"), default=0, help="seed of the queue backend's jitter and loss")
    p.add_argument("--insecure", action="store_true",
                   help="QUIC without TLS, no certificates, no access control (default: QUIC with mutual TLS + an ACL "
                        "from the topology)")
    p.add_argument("--cut", type=_cut, action="append", default=[], metavar="HOST:T0:DURATION",
                   help="cut HOST's link at swarm time T0 for DURATION s (100%% loss on its egress; queue backend)")
    p.add_argument("--skew", type=_lab_skew, action="append", default=[], metavar="SERVICE:S",
                   help="inject a clock skew into an agent's service, e.g. follower-3:200ms (testing)")
    p.add_argument("--compare-sim", action="store_true", help="report against the digital twin")
    p.add_argument("--json", action="store_true")
    p.add_argument("--cleanup", action="store_true",
                   help="delete leftover tvflab-* namespaces of labs that no longer run, then exit")

    p = sub.add_parser("export-row", help="write one follower's single-agent topology file")
    p.add_argument("file")
    p.add_argument("--id", type=int, required=True, dest="agent_id")
    p.add_argument("--out", help="default: stdout")

    p = sub.add_parser("demo", help="Example 1: networked swarm + report vs its twin, then the paper's figures")
    p.add_argument("--out-dir", default="runs/example1")
    p.add_argument("--duration", type=_positive("--duration"), help="swarm seconds (default 40)")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        if args.cmd == "check":
            return cmd_check(args.file)
        if args.cmd == "design":
            return cmd_design(args.file, args.json)
        if args.cmd == "simulate":
            s = simulate_cmd(args.file, args.duration, args.dt, args.variant, args.out, _impairment(args),
                             args.record_rate, args.compensation, args.stale)
            if args.json:
                print(_dump(s))
            else:
                _print_metrics(s)
                imp = {k: v for k, v in s["link"].items() if v and k not in ("seed", "reorder_delay", "burst")}
                print(f"links: {imp or 'ideal exchange'}; compensation: {s['compensation']}")
                print(f"wall: {s['wall_s']:.2f} s" + (f"; run: {s['out']}" if "out" in s else ""))
            return 0
        if args.cmd == "report":
            return cmd_report(args.file, args.json, args.plots, args.compare_sim)
        if args.cmd == "recover":
            from tvf_mesh.recording import recover

            src = Path(args.file)
            res = recover(src, args.out or src.with_name(f"{src.stem}.recovered{src.suffix}"))
            if args.json:
                print(_dump(res))
            else:
                for f in res["files"]:
                    state = "complete" if f["complete"] else "truncated: " + "; ".join(f["problems"])
                    print(f"{f['file']}: {f['messages']} messages ({state})")
                print(f"recovered {res['messages']} messages into {res['out']}")
            return 0
        if args.cmd == "agents":
            from tvf_mesh.agents import launch as _launch
            from tvf_mesh.topology import load_scenario

            ids = _id_list("--ids", args.ids)
            if not ids:
                raise TvfError(f"--ids: expected at least one follower id, got {args.ids!r}")
            sc = load_scenario(args.file)
            _check_followers("--ids", ids, sc)
            st = _settings(args)
            _check_run_inputs(args, st, sc)
            return _launch.cmd_agents(args.file, ids, args.gains, st)
        if args.cmd == "router":
            from tvf_mesh.router import run_router  # light: nothing of the agents' (a restart's start-up)

            return run_router(_net(args, "router"), _net_priority_given(args).get("net_priority", DEFAULT_NET_PRIORITY))
        if args.cmd in ("agent", "leader", "record"):
            from tvf_mesh.agents import launch
            from tvf_mesh.topology import load_scenario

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
            return launch.cmd_record(args.file, args.out, args.gains, st, args.impairment_json, args.launched_ns)
        if args.cmd == "swarm":
            from tvf_mesh.topology import load_scenario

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
                             args.restart, args.gains, skews, command_time_ns())
        if args.cmd == "export-row":
            from tvf_mesh.local import row_toml
            from tvf_mesh.topology import load_scenario

            text = row_toml(load_scenario(args.file), args.agent_id)
            if args.out:
                o = _out_file("--out", args.out)
                try:
                    o.write_text(text)
                except OSError as e:
                    raise TvfError(f"--out {o}: expected a writable file, got: {e.strerror or e}") from e
            else:
                print(text, end="")
            return 0
        if args.cmd == "demo":
            return cmd_demo(args.out_dir, args.duration)
        if args.cmd == "compose":
            from tvf_mesh.deploy import write_compose

            _out_file("--out", args.out)
            try:
                written = write_compose(args.file, args.out, args.duration, secure=not args.insecure)
            except OSError as e:
                raise TvfError(f"--out {args.out}: expected a writable place for the compose file and deploy/, "
                               f"got: {e}") from e
            for f in written:
                print(f"wrote {f}")
            return 0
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


if __name__ == "__main__":
    raise SystemExit(main())
