"""Impairment experiments: a grid of runs over delay × loss × jitter × compensation (× repeats).

Each cell is run twice: by the simulator with the same profile (the prediction, at the agents' tick
rate) and, unless ``sim_only``, as a networked swarm (local processes with the in-process impairment
on every receive path, or the netns lab with netem). Results go to ``<dir>/results.csv`` one row per
(cell, kind) as soon as that run finishes, so an interrupted experiment resumes where it stopped:
rows already in the CSV are not run again.

Metrics per run (over the first ``duration`` seconds):
* ``error_ss``: steady-state tracking error, the max over the last 10 s of every shape segment
  the run covers (the worst segment);
* ``t_conv``: convergence time, the first time after which the error stays below the tolerance
  (default 1.0, in output units; about six times Example 1's ideal steady state): empty when the
  run never gets there, e.g. at large delays without compensation.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tvf_mesh.deploy.plan import Links
from tvf_mesh.errors import TvfError
from tvf_mesh.model.scenario import FloatArray
from tvf_mesh.protocols.impair import Impairment

FIELDS = [
    "cell", "kind", "delay_ms", "loss", "jitter_ms", "compensation", "repeat", "seed", "error_ss", "t_conv",
    "error_last_10s", "c_bounded", "delivery_min", "link_age_median_ms", "wall_s", "run",
]
# networked rows also carry their replay twin (the simulator given the run's own sample ages,
# reports.netreport.compare_sim): optional, so that results files written before them still resume
REPLAY_FIELDS = ["replay_error_last_10s", "replay_coverage"]
DEFAULT_TOL = 1.0


class ExperimentError(TvfError):
    """An experiment cannot be set up or resumed (bad grid, a results file of another grid)."""


@dataclass(frozen=True)
class Cell:
    delay: float
    loss: float
    jitter: float
    compensation: str
    repeat: int

    @property
    def key(self) -> str:
        return (f"d{self.delay * 1e3:g}ms_l{self.loss * 100:g}pct_j{self.jitter * 1e3:g}ms_"
                f"{self.compensation}_r{self.repeat}")

    def seed(self, base: int) -> int:
        return base + self.repeat

    def impairment(self, base_seed: int, burst: float = 1.0) -> Impairment:
        return Impairment(delay=self.delay, loss=self.loss, jitter=self.jitter, burst=burst,
                          seed=self.seed(base_seed))


def grid(delays: Sequence[float], losses: Sequence[float], jitters: Sequence[float],
         compensations: Sequence[str], repeat: int) -> list[Cell]:
    if not delays or not losses or not jitters or not compensations or repeat < 1:
        raise ExperimentError(f"experiment grid: expected at least one delay, loss, jitter, compensation and "
                              f"repeat >= 1, got {list(delays)}, {list(losses)}, {list(jitters)}, "
                              f"{list(compensations)}, repeat {repeat}")
    return [Cell(d, p, j, c, r) for c, d, p, j, r in
            itertools.product(compensations, delays, losses, jitters, range(repeat))]


def convergence_time(t: FloatArray, err: FloatArray, tol: float, t_end: float) -> float | None:
    """First time after which err stays ≤ tol up to t_end (None: never within the run)."""
    ok = (t <= t_end) & np.isfinite(err)
    tt, ee = t[ok], err[ok]
    if tt.size == 0:
        return None
    above = np.nonzero(ee > tol)[0]
    if above.size == 0:
        return float(tt[0])
    last = int(above[-1])
    return float(tt[last + 1]) if last + 1 < tt.size else None


def steady_state(metrics: dict[str, Any]) -> float | None:
    segs = [s.get("max_last_10s") for s in metrics.get("segments") or []]
    vals = [float(v) for v in segs if v is not None]
    return max(vals) if vals else metrics.get("tracking_error_max_last_10s")


def read_rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        if set(FIELDS) - set(r):
            raise ExperimentError(f"{path}: expected a results file with columns {FIELDS}, got {sorted(r)}")
    return rows


def append_row(path: Path, row: dict[str, Any]) -> None:
    """One finished run, durably: a crash after this returns keeps it (resume skips it). A file
    begun before the replay columns keeps its own header (its new rows leave them out)."""
    new = not path.is_file()
    names = FIELDS + REPLAY_FIELDS
    if not new:
        with path.open(newline="") as f:
            names = next(csv.reader(f), names)
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=names, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow({k: _cell_value(row.get(k)) for k in names})
        f.flush()
        os.fsync(f.fileno())


def _cell_value(v: Any) -> Any:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return "" if v is None else v


# A runner takes (cell, out path or None) and returns the metrics dict of one run:
# error_ss, t_conv, error_last_10s, c_bounded, and for networked runs delivery_min, link_age_median_ms, run,
# replay_error_last_10s, replay_coverage.
Runner = Callable[[Cell, Path], dict[str, Any]]


def run_grid(
    cells: Sequence[Cell], out_dir: Path, runners: dict[str, Runner], base_seed: int,
    progress: Callable[[int, int, str], None] | None = None,
) -> list[dict[str, str]]:
    """Run every (cell, kind) not yet in ``out_dir/results.csv``; returns all rows."""
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / "results.csv"
    done = {(r["cell"], r["kind"]) for r in read_rows(csv_path)}
    todo = [(c, k) for c in cells for k in runners if (c.key, k) not in done]
    total = len(cells) * len(runners)
    finished = total - len(todo)
    if progress:
        progress(finished, total, f"{finished} of {total} runs already in {csv_path} (resuming)" if finished else "")
    for cell, kind in todo:
        t0 = time.monotonic()
        m = runners[kind](cell, out_dir / "runs" / f"{cell.key}_{kind}.mcap")
        row = {
            "cell": cell.key, "kind": kind, "delay_ms": cell.delay * 1e3, "loss": cell.loss,
            "jitter_ms": cell.jitter * 1e3, "compensation": cell.compensation, "repeat": cell.repeat,
            "seed": cell.seed(base_seed), "wall_s": time.monotonic() - t0, **m,
        }
        append_row(csv_path, row)
        finished += 1
        if progress:
            progress(finished, total, f"{cell.key} {kind}: error {_fmt(m.get('error_ss'))}")
    return read_rows(csv_path)


def _fmt(x: Any) -> str:
    return "n/a" if x is None or x == "" else f"{float(x):.3g}"


def _num(x: str | None) -> float:
    try:
        return float(x) if x not in (None, "") else math.nan
    except ValueError:
        return math.nan


def summary_table(rows: Sequence[dict[str, str]]) -> str:
    """Markdown: one line per (delay, loss, jitter, compensation), mean over repeats of each kind."""
    groups: dict[tuple[float, float, float, str], dict[str, list[dict[str, str]]]] = {}
    for r in rows:
        key = (_num(r["delay_ms"]), _num(r["loss"]), _num(r["jitter_ms"]), r["compensation"])
        groups.setdefault(key, {}).setdefault(r["kind"], []).append(r)
    kinds = sorted({r["kind"] for r in rows})
    both = {"net", "sim"} <= set(kinds)
    replayed = any(r.get("replay_error_last_10s") for r in rows if r["kind"] == "net")
    head = "| delay ms | loss % | jitter ms | compensation | " + " | ".join(
        f"{k} error | {k} t_conv s" for k in kinds) + (" | network / sim |" if both else " |") + (
        " network / replay |" if replayed else "")
    sep = "|" + "---|" * (4 + 2 * len(kinds) + (1 if both else 0) + (1 if replayed else 0))
    lines = [head, sep]
    for (d, p, j, comp), by in sorted(groups.items()):
        cells = [f"{d:g}", f"{100 * p:g}", f"{j:g}", comp]
        means: dict[str, float] = {}
        for k in kinds:
            rs = by.get(k, [])
            e = float(np.nanmean([_num(r["error_ss"]) for r in rs])) if rs else math.nan
            tc = [_num(r["t_conv"]) for r in rs]
            tcm = float(np.nanmean(tc)) if rs and not all(math.isnan(x) for x in tc) else math.nan
            means[k] = e
            cells += [f"{e:.3g}" if math.isfinite(e) else "n/a", f"{tcm:.3g}" if math.isfinite(tcm) else "never"]
        if both:
            ratio = means["net"] / means["sim"] if means.get("sim") else math.nan
            cells.append(f"{ratio:.2f}" if math.isfinite(ratio) else "n/a")
        if replayed:  # the last 10 s of each networked run against its own replay, mean over repeats
            pairs = [(_num(r.get("error_last_10s")), _num(r.get("replay_error_last_10s"))) for r in by.get("net", [])]
            ok = [(a, b) for a, b in pairs if math.isfinite(a) and math.isfinite(b) and b > 0]
            rr = float(np.mean([a / b for a, b in ok])) if ok else math.nan
            cells.append(f"{rr:.3f}" if math.isfinite(rr) else "n/a")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(rows: Sequence[dict[str, str]], path: Path) -> Path:
    """Steady-state error and convergence time against delay (one line per loss × compensation)
    and against loss (one line per delay × compensation); networked solid, simulator dashed."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 8), layout="constrained")
    axes = fig.subplots(2, 2)
    kinds = sorted({r["kind"] for r in rows})
    comps = sorted({r["compensation"] for r in rows})
    losses = sorted({_num(r["loss"]) for r in rows})
    delays = sorted({_num(r["delay_ms"]) for r in rows})
    colors = ["C0", "C1", "C2", "C3", "C4", "C5", "C6", "C7"]

    def series(x_name: str, fixed_name: str, fixed: float, comp: str, kind: str, y: str) -> tuple[list[float], list[float]]:
        pts: dict[float, list[float]] = {}
        for r in rows:
            if r["kind"] == kind and r["compensation"] == comp and _num(r[fixed_name]) == fixed:
                pts.setdefault(_num(r[x_name]), []).append(_num(r[y]))
        xs = sorted(pts)
        return xs, [float(np.nanmean(pts[x])) if not all(math.isnan(v) for v in pts[x]) else math.nan for x in xs]

    for col, (x_name, fixed_name, fixed_vals, xlabel) in enumerate(
        (("delay_ms", "loss", losses, "delay (ms)"), ("loss", "delay_ms", delays, "loss fraction"))
    ):
        for row_i, (y, ylabel) in enumerate((("error_ss", "steady-state error"), ("t_conv", "convergence time (s)"))):
            ax = axes[row_i][col]
            ci = 0
            for comp in comps:
                for fv in fixed_vals:
                    color = colors[ci % len(colors)]
                    ci += 1
                    for kind in kinds:
                        xs, ys = series(x_name, fixed_name, fv, comp, kind, y)
                        label = f"{comp}, {fixed_name} {fv:g}" + (f" ({kind})" if len(kinds) > 1 else "")
                        ax.plot(xs, ys, marker="o", color=color, linestyle="-" if kind == "net" else "--",
                                label=label)
            ax.set_xlabel(xlabel)
            ax.set_ylabel(ylabel)
            if y == "error_ss":
                ax.set_yscale("log")
            ax.grid(True, alpha=0.3)
    axes[0][0].legend(fontsize=7, ncols=2)
    axes[0][1].legend(fontsize=7, ncols=2)
    fig.suptitle("impairment experiment: networked (solid) vs simulator prediction (dashed)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def sim_runner(scenario: Any, gains: Any, duration: float, rate: float, variant: str | None,
               base_seed: int, burst: float = 1.0, tol: float = DEFAULT_TOL) -> Runner:
    """The prediction: the simulator at the agents' tick, with the cell's profile and compensation."""
    from tvf_mesh.sim.simulator import simulate

    def run(cell: Cell, _out: Path) -> dict[str, Any]:
        res = simulate(scenario, gains, duration=duration, dt=1.0 / rate, variant=variant,
                       link=cell.impairment(base_seed, burst), compensation=cell.compensation, progress=False)
        ss = steady_state(res.summary)
        return {"error_ss": ss, "t_conv": convergence_time(res.t, res.err, tol, duration),
                "error_last_10s": res.summary.get("tracking_error_max_last_10s"),
                "c_bounded": res.summary.get("c_bounded")}

    return run


def _net_metrics(out: Path, duration: float, tol: float) -> dict[str, Any]:
    from tvf_mesh.reports.netreport import compare_sim, network_metrics
    from tvf_mesh.reports.report import run_metrics, tracking_errors
    from tvf_mesh.runfile.recording import read_run

    run = read_run(out)
    m = run_metrics(run)
    nm = network_metrics(run)
    t, _, err = tracking_errors(run)
    ss = steady_state(m)
    twin = compare_sim(run, {**m, **nm}, link_model=False)  # its replay: what the run's own sample ages give
    return {"error_ss": ss, "t_conv": convergence_time(t, err, tol, duration),
            "error_last_10s": m.get("tracking_error_max_last_10s"), "c_bounded": m.get("c_bounded"),
            "delivery_min": nm.get("observer_delivery_min"),
            "link_age_median_ms": (nm.get("link_age_ms") or {}).get("median"), "run": str(out),
            "replay_error_last_10s": twin.get("replay_tracking_error_max_last_10s"),
            "replay_coverage": twin.get("replay_coverage")}


def swarm_runner(path: str, settings: Any, base_seed: int, burst: float = 1.0, tol: float = DEFAULT_TOL) -> Runner:
    """Networked: a local multi-process swarm with the cell's in-process impairment and compensation."""
    from dataclasses import replace

    from tvf_mesh.agents.launch import run_swarm

    def run(cell: Cell, out: Path) -> dict[str, Any]:
        st = replace(settings, compensation=cell.compensation, impairment=cell.impairment(base_seed, burst))
        out.parent.mkdir(parents=True, exist_ok=True)
        run_swarm(path, str(out), st)
        return _net_metrics(out, float(settings.duration), tol)

    return run


def lab_runner(path: str, duration: float, base_seed: int, tol: float = DEFAULT_TOL, *, secure: bool = True,
               data_links: Links | None = None) -> Runner:
    """Networked in the netns lab: every host's outgoing link impaired (netem, or the queue backend);
    `secure` and `data_links` as run_lab's."""
    from tvf_mesh.deploy.lab import Netem, run_lab

    def run(cell: Cell, out: Path) -> dict[str, Any]:
        out.parent.mkdir(parents=True, exist_ok=True)
        run_lab(path, str(out), duration, default=Netem(cell.delay, cell.jitter, cell.loss),
                compensation=cell.compensation, seed=cell.seed(base_seed), secure=secure, data_links=data_links)
        return _net_metrics(out, duration, tol)

    return run


def write_outputs(rows: Sequence[dict[str, str]], out_dir: Path) -> dict[str, str]:
    table = summary_table(rows)
    (out_dir / "table.md").write_text(table)
    png = plot(rows, out_dir / "experiment.png")
    (out_dir / "summary.json").write_text(json.dumps({"rows": len(rows), "table": str(out_dir / "table.md"),
                                                      "plot": str(png)}, indent=1) + "\n")
    return {"csv": str(out_dir / "results.csv"), "table": str(out_dir / "table.md"), "plot": str(png)}


__all__ = [
    "Cell", "ExperimentError", "append_row", "convergence_time", "grid", "lab_runner", "plot", "read_rows",
    "run_grid",
    "sim_runner", "steady_state", "summary_table", "swarm_runner", "write_outputs",
]
