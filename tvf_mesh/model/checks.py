"""Assumption checks of the paper's theorems, per protocol (docs/design.md §1).

`check_assumptions` returns one `Check` per assumption that applies to the scenario's protocol, each
naming the offenders (agents, edges, modes, times) when it fails; `require_assumptions` raises an
AssumptionError listing every failing check.

Applicability:
* all: at least one follower; (A, B) stabilizable; leader present for the tracking protocols and
  absent for the stabilization ones; leader input; c_i(0) support; the shape residual when K1 is known.
* output protocols (all but the *_state ones): (A, C) detectable.
* graph: undirected_tracking → follower subgraph undirected + spanning tree rooted at the leader;
  undirected_stabilization → undirected and connected; directed_full_access → spanning tree rooted at
  the leader + every follower hears it; directed_stabilization(_state) → strongly connected;
  directed_tracking(_state), bounded_input_tracking → spanning tree rooted at the leader.
  Leader protocols: the leader has no in-edges.
* leader input: u0 ≡ 0 except for bounded_input_tracking, which needs beta > 0 and max ‖u0‖ ≤ beta
  (sampled with step min(dt, 0.01) over [0, duration]).
* c_i(0): >= 1 (bounded_input_tracking), > 0 (other directed protocols), >= 0 (undirected ones, which
  also need c_ij(0) >= 0).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tvf_mesh.errors import AssumptionError, DesignError
from tvf_mesh.model.scenario import LEADER_PROTOCOLS, STATE_PROTOCOLS, Distribution, Edge, Graph, Scenario
from tvf_mesh.model.shapes import SHAPE_RESIDUAL_TOL, shape_residual_report
from tvf_mesh.model.topology import validation_grid

FloatArray = NDArray[np.float64]

MARGINAL_RE = -1e-9  # eigenvalues with Re >= this count as not asymptotically stable
RANK_TOL = 1e-9  # relative singular-value tolerance of the PBH rank tests

# Check names (also the names in AssumptionError messages).
FOLLOWERS = "at least one follower"
WHOLE_GRAPH = "the whole graph is described"
LEADER_PRESENT = "a leader exists"
NO_LEADER = "no leader (stabilization protocol)"
STABILIZABLE = "(A, B) stabilizable"
DETECTABLE = "(A, C) detectable"
LEADER_NO_IN = "leader receives no information from followers"
SPANNING_TREE = "directed spanning tree rooted at the leader"
FOLLOWERS_UNDIRECTED = "follower subgraph undirected"
UNDIRECTED = "graph undirected"
CONNECTED = "undirected graph connected"
FULL_ACCESS = "every follower hears the leader"
STRONGLY_CONNECTED = "graph strongly connected"
U0_ZERO = "leader input u0 = 0"
U0_BOUNDED = "leader input bounded by beta"
BETA_POSITIVE = "beta > 0"
C0_SUPPORT = "initial coupling weights c_i(0)"
C_EDGE0 = "initial edge weights c_ij(0) >= 0"
SHAPE = "shape satisfies dh/dt = (A + B K1) h"

_DIRECTED = frozenset(
    {
        "directed_full_access",
        "directed_stabilization",
        "directed_stabilization_state",
        "directed_tracking",
        "directed_tracking_state",
    }
)
_SPANNING_TREE_PROTOCOLS = frozenset(
    {
        "undirected_tracking",
        "directed_full_access",
        "directed_tracking",
        "directed_tracking_state",
        "bounded_input_tracking",
    }
)


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str
    offenders: tuple[str, ...] = ()

    def message(self) -> str:
        return f"Assumption '{self.name}' {'holds' if self.ok else 'fails'}: {self.detail}"


def _ids(ids: Iterable[int]) -> str:
    return ", ".join(str(i) for i in ids)


# ---------------------------------------------------------------- (A, B, C)


def _fmt_eig(z: complex) -> str:
    z = complex(z)
    return f"{z.real:.4g}" if abs(z.imag) < 1e-12 else f"{z.real:.4g}{z.imag:+.4g}j"


def uncontrollable_modes(A: FloatArray, B: FloatArray) -> list[complex]:
    """Eigenvalues of A with Re >= -1e-9 that fail the PBH test rank [A - λI, B] = n (SVD, relative tol)."""
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    n = A.shape[0]
    scale = max(1.0, float(np.linalg.norm(np.hstack([A, B]), 2)))
    bad: list[complex] = []
    for lam in np.linalg.eigvals(A):
        if lam.real < MARGINAL_RE:
            continue
        sv = np.linalg.svd(np.hstack([A - lam * np.eye(n), B.astype(np.complex128)]), compute_uv=False)
        # [A - λI, B] is n x (n+p): n singular values, the smallest decides the rank
        if sv[-1] <= RANK_TOL * scale and not any(abs(lam - b) < 1e-8 * scale for b in bad):
            bad.append(complex(lam))
    return bad


def stabilizable(A: FloatArray, B: FloatArray) -> bool:
    """PBH: rank [A − λI, B] = n for every eigenvalue λ of A with Re λ >= −1e-9."""
    return not uncontrollable_modes(A, B)


def undetectable_modes(A: FloatArray, C: FloatArray) -> list[complex]:
    """Eigenvalues of A with Re >= −1e-9 that fail rank [A − λI; C] = n."""
    return uncontrollable_modes(np.asarray(A, dtype=np.float64).T, np.asarray(C, dtype=np.float64).T)


def detectable(A: FloatArray, C: FloatArray) -> bool:
    """PBH (dual): rank [A − λI; C] = n for every eigenvalue λ of A with Re λ >= −1e-9."""
    return not undetectable_modes(A, C)


# ---------------------------------------------------------------- graphs


def reachable_from(graph: Graph, root: int) -> set[int]:
    """Agents with a directed path from `root` (information flows src -> dst), root included."""
    out: dict[int, list[int]] = {}
    for e in graph.edges:
        out.setdefault(e.src, []).append(e.dst)
    seen, stack = {root}, [root]
    while stack:
        for d in out.get(stack.pop(), []):
            if d not in seen:
                seen.add(d)
                stack.append(d)
    return seen


def strongly_connected_components(graph: Graph) -> list[tuple[int, ...]]:
    """SCCs of the follower subgraph, each sorted, ordered by smallest id (small graphs: reachability)."""
    fol = set(graph.followers)
    sub = Graph(
        followers=graph.followers, edges=tuple(e for e in graph.edges if e.src in fol and e.dst in fol)
    )
    reach = {a: reachable_from(sub, a) for a in graph.followers}
    comps: list[tuple[int, ...]] = []
    done: set[int] = set()
    for a in sorted(graph.followers):
        if a in done:
            continue
        comp = tuple(sorted(b for b in reach[a] if a in reach[b]))
        done |= set(comp)
        comps.append(comp)
    return comps


def undirected_components(graph: Graph) -> list[tuple[int, ...]]:
    """Connected components of the follower subgraph with edge directions ignored."""
    fol = set(graph.followers)
    both = tuple(e for e in graph.edges if e.src in fol and e.dst in fol)
    sym = Graph(followers=graph.followers, edges=both + tuple(Edge(e.dst, e.src, e.weight) for e in both))
    comps: list[tuple[int, ...]] = []
    done: set[int] = set()
    for a in sorted(graph.followers):
        if a not in done:
            comp = tuple(sorted(reachable_from(sym, a) & fol))
            done |= set(comp)
            comps.append(comp)
    return comps


def asymmetric_pairs(graph: Graph) -> list[tuple[int, int, float, float]]:
    """Follower pairs (i, j), i < j, with a_ij != a_ji: (i, j, a_ij, a_ji)."""
    fol = set(graph.followers)
    w: dict[tuple[int, int], float] = {}
    for e in graph.edges:
        if e.src in fol and e.dst in fol:
            w[(e.dst, e.src)] = w.get((e.dst, e.src), 0.0) + e.weight  # a_{dst,src}
    pairs = sorted({(min(i, j), max(i, j)) for i, j in w})
    out = []
    for i, j in pairs:
        aij, aji = w.get((i, j), 0.0), w.get((j, i), 0.0)
        if not math.isclose(aij, aji, rel_tol=1e-12, abs_tol=0.0):
            out.append((i, j, aij, aji))
    return out


def check_spanning_tree(graph: Graph) -> Check:
    if graph.leader is None:
        return Check(SPANNING_TREE, False, "there is no leader to root the tree", ("leader",))
    reach = reachable_from(graph, graph.leader)
    missing = [a for a in graph.followers if a not in reach]
    if missing:
        who = "follower" if len(missing) == 1 else "followers"
        verb = "is" if len(missing) == 1 else "are"
        return Check(
            SPANNING_TREE,
            False,
            f"{who} {_ids(missing)} {verb} not reachable from leader {graph.leader}",
            tuple(str(a) for a in missing),
        )
    return Check(SPANNING_TREE, True, f"every follower is reachable from leader {graph.leader}")


def check_leader_no_in_edges(graph: Graph) -> Check:
    bad = [e for e in graph.edges if graph.leader is not None and e.dst == graph.leader]
    if bad:
        names = tuple(f"{e.src}->{e.dst}" for e in bad)
        return Check(LEADER_NO_IN, False, f"leader {graph.leader} hears edges {', '.join(names)}", names)
    return Check(LEADER_NO_IN, True, "no edge ends at the leader")


def check_followers_undirected(graph: Graph, name: str = FOLLOWERS_UNDIRECTED) -> Check:
    bad = asymmetric_pairs(graph)
    if bad:
        # name the edge that exists first: "a_3,1 = 1 but a_1,3 = 0"
        parts = [
            f"a_{i},{j} = {aij:g} but a_{j},{i} = {aji:g}"
            if aij >= aji
            else f"a_{j},{i} = {aji:g} but a_{i},{j} = {aij:g}"
            for i, j, aij, aji in bad
        ]
        detail = "; ".join(parts)
        return Check(name, False, f"asymmetric pairs: {detail}", tuple(f"{i}-{j}" for i, j, _, _ in bad))
    return Check(name, True, "a_ij = a_ji for every follower pair")


def check_connected(graph: Graph) -> Check:
    comps = undirected_components(graph)
    if len(comps) > 1:
        names = tuple("{" + _ids(c) + "}" for c in comps)
        return Check(CONNECTED, False, f"{len(comps)} components {', '.join(names)}", names)
    return Check(CONNECTED, True, "one connected component")


def check_strongly_connected(graph: Graph) -> Check:
    comps = strongly_connected_components(graph)
    if len(comps) > 1:
        names = tuple("{" + _ids(c) + "}" for c in comps)
        # one concrete unreachable pair makes the message actionable
        a = comps[0][0]
        reach = reachable_from(graph, a)
        pair = next(((x, y) for x in (a,) for y in sorted(graph.followers) if y not in reach), None)
        if pair is None:
            b = comps[1][0]
            pair = (b, next(y for y in sorted(graph.followers) if y not in reachable_from(graph, b)))
        return Check(
            STRONGLY_CONNECTED,
            False,
            f"{len(comps)} strongly connected components {', '.join(names)}; "
            f"e.g. {pair[1]} is not reachable from {pair[0]}",
            names,
        )
    return Check(STRONGLY_CONNECTED, True, "every follower reaches every other")


def check_full_access(graph: Graph) -> Check:
    d = graph.leader_weights()
    missing = [a for a, di in zip(graph.followers, d, strict=True) if di <= 0]
    if missing:
        return Check(
            FULL_ACCESS,
            False,
            f"followers {_ids(missing)} do not hear leader {graph.leader}",
            tuple(str(a) for a in missing),
        )
    return Check(FULL_ACCESS, True, "a_i0 > 0 for every follower")


# ---------------------------------------------------------------- inputs, weights, shape


def _u0_grid(scenario: Scenario) -> tuple[FloatArray, FloatArray]:
    t = validation_grid(scenario)
    if scenario.leader_input.zero:
        return t, np.zeros_like(t)
    with np.errstate(over="ignore"):  # ||u0|| of huge finite entries is inf: the bound check fails
        return t, np.linalg.norm(scenario.leader_input.evaluate(t), axis=-1)


def _support_min(d: Distribution) -> float:
    if d.kind == "uniform":
        return d.low
    if d.kind == "normal":
        return d.low if d.high == 0 else -math.inf
    return d.low


def _check_c0(scenario: Scenario) -> Check:
    name = scenario.protocol.name
    d = scenario.protocol.c0
    lo = _support_min(d)
    if name == "bounded_input_tracking":
        ok, need = lo >= 1.0, ">= 1"
    elif name in _DIRECTED:
        ok, need = lo > 0.0, "> 0"
    else:
        ok, need = lo >= 0.0, ">= 0"
    what = (
        f"{d.kind}(low={d.low:g}, high={d.high:g})"
        if d.kind == "uniform"
        else (f"normal(mean={d.low:g}, std={d.high:g})" if d.kind == "normal" else f"constant({d.low:g})")
    )
    sup = "is unbounded below" if lo == -math.inf else f"has smallest value {lo:g}"
    detail = f"{name} needs c_i(0) {need}; c0 = {what} {sup}"
    return Check(C0_SUPPORT, ok, detail, () if ok else ("c0",))


def check_assumptions(scenario: Scenario, K1: FloatArray | None = None) -> list[Check]:
    """Every assumption of the scenario's protocol, in a fixed order. K1 (else [design] k1, if given)
    enables the shape residual check (relative tolerance SHAPE_RESIDUAL_TOL)."""
    proto = scenario.protocol.name
    g = scenario.graph
    dyn = scenario.dynamics
    checks: list[Check] = []

    checks.append(Check(FOLLOWERS, g.N >= 1, f"{g.N} followers", () if g.N >= 1 else ("followers",)))
    if g.external:
        # One agent's row: the graph assumptions are global properties no single row can show.
        checks.append(Check(
            WHOLE_GRAPH, False,
            f"single-agent view ([agents] external = {list(g.external)}): graph assumptions need the "
            "whole topology file", tuple(str(a) for a in g.external),
        ))
        return checks
    if proto in LEADER_PROTOCOLS:
        ok = g.leader is not None
        checks.append(
            Check(
                LEADER_PRESENT,
                ok,
                f"{proto} tracks a leader; " + (f"leader {g.leader}" if ok else "[agents] leader is missing"),
                () if ok else ("leader",),
            )
        )
    else:
        ok = g.leader is None
        checks.append(
            Check(
                NO_LEADER,
                ok,
                f"{proto} is leaderless; " + ("no leader" if ok else f"leader {g.leader} is given"),
                () if ok else (str(g.leader),),
            )
        )

    bad_b = uncontrollable_modes(dyn.A, dyn.B)
    checks.append(
        Check(
            STABILIZABLE,
            not bad_b,
            "uncontrollable modes with Re >= 0: " + ", ".join(_fmt_eig(z) for z in bad_b)
            if bad_b
            else "PBH rank test passes",
            tuple(_fmt_eig(z) for z in bad_b),
        )
    )
    if proto not in STATE_PROTOCOLS:
        bad_c = undetectable_modes(dyn.A, dyn.C)
        checks.append(
            Check(
                DETECTABLE,
                not bad_c,
                "unobservable modes with Re >= 0: " + ", ".join(_fmt_eig(z) for z in bad_c)
                if bad_c
                else "PBH rank test passes",
                tuple(_fmt_eig(z) for z in bad_c),
            )
        )

    if g.leader is not None and proto in LEADER_PROTOCOLS:
        checks.append(check_leader_no_in_edges(g))
    if proto == "undirected_tracking":
        checks.append(check_followers_undirected(g))
    if proto == "undirected_stabilization":
        checks.append(check_followers_undirected(g, UNDIRECTED))
        checks.append(check_connected(g))
    if proto in ("directed_stabilization", "directed_stabilization_state"):
        checks.append(check_strongly_connected(g))
    if proto in _SPANNING_TREE_PROTOCOLS and g.leader is not None:
        checks.append(check_spanning_tree(g))
    if proto == "directed_full_access" and g.leader is not None:
        checks.append(check_full_access(g))

    t, norm = _u0_grid(scenario)
    k = int(np.argmax(norm))
    umax, tmax = float(norm[k]), float(t[k])
    if proto == "bounded_input_tracking":
        beta = scenario.protocol.beta
        checks.append(Check(BETA_POSITIVE, beta > 0, f"beta = {beta:g}", () if beta > 0 else ("beta",)))
        ok = umax <= beta
        checks.append(
            Check(
                U0_BOUNDED,
                ok,
                f"max ||u0(t)|| = {umax:.6g} at t = {tmax:g} "
                f"{'<=' if ok else '>'} beta = {beta:g} (sampled on [0, {t[-1]:g}])",
                () if ok else (f"t={tmax:g}",),
            )
        )
    else:
        ok = umax == 0.0
        checks.append(
            Check(
                U0_ZERO,
                ok,
                f"{proto} needs u0 = 0; max ||u0(t)|| = {umax:.6g} at t = {tmax:g}",
                () if ok else (f"t={tmax:g}",),
            )
        )

    checks.append(_check_c0(scenario))
    if proto in ("undirected_tracking", "undirected_stabilization"):
        ce = scenario.protocol.c_edge0
        checks.append(Check(C_EDGE0, ce >= 0, f"c_edge0 = {ce:g}", () if ce >= 0 else ("c_edge0",)))

    K = K1 if K1 is not None else scenario.design.k1
    if K is not None:
        try:
            rep = shape_residual_report(
                scenario.shape, dyn.A, dyn.B, np.asarray(K, dtype=np.float64), scenario.simulation.duration
            )
        except DesignError as exc:  # no sample time inside a segment
            checks.append(Check(SHAPE, False, f"the residual cannot be sampled: {exc}", ("shape",)))
            return checks
        ok = rep.relative <= SHAPE_RESIDUAL_TOL
        fid = g.followers[rep.follower]
        checks.append(
            Check(
                SHAPE,
                ok,
                f"max relative residual {rep.relative:.3g} (absolute {rep.absolute:.3g}) "
                f"{'<=' if ok else '>'} {SHAPE_RESIDUAL_TOL:g}, worst at t = {rep.t:.6g} for follower {fid}",
                () if ok else (str(fid),),
            )
        )
    return checks


def require_assumptions(scenario: Scenario, K1: FloatArray | None = None) -> list[Check]:
    """check_assumptions, raising AssumptionError naming every failing check and its offenders."""
    checks = check_assumptions(scenario, K1)
    failed = [c.message() for c in checks if not c.ok]
    if failed:
        head = f"{scenario.path}: protocol {scenario.protocol.name}: {len(failed)} assumption(s) fail:\n  "
        raise AssumptionError(head + "\n  ".join(failed), failed)
    return checks
