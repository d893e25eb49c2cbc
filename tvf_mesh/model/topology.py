"""Topology (scenario) files: TOML → a frozen, validated `tvf_mesh.model.scenario.Scenario`.

Every table rejects unknown keys; every error is a TopologyError of the form
``"<file>: [table] field: expected X, got Y"``. Expressions (shape components, phases, leader input)
go through the safe parser of `tvf_mesh.model.expr` and are evaluated on a grid over [0, duration]
(step min(dt, 0.01)) at load, so a non-finite value fails here, naming the expression.
Graph *assumptions* (spanning trees, symmetry, edges into the leader, ...) are not checked here but by
`tvf_mesh.model.checks`, which names the theorem's assumption that fails.

File format (all tables except [dynamics], [agents], [shape] and [protocol] are optional)::

    [scenario]
    name = "example1"            # default: the file's stem
    description = "..."          # free text

    [dynamics]
    preset = "example1"          # "example1": A=[[0,I3],[-I3,0]], B=[0;I3], C=[I5 0] (paper Example 1)
                                 # "example2": A=[[0,I2],[0,0]],  B=[0;I2], C=[I3 0] (2-D double integrator)
    # or explicit matrices instead of a preset (not both):
    A = [[...], ...]             # n x n
    B = [[...], ...]             # n x p
    C = [[...], ...]             # q x n
    plant = "linear"             # "linear" | "unicycle" (unicycle needs n=4, p=2, A, B of the
                                 # double integrator: the hand-position linearised model)

    [dynamics.unicycle]          # required for plant = "unicycle", forbidden otherwise
    mass = 10.1                  # m_i [kg] > 0
    inertia = 0.13               # J_i [kg m^2] > 0
    hand = 0.12                  # L_i [m] > 0, hand-position offset

    [agents]
    leader = 0                   # integer id; omit for the leaderless (stabilization) protocols
    followers = [1, 2, 3]        # unique non-negative integer ids, not the leader; follower index =
                                 # position in this list

    [graph]
    edges = [[0, 1, 1.0], ...]   # [from, to, weight]: `to` hears `from` (a_{to,from} = weight > 0)
    undirected_edges = [[1, 2, 1.0], ...]   # [a, b, w]: adds a->b and b->a
                                 # ids must be known, no self-loops, no duplicate directed edges

    [shape]
    constants = {r = 2.0, w = 2.0}          # names usable in components and phases
    components = ["-r*cos(w*t+phi)", ...]   # n expressions of t, phi and the constants: base shape
                                            # b_k(t) = components(t, phi = phase_k)
    phases = ["(k-1)*pi/3", ...]            # one expression per base shape; variables k (1-based base
                                            # index) and the constants; the number of base shapes
    # If no segment is given: one segment at t = 0 with h_i = b_i (needs as many base shapes as
    # followers).

    [[shape.segment]]            # repeatable; starts strictly increasing, the first is 0
    start = 0.0
    average = [[1], [1, 3], ...] # one list per follower: h_i = mean of the listed base shapes b_k

    [leader_input]
    u0 = ["exp(-t)+1", ...]      # p expressions of t (and the constants below); or "zero" / omitted
    constants = {a = 1.0}        # optional names for u0

    [protocol]
    name = "bounded_input_tracking"  # one of tvf_mesh.model.scenario.PROTOCOLS
    variant = "discontinuous"    # "discontinuous" | "continuous" z(.) (Remark after Thm 5)
    beta = 4.0                   # >= 0; Thm 5 needs beta > 0 and beta >= max ||u0|| (checked later)
    delta = 0.01                 # > 0, boundary layer of the continuous z(.)
    epsilon = 1e-3               # >= 0, leakage eps_i of the continuous c_i
    gamma = "auto"               # "auto" | "identity" | "state"
    rho = "output"               # "output" | "oracle" | "zero" (Thm 2 / Thm 3 rho_i)
    k_edge = 1.0                 # > 0, k_ij and k_i of Thm 1 / Cor 1
    c_edge0 = 1.0                # >= 0, c_ij(0) = c_ji(0) of Thm 1 / Cor 1
    c0 = {distribution = "uniform", low = 1.0, high = 3.0}   # c_i(0)

    Distributions: {distribution = "uniform", low, high} (low <= high),
                   {distribution = "normal", mean, std} (std >= 0), {distribution = "constant", value}.

    [initial]
    seed = 1                     # integer >= 0
    x = {distribution = "uniform", low = -5.0, high = 5.0}      # every state entry (for the
                                 # unicycle: the hand state [s, s_dot])
    theta = {distribution = "uniform", low = -3.14159, high = 3.14159}   # unicycle heading
    leader_x = [0.0, ...]        # optional explicit x0(0), n numbers

    [design]
    k2 = {method = "poles", poles = ["-1", "-5", "-10+10j", "-10-10j", "-20", "-50"]}
                                 # n poles (strings parsed by complex(), or numbers), closed under
                                 # conjugation, real part < 0
    # or k2 = {method = "lqr", q = [n numbers >= 0], r = [p numbers > 0]}  (diagonals)
    # default (no k2): {method = "lqr", q = [1, ..., 1], r = [1, ..., 1]}
    observer = {q_min = 1.0, margin = 1e-3, decay = 0.0}   # q_min > 0, margin >= 0, decay >= 0
    k1 = [[...], ...]            # optional explicit K1 (p x n); default: fitted from the shape
    s_rhs = 1.0                  # > 0: S (A+BK2) + (A+BK2)^T S = -s_rhs I
    gains_preset = "paper_example1"   # optional: the paper's printed gains (needs n=6, p=3, q=5)

    [simulation]
    duration = 200.0             # > 0 [s]
    dt = 1e-3                    # 0 < dt <= duration [s]; duration / min(dt, 0.01) <= 1e6 (the
                                 # expressions are checked on that grid at load)
    record_rate = 50.0           # > 0 [Hz]

    [report]
    position = [0, 1]            # two distinct state indices < n: the plane of the snapshots
    snapshots = [0.0, 25.0]      # times in [0, duration]
"""

from __future__ import annotations

import copy
import hashlib
import keyword
import math
import tomllib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tvf_mesh.errors import TopologyError
from tvf_mesh.model.expr import BUILTIN_CONSTANTS, FUNCTIONS, Expr, compile_expr
from tvf_mesh.model.scenario import (
    PROTOCOLS,
    DesignSpec,
    Distribution,
    Dynamics,
    Edge,
    FloatArray,
    Graph,
    InitialSpec,
    K2Spec,
    LeaderInput,
    ObserverSpec,
    ProtocolName,
    ProtocolSpec,
    ReportSpec,
    Scenario,
    Segment,
    Shape,
    SimulationSpec,
    UnicycleParams,
    frozen_array,
)


def _example1() -> tuple[FloatArray, FloatArray, FloatArray]:
    i3, z3 = np.eye(3), np.zeros((3, 3))
    A = np.block([[z3, i3], [-i3, z3]])
    B = np.vstack([z3, i3])
    C = np.hstack([np.eye(5), np.zeros((5, 1))])
    return frozen_array(A), frozen_array(B), frozen_array(C)


def _example2() -> tuple[FloatArray, FloatArray, FloatArray]:
    i2, z2 = np.eye(2), np.zeros((2, 2))
    A = np.block([[z2, i2], [z2, z2]])
    B = np.vstack([z2, i2])
    C = np.hstack([np.eye(3), np.zeros((3, 1))])
    return frozen_array(A), frozen_array(B), frozen_array(C)


# (A, B, C) of the paper's examples.
PRESETS: dict[str, tuple[FloatArray, FloatArray, FloatArray]] = {
    "example1": _example1(),
    "example2": _example2(),
}
GAINS_PRESETS: dict[str, tuple[int, int, int]] = {"paper_example1": (6, 3, 5)}  # name -> (n, p, q)

_TOP_TABLES = (
    "scenario",
    "dynamics",
    "agents",
    "graph",
    "shape",
    "leader_input",
    "protocol",
    "initial",
    "design",
    "simulation",
    "report",
)
_REQUIRED_TOP = ("dynamics", "agents", "shape", "protocol")
GRID_STEP = 1e-2  # the validation grid's step is min(dt, GRID_STEP) ...
MAX_GRID_STEPS = 1_000_000  # ... and it has at most this many steps (memory: one float per step and base shape)


def _kind(v: object) -> str:
    names = {bool: "boolean", int: "integer", float: "float", str: "string", list: "array", dict: "table"}
    return names.get(type(v), type(v).__name__)


def _describe(v: object) -> str:
    r = repr(v)
    if len(r) > 80:
        r = r[:77] + "..."
    return f"{_kind(v)} {r}"


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _finite(v: object) -> float | None:
    """v as a float if it is a finite TOML number (not a boolean), else None."""
    if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v)):
        return float(v)
    return None


class _Table:
    """One TOML table (or inline table, then `prefix` = "key.") with its location for messages."""

    def __init__(
        self,
        file: str,
        name: str,
        data: object,
        allowed: Sequence[str],
        required: Sequence[str] = (),
        prefix: str = "",
    ) -> None:
        self.file, self.name, self.prefix = file, name, prefix
        if not isinstance(data, dict):
            where = f"{file}: [{name}]" + (f" {prefix[:-1]}" if prefix else "")
            raise TopologyError(f"{where}: expected a table, got {_describe(data)}")
        self.data: dict[str, object] = data
        for key in data:
            if key not in allowed:
                raise TopologyError(
                    f"{self.loc(key)}: expected one of the keys {', '.join(allowed)}, got unknown key {key!r}"
                )
        for key in required:
            if key not in data:
                raise self.err(key, "a value (required)", got="nothing")

    def loc(self, key: str) -> str:
        return f"{self.file}: [{self.name}] {self.prefix}{key}"

    def err(self, key: str, expected: str, value: object = None, got: str | None = None) -> TopologyError:
        return TopologyError(
            f"{self.loc(key)}: expected {expected}, got {got if got is not None else _describe(value)}"
        )

    def has(self, key: str) -> bool:
        return key in self.data

    def number(
        self, key: str, default: float | None = None, *, lo: float | None = None, strict: bool = False
    ) -> float:
        if key not in self.data:
            if default is None:
                raise self.err(key, "a number (required)", got="nothing")
            return default
        v = self.data[key]
        x = _finite(v)
        if x is None:
            raise self.err(key, "a finite number", v)
        if lo is not None and (x <= lo if strict else x < lo):
            raise self.err(key, f"a number {'>' if strict else '>='} {lo:g}", v)
        return x

    def integer(self, key: str, default: int | None = None, *, lo: int | None = None) -> int:
        if key not in self.data:
            if default is None:
                raise self.err(key, "an integer (required)", got="nothing")
            return default
        v = self.data[key]
        if not isinstance(v, int) or isinstance(v, bool):
            raise self.err(key, "an integer", v)
        if lo is not None and v < lo:
            raise self.err(key, f"an integer >= {lo}", v)
        return v

    def string(self, key: str, default: str | None = None, choices: Sequence[str] | None = None) -> str:
        if key not in self.data:
            if default is None:
                raise self.err(key, "a string (required)", got="nothing")
            return default
        v = self.data[key]
        if choices is not None and v not in choices:
            raise self.err(key, "one of " + ", ".join(repr(c) for c in choices), v)
        if not isinstance(v, str):
            raise self.err(key, "a string", v)
        return v

    def array(self, key: str) -> list[object]:
        v = self.data[key]
        if not isinstance(v, list):
            raise self.err(key, "an array", v)
        return v

    def numbers(
        self, key: str, count: int | None = None, *, lo: float | None = None, strict: bool = False
    ) -> list[float]:
        arr = self.array(key)
        what = f"an array of {count} finite numbers" if count is not None else "an array of finite numbers"
        if count is not None and len(arr) != count:
            raise self.err(key, what, got=f"{len(arr)} entries")
        out: list[float] = []
        for k, v in enumerate(arr):
            x = _finite(v)
            if x is None:
                raise self.err(f"{key}[{k}]", "a finite number", v)
            if lo is not None and (x <= lo if strict else x < lo):
                raise self.err(f"{key}[{k}]", f"a number {'>' if strict else '>='} {lo:g}", v)
            out.append(x)
        return out

    def matrix(self, key: str, rows: int | None, cols: int | None, label: str) -> FloatArray:
        """A rectangular matrix of finite numbers; `label` names the expected shape, e.g. "n x n = 6 x 6"."""
        v = self.data[key]
        expected = f"a {label} matrix (an array of rows of numbers)"
        if not isinstance(v, list) or not v or not all(isinstance(r, list) for r in v):
            raise self.err(key, expected, v)
        widths = {len(r) for r in v if isinstance(r, list)}
        if len(widths) != 1:
            raise self.err(key, expected, got=f"rows of unequal lengths {sorted(widths)}")
        shape = (len(v), widths.pop())
        if (
            shape[1] == 0
            or (rows is not None and shape[0] != rows)
            or (cols is not None and shape[1] != cols)
        ):
            raise self.err(key, expected, got=f"a {shape[0]} x {shape[1]} matrix")
        for i, r in enumerate(v):
            for j, x in enumerate(r):
                if _finite(x) is None:
                    raise self.err(f"{key}[{i}][{j}]", "a finite number", x)
        return frozen_array(v)

    def table(self, key: str, allowed: Sequence[str], required: Sequence[str] = ()) -> _Table:
        """An inline table value: messages say [name] key.sub."""
        return _Table(self.file, self.name, self.data[key], allowed, required, prefix=f"{self.prefix}{key}.")


def _grid(duration: float, dt: float) -> FloatArray:
    step = min(dt, GRID_STEP)
    n = math.floor(duration / step + 1e-9)
    t = np.arange(n + 1, dtype=np.float64) * step
    return t if t[-1] >= duration - 1e-12 else np.append(t, duration)


def _check_finite(values: FloatArray, t: FloatArray, loc: str, src: str, extra: str = "") -> None:
    bad = ~np.isfinite(values)
    if np.any(bad):
        idx = np.unravel_index(int(np.argmax(bad)), values.shape)
        raise TopologyError(
            f"{loc}: expected finite values of {src!r} on [0, {t[-1]:g}], got {values[idx]} at "
            f"t = {t[idx[0]]:g}{extra}"
        )


def _expr(tab: _Table, key: str, src: object, variables: Sequence[str], constants: dict[str, float]) -> Expr:
    if not isinstance(src, str):
        raise tab.err(key, "an expression string", src)
    return compile_expr(src, variables, tab.loc(key), constants)


def _constants(tab: _Table, reserved: Sequence[str]) -> dict[str, float]:
    if not tab.has("constants"):
        return {}
    sub = tab.data["constants"]
    if not isinstance(sub, dict):
        raise tab.err("constants", "a table of name = number", sub)
    out: dict[str, float] = {}
    for name, v in sub.items():
        bad_name = (
            not name.isidentifier()
            or keyword.iskeyword(name)
            or name.startswith("_")
            or name in reserved
            or name in FUNCTIONS
            or name in BUILTIN_CONSTANTS
        )
        if bad_name:
            raise tab.err(
                f"constants.{name}",
                "an identifier that is not t, a variable, a function, pi or e",
                got=f"name {name!r}",
            )
        x = _finite(v)
        if x is None:
            raise tab.err(f"constants.{name}", "a finite number", v)
        out[name] = x
    return out


def _distribution(tab: _Table, key: str, default: Distribution) -> Distribution:
    if not tab.has(key):
        return default
    kinds = ("uniform", "normal", "constant")
    raw = tab.data[key]
    if not isinstance(raw, dict):
        raise tab.err(key, "a table {distribution = ..., ...}", raw)
    kind = raw.get("distribution")
    if kind not in kinds:
        raise tab.err(
            f"{key}.distribution",
            "one of " + ", ".join(repr(k) for k in kinds),
            kind,
            got=None if "distribution" in raw else "nothing",
        )
    if kind == "uniform":
        sub = tab.table(key, ("distribution", "low", "high"), ("low", "high"))
        low, high = sub.number("low"), sub.number("high")
        if high < low:
            raise sub.err("high", f"a number >= low = {low:g}", sub.data["high"])
        return Distribution("uniform", low, high)
    if kind == "normal":
        sub = tab.table(key, ("distribution", "mean", "std"), ("mean", "std"))
        return Distribution("normal", sub.number("mean"), sub.number("std", lo=0.0))
    sub = tab.table(key, ("distribution", "value"), ("value",))
    return Distribution("constant", sub.number("value"))


def _dynamics(file: str, raw: object) -> Dynamics:
    tab = _Table(file, "dynamics", raw, ("preset", "A", "B", "C", "plant", "unicycle"))
    preset: str | None = None
    if tab.has("preset"):
        explicit = [k for k in ("A", "B", "C") if tab.has(k)]
        if explicit:
            raise tab.err(
                explicit[0],
                "either preset or explicit A, B, C, not both",
                got=f"preset = {tab.data['preset']!r} and {', '.join(explicit)}",
            )
        preset = tab.string("preset", choices=tuple(PRESETS))
        A, B, C = PRESETS[preset]
    else:
        for k in ("A", "B", "C"):
            if not tab.has(k):
                raise tab.err(k, "a matrix (or a preset: " + ", ".join(PRESETS) + ")", got="nothing")
        A = tab.matrix("A", None, None, "square (n x n)")
        n = A.shape[0]
        if A.shape[1] != n:
            raise tab.err("A", "a square (n x n) matrix", got=f"a {A.shape[0]} x {A.shape[1]} matrix")
        B = tab.matrix("B", n, None, f"(n x p) = ({n} x p)")
        C = tab.matrix("C", None, n, f"(q x n) = (q x {n})")
    plant = tab.string("plant", "linear", ("linear", "unicycle"))
    uni: UnicycleParams | None = None
    if plant == "unicycle":
        if not tab.has("unicycle"):
            raise tab.err("unicycle", "a [dynamics.unicycle] table for plant = 'unicycle'", got="nothing")
        A2, B2, _ = PRESETS["example2"]
        if A.shape != A2.shape or B.shape != B2.shape or not (np.allclose(A, A2) and np.allclose(B, B2)):
            raise tab.err(
                "plant",
                "A, B of the 2-D double integrator (n = 4, p = 2; preset 'example2') for plant = 'unicycle'",
                got=f"n = {A.shape[0]}, p = {B.shape[1]} with other A, B",
            )
        sub = _Table(
            file,
            "dynamics.unicycle",
            tab.data["unicycle"],
            ("mass", "inertia", "hand"),
            ("mass", "inertia", "hand"),
        )
        uni = UnicycleParams(
            mass=sub.number("mass", lo=0.0, strict=True),
            inertia=sub.number("inertia", lo=0.0, strict=True),
            hand=sub.number("hand", lo=0.0, strict=True),
        )
    elif tab.has("unicycle"):
        raise tab.err(
            "unicycle", "no [dynamics.unicycle] table for plant = 'linear'", got="a [dynamics.unicycle] table"
        )
    return Dynamics(A=A, B=B, C=C, plant=plant, unicycle=uni, preset=preset)  # type: ignore[arg-type]


def _agents(file: str, raw: object) -> tuple[tuple[int, ...], int | None, tuple[int, ...]]:
    tab = _Table(file, "agents", raw, ("leader", "followers", "external"), ("followers",))
    leader = tab.integer("leader", lo=0) if tab.has("leader") else None
    fol = tab.array("followers")
    if not fol:
        raise tab.err("followers", "a non-empty array of integer ids", fol)
    seen: set[int] = set()
    for k, a in enumerate(fol):
        if not isinstance(a, int) or isinstance(a, bool) or a < 0:
            raise tab.err(f"followers[{k}]", "a non-negative integer id", a)
        if a in seen:
            raise tab.err(f"followers[{k}]", "unique follower ids", got=f"id {a} twice")
        if a == leader:
            raise tab.err(f"followers[{k}]", f"follower ids other than the leader {leader}", got=f"id {a}")
        seen.add(a)
    ext = tab.array("external") if tab.has("external") else []
    for k, a in enumerate(ext):
        if not isinstance(a, int) or isinstance(a, bool) or a < 0:
            raise tab.err(f"external[{k}]", "a non-negative integer id", a)
        if a in seen or a == leader:
            raise tab.err(f"external[{k}]", "ids that are neither followers nor the leader", got=f"id {a}")
    return tuple(fol), leader, tuple(ext)  # type: ignore[arg-type]


def _graph(
    file: str, raw: object, followers: tuple[int, ...], leader: int | None, external: tuple[int, ...] = ()
) -> Graph:
    tab = _Table(file, "graph", raw, ("edges", "undirected_edges"))
    known = set(followers) | set(external) | ({leader} if leader is not None else set())
    edges: list[Edge] = []
    seen: dict[tuple[int, int], str] = {}
    into: dict[int, float] = {}  # sum of the in-weights of each agent (a row of the Laplacian)

    def parse(key: str, both: bool) -> None:
        if not tab.has(key):
            return
        for k, e in enumerate(tab.array(key)):
            loc = f"{key}[{k}]"
            form = "[a, b, weight]" if both else "[from, to, weight]"
            ok = (
                isinstance(e, list)
                and len(e) == 3
                and all(isinstance(x, int) and not isinstance(x, bool) for x in e[:2])
                and _is_number(e[2])
            )
            if not ok:
                raise tab.err(loc, f"{form} with integer ids and a number weight", e)
            a, b, w = int(e[0]), int(e[1]), float(e[2])  # type: ignore[index]
            for x in (a, b):
                if x not in known:
                    raise tab.err(loc, f"agent ids among {sorted(known)}", got=f"unknown id {x} in {e}")
            if a == b:
                raise tab.err(loc, "an edge between two different agents", got=f"self-loop {e}")
            if not (math.isfinite(w) and w > 0):
                raise tab.err(loc, "a finite weight > 0", got=f"weight {e[2]!r} in {e}")  # type: ignore[index]
            for s, d in ((a, b), (b, a)) if both else ((a, b),):
                if (s, d) in seen:
                    raise tab.err(
                        loc, "no duplicate edges", got=f"edge {s} -> {d} again (first at {seen[(s, d)]})"
                    )
                seen[(s, d)] = loc
                into[d] = into.get(d, 0.0) + w
                if not math.isfinite(into[d]):
                    raise tab.err(
                        loc,
                        f"weights whose sum into agent {d} is finite (a row of the Laplacian)",
                        got=f"weight {w:g} in {e}, which makes the sum overflow",
                    )
                edges.append(Edge(src=s, dst=d, weight=w))

    parse("edges", False)
    parse("undirected_edges", True)
    if external:
        for e in edges:
            if e.dst in external:
                raise TopologyError(
                    f"{file}: [graph]: expected only edges into the file's own followers in a single-agent "
                    f"view ([agents] external = {list(external)}), got edge {e.src} -> {e.dst}"
                )
    return Graph(followers=followers, edges=tuple(edges), leader=leader, external=external)


def _simulation(file: str, raw: object) -> SimulationSpec:
    tab = _Table(file, "simulation", raw, ("duration", "dt", "record_rate"))
    d = SimulationSpec()
    duration = tab.number("duration", d.duration, lo=0.0, strict=True)
    dt = tab.number("dt", d.dt, lo=0.0, strict=True)
    if dt > duration:
        raise tab.err("dt", f"a step <= duration = {duration:g}", got=f"{dt:g}")
    steps = duration / min(dt, GRID_STEP)
    if steps > MAX_GRID_STEPS:
        key = "dt" if dt < GRID_STEP and duration / GRID_STEP <= MAX_GRID_STEPS else "duration"
        raise tab.err(
            key,
            f"duration / min(dt, {GRID_STEP:g}) <= {MAX_GRID_STEPS:g} (the loader checks every expression on "
            "that grid)",
            got=f"{duration:g} / {min(dt, GRID_STEP):g} = {steps:.3g} steps",
        )
    return SimulationSpec(
        duration=duration, dt=dt, record_rate=tab.number("record_rate", d.record_rate, lo=0.0, strict=True)
    )


def _shape(file: str, raw: object, n: int, n_followers: int, grid: FloatArray | None) -> Shape:
    tab = _Table(
        file, "shape", raw, ("constants", "components", "phases", "segment"), ("components", "phases")
    )
    consts = _constants(tab, ("t", "phi", "k"))
    comps = tab.array("components")
    if len(comps) != n:
        raise tab.err("components", f"n = {n} expression strings", got=f"{len(comps)} entries")
    exprs = [_expr(tab, f"components[{j}]", s, ("phi",), consts) for j, s in enumerate(comps)]
    phase_src = tab.array("phases")
    if not phase_src:
        raise tab.err("phases", "a non-empty array of phase expressions (one per base shape)", phase_src)
    phases = np.empty(len(phase_src))
    for k, s in enumerate(phase_src):
        e = _expr(tab, f"phases[{k}]", s, ("k",), consts)
        if "t" in e.names:
            raise tab.err(f"phases[{k}]", "an expression of k and the constants (not of t)", s)
        val = float(e(k=float(k + 1)))
        if not math.isfinite(val):
            raise tab.err(f"phases[{k}]", "a finite value", got=f"{val} from {s!r} at k = {k + 1}")
        phases[k] = val
    phases.setflags(write=False)
    n_base = len(phase_src)

    def base(t: FloatArray) -> FloatArray:
        tt = np.asarray(t, dtype=np.float64)
        cols = [np.broadcast_to(e(t=tt[..., None], phi=phases), (*tt.shape, n_base)) for e in exprs]
        return np.stack(cols, axis=-1)

    for j, e in enumerate(exprs):
        if grid is None:  # found finite on the grid before (parse_scenario's grid_checked)
            break
        vals = np.broadcast_to(e(t=grid[:, None], phi=phases), (grid.shape[0], n_base))
        bad = ~np.isfinite(vals)
        if np.any(bad):
            ti, ki = np.unravel_index(int(np.argmax(bad)), bad.shape)
            raise TopologyError(
                f"{tab.loc(f'components[{j}]')}: expected finite values of {e.src!r} on [0, {grid[-1]:g}], "
                f"got {vals[ti, ki]} at t = {grid[ti]:g} for base shape k = {ki + 1} (phi = {phases[ki]:g})"
            )

    segments: list[Segment] = []
    if tab.has("segment"):
        segs = tab.array("segment")
        if not segs:
            raise tab.err("segment", "at least one [[shape.segment]]", segs)
        for s_idx, sraw in enumerate(segs):
            sub = _Table(file, f"shape.segment[{s_idx}]", sraw, ("start", "average"), ("start", "average"))
            start = sub.number("start")
            if s_idx == 0 and start != 0.0:
                raise sub.err("start", "0 for the first segment", sub.data["start"])
            if segments and start <= segments[-1].start:
                raise sub.err(
                    "start", f"a start > the previous segment's {segments[-1].start:g}", sub.data["start"]
                )
            avg = sub.array("average")
            if len(avg) != n_followers:
                raise sub.err(
                    "average",
                    f"N = {n_followers} lists of base-shape indices (one per follower)",
                    got=f"{len(avg)} entries",
                )
            groups: list[tuple[int, ...]] = []
            for i, grp in enumerate(avg):
                ok = (
                    isinstance(grp, list)
                    and grp
                    and all(isinstance(b, int) and not isinstance(b, bool) and 1 <= b <= n_base for b in grp)
                )
                if not ok:
                    raise sub.err(
                        f"average[{i}]", f"a non-empty list of base-shape indices in 1..{n_base}", grp
                    )
                groups.append(tuple(grp))  # type: ignore[arg-type]
            segments.append(Segment(start=start, groups=tuple(groups)))
    else:
        if n_base < n_followers:
            raise tab.err(
                "phases",
                f"at least N = {n_followers} base shapes when no [[shape.segment]] is given",
                got=f"{n_base}",
            )
        segments.append(Segment(start=0.0, groups=tuple((i + 1,) for i in range(n_followers))))
    return Shape(base=base, segments=tuple(segments), n_base=n_base, source=copy.deepcopy(tab.data))


def _leader_input(file: str, raw: object, p: int, grid: FloatArray | None) -> LeaderInput:
    def zero(t: FloatArray) -> FloatArray:
        return np.zeros((*np.shape(t), p))

    if raw is None:
        return LeaderInput(fn=zero, expressions=(), zero=True)
    tab = _Table(file, "leader_input", raw, ("u0", "constants"))
    consts = _constants(tab, ("t",))
    if not tab.has("u0") or tab.data["u0"] == "zero":
        return LeaderInput(fn=zero, expressions=(), zero=True)
    u0 = tab.data["u0"]
    if not isinstance(u0, list) or len(u0) != p:
        raise tab.err(
            "u0",
            f'p = {p} expression strings or "zero"',
            u0,
            got=f"{len(u0)} entries" if isinstance(u0, list) else None,
        )
    exprs = [_expr(tab, f"u0[{j}]", s, (), consts) for j, s in enumerate(u0)]
    for j, e in enumerate(exprs):
        if grid is None:
            break
        _check_finite(e(t=grid), grid, tab.loc(f"u0[{j}]"), e.src)

    def fn(t: FloatArray) -> FloatArray:
        tt = np.asarray(t, dtype=np.float64)
        return np.stack([e(t=tt) for e in exprs], axis=-1)

    return LeaderInput(fn=fn, expressions=tuple(e.src for e in exprs), zero=False)


def _protocol(file: str, raw: object) -> ProtocolSpec:
    tab = _Table(
        file,
        "protocol",
        raw,
        ("name", "variant", "beta", "delta", "epsilon", "gamma", "rho", "k_edge", "c_edge0", "c0"),
        ("name",),
    )
    d = ProtocolSpec(name="bounded_input_tracking")
    name: ProtocolName = tab.string("name", choices=PROTOCOLS)  # type: ignore[assignment]
    return ProtocolSpec(
        name=name,
        variant=tab.string("variant", d.variant, ("discontinuous", "continuous")),  # type: ignore[arg-type]
        beta=tab.number("beta", d.beta, lo=0.0),
        delta=tab.number("delta", d.delta, lo=0.0, strict=True),
        epsilon=tab.number("epsilon", d.epsilon, lo=0.0),
        gamma=tab.string("gamma", d.gamma, ("auto", "identity", "state")),  # type: ignore[arg-type]
        rho=tab.string("rho", d.rho, ("output", "oracle", "zero")),  # type: ignore[arg-type]
        k_edge=tab.number("k_edge", d.k_edge, lo=0.0, strict=True),
        c0=_distribution(tab, "c0", d.c0),
        c_edge0=tab.number("c_edge0", d.c_edge0, lo=0.0),
    )


def _initial(file: str, raw: object, n: int) -> InitialSpec:
    tab = _Table(file, "initial", raw, ("seed", "x", "theta", "leader_x"))
    d = InitialSpec()
    lx = tuple(tab.numbers("leader_x", n)) if tab.has("leader_x") else None
    return InitialSpec(
        seed=tab.integer("seed", d.seed, lo=0),
        x=_distribution(tab, "x", d.x),
        theta=_distribution(tab, "theta", d.theta),
        leader_x=lx,
    )


def _poles(tab: _Table, n: int) -> tuple[complex, ...]:
    raw = tab.array("poles")
    expected = f"n = {n} poles closed under conjugation"
    vals: list[complex] = []
    for k, v in enumerate(raw):
        try:
            if isinstance(v, bool) or not isinstance(v, str | int | float):
                raise ValueError
            z = complex(v.replace(" ", "")) if isinstance(v, str) else complex(v)
        except ValueError:
            raise tab.err(f"poles[{k}]", 'a complex number string such as "-10+10j"', v) from None
        if not (math.isfinite(z.real) and math.isfinite(z.imag)):
            raise tab.err(f"poles[{k}]", "a finite pole", v)
        vals.append(z)
    got = "[" + ", ".join(repr(v) for v in raw) + "]"
    if len(vals) != n:
        raise tab.err("poles", expected, got=f"{len(vals)}: {got}")
    rest = list(vals)
    out: list[complex] = []
    while rest:
        z = rest.pop(0)
        tol = 1e-9 * max(1.0, abs(z))
        if abs(z.imag) <= tol:
            out.append(complex(z.real, 0.0))
            continue
        match = [i for i, w in enumerate(rest) if abs(w - z.conjugate()) <= tol]
        if not match:
            raise tab.err("poles", expected, got=f"{got} ({v_str(z)} has no conjugate)")
        rest.pop(match[0])
        out += [z, z.conjugate()]
    unstable = [z for z in out if z.real >= 0]
    if unstable:
        raise tab.err(
            "poles",
            "poles with negative real part (A + B K2 Hurwitz)",
            got=f"{got} ({', '.join(v_str(z) for z in unstable)})",
        )
    return tuple(out)


def v_str(z: complex) -> str:
    """A pole as people write it: -10+10j, -1."""
    return f"{z.real:g}" if z.imag == 0 else f"{z.real:g}{z.imag:+g}j"


def _design(file: str, raw: object, dyn: Dynamics) -> DesignSpec:
    tab = _Table(file, "design", raw, ("k2", "observer", "k1", "s_rhs", "gains_preset"))
    d = DesignSpec()
    # No k2 given: LQR with identity weights, a design that exists whenever (A, B) is stabilizable.
    k2 = K2Spec(method="lqr", lqr_q=(1.0,) * dyn.n, lqr_r=(1.0,) * dyn.p)
    if tab.has("k2"):
        m = tab.data["k2"].get("method", "poles") if isinstance(tab.data["k2"], dict) else None
        if m == "poles":
            sub = tab.table("k2", ("method", "poles"), ("poles",))
            k2 = K2Spec(method="poles", poles=_poles(sub, dyn.n))
        elif m == "lqr":
            sub = tab.table("k2", ("method", "q", "r"), ("q", "r"))
            k2 = K2Spec(
                method="lqr",
                lqr_q=tuple(sub.numbers("q", dyn.n, lo=0.0)),
                lqr_r=tuple(sub.numbers("r", dyn.p, lo=0.0, strict=True)),
            )
        else:
            raise tab.err(
                "k2.method" if m is not None else "k2",
                "method 'poles' or 'lqr'",
                m if m is not None else tab.data["k2"],
            )
    obs = d.observer
    if tab.has("observer"):
        sub = tab.table("observer", ("q_min", "margin", "decay"))
        obs = ObserverSpec(
            q_min=sub.number("q_min", obs.q_min, lo=0.0, strict=True),
            margin=sub.number("margin", obs.margin, lo=0.0),
            decay=sub.number("decay", obs.decay, lo=0.0),
        )
    k1 = tab.matrix("k1", dyn.p, dyn.n, f"(p x n) = ({dyn.p} x {dyn.n})") if tab.has("k1") else None
    gp: str | None = None
    if tab.has("gains_preset"):
        gp = tab.string("gains_preset", choices=tuple(GAINS_PRESETS))
        dims = GAINS_PRESETS[gp]
        if (dyn.n, dyn.p, dyn.q) != dims:
            raise tab.err(
                "gains_preset",
                f"dynamics with (n, p, q) = {dims} for {gp!r}",
                got=f"(n, p, q) = {(dyn.n, dyn.p, dyn.q)}",
            )
    return DesignSpec(
        k2=k2, observer=obs, k1=k1, s_rhs=tab.number("s_rhs", d.s_rhs, lo=0.0, strict=True), gains_preset=gp
    )


def _report(file: str, raw: object, n: int, duration: float) -> ReportSpec:
    tab = _Table(file, "report", raw, ("position", "snapshots"))
    d = ReportSpec()
    pos = d.position
    if tab.has("position"):
        v = tab.data["position"]
        ok = (
            isinstance(v, list)
            and len(v) == 2
            and all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x < n for x in v)
            and v[0] != v[1]
        )
        if not ok:
            raise tab.err("position", f"two distinct state indices in 0..{n - 1}", v)
        pos = (int(v[0]), int(v[1]))  # type: ignore[index]
    snaps = d.snapshots
    if tab.has("snapshots"):
        vals = tab.numbers("snapshots")
        for k, s in enumerate(vals):
            if not 0.0 <= s <= duration:
                raise tab.err(f"snapshots[{k}]", f"a time in [0, {duration:g}]", got=f"{s:g}")
        snaps = tuple(vals)
    return ReportSpec(position=pos, snapshots=snaps)


def _deepest(text: str) -> tuple[int, int, int]:
    """(line, column, depth) of the deepest [ / { nesting, skipping strings and comments: a hint for a
    message, not a TOML parser."""
    depth, best, where = 0, 0, (1, 1)
    line, col, quote, escaped, comment = 1, 0, "", False, False
    for ch in text:
        col += 1
        if ch == "\n":
            line, col, comment = line + 1, 0, False
        elif comment:
            continue
        elif quote:
            if escaped:
                escaped = False
            elif ch == "\\" and quote == '"':
                escaped = True
            elif ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            comment = True
        elif ch in "[{":
            depth += 1
            if depth > best:
                best, where = depth, (line, col)
        elif ch in "]}":
            depth = max(0, depth - 1)
    return where[0], where[1], best


def parse_scenario(text: str, path: str, *, grid_checked: bool = False) -> Scenario:
    """Parse and validate a topology file's text; `path` names the file in messages.

    grid_checked: the expressions of this very text were found finite on the grid before (by this
    code: load_scenario's record of it), so their evaluation on the grid, most of the cost, is skipped;
    every other check runs."""
    file = str(path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TopologyError(f"{file}: expected valid TOML, got a syntax error: {exc}") from None
    except RecursionError:  # tomllib recurses into nested arrays and inline tables
        line, col, depth = _deepest(text)
        raise TopologyError(
            f"{file}: expected valid TOML, got arrays or inline tables nested too deeply for the parser "
            f"({depth} levels at line {line}, column {col})"
        ) from None
    for key in doc:
        if key not in _TOP_TABLES:
            raise TopologyError(
                f"{file}: [{key}]: expected one of the tables {', '.join(_TOP_TABLES)}, "
                f"got unknown table {key!r}"
            )
    for key in _REQUIRED_TOP:
        if key not in doc:
            raise TopologyError(f"{file}: [{key}]: expected a [{key}] table (required), got nothing")
    empty: dict[str, object] = {}
    meta = _Table(file, "scenario", doc.get("scenario", empty), ("name", "description"))
    name = meta.string("name", Path(file).stem)
    meta.string("description", "")

    dyn = _dynamics(file, doc["dynamics"])
    followers, leader, external = _agents(file, doc["agents"])
    graph = _graph(file, doc.get("graph", empty), followers, leader, external)
    sim = _simulation(file, doc.get("simulation", empty))
    grid = None if grid_checked else _grid(sim.duration, sim.dt)
    shape = _shape(file, doc["shape"], dyn.n, len(followers), grid)
    u0 = _leader_input(file, doc.get("leader_input"), dyn.p, grid)
    return Scenario(
        name=name,
        path=file,
        source_text=text,
        dynamics=dyn,
        graph=graph,
        shape=shape,
        leader_input=u0,
        protocol=_protocol(file, doc["protocol"]),
        initial=_initial(file, doc.get("initial", empty), dyn.n),
        design=_design(file, doc.get("design", empty), dyn),
        simulation=sim,
        report=_report(file, doc.get("report", empty), dyn.n, sim.duration),
    )


# (path, text) -> its Scenario. Validating the expressions on the grid costs 0.2-1 s per text
# (200 001 times x every base shape; done once per text and code version, see _grid_mark); an agent
# process loads its file twice (CLI checks, then the command), and the children `tvf swarm` forks
# inherit the launcher's loads. parse_scenario is a pure function of (text, path, grid_checked) and
# Scenario is frozen with read-only arrays, so sharing one is sound.
_LOADED: dict[tuple[str, str], Scenario] = {}


def _grid_mark(path: str, text: str) -> Path | None:
    """The file whose existence records that this code found `text`'s expressions finite on its grid
    (keyed by the package's sources and the text, not the path, which only names the file in
    messages; None: no cache directory to be had)."""
    from tvf_mesh import cache_base, source_hash

    h = hashlib.sha256(f"{source_hash()}\0".encode())
    h.update(text.encode())
    try:
        return cache_base() / "grid-checked" / h.hexdigest()
    except RuntimeError:  # Path.home() without a home
        return None


GRID_MARKS_MAX = 1024  # marks kept (empty files); beyond, the directory starts afresh


def _set_mark(mark: Path) -> None:
    """Best effort: without its mark the next load of the text checks the grid again."""
    try:
        mark.parent.mkdir(parents=True, exist_ok=True)
        old = list(mark.parent.iterdir())
        if len(old) >= GRID_MARKS_MAX:  # e.g. a fuzzer's many texts
            for p in old:
                p.unlink(missing_ok=True)
        mark.touch()
    except OSError:
        pass


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a topology file (TOML). The file is read every time; the same text is
    parsed once per process. Evaluating the expressions on the grid (0.2-1 s, most of a load) is
    done once per text and version of this code: a mark in the cache directory records that it
    passed (a file whose expressions fail never gets one)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise TopologyError(
            f"{path}: expected a readable UTF-8 TOML file, got {type(exc).__name__}: {exc}"
        ) from None
    key = (str(path), text)
    sc = _LOADED.get(key)
    if sc is None:
        mark = _grid_mark(str(path), text)
        checked = mark is not None and mark.exists()
        sc = parse_scenario(text, str(path), grid_checked=checked)
        if mark is not None and not checked:
            _set_mark(mark)
        if len(_LOADED) >= 16:  # a long process (tests, experiments) loading many files
            _LOADED.pop(next(iter(_LOADED)))
        _LOADED[key] = sc
    return sc


# Used by callers that want the grid the loader validated expressions on.
def validation_grid(scenario: Scenario) -> FloatArray:
    """Times at which the loader checked the expressions: step min(dt, 0.01) over [0, duration]."""
    return _grid(scenario.simulation.duration, scenario.simulation.dt)


__all__ = ["GAINS_PRESETS", "PRESETS", "load_scenario", "parse_scenario", "v_str", "validation_grid"]
