"""Frozen, validated scenario objects: what one topology file describes.

`tvf_mesh.model.topology.load_scenario(path)` builds these from TOML; everything downstream (design,
simulator, agents) takes them read-only. Arrays are float64 and marked read-only.

Agent ids are the integers of the file. Followers are indexed 0..N-1 in the order of
`Graph.followers`; the leader (if any) is kept apart.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

PROTOCOLS = (
    "undirected_tracking",
    "undirected_stabilization",
    "directed_full_access",
    "directed_stabilization",
    "directed_stabilization_state",
    "directed_tracking",
    "directed_tracking_state",
    "bounded_input_tracking",
)
ProtocolName = Literal[
    "undirected_tracking",
    "undirected_stabilization",
    "directed_full_access",
    "directed_stabilization",
    "directed_stabilization_state",
    "directed_tracking",
    "directed_tracking_state",
    "bounded_input_tracking",
]
# Protocols whose theorem has a leader (tracking) vs. leaderless (stabilization).
LEADER_PROTOCOLS = frozenset(
    {
        "undirected_tracking",
        "directed_full_access",
        "directed_tracking",
        "directed_tracking_state",
        "bounded_input_tracking",
    }
)
STATE_PROTOCOLS = frozenset({"directed_stabilization_state", "directed_tracking_state"})


def frozen_array(a: object) -> FloatArray:
    arr = np.array(a, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class UnicycleParams:
    mass: float  # m_i [kg]
    inertia: float  # J_i [kg m^2]
    hand: float  # L_i [m], hand-position offset


@dataclass(frozen=True)
class Dynamics:
    A: FloatArray  # (n, n)
    B: FloatArray  # (n, p)
    C: FloatArray  # (q, n)
    plant: Literal["linear", "unicycle"] = "linear"
    unicycle: UnicycleParams | None = None
    preset: str | None = None

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def p(self) -> int:
        return int(self.B.shape[1])

    @property
    def q(self) -> int:
        return int(self.C.shape[0])


@dataclass(frozen=True)
class Edge:
    src: int  # agent id that sends
    dst: int  # agent id that hears src (a_{dst,src} = weight > 0)
    weight: float


@dataclass(frozen=True)
class Graph:
    followers: tuple[int, ...]
    edges: tuple[Edge, ...]
    leader: int | None = None
    # Single-agent view ([agents] external): in-neighbours named by the edges but not described in
    # the file. Such a file is one agent's row of the graph; global assumptions cannot be checked on it.
    external: tuple[int, ...] = ()

    @property
    def N(self) -> int:
        return len(self.followers)

    def index(self, agent_id: int) -> int:
        """Follower index 0..N-1 of an agent id (KeyError for the leader or unknown ids)."""
        return self.followers.index(agent_id)

    def in_edges(self, agent_id: int) -> tuple[Edge, ...]:
        """The edges agent_id hears: its own row of the graph, all an agent may know."""
        return tuple(e for e in self.edges if e.dst == agent_id)

    def adjacency(self) -> FloatArray:
        """Follower adjacency a_ij (N x N), i hears j, i, j follower indices."""
        idx = {a: k for k, a in enumerate(self.followers)}
        M = np.zeros((self.N, self.N))
        for e in self.edges:
            if e.src in idx and e.dst in idx:
                M[idx[e.dst], idx[e.src]] += e.weight
        return M

    def leader_weights(self) -> FloatArray:
        """d_i = a_i0 (N,), zero when there is no leader."""
        idx = {a: k for k, a in enumerate(self.followers)}
        d = np.zeros(self.N)
        if self.leader is not None:
            for e in self.edges:
                if e.src == self.leader and e.dst in idx:
                    d[idx[e.dst]] += e.weight
        return d

    def laplacian(self) -> FloatArray:
        """Laplacian of the follower subgraph (N x N). L1 = laplacian() + diag(leader_weights())."""
        M = self.adjacency()
        return np.asarray(np.diag(M.sum(axis=1)) - M, dtype=np.float64)


@dataclass(frozen=True)
class Segment:
    start: float
    # h_i = mean of base shapes b_k for k in groups[i] (k are 1-based base indices, as in the file)
    groups: tuple[tuple[int, ...], ...]


@dataclass(frozen=True)
class Shape:
    """h_i(t) = mean_{k in groups_i(t)} b_k(t), with b_k(t) = components(t, phi = phase_k)."""

    # Vectorised evaluation of the base shapes: times (T,) -> (T, N_base, n).
    base: Callable[[FloatArray], FloatArray]
    segments: tuple[Segment, ...]
    n_base: int
    source: dict[str, object] = field(default_factory=dict)  # the [shape] table as written

    def segment_starts(self) -> tuple[float, ...]:
        return tuple(s.start for s in self.segments)

    def mixing(self, k: int) -> FloatArray:
        """(N, n_base) averaging matrix of segment k."""
        seg = self.segments[k]
        M = np.zeros((len(seg.groups), self.n_base))
        for i, grp in enumerate(seg.groups):
            for b in grp:
                M[i, b - 1] += 1.0 / len(grp)
        return M

    def evaluate(self, t: FloatArray) -> FloatArray:
        """h at times t (T,) -> (T, N, n); segment k holds on [start_k, start_{k+1})."""
        t = np.asarray(t, dtype=np.float64)
        b = self.base(t)  # (T, n_base, n)
        starts = np.array(self.segment_starts())
        seg = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
        n_f = len(self.segments[0].groups)
        out = np.empty((t.shape[0], n_f, b.shape[2]))
        for k, sg in enumerate(self.segments):
            mask = seg == k
            if not np.any(mask):
                continue
            bm = b[mask]
            # Gather, not a dense (N x n_base) product: most followers take one base shape, and a
            # dense mixing costs N * n_base per sample (1000 followers: 98 % of the run).
            single = [i for i, grp in enumerate(sg.groups) if len(grp) == 1]
            part = np.empty((bm.shape[0], n_f, b.shape[2]))
            if single:
                part[:, single] = bm[:, [sg.groups[i][0] - 1 for i in single]]
            for i, grp in enumerate(sg.groups):
                if len(grp) > 1:
                    part[:, i] = bm[:, [g - 1 for g in grp]].mean(axis=1)
            out[mask] = part
        return out


@dataclass(frozen=True)
class LeaderInput:
    """u0(t): vectorised, times (T,) -> (T, p). Zero input when `zero` is True."""

    fn: Callable[[FloatArray], FloatArray]
    expressions: tuple[str, ...]
    zero: bool = False

    def evaluate(self, t: FloatArray) -> FloatArray:
        return self.fn(np.asarray(t, dtype=np.float64))


@dataclass(frozen=True)
class Distribution:
    kind: Literal["uniform", "normal", "constant"]
    low: float = 0.0  # uniform low / normal mean / constant value
    high: float = 0.0  # uniform high / normal std

    def sample(self, rng: np.random.Generator, shape: tuple[int, ...]) -> FloatArray:
        if self.kind == "uniform":
            return rng.uniform(self.low, self.high, size=shape)
        if self.kind == "normal":
            return rng.normal(self.low, self.high, size=shape)
        return np.full(shape, self.low)


@dataclass(frozen=True)
class ProtocolSpec:
    name: ProtocolName
    variant: Literal["discontinuous", "continuous"] = "discontinuous"
    beta: float = 0.0  # bound used in z(.) terms (Thm 5)
    delta: float = 0.01  # continuous z(.) boundary layer
    epsilon: float = 1e-3  # continuous c_i leakage eps_i
    gamma: Literal["auto", "identity", "state"] = "auto"  # Gamma choice; auto = the theorem's
    # rho_i for Thm 2 / Thm 3 whose paper form needs an unmeasured state (docs/design.md §3):
    rho: Literal["output", "oracle", "zero"] = "output"
    k_edge: float = 1.0  # k_ij, k_i of Thm 1 / Cor 1
    c0: Distribution = Distribution("uniform", 1.0, 3.0)  # c_i(0)
    c_edge0: float = 1.0  # c_ij(0) = c_ji(0) of Thm 1 / Cor 1


@dataclass(frozen=True)
class InitialSpec:
    seed: int = 0
    x: Distribution = Distribution("uniform", -5.0, 5.0)  # every state entry, followers and leader
    theta: Distribution = Distribution("uniform", -np.pi, np.pi)  # unicycle heading
    leader_x: tuple[float, ...] | None = None  # explicit x0(0) overrides the distribution


@dataclass(frozen=True)
class K2Spec:
    method: Literal["poles", "lqr"] = "poles"
    poles: tuple[complex, ...] = ()
    lqr_q: tuple[float, ...] = ()  # diagonal of Q_lqr (n)
    lqr_r: tuple[float, ...] = ()  # diagonal of R_lqr (p)


@dataclass(frozen=True)
class ObserverSpec:
    """Normalisation of the observer LMIs: min trace(X) s.t. X >= q_min I, LMI(X) <= -margin I."""

    q_min: float = 1.0
    margin: float = 1e-3
    decay: float = 0.0  # optional extra decay: LMI(X) + 2 decay X <= -margin I


@dataclass(frozen=True)
class DesignSpec:
    k2: K2Spec = K2Spec()
    observer: ObserverSpec = ObserverSpec()
    k1: FloatArray | None = None  # explicit K1 (p, n); None = fit from the shape
    s_rhs: float = 1.0  # S solves S Acl + Acl^T S = -s_rhs I
    gains_preset: str | None = None  # "paper_example1": the paper's printed Q, F, K2, S


@dataclass(frozen=True)
class SimulationSpec:
    duration: float = 200.0
    dt: float = 1e-3
    record_rate: float = 50.0  # Hz of samples written to the MCAP


@dataclass(frozen=True)
class ReportSpec:
    position: tuple[int, int] = (0, 1)  # state indices plotted as the plane of the snapshots
    snapshots: tuple[float, ...] = ()  # times of the position snapshots (empty = automatic)


@dataclass(frozen=True)
class Scenario:
    name: str
    path: str
    source_text: str  # the TOML as read (goes into the run manifest)
    dynamics: Dynamics
    graph: Graph
    shape: Shape
    leader_input: LeaderInput
    protocol: ProtocolSpec
    initial: InitialSpec
    design: DesignSpec
    simulation: SimulationSpec
    report: ReportSpec = ReportSpec()
