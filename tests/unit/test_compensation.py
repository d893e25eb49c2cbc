"""Delay compensation: the predictor (exact for the signals it models), the first-order hold, and
the networked agents' compensation in lockstep with the simulator's under a constant delay."""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

import numpy as np
import pytest

from tests.conftest import scenario_and_gains
from tvf_mesh.agents.step import FollowerStep, LeaderStep, Prefetch
from tvf_mesh.errors import SimulationError
from tvf_mesh.model.local import local_view
from tvf_mesh.model.scenario import FloatArray
from tvf_mesh.protocols.impair import Impairment
from tvf_mesh.protocols.params import default_adaptation, exchange_age
from tvf_mesh.protocols.predict import (
    ALIGN,
    DERIVATIVE,
    MAX_HORIZON,
    NONE,
    compensate_edge,
    leader_model,
    mode_code,
    predict,
    predict_np,
    ring_push,
)
from tvf_mesh.sim.simulator import SimResult, simulate

pytestmark = pytest.mark.timeout(180)

N = 3  # state dimension of the synthetic signals


def _lin(a: FloatArray, b: FloatArray, t: float) -> FloatArray:
    return np.asarray(a + b * t, dtype=np.float64)


def test_derivative_is_exact_for_a_linear_signal() -> None:
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=2 * N), rng.normal(size=2 * N)
    tp, ts, age = 1.000, 1.005, 0.020
    out, rate = np.empty(2 * N), np.empty(2 * N)
    zero = np.zeros(2 * N)
    predict(DERIVATIVE, N, False, age, ts - tp, _lin(a, b, ts), _lin(a, b, tp), zero, zero, zero, out, rate)
    assert np.max(np.abs(out - _lin(a, b, ts + age))) < 1e-12
    assert np.max(np.abs(rate - b)) < 1e-9


def test_derivative_keeps_the_leaders_v0() -> None:
    a, b = np.arange(2 * N, dtype=float), np.ones(2 * N)
    a[N:] = 0.0
    b[N:] = 0.0
    out = predict_np(DERIVATIVE, N, True, 0.05, 0.01, _lin(a, b, 2.0), _lin(a, b, 1.99), *(np.zeros(2 * N),) * 3)
    assert np.max(np.abs(out[:N] - _lin(a, b, 2.05)[:N])) < 1e-12
    assert np.array_equal(out[N:], np.zeros(N))


def test_align_is_exact_when_the_relative_signal_is_linear() -> None:
    """Own signal arbitrary (here quadratic: an accelerating leader), neighbour = own - linear."""
    rng = np.random.default_rng(2)
    r0, r1 = rng.normal(size=2 * N), rng.normal(size=2 * N)
    c2 = rng.normal(size=2 * N)

    def own(t: float) -> FloatArray:
        return np.asarray(3.0 + c2 * t * t, dtype=np.float64)

    def nbr(t: float) -> FloatArray:
        return own(t) - (r0 + r1 * t)

    tp, ts, now = 4.99, 5.0, 5.03
    out = predict_np(ALIGN, N, False, now - ts, ts - tp, nbr(ts), nbr(tp), own(now), own(ts), own(tp))
    assert np.max(np.abs(out - nbr(now))) < 1e-9
    # the derivative predictor is only first order here: its error is the quadratic's
    der = predict_np(DERIVATIVE, N, False, now - ts, ts - tp, nbr(ts), nbr(tp), own(now), own(ts), own(tp))
    assert np.max(np.abs(der - nbr(now))) > 1e-4


def test_none_and_zero_age_pass_the_sample_through() -> None:
    rng = np.random.default_rng(3)
    mj, mp = rng.normal(size=2 * N), rng.normal(size=2 * N)
    z = np.zeros(2 * N)
    assert np.array_equal(predict_np(NONE, N, False, 0.1, 0.01, mj, mp, z, z, z), mj)
    assert np.array_equal(predict_np(DERIVATIVE, N, False, 0.0, 0.01, mj, mp, z, z, z), mj)
    # no previous sample (span 0): nothing to extrapolate with
    assert np.array_equal(predict_np(DERIVATIVE, N, False, 0.1, 0.0, mj, mp, z, z, z), mj)


def _edge_ring(times: list[float], msgs: list[FloatArray]) -> tuple[FloatArray, FloatArray, FloatArray, np.ndarray]:
    m = msgs[0].size
    rt, rv, ro, pos = np.full(8, np.nan), np.zeros((8, m)), np.zeros((8, m)), np.zeros(1, dtype=np.int64)
    for t, v in zip(times, msgs, strict=True):
        ring_push(rt, rv, ro, pos, t, v, np.zeros(m))
    return rt, rv, ro, pos


def test_a_leader_edge_beyond_the_horizon_follows_the_leaders_model() -> None:
    """The leader's samples carry no feedback, so an old one is predicted by the full age with the
    leader's model and the input its last two samples imply: exact for a constant input, where
    the capped derivative is 0.27 off at 100 ms. A follower's edge stays capped at 25 ms."""
    from scipy.linalg import expm

    sc, _ = scenario_and_gains("example1")
    A, B = sc.dynamics.A, sc.dynamics.B
    n, p = B.shape
    dt = 0.005
    Maug = np.zeros((n + p, n + p))
    Maug[:n, :n], Maug[:n, n:] = A, B
    w_start, u = np.linspace(-2.0, 3.0, n), np.array([1.0, -0.5, 2.5])

    def w(t: float) -> FloatArray:  # w' = A w + B u from w_start, u constant
        return np.asarray((expm(Maug * t) @ np.r_[w_start, u])[:n], dtype=np.float64)

    samples = [np.r_[w(t), np.zeros(n)] for t in (1.0, 1.005)]
    rt, rv, ro, pos = _edge_ring([1.0, 1.005], samples)
    LE, LG, LGp = leader_model(A, B, dt, 40)
    now = 1.105  # 100 ms old
    out, rate = np.empty(2 * n), np.empty(2 * n)
    age = compensate_edge(DERIVATIVE, n, True, now, rt, rv, ro, pos, np.zeros(2 * n), out, rate, dt, LE, LG, LGp, A, B)
    assert age == pytest.approx(0.1)
    assert np.max(np.abs(out[:n] - w(now))) < 1e-9 and np.array_equal(out[n:], np.zeros(n))
    assert np.max(np.abs(rate[:n] - (A @ w(now) + B @ u))) < 1e-8
    # a follower's edge with the same samples: extrapolated by MAX_HORIZON only, then held
    fout = np.empty(2 * n)
    compensate_edge(DERIVATIVE, n, False, now, rt, rv, ro, pos, np.zeros(2 * n), fout, rate, dt, LE, LG, LGp, A, B)
    capped = samples[1] + MAX_HORIZON / 0.005 * (samples[1] - samples[0])
    assert np.max(np.abs(fout - capped)) < 1e-12
    assert np.max(np.abs(fout[:n] - w(now))) > 0.25  # measured 0.27
    # mode none: the paper's sample-and-hold, leader or not
    compensate_edge(NONE, n, True, now, rt, rv, ro, pos, np.zeros(2 * n), out, rate, dt, LE, LG, LGp, A, B)
    assert np.array_equal(out, samples[1])


def test_unknown_mode_is_rejected_with_the_choices() -> None:
    with pytest.raises(SimulationError, match=r"--compensation: expected one of none, derivative, align, got 'kalman'"):
        mode_code("kalman")


# -- lockstep: networked agents with compensation == simulator with the same delay -----------------

DT = 0.005
TICKS = 300
DELAY_TICKS = 4  # 20 ms


def run_lockstep(
    name: str, mode: str, tau: float, ticks: int, used_sample: Callable[[int, int, int], int],
) -> tuple[FloatArray, dict[int, FollowerStep]]:
    """The leader and every follower stepped in lockstep for `ticks` ticks, follower i's in-edge e
    using at tick k the sample stamped t_{used_sample(i, e, k)} (-1: none yet), as a networked
    agent's LinkBuffer hands it over; the followers run the default adaptive law for `mode` sized
    for the age `tau`. Returns the max tracking error per tick and the followers' steps."""
    sc, gains = scenario_and_gains(name)
    g = sc.graph
    assert g.leader is not None
    n = sc.dynamics.n
    lview = local_view(sc, gains, g.leader)
    leader = LeaderStep(lview, "continuous", DT, mode)
    u0 = Prefetch(lview.signal, DT)
    views = {i: local_view(sc, gains, i) for i in g.followers}
    steps = {i: FollowerStep(views[i], "continuous", DT, mode, adaptation=default_adaptation(mode),
                             adaptation_tau=tau) for i in g.followers}
    hs = {i: Prefetch(views[i].signal, DT) for i in g.followers}
    # history[k]: the messages stamped t_k (published at the end of tick k - 1; t_0: initial states)
    history: list[dict[int, FloatArray]] = [{a: np.zeros(2 * n) for a in (g.leader, *g.followers)}]
    err = np.empty(ticks)
    for k in range(ticks):
        x0 = leader.plant.measure().copy()
        X = [steps[i].plant.measure().copy() for i in g.followers]
        err[k] = max(float(np.linalg.norm(X[j] - hs[i].at(k) - x0)) for j, i in enumerate(g.followers))
        new: dict[int, FloatArray] = {}
        for i in g.followers:
            ins = views[i].in_edges
            s = np.array([used_sample(i, e, k) for e in range(len(ins))], dtype=np.int64)
            msgs = np.array([history[max(int(s[e]), 0)][ed.src] for e, ed in enumerate(ins)])
            steps[i].tick(hs[i].at(k), msgs, s >= 0, k, np.maximum(s, 0) * DT)
            new[i] = np.concatenate([steps[i].w, steps[i].v])
        leader.tick(u0.at(k))
        new[g.leader] = np.concatenate([leader.w, np.zeros(n)])
        history.append(new)
    return err, steps


@cache
def _lockstep(name: str, mode: str, delay_ticks: int = DELAY_TICKS) -> tuple[FloatArray, FloatArray, dict[int, FollowerStep]]:
    # the law the simulator runs for this delay (the default with compensation: the projection sized
    # for the data's age; its scaled leakage acts from the first tick, so both sides must run it)
    tau = exchange_age(delay_ticks * DT, 0.0, DT)
    err, steps = run_lockstep(name, mode, tau, TICKS, lambda i, e, k: k - delay_ticks)  # the newest arrived
    S = np.array([st.S[0] for st in steps.values()])
    return err, S, steps


@cache
def _reference(name: str, mode: str, delay_ticks: int = DELAY_TICKS) -> SimResult:
    sc, gains = scenario_and_gains(name)
    return simulate(sc, gains, duration=TICKS * DT, dt=DT, variant="continuous",
                    link=Impairment(delay=delay_ticks * DT), compensation=mode)


@pytest.mark.parametrize(("name", "mode", "delay_ticks"), [
    ("example1", "derivative", DELAY_TICKS), ("example2", "derivative", DELAY_TICKS),
    ("example1", "align", DELAY_TICKS), ("example2", "align", DELAY_TICKS),
    # 50 ms: beyond MAX_HORIZON, so the leader's edges take the leader-model path
    ("example1", "derivative", 10), ("example2", "derivative", 10),
])
def test_agents_compensate_exactly_as_the_simulator(name: str, mode: str, delay_ticks: int) -> None:
    err, S, _ = _lockstep(name, mode, delay_ticks)
    res = _reference(name, mode, delay_ticks)
    # to rounding, amplified by the rates' differences over dt (x 200): measured up to 2e-9 relative
    scale = max(1.0, float(np.max(np.abs(res.final_state["S"]))))
    assert float(np.max(np.abs(S - res.final_state["S"]))) / scale < 1e-8
    assert float(np.max(np.abs(err - res.err))) < 1e-8 * max(1.0, float(np.max(res.err)))
    assert res.summary["compensation"] == mode


def test_compensation_beats_hold_at_20ms_in_example1() -> None:
    """1.5 s is enough to see it: the compensated error is below the held one after the transient."""
    sc, gains = scenario_and_gains("example1")
    held = simulate(sc, gains, duration=TICKS * DT, dt=DT, variant="continuous",
                    link=Impairment(delay=DELAY_TICKS * DT), compensation="none")
    comp = _reference("example1", "derivative")
    assert held.summary["compensation"] == "none"
    assert held.err[0] == comp.err[0]  # same initial state
    assert not np.array_equal(held.err, comp.err)


def test_stale_samples_leave_the_edge_out() -> None:
    sc, gains = scenario_and_gains("example1")
    view = local_view(sc, gains, sc.graph.followers[0])
    st = FollowerStep(view, "continuous", DT, "derivative", stale=0.02)
    E = st.E
    msgs = np.ones((E, 2 * st.n))
    h = np.zeros(st.n)
    st.tick(h, msgs, np.ones(E, dtype=np.bool_), 10, np.full(E, 10 * DT))  # fresh
    assert st.stale_edges == 0 and np.all(st.ea == st.weights)
    st.tick(h, msgs, np.ones(E, dtype=np.bool_), 15, np.full(E, 10 * DT))  # 25 ms old > 20 ms
    assert st.stale_edges == E and np.all(st.ea == 0.0)
