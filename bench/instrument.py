"""Where `tvf_mesh.sim.simulator.simulate` spends its time, without editing it.

`instrumented(scenario)` yields a copy of the scenario whose shape / leader input time their
`evaluate` calls, and while active wraps the module attributes `simulate` looks up at call time
(`tvf_mesh.sim.simulator._kernel`, `tvf_mesh.sim.simulator._resample`, `tvf_mesh.reports.report.series_metrics`) with timers.
The wrappers cost one `perf_counter` pair per call (a few per 20 000-step chunk), so an instrumented
run is also the timed run. `kernel_tick_probe` times `core.tick_batch` alone (the protocol step of
every follower) on a frozen state, to split the kernel into protocol ticks vs the rest of the loop.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any

import numba
import numpy as np

import tvf_mesh.reports.report as report_mod
import tvf_mesh.sim.simulator as sim_mod
from tvf_mesh.model.design import Gains
from tvf_mesh.model.scenario import FloatArray, LeaderInput, Scenario, Shape
from tvf_mesh.protocols import core


@dataclass
class Timers:
    seconds: dict[str, float] = field(default_factory=dict)
    calls: dict[str, int] = field(default_factory=dict)
    shape_grids: list[FloatArray] = field(default_factory=list)  # the t arrays simulate evaluated h on

    def add(self, key: str, dt: float) -> None:
        self.seconds[key] = self.seconds.get(key, 0.0) + dt
        self.calls[key] = self.calls.get(key, 0) + 1

    def reset(self) -> None:
        self.seconds.clear()
        self.calls.clear()
        self.shape_grids.clear()


TIMERS = Timers()


class TimedShape(Shape):
    def evaluate(self, t: FloatArray) -> FloatArray:
        TIMERS.shape_grids.append(np.array(t, dtype=np.float64))
        t0 = time.perf_counter()
        out = super().evaluate(t)
        TIMERS.add("shape.evaluate", time.perf_counter() - t0)
        return out


class TimedLeaderInput(LeaderInput):
    def evaluate(self, t: FloatArray) -> FloatArray:
        t0 = time.perf_counter()
        out = super().evaluate(t)
        TIMERS.add("leader_input.evaluate", time.perf_counter() - t0)
        return out


def _timed(key: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            TIMERS.add(key, time.perf_counter() - t0)

    return wrapper


@contextmanager
def instrumented(scenario: Scenario) -> Iterator[Scenario]:
    sh, li = scenario.shape, scenario.leader_input
    timed = replace(
        scenario,
        shape=TimedShape(base=sh.base, segments=sh.segments, n_base=sh.n_base, source=sh.source),
        leader_input=TimedLeaderInput(fn=li.fn, expressions=li.expressions, zero=li.zero),
    )
    saved = (sim_mod._kernel, sim_mod._resample, report_mod.series_metrics)
    sim_mod._kernel = _timed("_kernel", saved[0])
    sim_mod._resample = _timed("_resample", saved[1])
    report_mod.series_metrics = _timed("series_metrics", saved[2])
    TIMERS.reset()
    try:
        yield timed
    finally:
        sim_mod._kernel, sim_mod._resample, report_mod.series_metrics = saved


def gather_shape_seconds(shape: Shape, grids: list[FloatArray]) -> tuple[float, float]:
    """(seconds of shape.base alone, seconds of base + an index gather) on the given grids.

    The gather is what `Shape.evaluate`'s mixing reduces to when every group is a single base shape
    (e.g. one segment, h_i = b_i); checked equal to `evaluate` on the first grid.
    """
    seg = shape.segments[0]
    single = len(shape.segments) == 1 and all(len(g) == 1 for g in seg.groups)
    idx = np.array([g[0] - 1 for g in seg.groups]) if single else None
    t_base = 0.0
    t_gather = 0.0
    for k, t in enumerate(grids):
        t0 = time.perf_counter()
        b = shape.base(t)
        t1 = time.perf_counter()
        out = np.ascontiguousarray(b[:, idx, :]) if idx is not None else b
        t2 = time.perf_counter()
        t_base += t1 - t0
        t_gather += t2 - t0
        if k == 0 and idx is not None and not np.allclose(out, shape.evaluate(t), rtol=1e-12, atol=1e-12):
            raise AssertionError("gather shape evaluation differs from Shape.evaluate")
    return t_base, (t_gather if idx is not None else float("nan"))


@numba.njit(cache=True, nogil=True)
def _tick_loop(
    P: core.Params,
    MEAS: FloatArray,
    H: FloatArray,
    S0: FloatArray,
    S: FloatArray,
    indptr: np.ndarray,
    ea: FloatArray,
    emsg: FloatArray,
    erel: FloatArray,
    eleader: np.ndarray,
    EC: FloatArray,
    ORACLE: FloatArray,
    dt: float,
    U: FloatArray,
    ws: FloatArray,
    stats: np.ndarray,
    reps: int,
) -> None:
    for _ in range(reps):
        S[:, :] = S0
        core.tick_batch(P, MEAS, H, S, indptr, ea, emsg, erel, eleader, EC, ORACLE, dt, U, ws, stats,
                        np.zeros((emsg.shape[0], emsg.shape[1])), np.zeros(MEAS.shape))


def kernel_tick_probe(
    scenario: Scenario, gains: Gains, final_state: dict[str, FloatArray], t: float, reps: int
) -> dict[str, float]:
    """Seconds per follower tick of `core.tick_batch` on a frozen state (the end state of a run)."""
    dt = scenario.simulation.dt
    P = sim_mod.build_params(scenario, gains, dt=dt)
    S0 = np.ascontiguousarray(final_state["S"])
    X = final_state["X"]
    N, n = X.shape
    MEAS = np.zeros((N, n))
    MEAS[:, : P.r] = X @ P.Cm.T
    H = np.ascontiguousarray(scenario.shape.evaluate(np.array([t]))[0])
    indptr, esrc, ea, eleader = sim_mod._csr(scenario)
    E = ea.shape[0]
    emsg = np.zeros((E, 2 * n))
    for e in range(E):
        if esrc[e] < 0:
            emsg[e, :n] = final_state["w0"]
        else:
            emsg[e] = S0[esrc[e], : 2 * n]
    deg = int(np.diff(indptr).max())
    args = (
        P,
        MEAS,
        H,
        S0,
        S0.copy(),
        indptr,
        ea,
        emsg,
        np.zeros((E, n)),
        eleader,
        np.ones(E),
        np.zeros((N, n)),
        dt,
        np.zeros((N, P.p)),
        np.zeros(core.workspace_size(n, P.p, deg)),
    )
    _tick_loop(*args, np.zeros(3, dtype=np.int64), 1)  # compile / load from cache
    stats = np.zeros(3, dtype=np.int64)
    t0 = time.perf_counter()
    _tick_loop(*args, stats, reps)
    wall = time.perf_counter() - t0
    return {"s_per_tick": wall / (reps * N), "fast_path_fraction": float(stats[2]) / (reps * N)}
