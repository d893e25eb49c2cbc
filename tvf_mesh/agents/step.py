"""Pure per-agent machinery of the networked processes: no clock, no I/O, no asyncio.

* :class:`FollowerStep`: plant (exact ZOH, or the unicycle with its linearising inner loop), own
  measurement, one protocol tick from :mod:`tvf_mesh.protocols.core` (a batch of one) per period.
* :class:`LeaderStep`: x_0 under u_0(t) and the leader's observer w_0, exactly as the simulator.
* :class:`LinkBuffer`: what one in-edge delivered; picks the sample used at a tick, keeps the
  link's counters and ages. The reference semantics: the agents run the compiled
  :class:`tvf_mesh.agents.inlinks.InLinks`, which the tests hold to it.
* :class:`Prefetch`: h_i(t) / u_0(t) evaluated in vectorised blocks of ticks.

Publish-ahead: a tick integrates the observer from t_k to t_{k+1} with the neighbours' data held, so
at the end of tick k the agent already knows its observer state at t_{k+1} and sends it stamped
t_{k+1}. Receivers tick at t_{k+1} with data sampled at t_{k+1} when it arrived within a period;
otherwise they use the latest older sample. That is the simulator's exchange with each late sample
counted as a one-period hold, which is how the digital twin replays a run.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from tvf_mesh.model.local import LocalView
from tvf_mesh.model.scenario import STATE_PROTOCOLS, FloatArray
from tvf_mesh.model.systems import unicycle_from_hand, unicycle_hand, unicycle_step, zoh
from tvf_mesh.net.ticker import Series, percentiles
from tvf_mesh.net.wire import ObserverMsg
from tvf_mesh.protocols import core
from tvf_mesh.protocols.follower import (
    CNT_SIZE,
    DEGRADED,
    FINITE,
    GUARD,
    K_PREV,
    LOST,
    NO_TICK,
    STALE,
    follower_tick,
)
from tvf_mesh.protocols.params import (
    UNICYCLE_SUBSTEPS,
    adaptation_for,
    build_params,
    coupling_norm,
    leader_observer_zoh,
)
from tvf_mesh.protocols.predict import (
    DEFAULT_LEADER_TIMEOUT,
    DEFAULT_STALE,
    NONE,
    leader_model,
    leader_model_at,
    mode_code,
    ring_slots,
)


def _tick_abi() -> Callable[..., None]:
    """follower_tick's C entry point as a ctypes function (tvf_mesh.agents.tick_abi; loaded from
    numba's cache, compiled once on a fresh clone)."""
    import ctypes

    from tvf_mesh.agents.tick_abi import follower_tick_abi

    proto = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                             ctypes.c_int64, ctypes.c_bool)
    fn: Callable[..., None] = proto(cast(int, follower_tick_abi.address))
    return fn


def all_finite(*arrays: FloatArray) -> bool:
    """Every value of these small float arrays finite. A nan or inf makes a sum non-finite; finite
    values can only make it so by overflowing (|x| ~ 1e308), and then the exact check decides. For
    a few dozen values the builtin sum of a list is ~4x cheaper than numpy's isfinite + all."""
    for a in arrays:
        if not math.isfinite(sum(a.ravel().tolist())) and not bool(np.isfinite(a).all()):
            return False
    return True


class Prefetch:
    """Values of a vectorised signal at tick times k * dt, evaluated ``block`` ticks at a time."""

    def __init__(self, fn: Callable[[FloatArray], FloatArray], dt: float, block: int = 256) -> None:
        self.fn = fn
        self.dt = float(dt)
        self.block = int(block)
        self._k0 = -1
        self._vals: FloatArray = np.zeros((0, 0))

    def at(self, k: int) -> FloatArray:
        if not (self._k0 <= k < self._k0 + self._vals.shape[0]):
            self._k0 = k
            t = (k + np.arange(self.block)) * self.dt
            self._vals = np.ascontiguousarray(self.fn(np.asarray(t, dtype=np.float64)))
        out: FloatArray = self._vals[k - self._k0]
        return out


class _Plant:
    def __init__(self, view: LocalView, dt: float) -> None:
        dyn = view.scenario.dynamics
        self.unicycle = dyn.plant == "unicycle"
        self.n, self.p = dyn.n, dyn.p
        self.x = np.array(view.initial.x, dtype=np.float64)  # the linear model's state (hand state)
        self.q = np.zeros(5)
        self.dt = float(dt)
        self.Phi, self.Gam = zoh(dyn.A, dyn.B, dt)
        self.um = self.uJ = self.uL = 1.0
        if self.unicycle:
            assert dyn.unicycle is not None
            self.um, self.uJ, self.uL = dyn.unicycle.mass, dyn.unicycle.inertia, dyn.unicycle.hand
            self.q = unicycle_from_hand(self.x, view.initial.theta, self.uL)

    def measure(self) -> FloatArray:
        if self.unicycle:
            unicycle_hand(self.q, self.uL, self.x)
        return self.x

    def advance(self, u: FloatArray) -> None:
        if self.unicycle:
            unicycle_step(self.q, u, self.um, self.uJ, self.uL, self.dt, UNICYCLE_SUBSTEPS)
        else:
            self.x = self.Phi @ self.x + self.Gam @ u


class FollowerStep:
    """Follower i's plant and protocol state; :meth:`tick` is one period."""

    def __init__(
        self, view: LocalView, variant: str | None, dt: float, compensation: str = "none",
        stale: float = DEFAULT_STALE, leader_timeout: float = DEFAULT_LEADER_TIMEOUT,
        adaptation: str = "paper", adaptation_tau: float = 0.0, abi: bool = True,
    ) -> None:
        """``adaptation``: the adaptive law of c_i (tvf_mesh.protocols.core.ADAPTATIONS), sized for
        neighbour data ``adaptation_tau`` seconds old (tvf_mesh.protocols.params.adaptation_for).
        ``abi``: ticks call follower_tick through its C entry point (tvf_mesh.agents.tick_abi: the
        same compiled step, without the dispatcher's per-argument checks); False: the dispatcher."""
        if view.role != "follower":
            raise ValueError("FollowerStep needs a follower's view")
        sc = view.scenario
        norm_fc = coupling_norm(sc, view.gains)
        self.adaptation = adaptation_for(adaptation, norm_fc, adaptation_tau)
        self.P = build_params(sc, view.gains, variant, dt=dt, adaptation=self.adaptation)
        self.dt = float(dt)
        self.n, self.p, self.r = self.P.n, self.P.p, self.P.r
        self.state_meas = sc.protocol.name in STATE_PROTOCOLS
        self.plant = _Plant(view, dt)
        n = self.n
        E = len(view.in_edges)
        self.E = E
        self.S = np.zeros((1, 2 * n + 1))
        self.S[0, 2 * n] = view.initial.c
        self.indptr = np.array([0, E], dtype=np.int64)
        self.weights = np.array([e.weight for e in view.in_edges], dtype=np.float64)
        self.ea = self.weights.copy()
        self.eleader = np.array([e.leader for e in view.in_edges], dtype=np.bool_)
        self.leader_edges = np.flatnonzero(self.eleader).tolist()  # the lost-leader check runs every tick
        self.emsg = np.zeros((E, 2 * n))
        self.erel = np.zeros((E, n))
        self.EC = np.full(E, float(sc.protocol.c_edge0))
        self.MEAS = np.zeros((1, n))
        self.H = np.zeros((1, n))
        self.ORACLE = np.zeros((1, n))
        self.U = np.zeros((1, self.p))
        self.ws = np.zeros(core.workspace_size(n, self.p, max(E, 1)))
        self.stats = np.zeros(3, dtype=np.int64)
        # delay compensation (tvf_mesh.protocols.predict), the simulator's per-edge state
        self.comp = mode_code(compensation) if self.P.proto >= core.DIRECTED_TRACKING else NONE
        self.compensation = compensation if self.comp != NONE else "none"
        self.stale = float(stale)
        R = ring_slots(self.stale, self.dt) if self.comp != NONE else 2
        self.RT = np.full((E, R), np.nan)  # per edge: received samples' times, messages, own messages
        self.RV = np.zeros((E, R, 2 * n))
        self.RO = np.zeros((E, R, 2 * n))
        self.RP = np.zeros(E, dtype=np.int64)
        self.ERATE = np.zeros((E, 2 * n))
        self.MRATE = np.zeros((1, n))
        self.meas_prev = np.zeros(n)
        # counters and flags of the compiled tick (tvf_mesh.protocols.follower: K_PREV, STALE, ...)
        self.cnt = np.zeros(CNT_SIZE, dtype=np.int64)
        self.cnt[K_PREV] = NO_TICK
        self._no_t = np.zeros(E)
        # where each tick stores the plant's state (store_plant_state): nothing until bound
        self._store_head = np.zeros(4, dtype=np.int64)
        self._store_vals = np.zeros(0)
        self._store_epoch = 0
        self._store_magic = 0
        self.ring_len = int(math.ceil(self.stale / self.dt)) + 2
        self.ring = np.zeros((self.ring_len, 2 * n))
        self.ring_k = np.full(self.ring_len, -1, dtype=np.int64)
        self.own = np.zeros(2 * n)
        self._saved_S = self.S.copy()
        self._saved_EC = self.EC.copy()
        self._last_u = np.zeros(self.p)
        # leader lost: a leader sample older than leader_timeout is replaced by the model's prediction
        # w_0(t) = e^{A (t - t_s)} w_0(t_s) + Γ(t - t_s) û_0, û_0 from its last two samples, v_0 = 0
        self.leader_timeout = float(leader_timeout)
        # the leader's model over the ages a leader edge is predicted by the compensation (up to the
        # staleness limit); longer outages compute theirs (one per tick)
        self.LE, self.LG, self.LGp = leader_model(
            self.P.A, self.P.B, self.dt, int(math.ceil(self.stale / self.dt)) + 1 if self.comp != NONE else 0,
        )
        self.leader_idx = np.array(self.leader_edges, dtype=np.int64)
        self._pred_age = np.full(E, -1.0)  # per edge: the age PE/PG hold
        self.PE = np.zeros((E, n, n))
        self.PG = np.zeros((E, n, self.p))
        self._pred_out = np.zeros(2 * n)
        self._pred_rate = np.zeros(2 * n)
        # the C entry point's tables (see _pack), for the arrays a tick passed last
        self._abi = _tick_abi() if abi else None
        self._h = np.zeros(n)  # h_i(t_k) copied here: the prefetched row's address changes every tick
        self._packed: tuple[object, ...] = ()
        self._tables: tuple[np.ndarray, ...] = ()
        self._table_addrs: tuple[int, int, int, int] = (0, 0, 0, 0)

    @property
    def x(self) -> FloatArray:
        # the plant's state now: a unicycle's hand state is otherwise the one measured at the last
        # tick (one tick old after its advance), and the telemetry of t_k carried x(t_{k-1}) next to
        # h(t_k): Example 2's reported error was 1.3-1.45x its twin's from that alone
        return self.plant.measure()

    @property
    def w(self) -> FloatArray:
        return self.S[0, : self.n]

    @property
    def v(self) -> FloatArray:
        return self.S[0, self.n : 2 * self.n]

    @property
    def c(self) -> float:
        return float(self.S[0, 2 * self.n])

    @property
    def u(self) -> FloatArray:
        out: FloatArray = self.U[0]
        return out

    def measure(self) -> FloatArray:
        x = self.plant.measure()
        if self.state_meas:
            self.MEAS[0, :] = x
        else:
            self.MEAS[0, : self.r] = self.P.Cm @ x
        return self.y

    def tick(
        self, h: FloatArray, msgs: FloatArray, have: np.ndarray, k: int = 0, t_samples: FloatArray | None = None,
    ) -> bool:
        """Measure at t_k, compute u_k, integrate the observer to t_{k+1}, advance the plant; True
        when observer and plant are finite afterwards.

        msgs (E, 2n): the latest [w_j, v_j] per in-edge; have (E,) bool: edges with any data yet
        (an edge that never delivered is left out rather than read as zeros); t_samples (E,): their
        sample times, which the compensation predicts from to t_k = k dt (none: used as they are).
        One compiled call (:func:`tvf_mesh.protocols.follower.follower_tick`)."""
        use_t = t_samples is not None
        ts = t_samples if t_samples is not None else self._no_t
        if use_t and self.leader_edges:
            self._leader_beyond_tables(k * self.dt, have, ts)
        pl = self.plant
        if self._abi is None:
            cast(Any, follower_tick)(*self._args(h, msgs, have, k, ts, use_t))
            return bool(self.cnt[FINITE])
        pk = self._packed
        # the tables hold addresses: re-laid whenever an array they point to may have been replaced
        # (a tick's other buffers, the plant's state after a rejoin or warm-up; the state file: below)
        if not pk or msgs is not pk[0] or have is not pk[1] or ts is not pk[2] or pl.x is not pk[3] or pl.q is not pk[4]:
            self._pack(msgs, have, ts)
        self._h[:] = h
        a, d, i, f = self._table_addrs
        self._abi(a, d, i, f, k, use_t)
        return bool(self.cnt[FINITE])

    def _args(self, h: FloatArray, msgs: FloatArray, have: np.ndarray, k: int, ts: FloatArray,
              use_t: bool) -> tuple[object, ...]:
        """follower_tick's arguments, in its order: the one list both call paths (and _pack) use."""
        pl = self.plant
        return (
            self.P, self.MEAS, self.H, self.S, self.indptr, self.ea, self.emsg, self.erel, self.eleader, self.EC,
            self.ORACLE, self.dt, self.U, self.ws, self.stats, self.ERATE, self.MRATE,
            h, msgs, have, self.weights, k, ts, use_t, self.comp, self.stale, self.RT, self.RV, self.RO, self.RP,
            self.ring, self.ring_k, self.own, self.meas_prev, self.LE, self.LG, self.LGp, self.leader_idx,
            self.leader_timeout, self.PE, self.PG, self._pred_out, self._pred_rate, self._saved_S, self._saved_EC,
            self._last_u, self.cnt, pl.x, pl.q, pl.Phi, pl.Gam, pl.unicycle, pl.um, pl.uJ, pl.uL, UNICYCLE_SUBSTEPS,
            self.state_meas, self._store_head, self._store_vals, self._store_epoch, self._store_magic,
        )

    def _pack(self, msgs: FloatArray, have: np.ndarray, ts: FloatArray) -> None:
        """Lay the current arguments out as the C entry point's tables (tick_abi.LAYOUT): every
        array's address and shape, every constant scalar. The arrays stay referenced here, so an
        address in the tables never outlives its array."""
        from tvf_mesh.agents import tick_abi

        # LAYOUT names follower_tick's parameters in order (P's fields in place of P)
        names = ["P", *(n for n, _, _ in tick_abi.LAYOUT if not n.startswith("P."))]
        vals = dict(zip(names, self._args(self._h, msgs, have, 0, ts, True), strict=True))
        for fld in self.P._fields:
            vals[f"P.{fld}"] = getattr(self.P, fld)
        addrs: list[int] = []
        dims: list[int] = []
        ints: list[int] = []
        flts: list[float] = []
        keep: list[object] = []
        for name, kind, det in tick_abi.LAYOUT:
            if name in tick_abi.PER_CALL:
                continue
            v = vals[name]
            if kind == "array":
                dtype, ndim = cast(tuple[str, int], det)
                if not (isinstance(v, np.ndarray) and v.dtype == np.dtype(dtype) and v.ndim == ndim
                        and v.flags.c_contiguous):
                    raise TypeError(f"follower_tick's {name}: expected a C-contiguous {dtype} array of {ndim} "
                                    f"dimension(s), got {getattr(v, 'dtype', type(v))} {getattr(v, 'shape', '')}")
                addrs.append(v.ctypes.data)
                dims.extend(v.shape)
                keep.append(v)
            elif kind == "float":
                flts.append(float(v))  # type: ignore[arg-type]
            else:
                ints.append(int(v))  # type: ignore[call-overload]
        tables = (np.array(addrs, dtype=np.int64), np.array(dims or [0], dtype=np.int64),
                  np.array(ints or [0], dtype=np.int64), np.array(flts or [0.0], dtype=np.float64))
        self._tables = tables
        self._table_addrs = tuple(int(t.ctypes.data) for t in tables)  # type: ignore[assignment]
        self._packed = (msgs, have, ts, self.plant.x, self.plant.q, *keep)

    def _leader_beyond_tables(self, t: float, have: np.ndarray, t_samples: FloatArray) -> None:
        """e^{A a}, Γ(a) into PE[e], PG[e] for a lost leader edge whose age a is beyond the tables
        (mode none keeps none; a long outage): computed here, once per new age."""
        steps = self.LE.shape[0] - 1
        for e in self.leader_edges:
            if not have[e]:
                continue
            age = t - float(t_samples[e])
            if age <= self.leader_timeout or int(round(age / self.dt)) <= steps:
                continue
            if abs(age - self._pred_age[e]) > 1e-12:
                self.PE[e], self.PG[e] = leader_model_at(self.P.A, self.P.B, age)
                self._pred_age[e] = age

    @property
    def stale_edges(self) -> int:
        """Edge-ticks left out because their sample was older than the staleness limit."""
        return int(self.cnt[STALE])

    @property
    def guard_rejects(self) -> int:
        """Ticks whose observer step came out non-finite and was refused."""
        return int(self.cnt[GUARD])

    @property
    def leader_lost(self) -> bool:
        """The last tick ran on a predicted leader."""
        return bool(self.cnt[LOST])

    @property
    def degraded_ticks(self) -> int:
        return int(self.cnt[DEGRADED])

    @property
    def y(self) -> FloatArray:
        """The measurement of the last tick (or :meth:`measure`)."""
        out: FloatArray = self.MEAS[0, : self.MEAS.shape[1] if self.state_meas else self.r].copy()
        return out

    def store_plant_state(self, head: np.ndarray, vals: FloatArray, epoch_ns: int, magic: int) -> None:
        """From the next tick on, write the plant's state at t_{k+1} into ``vals`` ([x, q], e.g. a
        memory-mapped file) and then ``head`` = [magic, epoch_ns, k + 1, ...] after each tick whose
        state is finite."""
        if vals.shape != (self.n + 5,) or head.shape != (4,):
            raise ValueError(f"store_plant_state: expected head (4,) and vals ({self.n + 5},), got {head.shape}, {vals.shape}")
        self._store_head, self._store_vals = head, vals
        self._store_epoch, self._store_magic = int(epoch_ns), int(magic)
        self._packed = ()  # the C entry point's tables point at the old arrays: re-laid at the next tick

    def plant_state(self) -> FloatArray:
        """The plant's state as one vector (linear state, then the unicycle's q): what a controller
        crash does not lose (a stand-in for the physical robot)."""
        return np.concatenate((self.plant.x, self.plant.q))

    def rejoin(self, saved: FloatArray, steps: int, h: FloatArray) -> None:
        """Re-initialise after a controller restart: the plant resumes from ``saved`` (its state when
        the old process died), runs ``steps`` ticks with zero input (nobody controlled it meanwhile),
        and the observer starts from the agent's own measurement: w_i = v_i = C⁺ (y_i − C h_i), the
        least-squares state consistent with what it measures now (unmeasured components 0), c_i as
        at the start."""
        n = self.n
        if saved.shape != (n + 5,) or not np.all(np.isfinite(saved)):
            raise ValueError(f"rejoin: expected a finite plant state of {n + 5} numbers, got shape {saved.shape}")
        self.plant.x = saved[:n].copy()
        self.plant.q = saved[n:].copy()
        zero = np.zeros(self.p)
        for _ in range(max(0, int(steps))):
            self.plant.advance(zero)
        y = self.measure()
        est = np.linalg.pinv(self.P.Cm) @ (y - self.P.Cm @ h)
        self.S[0, :n] = est
        self.S[0, n : 2 * n] = est
        self._last_u[:] = 0.0

    def warm(self) -> None:
        """One throw-away tick: loads the compiled step (tens of ms) before the loop has deadlines."""
        saved = (self.S.copy(), self.EC.copy(), self.plant.x.copy(), self.plant.q.copy(), self.U.copy(),
                 self.stats.copy())
        self.tick(np.zeros(self.n), np.zeros((self.E, 2 * self.n)), np.ones(self.E, dtype=np.bool_))
        if self.comp != NONE:  # compiles the predictor too; its per-edge state is reset below
            self.tick(np.zeros(self.n), np.zeros((self.E, 2 * self.n)), np.ones(self.E, dtype=np.bool_), 0,
                      np.zeros(self.E))
        if self.leader_edges:  # and the lost-leader prediction (a first call in a tick loads it: ms to s)
            k = int(round(2.0 * self.leader_timeout / self.dt)) + 1
            self.tick(np.zeros(self.n), np.zeros((self.E, 2 * self.n)), np.ones(self.E, dtype=np.bool_), k,
                      np.zeros(self.E))
            self._pred_age[:] = -1.0
        self.S[:], self.EC[:], self.plant.x, self.plant.q, self.U[:], self.stats[:] = saved
        self.RT[:] = np.nan
        self.RP[:] = 0
        self.ring_k[:] = -1
        self.cnt[:] = 0
        self.cnt[K_PREV] = NO_TICK
        self.MRATE[:] = 0.0
        self.ERATE[:] = 0.0

    def finite(self) -> bool:
        return all_finite(self.S, self.plant.x)


class LeaderStep:
    """x_0 under u_0 held over each period, and w_0' = (A + F C) w_0 + B u_0 − F y_0, discretised as
    the simulator does for the same compensation (y_0 held, or x_0 and w_0 integrated together)."""

    def __init__(self, view: LocalView, variant: str | None, dt: float, compensation: str = "none") -> None:
        sc = view.scenario
        self.P = build_params(sc, view.gains, variant, dt=dt)
        self.n = self.P.n
        joint = compensation != "none" and self.P.proto >= core.DIRECTED_TRACKING
        self.plant = _Plant(view, dt)
        self.Pho, self.Gou, self.Gox = leader_observer_zoh(self.P, dt, joint)
        # the sample it sends, [w_0, v_0 = 0], in one array updated in place (agents.inlinks.SampleWriter
        # reads it where it lives)
        self.wv = np.zeros(2 * self.n)
        self.u = np.zeros(self.P.p)
        self.y = np.zeros(self.P.r)

    @property
    def w(self) -> FloatArray:
        return self.wv[: self.n]

    @property
    def x(self) -> FloatArray:
        return self.plant.measure()  # now, not as of the last tick (FollowerStep.x says why)

    def measure(self) -> FloatArray:
        self.y = self.P.Cm @ self.plant.measure()
        return self.y

    def tick(self, u0: FloatArray) -> None:
        x = self.plant.measure()
        self.y = self.P.Cm @ x
        self.u = np.array(u0, dtype=np.float64)
        self.wv[: self.n] = self.Pho @ self.w + self.Gou @ self.u + self.Gox @ x
        self.plant.advance(self.u)


def age_percentiles(a: Series, recent: int | None) -> dict[str, float | None]:
    """p50, p99 and max of a link's ages: over the newest ``recent`` samples, else the run's."""
    v = a.tail(recent) if recent else a.values()
    if not v.size:
        return {"p50": None, "p99": None, "max": None}
    p50, p99, mx = percentiles(v, (50, 99, 100))
    return {"p50": float(p50), "p99": float(p99), "max": float(mx) if recent else a.max}


@dataclass(slots=True)
class _Held:
    msg: ObserverMsg
    rx_ns: int


class LinkBuffer:
    """In-edge src -> this agent: received samples, the one used at each tick, and statistics.

    lost = sequence numbers skipped and never received; reordered = samples that arrived after a
    later one (the decoder rejects them as replayed; they are counted here, not used). A sender that
    restarts (a larger incarnation) starts a new sequence: the old one's span is kept for delivery,
    and the gap between the two is the sender's downtime, not loss.
    """

    def __init__(self, src: int, period_s: float) -> None:
        self.src = src
        self.period = float(period_s)
        self.pending: list[_Held] = []
        self.current: _Held | None = None
        self.received = 0
        self.reordered = 0
        self.gaps = 0
        self.first_seq: int | None = None
        self.last_seq: int | None = None
        self.inc: int | None = None
        self.restarts = 0
        self.span_before = 0  # sequence span of the sender's earlier incarnations
        self.missing_ticks = 0  # ticks with no sample at all yet
        self.superseded = 0
        self.age_rx_ms = Series(1)  # receive - send of each received sample (bounded: net.ticker.Series)
        self.age_tick_ms = Series(2)  # tick time - sample time of the data used, per tick
        self.age_steps: dict[int, int] = {}
        self.last_steps = 0  # the age in ticks of the sample the last select() handed over

    def offer(self, msg: ObserverMsg, rx_ns: int) -> None:
        self.received += 1
        if self.inc is not None and msg.inc > self.inc and self.first_seq is not None and self.last_seq is not None:
            self.restarts += 1
            self.span_before += self.last_seq - self.first_seq + 1
            self.first_seq = None
        self.inc = msg.inc
        if self.first_seq is None:
            self.first_seq = msg.seq
        elif self.last_seq is not None and msg.seq > self.last_seq + 1:
            self.gaps += msg.seq - self.last_seq - 1
        self.last_seq = msg.seq
        self.age_rx_ms.append((rx_ns - msg.sent_ns) / 1e6)
        self.pending.append(_Held(msg, rx_ns))

    def late(self) -> None:
        """A sample older than the last one arrived (rejected as replayed by the decoder)."""
        self.reordered += 1

    @property
    def lost(self) -> int:
        return max(0, self.gaps - self.reordered)

    def select(self, t_tick: float, now_ns: int | None = None) -> _Held | None:
        """The newest sample with sample time <= t_tick (samples from later ticks stay pending);
        with now_ns, only samples released by then (an in-process impairment delays the release)."""
        tol = 0.25 * self.period
        keep: list[_Held] = []
        for h in self.pending:
            if h.msg.t <= t_tick + tol and (now_ns is None or h.rx_ns <= now_ns):
                if self.current is None or h.msg.t >= self.current.msg.t:
                    self.current = h
                else:
                    self.superseded += 1  # released after a newer one (impairment reordering)
            else:
                keep.append(h)
        self.pending = keep
        if self.current is None:
            self.missing_ticks += 1
            return None
        age = t_tick - self.current.msg.t
        self.age_tick_ms.append(age * 1e3)
        steps = max(0, int(math.floor(age / self.period + 0.5)))
        self.age_steps[steps] = self.age_steps.get(steps, 0) + 1
        self.last_steps = steps
        return self.current

    def delivery(self) -> float | None:
        if self.first_seq is None or self.last_seq is None:
            return None
        span = self.span_before + self.last_seq - self.first_seq + 1
        return min(1.0, self.received / span) if span > 0 else None

    def summary(self, recent: int | None = None) -> dict[str, object]:
        """Counters over the run; age percentiles over the last ``recent`` samples (None: all)."""
        return {
            "src": self.src,
            "received": self.received,
            "lost": self.lost,
            "reordered": self.reordered,
            "first_seq": self.first_seq,
            "last_seq": self.last_seq,
            "restarts": self.restarts,
            "delivery": self.delivery(),
            "missing_ticks": self.missing_ticks,
            "superseded": self.superseded,
            "age_rx_ms": age_percentiles(self.age_rx_ms, recent),
            "age_tick_ms": age_percentiles(self.age_tick_ms, recent),
            "age_steps": {str(k): v for k, v in sorted(self.age_steps.items())},
        }


__all__ = ["FollowerStep", "LeaderStep", "LinkBuffer", "Prefetch"]
