"""Argument types (durations, fractions, ids, links) and the option groups the commands share
(network, impairment, run settings), with what they build from parsed arguments."""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from tvf_mesh.errors import TvfError
from tvf_mesh.net.sched import DEFAULT_NET_PRIORITY, TICK_PRIORITY, net_priority_problem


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
    g.add_argument("--adaptation", choices=["paper", "leakage", "deadzone", "projection"], default=None,
                   help="adaptive law of c_i (default: projection with compensation, the paper's without; "
                        "docs/delay.md)")
    g.add_argument("--adaptation-delay", type=_seconds("--adaptation-delay"), default=None, metavar="S",
                   help="age of neighbour data the law is sized for (default: --delay + --jitter + half a period)")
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
    from tvf_mesh.net.transport import zenoh_config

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


def _write_out(flag: str, path: str | Path, text: str) -> Path:
    """Write ``text`` to an output file (:func:`_out_file`'s checks); TvfError naming the OS error."""
    o = _out_file(flag, path)
    try:
        o.write_text(text)
    except OSError as e:
        raise TvfError(f"{flag} {o}: expected a writable file, got: {e.strerror or e}") from e
    return o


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
    from tvf_mesh.deploy.lab import parse_cut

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
    from tvf_mesh.protocols.impair import Impairment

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
        p.add_argument("--linger", type=_seconds("--linger"), default=0.5, metavar="S",
                       help="seconds the session stays open after the final statistics, for a lossy link to "
                            "retransmit them (default 0.5; the lab sets 3 where its hosts lose packets)")
        p.add_argument("--clock-offset", type=_seconds_signed("--clock-offset"), default=0.0, metavar="S",
                       help="inject a clock skew: this agent's wall clock runs S ahead (testing; default 0)")
        p.add_argument("--state-dir", metavar="DIR", default=None,
                       help="keep each follower's plant state in DIR, so a restarted follower takes its plant "
                            "over (tvf swarm sets one per run)")
    p.add_argument("--log-level", type=_log_level, default="INFO", help="DEBUG, INFO, WARNING, ERROR or CRITICAL")
    _net_args(p)
    _impair_args(p, "derivative")


def _net(args: argparse.Namespace, mode: str | None = None) -> Any:
    from tvf_mesh.net.transport import NetConfig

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
        adaptation=args.adaptation, adaptation_delay=args.adaptation_delay,
        state_dir=getattr(args, "state_dir", None), leader_timeout=getattr(args, "leader_timeout", 0.2),
        clock_offset=getattr(args, "clock_offset", 0.0), max_clock_offset=getattr(args, "max_clock_offset", 0.05),
        linger=getattr(args, "linger", 0.5),
        live=getattr(args, "live", None),
    )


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
