"""One benchmark case per process: `python bench/cases.py CASE [--quick]` prints one JSON line.

`bench/run.py` starts each case in its own subprocess so that the peak RSS it reports
(`resource.getrusage(RUSAGE_SELF).ru_maxrss`) belongs to that case alone. Every compiled run is
preceded by a short warm-up call so that numba compilation (or cache loading) is excluded.

Cases
  baseline  Example 1 on a short horizon with the numpy reference loop (RK4 and explicit Euler) and
            with the compiled simulator; cross-validation of the two (max tracking error over the
            last 2 s of a 10 s run).
  example1  Example 1, 200 s at dt = 1e-3, six followers; wall split into shape / leader-input
            evaluation, the compiled kernel, the metrics, and the rest.
  large     1000 followers on a random sparse digraph, 20 s at dt = 1e-3 (same split), plus the
            numpy loop on that graph for a few steps to scale.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import scenarios
from baseline_numpy import simulate_numpy
from instrument import TIMERS, gather_shape_seconds, instrumented, kernel_tick_probe

from tvf_mesh.model.design import Gains, design
from tvf_mesh.model.scenario import Scenario
from tvf_mesh.sim.simulator import SimResult, simulate


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def warm_up(sc: Scenario, g: Gains) -> float:
    t0 = time.perf_counter()
    simulate(sc, g, duration=min(0.05, sc.simulation.duration), progress=False)
    return time.perf_counter() - t0


def timed_split(sc: Scenario, g: Gains, duration: float) -> tuple[float, SimResult, dict[str, Any]]:
    """One instrumented simulate(): (wall s, result, split in s)."""
    with instrumented(sc) as tsc:
        t0 = time.perf_counter()
        res = simulate(tsc, g, duration=duration, progress=False)
        wall = time.perf_counter() - t0
    sec = dict(TIMERS.seconds)
    split = {
        "shape.evaluate": sec.get("shape.evaluate", 0.0),
        "leader_input.evaluate": sec.get("leader_input.evaluate", 0.0),
        "_kernel": sec.get("_kernel", 0.0),
        "metrics": sec.get("series_metrics", 0.0) + sec.get("_resample", 0.0),
    }
    # simulate may evaluate the next chunk's inputs in a thread while the kernel runs: then the
    # pieces overlap and their sum exceeds the wall time.
    rest = wall - sum(split.values())
    split["other"] = max(0.0, rest)
    split["overlap"] = max(0.0, -rest)
    split["chunks"] = TIMERS.calls.get("_kernel", 0)
    base_s, gather_s = gather_shape_seconds(sc.shape, list(TIMERS.shape_grids))
    split["shape.base_only"] = base_s
    split["shape.gather_alternative"] = gather_s
    return wall, res, split


def _run_summary(res: SimResult) -> dict[str, Any]:
    s = res.summary
    return {
        "tracking_error_final": s.get("tracking_error_final"),
        "tracking_error_max_last_10s": s.get("tracking_error_max_last_10s"),
        "c_bounded": s.get("c_bounded"),
        "exp_euler_fraction": s.get("exp_euler_fraction"),
    }


def case_baseline(quick: bool) -> dict[str, Any]:
    sc, src = scenarios.example1()
    g = design(sc)
    horizon, window = (2.0, 0.5) if quick else (10.0, 2.0)
    dt = sc.simulation.dt
    warm_up(sc, g)
    t0 = time.perf_counter()
    res = simulate(sc, g, duration=horizon, progress=False)
    wall_c = time.perf_counter() - t0
    out: dict[str, Any] = {
        "case": "baseline",
        "source": src,
        "sim_s": horizon,
        "dt": dt,
        "agents": sc.graph.N,
    }
    last = res.t >= horizon - window - 1e-9
    out["compiled"] = {"wall_s": wall_c, "err_window_max": float(res.err[last].max())}
    for method in ("rk4", "euler"):
        b = simulate_numpy(sc, g, horizon, dt=dt, method=method)
        emax = float(b.err[last].max())
        out[method] = {
            "wall_s": b.wall_s,
            "s_per_agent_step": b.wall_s / (b.steps * b.agents),
            "err_window_max": emax,
            "rel_diff_vs_compiled": abs(emax - out["compiled"]["err_window_max"])
            / out["compiled"]["err_window_max"],
            "max_abs_err_diff_whole_run": float(np.abs(b.err - res.err).max()),
            "c_final_max_abs_diff": float(np.abs(b.c - res.final_state["S"][:, -1]).max()),
        }
    out["window_s"] = window
    out["rss_mib"] = rss_mib()
    return out


def case_example1(quick: bool) -> dict[str, Any]:
    sc, src = scenarios.example1()
    g = design(sc)
    duration = 20.0 if quick else sc.simulation.duration
    warm = warm_up(sc, g)
    best: tuple[float, SimResult, dict[str, Any]] | None = None
    walls = []
    for _ in range(1 if quick else 3):
        run = timed_split(sc, g, duration)
        walls.append(run[0])
        if best is None or run[0] < best[0]:
            best = run
    assert best is not None
    wall, res, split = best
    probe = kernel_tick_probe(sc, g, res.final_state, float(res.t[-1]), reps=2000 if quick else 50000)
    steps = res.t.shape[0]
    return {
        "case": "example1",
        "source": src,
        "sim_s": duration,
        "dt": sc.simulation.dt,
        "steps": steps,
        "agents": sc.graph.N,
        "edges": len(sc.graph.edges),
        "wall_s": wall,
        "walls_s": walls,
        "warmup_s": warm,
        "split_s": split,
        "tick_probe": probe,
        "ticks_est_s": probe["s_per_tick"] * steps * sc.graph.N,
        "run": _run_summary(res),
        "rss_mib": rss_mib(),
    }


def case_large(quick: bool) -> dict[str, Any]:
    n_f, duration, b_steps = (100, 1.0, 10) if quick else (1000, 20.0, 20)
    t0 = time.perf_counter()
    sc = scenarios.large(n_f, duration)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    g = design(sc)
    design_s = time.perf_counter() - t0
    warm = warm_up(sc, g)
    wall, res, split = timed_split(sc, g, duration)
    rss = rss_mib()  # before the baseline below, which needs far less
    probe = kernel_tick_probe(sc, g, res.final_state, float(res.t[-1]), reps=50 if quick else 500)
    steps = res.t.shape[0]
    dt = sc.simulation.dt
    b = simulate_numpy(sc, g, b_steps * dt, dt=dt, method="rk4")
    hearers = sum(1 for e in sc.graph.edges if e.src == sc.graph.leader)
    return {
        "case": "large",
        "sim_s": duration,
        "dt": dt,
        "steps": steps,
        "agents": sc.graph.N,
        "edges": len(sc.graph.edges),
        "leader_hearers": hearers,
        "build_s": build_s,
        "design_s": design_s,
        "warmup_s": warm,
        "wall_s": wall,
        "split_s": split,
        "tick_probe": probe,
        "ticks_est_s": probe["s_per_tick"] * steps * sc.graph.N,
        "baseline_rk4": {
            "steps": b.steps,
            "wall_s": b.wall_s,
            "s_per_agent_step": b.wall_s / (b.steps * b.agents),
        },
        "run": _run_summary(res),
        "rss_mib": rss,
    }


CASES = {"baseline": case_baseline, "example1": case_example1, "large": case_large}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("case", choices=sorted(CASES))
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    os.environ.setdefault("TVF_PROGRESS", "0")
    out = CASES[a.case](a.quick)
    print(json.dumps(out, default=float))


if __name__ == "__main__":
    main()
