"""Fuzzing `tvf` flags: every subcommand, every flag its --help lists, with bad values (non-numbers for
numeric flags; negative, zero, NaN and infinite rates, durations and probabilities; unknown ids and
choices; missing files, directories and garbage where files are expected; missing required flags and
unknown ones), called in-process through `tvf_mesh.cli.main` (tests/system/test_cli.py runs the same
entry point as `python -m tvf_mesh.cli`).

Every case must be refused during argument and input validation: exit status 2, no exception out of
main (a traceback for a user), no "Traceback" on stderr, and one error line, the last on stderr,
`tvf <cmd>: error: ...`, that names the flag (or the bad value) and says what was expected and what
was found (`expected ..., got ...`, or argparse's own "invalid choice: 'x' (choose from ...)",
"invalid int value: 'x'", "the following arguments are required: --id", "unrecognized arguments: ...").

Nothing runs: the places where each command starts its work are replaced by a sentinel that stops
the call, so a case that gets through validation is reported as "accepted" instead of starting
anything. The agents (agent, agents, leader) are built for real on a stand-in Zenoh session (their
settings, impairment samplers and state files are checked as at a real start; the session's config
is built and checked by tvf_mesh.net.transport.zenoh_config) and stopped before their first tick; the
recorder and the router stop where they would open their session (after the config check); the swarm
before it spawns processes; the simulator at its first link sampler; the experiment before its grid;
the lab before it makes namespaces; compose before it makes certificates. Each base command line (no
bad value) is checked to reach its sentinel first. Gains are designed once per
topology, and the topologies are the shipped ones cut to 2 s at dt = 0.01 (see test_fuzz_topology.py).

Defects found in files this change may not touch (cli.py, agents/, recording.py, report.py, wire.py)
are listed in KNOWN_FINDINGS: those cases are asserted to still fail, so a fix must empty the list.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import random
import re
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any
from unittest import mock

import pytest

import tvf_mesh.agents.launch as launch
import tvf_mesh.agents.recorder as recorder
import tvf_mesh.agents.runtime as runtime
import tvf_mesh.cli as cli
import tvf_mesh.deploy.experiment as experiment
import tvf_mesh.deploy.lab as lab
import tvf_mesh.deploy.security as security
import tvf_mesh.model.design as design_mod
import tvf_mesh.net.transport as transport
import tvf_mesh.protocols.impair as impair
from tests.conftest import TOPOLOGIES
from tests.unit.test_fuzz_topology import short_horizon_text

pytestmark = pytest.mark.timeout(240)

CASES = 4000
SEED = 20261216

# ---------------------------------------------------------------- known findings
# (command, flag, value) -> what happens now. Defects in files this change may not edit; each entry
# is asserted to still fail as described, so fixing one makes this test fail until it is removed.


def _findings(*groups: tuple[tuple[str, ...], str, tuple[str, ...], str]) -> dict[tuple[str, str, str], str]:
    return {(c, flag, v): what for cmds, flag, values, what in groups for c in cmds for v in values}


NETWORKED = ("agent", "agents", "leader", "record", "swarm")
# The first run of this fuzz found 115 failing combinations (tracebacks for a negative --seed and a
# non-integer --row-only; flags accepted and refused only by spawned processes, or never; messages
# without the flag or expected/got); all fixed in cli.py, launch.py and recording.py.
KNOWN_FINDINGS: dict[tuple[str, str, str], str] = _findings()


# ---------------------------------------------------------------- the sandbox


class ReachedWork(BaseException):
    """A case got through validation to where the command starts its work (BaseException: no
    `except Exception` in the code under test swallows it)."""


def _stop(what: str) -> Callable[..., Any]:
    def stop(*_a: Any, **_k: Any) -> Any:
        raise ReachedWork(what)

    return stop


def _stop_at_session(what: str) -> Callable[..., Any]:
    """run_recorder(scenario, gains, out, settings, ...): stop where its session opens."""

    def stop(_sc: Any, _g: Any, _out: Any, settings: Any, *_a: Any, **_k: Any) -> Any:
        transport.zenoh_config(settings.net)
        raise ReachedWork(what)

    return stop


def _then_stop(real: Callable[..., Any], what: str) -> Callable[..., Any]:
    """Run the real (cheap, validating) step, then stop before the work that follows it."""

    def step(*a: Any, **k: Any) -> Any:
        real(*a, **k)
        raise ReachedWork(what)

    return step


@dataclass(frozen=True)
class Files:
    ex1: str  # example1 (leader, bounded input), 2 s
    ex2: str  # example2 (unicycle)
    leaderless: str  # directed_stabilization
    undirected: str  # undirected_tracking (cannot run networked)
    bad: dict[str, str]  # symbolic name -> path of a bad file or folder
    out: Path  # a folder for outputs


@pytest.fixture
def sandbox(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Files:
    def fast(name: str) -> str:
        p = tmp_path / f"{name}.toml"
        p.write_text(short_horizon_text((TOPOLOGIES / f"{name}.toml").read_text()))
        return str(p)

    ex1 = fast("example1")
    bad_dir = tmp_path / "a_folder"
    bad_dir.mkdir()
    (tmp_path / "not_a_folder").write_text("x")
    bad: dict[str, str] = {
        "<missing>": str(tmp_path / "missing.toml"),
        "<folder>": str(bad_dir),
        "<empty>": str(tmp_path / "empty.toml"),
        "<binary>": str(tmp_path / "binary.toml"),
        "<bad toml>": str(tmp_path / "syntax.toml"),
        "<bad field>": str(tmp_path / "field.toml"),
        "<json list>": str(tmp_path / "list.json"),
        "<not json>": str(tmp_path / "text.json"),
        "<under a file>": str(tmp_path / "not_a_folder" / "x.mcap"),
        "<in /proc>": "/proc/tvf-fuzz/x.mcap",
    }
    Path(bad["<empty>"]).write_text("")
    Path(bad["<binary>"]).write_bytes(bytes(range(256)) * 4)
    Path(bad["<bad toml>"]).write_text(Path(ex1).read_text().replace("[agents]", "[agents", 1))
    Path(bad["<bad field>"]).write_text(Path(ex1).read_text().replace("beta = 4.0", "beta = -4.0", 1))
    Path(bad["<json list>"]).write_text("[1, 2]")
    Path(bad["<not json>"]).write_text("{gains: nope")
    out = tmp_path / "out"
    out.mkdir()
    monkeypatch.chdir(tmp_path)  # default output paths (runs/..., docker-compose.yml) land here

    # design once per topology; one parser for every case (main builds one per call: 9 ms)
    real_design = design_mod.design
    designed: dict[str, Any] = {}

    def design(sc: Any) -> Any:
        if sc.source_text not in designed:
            designed[sc.source_text] = real_design(sc)
        return designed[sc.source_text]

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    monkeypatch.setattr(design_mod, "design", design)
    monkeypatch.setattr(launch, "design", design, raising=False)
    # where the commands start their work
    def stand_in_session(net: Any) -> Any:
        transport.zenoh_config(net)  # what open_session does before zenoh.open
        return mock.MagicMock(name="zenoh.Session")

    monkeypatch.setattr(runtime, "open_session", stand_in_session)  # agents: built for real ...
    monkeypatch.setattr(runtime, "make_realtime", _stop("agent built"))  # ... stopped before they tick
    for cls in (runtime.Follower, runtime.Leader):  # nothing ran: no final statistics, no 0.5 s linger
        monkeypatch.setattr(cls, "shutdown", lambda self: None)
    monkeypatch.setattr(recorder, "run_recorder", _stop_at_session("recorder"))
    monkeypatch.setattr(transport, "open_session", _then_stop(transport.zenoh_config, "session"))  # router
    monkeypatch.setattr(launch, "warm_compiled", lambda *a, **k: None)
    monkeypatch.setattr(launch, "swarm_children", _stop("swarm processes"))
    monkeypatch.setattr(impair.Impairment, "sampler", _then_stop(impair.Impairment.sampler, "simulation"))
    monkeypatch.setattr(experiment, "run_grid", _stop("experiment grid"))
    monkeypatch.setattr(lab, "require_root", lambda: None)  # the same cases whoever runs the test
    monkeypatch.setattr(lab, "impairments", _then_stop(lab.impairments, "lab namespaces"))
    monkeypatch.setattr(lab, "cleanup_leftovers", _stop("lab cleanup"))
    monkeypatch.setattr(security, "make_certs", _stop("compose certificates"))
    monkeypatch.setattr(cli, "cmd_demo", _stop("demo"))
    return Files(ex1, fast("example2"), fast("directed_stabilization"), fast("undirected_tracking"), bad, out)


@dataclass
class Outcome:
    code: int | str  # exit status, "accepted: <where>" or "<Exception>"
    out: str
    err: str
    seconds: float


def run(argv: list[str]) -> Outcome:
    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    code: int | str
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main(argv)
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 2 if e.code else 0
        except ReachedWork as e:
            code = f"accepted: {e}"
        except Exception as e:  # a user would see a traceback
            code = f"{type(e).__name__}: {e}"
    return Outcome(code, out.getvalue(), err.getvalue(), time.perf_counter() - t0)


# ---------------------------------------------------------------- flags and bad values


@cache
def subcommands() -> dict[str, argparse.ArgumentParser]:
    ap = cli.build_parser()
    (sub,) = [a for a in ap._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def help_flags(cmd: str) -> set[str]:
    """The flags `tvf <cmd> --help` lists (hidden ones are not a user's interface)."""
    o = run([cmd, "--help"])
    assert o.code == 0, o
    return set(re.findall(r"(?m)^  (?:-\w, )?(--[a-z][a-z0-9-]*)", o.out)) - {"--help"}


def kind(action: argparse.Action) -> str:
    if isinstance(action, argparse._StoreTrueAction):
        return "switch"
    if action.choices is not None:
        return "choice"
    t = getattr(action.type, "__qualname__", "") if action.type is not None else "str"
    for k in ("_number", "_seconds", "_fraction", "_list", "_edge", "_link", "_net_priority"):
        if t.startswith(k):
            return k[1:]
    return {"int": "int", "float": "float"}.get(t, "str" if action.type is None else t)


# values argparse's type must refuse (each is checked against the type before use)
TYPE_BAD: dict[str, list[str]] = {
    "number": ["abc", "", "nan", "NaN", "inf", "-inf", "-1", "0", "-0", "1e999", "-1e999", "0x10", "5s", "1,5",
               "one", "1e", ".", "0.5"],
    "seconds": ["abc", "-1", "-5ms", "nan", "inf", "infms", "5 parsecs", "1e999", "ms", "", "1h", "--1s", "5mss",
                "-0.001s", "nan ms"],
    "fraction": ["1", "1.5", "100%", "120%", "-0.1", "-5%", "nan", "abc", "", "%", "inf", "1e999", "0.5.5"],
    "list": ["", ",", "0,fast", "0,-5ms", "nan", "1,2,x%", ",,", "5ms,abc", "-1", "200%"],
    "edge": ["1-2", "a:b", "1:", ":2", "", "1:2:3", "x", "1.5:2", "1;2"],
    "link": ["x", "=20ms", "a=", "a=1/2/3/4", "a=fast", "a=5ms/120%", "a=5ms/5%/x", "follower-1", "a=-1ms"],
    "int": ["x", "1.5", "", "1e3", "0x10", "one", "nan"],
    "float": ["x", "", "one", "1,5"],
    "net_priority": ["x", "", "1.5", "10", "-1", "99", "nan", "5x"],
}
# values the type accepts but the command must refuse, by (kind or flag)
SEMANTIC_BAD: dict[str, list[str]] = {
    "edge": ["99:98", "1:1", "-1:2", "2:1", "0:0"],
    "link": ["nobody=20ms", "follower-99=5ms"],
    "--phase": ["-0.1", "0.9", "1", "nan", "inf", "-inf"],
    "--rate": ["0.5", "5001", "1e6"],
    "--seed": ["-1", "-9999999999"],
    "--id": ["99", "-1", "1000000"],
    "--per-process": ["0", "-1"],
    "--restart": ["-1"],
    "--repeat": ["0", "-1"],
    "--ids": ["1,x", "", ",", "99", "1,1", "-1", "x"],
    "--row-only": ["x", "99", "1,x", "0"],
    "--await": ["99", "1,x"],
    "--log-level": ["LOUD", "", "42x"],
    "--exchange-period": ["7ms", "0.0015"],
    "--dt": ["3"],  # > the 2 s duration
    "--connect": ["nonsense", "tcp/", ""],
    "--listen": ["nonsense", "tcp/", ""],
}
FILE_FLAGS = {  # flag -> symbolic bad files
    "--gains": ["<missing>", "<folder>", "<empty>", "<json list>", "<not json>", "<binary>"],
    "--zenoh-config": ["<missing>", "<folder>", "<binary>"],
    "--impairment-json": ["<missing>", "<folder>", "<json list>", "<not json>"],
    "--state-dir": ["<empty>", "<in /proc>"],
}
OUT_FLAGS = {"record", "swarm", "compose", "export-row", "lab"}  # --out refused before any work
OUT_BAD = ["<folder>", "<under a file>", "<in /proc>"]
TOPOLOGY_BAD = ["<missing>", "<folder>", "<empty>", "<binary>", "<bad toml>", "<bad field>"]
RUN_BAD = ["<missing>", "<folder>", "<empty>", "<binary>", "<bad toml>"]  # report / recover inputs
SKIP = {  # flags whose values are checked by the work itself, not by validation
    "--plots",  # report: needs a valid run first
    "--out-dir",  # demo: replaced by the sentinel
    "--cleanup",  # lab: deletes namespaces
}


UNUSED = {"leader": {"--state-dir", "--seed"}}  # the leader keeps no plant file and receives nothing


def base_argv(cmd: str, f: Files) -> list[str] | None:
    o = str(f.out)
    return {
        "check": ["check", f.ex1],
        "design": ["design", f.ex1],
        "simulate": ["simulate", f.ex1],
        "agent": ["agent", f.ex1, "--id", "1"],
        "agents": ["agents", f.ex1, "--ids", "1,2"],
        "leader": ["leader", f.ex1],
        "record": ["record", f.ex1, "--out", f"{o}/rec.mcap"],
        "router": ["router"],
        "swarm": ["swarm", f.ex1, "--duration", "1", "--out", f"{o}/swarm.mcap"],
        "compose": ["compose", f.ex1, "--out", f"{o}/compose/docker-compose.yml"],
        "experiment": ["experiment", f.ex1, "--out", f"{o}/exp"],
        "lab": ["lab", f.ex1, "--duration", "1", "--out", f"{o}/lab.mcap"],
        "export-row": ["export-row", f.ex1, "--id", "1", "--out", f"{o}/row.toml"],
        "demo": ["demo"],
    }.get(cmd)


@dataclass(frozen=True)
class Case:
    cmd: str
    argv: tuple[str, ...]
    flag: str  # the bad flag ("FILE" for the positional)
    value: str  # its bad value as written in KNOWN_FINDINGS (symbolic for files)
    family: str  # type, semantic, file, out, required, unknown, switch


def _with(argv: list[str], flag: str, value: str | None) -> list[str]:
    """argv with `flag value` set (replacing a value already there); value None drops the flag."""
    out = list(argv)
    if flag in out:
        i = out.index(flag)
        del out[i : i + 2]
    return out if value is None else [*out, flag, value]


def cases(f: Files, r: random.Random) -> list[Case]:
    """Every (subcommand, flag, bad value) combination, in a seeded order, each with 0-2 valid flags
    at their default values mixed in."""
    pool: list[Case] = []
    for cmd, p in subcommands().items():
        base = base_argv(cmd, f)
        listed = help_flags(cmd)
        actions = {s: a for a in p._actions for s in a.option_strings if s.startswith("--")}
        assert listed <= set(actions), (cmd, listed - set(actions))
        files = RUN_BAD if cmd in ("report", "recover") else TOPOLOGY_BAD
        if any(not a.option_strings and a.dest == "file" for a in p._actions):
            for v in files:
                argv = [cmd, f.bad[v], *(base[2:] if base else [])]
                pool.append(Case(cmd, tuple(argv), "FILE", v, "file"))
        if base is None:  # report, recover: no valid run to hang flags on
            continue
        if cmd in ("leader", "agent", "agents", "swarm"):
            sem = {"leader": f.leaderless, "agent": f.undirected, "agents": f.undirected, "swarm": f.undirected}[cmd]
            pool.append(Case(cmd, (cmd, sem, *base[2:]), "FILE", f"<{Path(sem).stem}>", "semantic"))
        pool.append(Case(cmd, (*base, "--bogus-flag", "1"), "--bogus-flag", "1", "unknown"))
        for flag in sorted(listed - SKIP - UNUSED.get(cmd, set())):
            a = actions[flag]
            k = kind(a)
            if a.required:
                pool.append(Case(cmd, tuple(_with(base, flag, None)), flag, "<omitted>", "required"))
            if k == "switch":
                pool.append(Case(cmd, (*base, f"{flag}=yes"), flag, "=yes", "switch"))
                continue
            values: list[tuple[str, str]] = []
            if k == "choice":
                ch = [str(c) for c in a.choices or ()]
                values += [(v, "type") for v in ("", "xyz", ch[0].upper(), ch[0] + " ", ",".join(ch[:2]))]
            for v in TYPE_BAD.get(k, []):
                try:
                    a.type(v)  # type: ignore[misc]
                except (argparse.ArgumentTypeError, ValueError, TypeError):
                    values.append((v, "type"))
            values += [(v, "semantic") for v in SEMANTIC_BAD.get(flag, SEMANTIC_BAD.get(k, []))]
            if flag == "--compensation" and k == "str":  # experiment (a list) and lab (one mode)
                values += [(v, "semantic") for v in ("kalman", "none,kalman", "", ",")]
            if flag == "--out" and cmd in OUT_FLAGS:
                values += [(v, "out") for v in OUT_BAD]
            for v, fam in values:
                argv = _with(base, flag, f.bad[v] if fam == "out" else v)
                if flag == "--seed" and "--loss" in actions:  # the seed matters once links are impaired
                    argv += ["--loss", "10%"]
                pool.append(Case(cmd, tuple(argv), flag, v, fam))
            for v in FILE_FLAGS.get(flag, []):
                argv = _with(base, flag, f.bad[v])
                if flag == "--zenoh-config":
                    argv += ["--mode", "client"]
                pool.append(Case(cmd, tuple(argv), flag, v, "file"))
    extras = {cmd: [(s, str(a.default)) for s, a in
                    ((s, a) for a in p._actions for s in a.option_strings if s.startswith("--"))
                    if kind(a) in ("number", "seconds", "fraction", "int", "choice") and a.default is not None
                    and a.help != argparse.SUPPRESS and not isinstance(a.default, list)]
              for cmd, p in subcommands().items()}
    with_file = {cmd for cmd, p in subcommands().items() if any(a.dest == "file" for a in p._actions)}
    out: list[Case] = []
    for i in range(CASES):
        c = pool[i] if i < len(pool) else r.choice(pool)  # every combination once, then seeded repeats
        argv = list(c.argv)
        for flag, default in r.sample(extras[c.cmd], min(len(extras[c.cmd]), r.choice((0, 0, 1, 2)))):
            if flag != c.flag and flag not in argv and c.family != "required":
                at = 2 if c.cmd in with_file else 1
                argv[at:at] = [flag, default]  # after the subcommand and its file
        out.append(Case(c.cmd, tuple(argv), c.flag, c.value, c.family))
    return out


# ---------------------------------------------------------------- checks

ARGPARSE_FORMS = (
    r"invalid choice: '.*' \(choose from ", r"invalid int value: '.*'", r"invalid float value: '.*'",
    r"expected one argument", r"the following arguments are required: ", r"unrecognized arguments: ",
    r"ignored explicit argument '.*'",
)


def problems(c: Case, o: Outcome, f: Files) -> list[str]:
    if isinstance(o.code, str):
        return [o.code]  # accepted, or an exception out of main
    out: list[str] = []
    if o.code != 2:
        out.append(f"exit status {o.code}")
    if "Traceback" in o.err:
        out.append("a traceback on stderr")
    lines = [ln for ln in o.err.splitlines() if ln.strip()]
    usage = bool(lines) and lines[0].startswith("usage:")
    errs = [ln for ln in lines if ": error: " in ln]
    if len(errs) != 1 or lines[-1] != errs[0] or (not usage and len(lines) != 1):
        out.append(f"not one error line on stderr: {lines[-3:]!r}")
        return out
    line = errs[0]
    # argparse's top-level parser reports unknown flags of every subcommand as "tvf: error: ..."
    if not (line.startswith(f"tvf {c.cmd}: error: ") or line.startswith("tvf: error: unrecognized arguments: ")):
        out.append(f"error line does not start with 'tvf {c.cmd}: error: '")
    shown = f.bad.get(c.value, c.value)
    edge = re.fullmatch(r"(-?\d+):(-?\d+)", c.value)
    named = (
        (c.flag != "FILE" and re.search(rf"(?<![\w-])(?:--)?{re.escape(c.flag.lstrip('-'))}(?![\w-])", line) is not None)
        or (c.family in ("file", "out", "semantic", "type") and len(shown) > 1 and shown in line)
        or (edge is not None and f"{edge[1]} -> {edge[2]}" in line)
        or (c.flag == "FILE" and any(p in line for p in (f.ex1, f.ex2, f.leaderless, f.undirected)))
    )
    if not named:
        out.append("does not name the flag or the value")
    if not (re.search(r"\bexpected\b.*\bgot\b", line) or any(re.search(p, line) for p in ARGPARSE_FORMS)):
        out.append("does not say what was expected and what was found")
    return out


def _key(c: Case) -> tuple[str, str, str]:
    return (c.cmd, c.flag, c.value)


# ---------------------------------------------------------------- the test


def test_bad_flags_refused_with_one_clear_line(sandbox: Files, capsys: pytest.CaptureFixture[str]) -> None:
    f = sandbox
    for cmd in subcommands():  # the base command lines are valid: they reach their sentinel (or finish)
        base = base_argv(cmd, f)
        if base is not None:
            o = run(base)
            assert o.code == 0 or str(o.code).startswith("accepted"), (base, o.code, o.err[-500:])
    r = random.Random(SEED)
    outcomes: Counter[str] = Counter()
    by_cmd: Counter[str] = Counter()
    families: Counter[str] = Counter()
    failing: dict[tuple[str, str, str], str] = {}
    examples: dict[tuple[str, str, str], tuple[str, ...]] = {}
    seconds: Counter[str] = Counter()
    slowest = (0.0, ("",))
    t0 = time.perf_counter()
    n = 0
    todo = cases(f, r)
    for c in todo:
        n += 1
        by_cmd[c.cmd] += 1
        families[c.family] += 1
        o = run(list(c.argv))
        seconds[c.cmd] += o.seconds
        slowest = max(slowest, (o.seconds, c.argv))
        probs = problems(c, o, f)
        if isinstance(o.code, str):
            outcomes["accepted" if o.code.startswith("accepted") else "exception"] += 1
        elif o.code == 2:
            outcomes["argparse" if o.err.lstrip().startswith("usage:") else "command"] += 1
        else:
            outcomes[f"exit {o.code}"] += 1
        if probs:
            failing.setdefault(_key(c), "; ".join(probs) + (f" [{o.err.strip().splitlines()[-1][:200]}]"
                                                             if o.err.strip() and not isinstance(o.code, str) else ""))
            examples.setdefault(_key(c), c.argv)
    wall = time.perf_counter() - t0
    new = {k: v for k, v in failing.items() if k not in KNOWN_FINDINGS}
    fixed = sorted(set(KNOWN_FINDINGS) - set(failing))
    with capsys.disabled():
        print(f"\ncli fuzz: {n} command lines tried in {wall:.1f} s ({len({_key(c) for c in todo})} distinct "
              f"command/flag/value combinations) by subcommand {dict(sorted(by_cmd.items()))}, by family "
              f"{dict(families)}; outcomes {dict(outcomes)}; failing combinations {len(failing)} "
              f"({len(failing) - len(new)} known findings, {len(new)} new); seconds by subcommand "
              f"{ {k: round(v, 1) for k, v in seconds.most_common()} }; slowest {slowest[0]:.2f} s: {slowest[1][:3]}")
        for k, v in sorted(new.items()):
            print(f"   NEW {k}: {v}\n       argv: {' '.join(examples[k])}")
    assert n >= 3000
    assert new == {}, f"{len(new)} new failing combinations (printed above)"
    assert fixed == [], f"fixed, remove from KNOWN_FINDINGS: {fixed}"
    assert outcomes["argparse"] > 1000 and outcomes["command"] > 300
