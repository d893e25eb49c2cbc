"""Fuzzing the topology loader with 10 000 malformed files derived from the shipped topologies: every
rejection is a TopologyError (ExpressionError included) with a one-line message that names the file
and the field and says what was expected and what was found; nothing else escapes; every accepted
mutant parses to finite arrays and goes through the assumption checks without an exception.

A seeded generator (as in test_fuzz_wire.py: hypothesis takes minutes for this many examples) starts
from each file in topologies/ with its horizon cut to 2 s at dt = 0.01 (the loader evaluates every
expression on a grid of step min(dt, 0.01) over the whole run: 40-200 ms a file at the shipped
120-200 s and 1 ms, 1-2 ms at 2 s) and applies one to three mutations from these families:

* text: truncation, bit flips and inserted bytes (through a file, so invalid UTF-8 is read too),
  deleted, duplicated, swapped and garbage lines, arrays/inline tables nested thousands deep;
* structure: missing and unknown tables and keys, a table replaced by a value, any value replaced by
  one of every TOML type (strings, booleans, huge and negative integers, NaN/Inf, dates, arrays,
  tables);
* fields: bad agent ids (duplicate, negative, huge, non-integer, the leader's), edges to unknown agents,
  self loops, duplicate edges, bad weights (NaN, Inf, negative, zero, huge, strings), matrices of the
  wrong shape or with non-finite entries, non-finite and out-of-range numbers anywhere, bad expressions
  in the shape and the leader input (syntax errors, unknown names, forbidden constructs such as
  __import__ and attribute access, huge exponents and literals, division by zero), wrong lengths of
  components, phases, u0, poles, weights, initial conditions and segment averages, bad segments, bad
  distributions and poles, extreme horizons.
"""

from __future__ import annotations

import copy
import datetime
import math
import random
import re
import tomllib
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w

from tvf_mesh.errors import DesignError, TopologyError
from tvf_mesh.model.checks import check_assumptions
from tvf_mesh.model.scenario import Scenario
from tvf_mesh.model.shapes import fit_k1
from tvf_mesh.model.topology import PRESETS, load_scenario, parse_scenario, validation_grid

pytestmark = pytest.mark.timeout(120)

INPUTS = 10_000
SEED = 20261215
ROOT = Path(__file__).resolve().parents[2]
TOPOLOGIES = sorted((ROOT / "topologies").glob("*.toml"))

NAN, INF = float("nan"), float("inf")
JUNK: list[Any] = [
    "", "x", "1.0", "nan", "zero", "__import__('os')", True, False, 0, -1, 1, 7, 2**31, 2**63 - 1, -(2**63),
    2**70, 0.0, -0.0, -1.5, 0.5, 1e308, 1.7976931348623157e308, 5e-324, NAN, INF, -INF, [], [1], [1.0, "a"],
    [[1, 2], [3]], [[NAN]], {}, {"a": 1}, {"distribution": "uniform"}, datetime.date(2026, 12, 15),
    datetime.time(12, 0), datetime.datetime(2026, 12, 15, 1, 2, 3),
]
EXTREME: list[Any] = [NAN, INF, -INF, -1, -1.0, 0, 0.0, -0.0, 1e308, -1e308, 5e-324, 1e-300, 2**63 - 1,
                      -(2**63), 2**70, 1e300, 0.5, 3, True]
BAD_IDS: list[Any] = [-1, -(2**63), 2**63 - 1, 2**70, 1.0, 1.5, NAN, "1", "a", True, False, [1], {"id": 1}, None]
BAD_WEIGHTS: list[Any] = [NAN, INF, -INF, -1.0, 0, 0.0, -0.0, -(2**63), "1.0", "one", True, [1.0], {}, 1e308,
                          1.7976931348623157e308, 5e-324]
BAD_EXPRESSIONS: list[str] = [
    # syntax
    "sin(", "1 +", "**2", "t t", ")", "(t", "1..2", "t = 1", "import os", "lambda", "def f(): 1", "t;t", "\\",
    "\x00", "1\x00", "t\n+1", "#", "`t`", "$t", "t!", "", "   ", "\t",
    # names and functions
    "foo", "x*t", "phi", "k", "T", "Sin(t)", "sine(t)", "pi()", "sin", "sin(t, t)", "atan2(t)", "clip(t)",
    "where(t, 1)", "sin()", "open('x')", "eval('1')", "exec('1')", "print(t)", "globals()", "np.sin(t)",
    "math.pi", "sin(x=t)", "sin(*t)", "max(**t)",
    # forbidden constructs
    "__import__('os')", "__import__('os').system('true')", "().__class__", "t.real", "t.__class__",
    "(1).__class__.__bases__", "[1][0]", "t[0]", "lambda: 1", "(lambda: 1)()", "[t for t in (1, 2)]",
    "{t for t in (1,)}", "(t for t in (1,))", "(y := 2)", "t if t else 1", "t and 1", "not t", "~t",
    "t // 2", "t @ t", "t | 1", "t << 2", "t in (1, 2)", "t is 1", "(1, 2)", "[1, 2]", "{1}", "{'a': 1}",
    "f'{t}'", "'abc'", "b'a'", "1j", "1j * t", "True", "None", "...", "__builtins__", "__t", "_t",
    # huge and non-finite values
    "10**10**10", "9**9**9**9", "t**1e308", "exp(1e5*t)", "exp(exp(exp(t)))", "1e999", "-1e999",
    "1" + "0" * 400, "1" + "0" * 308, "2**1024", "1/0", "1/(t-t)", "0/0", "log(t-1e9)", "log(0*t)",
    "sqrt(t-1e9)", "arcsin(t+2)", "tan(pi/2+0*t)", "1e308*1e308", "cosh(1000+t)", "10.0**400",
    # huge but finite
    "1e300*t", "1e307*sin(t)", "1e308", "-1e308*cos(t)", "exp(700)*t", "1e-320*t",
    # size
    "t+" * 600 + "t", "-" * 999 + "t", "(" * 300 + "t" + ")" * 300, "t" * 1001, "sin(" * 100 + "t" + ")" * 100,
    "+".join(["t"] * 300),
    # unicode
    "t·2", "\u2212t", "ｔ", "t\u200b", "é", "t\ud7ff",
]
EXPRESSION_FIELDS = (("shape", "components"), ("shape", "phases"), ("leader_input", "u0"))
UNKNOWN_NAMES = ("colour", "Agents", "edge", "followers2", "x", "A B", "name ", "durationn", "seeds", "k3")


def short_horizon_text(text: str) -> str:
    """The shipped file with a 2 s horizon at dt = 0.01 (snapshots inside it), its [simulation] table
    first (so that a truncated file keeps it: without it the defaults, 200 s at 1 ms, cost 0.2-0.7 s a
    parse); comments kept."""
    text = re.sub(r"(?m)^duration = .*$", "duration = 2.0", text)
    text = re.sub(r"(?m)^dt = .*$", "dt = 0.01", text)
    text = re.sub(r"(?m)^snapshots = .*$", "snapshots = [0.0, 1.0, 2.0]", text)
    sim = re.search(r"(?ms)^\[simulation\]\n.*?(?=^\[|\Z)", text)
    assert sim is not None
    return sim.group(0) + "\n" + text[: sim.start()] + text[sim.end() :]


def _keep_short_horizon(doc: dict[str, Any], r: random.Random) -> None:
    """Most of the time, put back a [simulation] duration / dt that a mutation removed (see short_horizon_text)."""
    if r.random() < 0.9:
        sim = doc.setdefault("simulation", {"duration": 2.0, "dt": 0.01})
        if isinstance(sim, dict):
            sim.setdefault("duration", 2.0)
            sim.setdefault("dt", 0.01)


# ---------------------------------------------------------------- structure helpers

Path_ = tuple[str | int, ...]


def _nodes(x: Any, path: Path_ = ()) -> Iterator[tuple[Path_, Any]]:
    yield path, x
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _nodes(v, (*path, k))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _nodes(v, (*path, i))


def _same(a: Any, b: Any) -> bool:
    """Equal values of the same TOML types (True == 1 and 0.0 == -0.0 == 0 are different in a file)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b) and (not isinstance(a, float) or math.copysign(1.0, a) == math.copysign(1.0, b))


def _get(doc: Any, path: Path_) -> Any:
    for p in path:
        doc = doc[p]
    return doc


def _put(doc: Any, path: Path_, value: Any) -> None:
    _get(doc, path[:-1])[path[-1]] = value


def _table(doc: dict[str, Any], r: random.Random, *names: str) -> dict[str, Any]:
    """doc[names[0]][names[1]]..., created (as tables) where missing or not a table."""
    node: dict[str, Any] = doc
    for n in names:
        if not isinstance(node.get(n), dict):
            node[n] = {}
        node = node[n]
    return node


def _mutate_list(r: random.Random, arr: list[Any], pool: list[Any]) -> list[Any]:
    """Another length: shorter, longer (a copy or junk appended), empty, or one entry replaced."""
    arr = list(arr)
    op = r.choice(("drop", "add", "add_junk", "empty", "replace"))
    if op == "drop" and arr:
        arr.pop(r.randrange(len(arr)))
    elif op == "add":
        arr.append(copy.deepcopy(r.choice(arr)) if arr else r.choice(pool))
    elif op == "add_junk":
        arr.insert(r.randrange(len(arr) + 1), r.choice(pool))
    elif op == "empty":
        arr = []
    elif arr:
        arr[r.randrange(len(arr))] = r.choice(pool)
    return arr


def _bad_expression(r: random.Random, good: str) -> str:
    bad = r.choice(BAD_EXPRESSIONS)
    return r.choice((bad, bad, f"{good} + {bad}", f"({bad})*{good}", f"{good}{bad}"))


# ---------------------------------------------------------------- structural mutations (on the dict)


def m_tables(doc: dict[str, Any], r: random.Random) -> str:
    op = r.randrange(3)
    if op == 0 and doc:
        doc.pop(r.choice(sorted(doc)))
    elif op == 1:
        doc[r.choice(UNKNOWN_NAMES)] = {"a": 1}
    elif doc:
        doc[r.choice(sorted(doc))] = r.choice([v for v in JUNK if not isinstance(v, dict)])
    return "tables"


def m_keys(doc: dict[str, Any], r: random.Random) -> str:
    tables = [v for p, v in _nodes(doc) if isinstance(v, dict) and p]
    if not tables:
        return "keys"
    tab = r.choice(tables)
    if r.random() < 0.5 and tab:
        tab.pop(r.choice(sorted(tab)))
    else:
        tab[r.choice(UNKNOWN_NAMES)] = r.choice(JUNK)
    return "keys"


def m_types(doc: dict[str, Any], r: random.Random) -> str:
    nodes = [p for p, _ in _nodes(doc) if len(p) >= 2]
    if nodes:
        _put(doc, r.choice(nodes), copy.deepcopy(r.choice(JUNK)))
    return "types"


def m_numbers(doc: dict[str, Any], r: random.Random) -> str:
    nums = [p for p, v in _nodes(doc) if isinstance(v, int | float) and not isinstance(v, bool)]
    if nums:
        _put(doc, r.choice(nums), r.choice(EXTREME))
    return "numbers"


def m_agents(doc: dict[str, Any], r: random.Random) -> str:
    ag = _table(doc, r, "agents")
    fol = list(ag.get("followers", [1, 2, 3])) if isinstance(ag.get("followers"), list) else [1, 2, 3]
    op = r.randrange(6)
    if op == 0 and fol:  # duplicate
        fol.insert(r.randrange(len(fol) + 1), r.choice(fol))
    elif op == 1:  # a bad id
        pos = r.randrange(len(fol) + 1)
        fol[pos:pos + r.randrange(2)] = [r.choice(BAD_IDS[:-1])]
    elif op == 2:  # the leader among the followers
        if "leader" in ag:
            fol.append(ag["leader"])
        else:
            ag["leader"] = fol[0] if fol else 0
    elif op == 3:  # a bad leader
        ag["leader"] = r.choice([x for x in BAD_IDS if x is not None])
    elif op == 4:
        fol = r.choice([[], [[1]], "1,2,3", {"1": 1}, [1] * 2])
    else:  # external ids overlapping or bad
        ag["external"] = r.choice([[fol[0] if fol else 1], [-1], ["x"], [ag.get("leader", 0)], 7, [2**70]])
    ag["followers"] = fol
    return "agents"


def m_graph(doc: dict[str, Any], r: random.Random) -> str:
    g = _table(doc, r, "graph")
    key = r.choice(("edges", "undirected_edges"))
    edges = g.get(key) if isinstance(g.get(key), list) else []
    edges = [list(e) if isinstance(e, list) else e for e in edges]
    fol = doc.get("agents", {}).get("followers", [1, 2]) if isinstance(doc.get("agents"), dict) else [1, 2]
    a = r.choice(fol) if isinstance(fol, list) and fol else 1
    op = r.randrange(7)
    if op == 0:  # unknown agent
        edges.append(r.choice([[a, 99, 1.0], [99, a, 1.0], [a, 2**63 - 1, 1.0], [-1, a, 1.0], [a, 2**70, 1.0]]))
    elif op == 1:  # self loop
        edges.append([a, a, r.choice([1.0, 2.0])])
    elif op == 2 and edges:  # bad weight
        e = r.randrange(len(edges))
        if isinstance(edges[e], list) and len(edges[e]) == 3:
            edges[e][2] = r.choice(BAD_WEIGHTS)
    elif op == 3 and edges:  # duplicate edge (same direction, or reversed for undirected)
        e = copy.deepcopy(r.choice(edges))
        if isinstance(e, list) and len(e) >= 2 and r.random() < 0.5:
            e[0], e[1] = e[1], e[0]
        edges.append(e)
    elif op == 4:  # malformed edge
        edges.append(r.choice([[a, 1], [a, 2, 1.0, 4], [], "0->1", {"from": 0, "to": 1}, [a, "2", 1.0],
                               [1.5, a, 1.0], [True, a, 1.0], [a, [2], 1.0]]))
    elif op == 5:  # weights so large that a row sum overflows
        others = [b for b in fol if b != a] if isinstance(fol, list) else []
        edges += [[b, a, 1.7976931348623157e308] for b in others[:2]]
    else:
        edges = r.choice(JUNK)
    g[key] = edges
    return "graph"


def m_matrices(doc: dict[str, Any], r: random.Random) -> str:
    if r.random() < 0.3:  # [design] k1
        _table(doc, r, "design")["k1"] = r.choice([
            [[0.0] * 6] * 3, [[0.0] * 4] * 2, [[0.0] * 6] * 2, [[0.0] * 5] * 3, [[NAN] * 6] * 3, [[INF] * 4] * 2,
            [[1.0] * 6, [1.0] * 5, [1.0] * 6], [], [[]], [1.0, 2.0], [["a"] * 6] * 3, [[-3.0, 0, 0, 0, 0, 0]] * 3,
            [[0.0, 0, 0, 0]] * 2,
        ])
        return "matrices"
    dyn = _table(doc, r, "dynamics")
    preset = dyn.get("preset")
    if isinstance(preset, str) and preset in PRESETS and r.random() < 0.6:  # the file's own matrices written out: sizes still fit
        mats = {k: np.asarray(v).tolist() for k, v in zip("ABC", PRESETS[preset], strict=True)}
        if r.random() < 0.7:
            m = mats[r.choice("ABC")]
            m[r.randrange(len(m))][r.randrange(len(m[0]))] = r.choice(EXTREME)
        dyn.pop("preset")
        dyn.update(mats)
        return "matrices"
    n = r.choice((1, 2, 3, 4))
    p = r.choice((1, 2))
    A = [[float(r.randint(-2, 2)) for _ in range(n)] for _ in range(n)]
    B = [[float(r.randint(-1, 1)) for _ in range(p)] for _ in range(n)]
    C = [[1.0] + [0.0] * (n - 1)]
    mats = {"A": A, "B": B, "C": C}
    bad = r.choice(("A", "B", "C"))
    op = r.randrange(8)
    m = mats[bad]
    if op == 0:  # ragged
        m[0] = [*m[0], 0.0]
    elif op == 1:  # wrong dimension
        mats[bad] = [*m, list(m[0])] if r.random() < 0.5 else [[*row, 0.0] for row in m]
    elif op == 2:  # non-finite entry
        m[r.randrange(len(m))][0] = r.choice((NAN, INF, -INF))
    elif op == 3:
        mats[bad] = r.choice(([], [[]], [1.0, 2.0], 1.0, "eye(2)", [[1.0, "a"]], [[True]], {"rows": 1}))
    elif op == 4:  # huge but finite
        m[0][0] = r.choice((1e308, -1.7976931348623157e308, 1e300))
    elif op == 5:  # a preset as well
        dyn["preset"] = r.choice(("example1", "example2", "example3", ""))
    elif op == 6:  # unicycle plant with other dynamics
        dyn["plant"] = "unicycle"
        dyn["unicycle"] = {"mass": 1.0, "inertia": 1.0, "hand": 0.1}
    else:
        mats.pop(bad)
    if op != 5:
        dyn.pop("preset", None)
    dyn.update(mats)
    return "matrices"


def m_expressions(doc: dict[str, Any], r: random.Random) -> str:
    sites: list[Path_] = []
    for tab, key in EXPRESSION_FIELDS:
        arr = doc.get(tab, {}).get(key) if isinstance(doc.get(tab), dict) else None
        if isinstance(arr, list):
            sites += [(tab, key, i) for i, v in enumerate(arr) if isinstance(v, str)]
    if not sites or r.random() < 0.1:  # a leader input where there was none or "zero"
        _table(doc, r, "leader_input")["u0"] = [_bad_expression(r, "t") for _ in range(r.choice((2, 3)))]
        return "expressions"
    site = r.choice(sites)
    _put(doc, site, _bad_expression(r, _get(doc, site)))
    return "expressions"


def m_lengths(doc: dict[str, Any], r: random.Random) -> str:
    sites = [
        ("shape", "components"), ("shape", "phases"), ("leader_input", "u0"), ("initial", "leader_x"),
        ("design", "k2", "poles"), ("design", "k2", "q"), ("design", "k2", "r"), ("report", "position"),
        ("report", "snapshots"), ("agents", "followers"), ("graph", "edges"),
    ]
    segs = doc.get("shape", {}).get("segment", []) if isinstance(doc.get("shape"), dict) else []
    sites += [("shape", "segment", i, "average") for i in range(len(segs) if isinstance(segs, list) else 0)]
    site = r.choice(sites)
    try:
        cur = _get(doc, site)
    except (KeyError, IndexError, TypeError):
        cur = None
    if site[-1] == "leader_x" and cur is None:
        cur = [0.0] * r.choice((3, 4, 5, 6, 7))
    elif site[-2:] == ("k2", "q") or site[-2:] == ("k2", "r"):
        _table(doc, r, "design", "k2").update({"method": "lqr", "q": [1.0] * 6, "r": [1.0] * 3})
        cur = _get(doc, site)
    if not isinstance(cur, list):
        return "lengths"
    new = _mutate_list(r, cur, [*JUNK, "1", 1.0, [1]])
    parent = _table(doc, r, *[str(s) for s in site[:-1]]) if all(isinstance(s, str) for s in site[:-1]) else (
        _get(doc, site[:-1]))
    parent[site[-1]] = new
    return "lengths"


def m_segments(doc: dict[str, Any], r: random.Random) -> str:
    shape = _table(doc, r, "shape")
    segs = shape.get("segment") if isinstance(shape.get("segment"), list) else []
    segs = [dict(s) if isinstance(s, dict) else s for s in segs]
    op = r.randrange(7)
    dicts = [s for s in segs if isinstance(s, dict)]
    if op == 0 and dicts:
        dicts[0]["start"] = r.choice((1.0, -1.0, NAN, INF, "0", 1e-300, True))
    elif op == 1 and len(dicts) > 1:
        dicts[-1]["start"] = r.choice((0.0, dicts[0].get("start", 0.0), -5.0, NAN))
    elif op == 2 and dicts:
        s = r.choice(dicts)
        avg = s.get("average")
        if isinstance(avg, list) and avg:
            i = r.randrange(len(avg))
            avg = list(avg)
            avg[i] = r.choice(([0], [-1], [99], [1.5], [True], [], ["1"], 1, [1, 2**70], [[1]]))
            s["average"] = avg
    elif op == 3:
        segs = r.choice(([], [{}], [1], ["start"], [{"start": 0.0}], [{"average": [[1]]}]))
    elif op == 4:
        segs.append({"start": r.choice((1e300, 1.0, 0.5)), "average": [[1]] * r.choice((1, 5, 6, 10))})
    elif op == 5 and dicts:  # segments closer than the K1 fit's sampling margin
        gap = r.choice((1e-5, 1e-4, 0.01))
        segs = [{"start": k * gap, "average": dicts[0].get("average", [[1]])} for k in range(r.choice((3, 20, 60)))]
        _table(doc, r, "simulation")["duration"] = len(segs) * gap
    else:
        shape.pop("segment", None)
        shape["phases"] = (shape.get("phases") or ["0"])[:1] if isinstance(shape.get("phases"), list) else ["0"]
        return "segments"
    shape["segment"] = segs
    return "segments"


def m_distributions(doc: dict[str, Any], r: random.Random) -> str:
    where = r.choice((("protocol", "c0"), ("initial", "x"), ("initial", "theta")))
    tab = _table(doc, r, where[0])
    tab[where[1]] = r.choice([
        {"distribution": "uniform", "low": 3.0, "high": 1.0},
        {"distribution": "uniform", "low": NAN, "high": 1.0},
        {"distribution": "uniform", "low": -INF, "high": INF},
        {"distribution": "uniform", "low": 1.0},
        {"distribution": "normal", "mean": 0.0, "std": -1.0},
        {"distribution": "normal", "mean": 0.0},
        {"distribution": "normal", "mean": 1e308, "std": 1e308},
        {"distribution": "constant"},
        {"distribution": "constant", "value": "1"},
        {"distribution": "constant", "value": 1.0, "low": 0.0},
        {"distribution": "beta", "a": 1.0},
        {"distribution": ["uniform"], "low": 0.0, "high": 1.0},
        {"low": 0.0, "high": 1.0},
        {}, "uniform", 1.0, [0.0, 1.0],
    ])
    return "distributions"


def m_poles(doc: dict[str, Any], r: random.Random) -> str:
    k2 = _table(doc, r, "design", "k2")
    if r.random() < 0.2:
        k2["method"] = r.choice(("place", "", "LQR", 1, ["poles"], True))
        return "poles"
    k2.pop("q", None)
    k2.pop("r", None)
    k2["method"] = "poles"
    poles = list(k2.get("poles", ["-1", "-2"])) if isinstance(k2.get("poles"), list) else ["-1", "-2"]
    poles = _mutate_list(r, poles, ["1", "0", "0j", "-1+1j", "abc", "nan", "inf", "-inf", "1e999j", "", "-1+",
                                    "- 1", "(-1)", "-1e-400", "j", NAN, INF, -1, 1, True, [-1], {"re": -1}, "1+2",
                                    "-1-1j", "-1e308+1e308j", "--1"])
    k2["poles"] = poles
    return "poles"


def m_choices(doc: dict[str, Any], r: random.Random) -> str:
    tab, key = r.choice((("protocol", "name"), ("protocol", "variant"), ("protocol", "gamma"), ("protocol", "rho"),
                         ("dynamics", "preset"), ("dynamics", "plant"), ("design", "gains_preset"),
                         ("scenario", "name"), ("leader_input", "u0")))
    _table(doc, r, tab)[key] = r.choice(("", "Bounded_Input_Tracking", "continuous ", "paper_example1", "zero",
                                         "example1", "unicycle", "state", "oracle", "x" * 300, "\x00", 0, True,
                                         ["example1"], {"name": "x"}, "directed_tracking", "linear"))
    return "choices"


def m_horizon(doc: dict[str, Any], r: random.Random) -> str:
    sim = _table(doc, r, "simulation")
    if r.random() < 0.3:  # a consistent but very short run, or one longer than the loader's grid allows
        sim["duration"], sim["dt"] = r.choice(((1e-4, 1e-5), (2e-4, 1e-4), (1e-3, 1e-4), (5e-324, 5e-324),
                                               (1.5e4, 0.01), (2e4, 0.02), (1e5, 0.1), (20.0, 1e-5)))
        rep = doc.get("report")
        if isinstance(rep, dict):
            rep.pop("snapshots", None)
        return "horizon"
    sim[r.choice(("duration", "dt", "record_rate"))] = r.choice(
        (1e-300, 5e-324, 1e-9, 1e-7, 1e6, 1e9, 1e300, 1.7976931348623157e308, 2**63 - 1, 0.0, -1.0, NAN, INF, 3.0))
    return "horizon"


STRUCTURAL: dict[str, Callable[[dict[str, Any], random.Random], str]] = {
    f.__name__[2:]: f
    for f in (m_tables, m_keys, m_types, m_numbers, m_agents, m_graph, m_matrices, m_expressions, m_lengths,
              m_segments, m_distributions, m_poles, m_choices, m_horizon)
}


# ---------------------------------------------------------------- text mutations


def t_truncate(text: str, r: random.Random) -> str:
    return text[: r.randrange(len(text) + 1)]


def t_lines(text: str, r: random.Random) -> str:
    lines = text.splitlines()
    for _ in range(r.randint(1, 3)):
        i, j = r.randrange(len(lines)), r.randrange(len(lines))
        op = r.randrange(5)
        if op == 0:
            lines.pop(i)
        elif op == 1:
            lines.insert(i, lines[j])
        elif op == 2:
            lines[i], lines[j] = lines[j], lines[i]
        elif op == 3:
            lines[i] = r.choice(("[", "]]", "x = ", "= 1", "[graph", "edges = [[0, 1, 1.0]", "a = 'b", '"""',
                                 "followers = [1, 2", "[[shape.segment]]", "\x7f", "\ufeff[agents]"))
        else:
            value = r.choice(("1", "nan", "[1]", "{a = 1}", '"x"'))
            lines.insert(i, f"{r.choice(UNKNOWN_NAMES)} = {value}")
        if not lines:
            break
    return "\n".join(lines) + "\n"


def t_nesting(text: str, r: random.Random) -> str:
    depth = r.choice((50, 200, 400, 1000, 5000))
    value = r.choice(("[" * depth + "]" * depth, "{a = " * depth + "1" + "}" * depth,
                      "[" * depth + "1" + "]" * depth, "[{a = " * depth + "1" + "}]" * depth))
    where = r.choice(("[report]", "[graph]", "[shape]", "[initial]"))
    key = r.choice(("snapshots", "edges", "phases", "leader_x", "extra"))
    if where in text:
        return text.replace(where, f"{where}\n{key} = {value}", 1)
    return text + f"\n{where}\n{key} = {value}\n"


def b_bytes(data: bytes, r: random.Random) -> bytes:
    b = bytearray(data)
    for _ in range(r.randint(1, 4)):
        i = r.randrange(len(b))
        if r.random() < 0.7:
            b[i] ^= 1 << r.randrange(8)
        else:
            b[i:i] = bytes([r.choice((0x00, 0x80, 0xC3, 0xFF, 0xFE, 0x22, 0x5B, 0x7D, 0x0A))])
    return bytes(b)


TEXTUAL = {"truncate": t_truncate, "lines": t_lines, "nesting": t_nesting}


# ---------------------------------------------------------------- checks

_LOCATED = re.compile(
    r": \[(?P<table>[^\[\]]+(?:\[\d+\])?)\](?: (?P<field>[^:]+))?: "  # [table] field:
)
_TOML_AT = re.compile(r"expected valid TOML, got .*(?:line \d+, column \d+|end of document)")


def message_problems(msg: str, file: str) -> list[str]:
    out: list[str] = []
    if not msg.startswith(f"{file}: "):
        out.append("does not start with the file")
    if "\n" in msg:
        out.append("is not one line")
    if not re.search(r"\bexpected\b.*\bgot\b", msg):
        out.append("does not say 'expected ..., got ...'")
    located = (
        _LOCATED.search(msg) is not None
        or _TOML_AT.search(msg) is not None
        or re.search(r"expected a readable UTF-8 TOML file, got UnicodeDecodeError: .* position \d+", msg) is not None
    )
    if not located:
        out.append("names no field (nor a line of the file)")
    return out


def error_kind(exc: TopologyError) -> str:
    msg = str(exc)
    m = _LOCATED.search(msg)
    if "got unknown table" in msg:
        where = "unknown table"
    elif m is not None:
        where = re.sub(r"\[\d+\]", "", m.group("table"))
    elif "valid TOML" in msg:
        where = "toml syntax"
    elif "UTF-8" in msg:
        where = "encoding"
    else:
        where = "?"
    return f"{type(exc).__name__} [{where}]"


# Tables whose validation reads another table: n, p, q of [dynamics] size the shape, the leader input,
# the initial state, the design and the report plane; the followers of [agents] the graph and the
# segments; the horizon of [simulation] the expression grid and the snapshots.
DEPENDENTS = {
    "dynamics": {"shape", "leader_input", "initial", "design", "report"},
    "agents": {"graph", "shape"},
    "simulation": {"shape", "leader_input", "report"},
}


def blamed_table(msg: str) -> str | None:
    """The top-level table a message names ([shape.segment[2]] -> shape), None for file-level errors."""
    m = _LOCATED.search(msg)
    return None if m is None else m.group("table").split(".")[0].split("[")[0]


def finite_problems(sc: Scenario) -> list[str]:
    """Names of the parsed arrays and numbers that are not finite."""
    dyn, g, d, pr, ini = sc.dynamics, sc.graph, sc.design, sc.protocol, sc.initial
    grid = validation_grid(sc)
    t = np.unique(np.concatenate([grid[:: max(1, grid.size // 200)], grid[-1:],
                                  [s for s in sc.shape.segment_starts() if s <= grid[-1]]]))
    arrays: dict[str, Any] = {
        "A": dyn.A, "B": dyn.B, "C": dyn.C, "adjacency": g.adjacency(), "leader_weights": g.leader_weights(),
        "laplacian": g.laplacian(), "edge weights": [e.weight for e in g.edges], "h(t)": sc.shape.evaluate(t),
        "u0(t)": sc.leader_input.evaluate(t), "k1": d.k1 if d.k1 is not None else [],
        "poles": [[z.real, z.imag] for z in d.k2.poles], "lqr": [*d.k2.lqr_q, *d.k2.lqr_r],
        "observer": [d.observer.q_min, d.observer.margin, d.observer.decay, d.s_rhs],
        "protocol": [pr.beta, pr.delta, pr.epsilon, pr.k_edge, pr.c_edge0, pr.c0.low, pr.c0.high],
        "initial": [ini.x.low, ini.x.high, ini.theta.low, ini.theta.high, *(ini.leader_x or ())],
        "simulation": [sc.simulation.duration, sc.simulation.dt, sc.simulation.record_rate],
        "snapshots": list(sc.report.snapshots),
    }
    if dyn.unicycle is not None:
        arrays["unicycle"] = [dyn.unicycle.mass, dyn.unicycle.inertia, dyn.unicycle.hand]
    return [k for k, v in arrays.items() if not np.all(np.isfinite(np.asarray(v, dtype=np.float64)))]


# ---------------------------------------------------------------- the test


def _short(x: object, limit: int = 300) -> str:
    r = repr(x)
    return r if len(r) <= limit else r[:limit] + f"... ({len(r)} chars)"


def test_10k_malformed_topologies_rejected_clearly(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    r = random.Random(SEED)
    bases = {p.stem: short_horizon_text(p.read_text()) for p in TOPOLOGIES}
    docs = {k: tomllib.loads(v) for k, v in bases.items()}
    for k, v in bases.items():  # the shortened shipped files are valid
        parse_scenario(v, f"{k}.toml")
    families: Counter[str] = Counter()
    kinds: Counter[str] = Counter()
    crashes: list[str] = []
    accepted = rejected = 0
    names_target = Counter[str]()
    k1_refused: Counter[str] = Counter()
    fitted = 0
    fit_inputs: set[tuple[Any, ...]] = set()
    for i in range(INPUTS):
        base = r.choice(sorted(bases))
        file = f"fuzz/{base}-{i}.toml"
        mode = r.random()
        target: str | None = None
        raw: bytes | None = None
        if mode < 0.08:
            fam = "bytes"
            raw = b_bytes(bases[base].encode(), r)
        elif mode < 0.25:
            fam = r.choice(sorted(TEXTUAL))
            text = TEXTUAL[fam](bases[base], r)
        else:
            doc = copy.deepcopy(docs[base])
            ops = [r.choice(sorted(STRUCTURAL)) for _ in range(r.choice((1, 1, 1, 2, 3)))]
            labels = [STRUCTURAL[o](doc, r) for o in ops]
            _keep_short_horizon(doc, r)
            fam = labels[0] if len(labels) == 1 else "stacked"
            if len(labels) == 1:  # one mutation: the message must blame the mutated table (or a dependent)
                orig = docs[base]
                changed = {k for k in {*doc, *orig} if k not in doc or k not in orig or not _same(doc[k], orig[k])}
                target = "|".join(sorted(changed | {d for c in changed for d in DEPENDENTS.get(c, ())}))
            try:
                text = tomli_w.dumps(doc)
            except (TypeError, ValueError) as e:  # tomli_w cannot write it (e.g. None): not an input
                crashes.append(f"generator: {fam}: {e}")
                continue
        families[fam] += 1
        try:
            if raw is not None:
                f = tmp_path / f"{base}-{i}.toml"
                f.write_bytes(raw)
                file = str(f)
                sc = load_scenario(f)
            else:
                sc = parse_scenario(text, file)
        except TopologyError as e:
            rejected += 1
            kinds[error_kind(e)] += 1
            probs = message_problems(str(e), file)
            if target is not None:
                blamed = blamed_table(str(e))
                if blamed not in target.split("|"):
                    probs.append(f"blames [{blamed}], not the mutated {target}")
                else:
                    names_target[fam] += 1
            if probs:
                crashes.append(f"input {i} ({fam}): message {', '.join(probs)}: {_short(str(e))}")
            continue
        except Exception as e:  # anything but a TopologyError is a crash
            crashes.append(f"input {i} ({fam}): {type(e).__name__}: {_short(str(e))}")
            continue
        accepted += 1
        bad = finite_problems(sc)
        if bad:
            crashes.append(f"input {i} ({fam}): accepted with non-finite {bad}")
        try:
            check_assumptions(sc, sc.design.k1)
        except Exception as e:  # the checks report, they do not raise
            crashes.append(f"input {i} ({fam}): check_assumptions raised {type(e).__name__}: {_short(str(e))}")
        dyn = sc.dynamics
        key = (dyn.A.tobytes(), dyn.A.shape, dyn.B.tobytes(), dyn.B.shape, repr(sc.shape.source),
               sc.simulation.duration)
        if key in fit_inputs:  # most accepted mutants changed nothing the fit reads
            continue
        fit_inputs.add(key)
        try:  # the first design step: a finite K1 or a DesignError
            k1 = fit_k1(sc.shape, dyn.A, dyn.B, sc.simulation.duration)
            if not np.all(np.isfinite(k1)):
                crashes.append(f"input {i} ({fam}): fit_k1 returned a non-finite K1")
            fitted += 1
        except DesignError as e:
            k1_refused[str(e).split(":")[0]] += 1
        except Exception as e:
            crashes.append(f"input {i} ({fam}): fit_k1 raised {type(e).__name__}: {_short(str(e))}")
    tried = sum(families.values())
    with capsys.disabled():
        print(f"\ntopology fuzz: {tried} inputs tried from {len(bases)} files, by family {dict(sorted(families.items()))}; "
              f"accepted {accepted}, rejected {rejected} by kind {dict(kinds.most_common())}; "
              f"single-mutation rejections blaming the mutated table: {sum(names_target.values())}; K1 fitted for "
              f"{fitted} distinct accepted (A, B, shape, horizon), refused with a DesignError for "
              f"{sum(k1_refused.values())} {dict(k1_refused)}; crashes {len(crashes)}")
        for c in crashes[:40]:
            print("  ", c)
    assert crashes == []
    assert tried == INPUTS and accepted + rejected == tried
    assert set(families) == {*STRUCTURAL, *TEXTUAL, "bytes", "stacked"}
    tables = {k.split("[")[1].rstrip("]") for k in kinds}
    assert {"toml syntax", "encoding", "unknown table", "scenario", "dynamics", "agents", "graph", "shape",
            "shape.segment", "leader_input", "protocol", "initial", "design", "simulation", "report"} <= tables
    assert kinds["ExpressionError [shape]"] > 200 and kinds["ExpressionError [leader_input]"] > 20
    assert sum(names_target.values()) > 3000  # single mutations, each blamed on its own table
    assert accepted > 500 and fitted > 50  # seeded: 865 accepted, 110 distinct K1 fits
    assert set(k1_refused) == {"shape samples", "K1 from the shape"}
