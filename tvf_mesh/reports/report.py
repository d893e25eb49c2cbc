"""Metrics and figures of a run: one set of metric definitions for the simulator and the report.

:func:`tvf_mesh.sim.metrics.series_metrics` is THE definition of the numbers a run is judged by; the
simulator calls it on its full-rate arrays, :func:`run_metrics` on the samples read back from an MCAP
run file. The figures
(:func:`make_plots`) are the paper's: tracking error, estimation errors, coupling gains and formation
snapshots through the shape changes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tvf_mesh.errors import RecordingError
from tvf_mesh.runfile.progress import Progress
from tvf_mesh.runfile.recording import AgentSeries, RunData
from tvf_mesh.sim.metrics import C_GROWTH, WINDOW_S, series_metrics

FloatArray = NDArray[np.float64]

# ----------------------------------------------------------------------------------------------
# From a run file
# ----------------------------------------------------------------------------------------------


def _interp(t_ref: FloatArray, t: FloatArray, values: FloatArray) -> FloatArray:
    """values (K,) or (K, d) sampled at t, linearly interpolated at t_ref, per column."""
    if values.ndim == 1:
        return np.asarray(np.interp(t_ref, t, values), dtype=np.float64)
    out = np.empty((t_ref.shape[0], values.shape[1]))
    for j in range(values.shape[1]):
        out[:, j] = np.interp(t_ref, t, values[:, j])
    return out


def _valid(s: AgentSeries) -> NDArray[np.bool_]:
    return np.isfinite(s.t)


def _field(s: AgentSeries, name: str) -> FloatArray:
    arr = s.get(name)
    if arr is None:
        raise RecordingError(
            f"agent {s.id} ({s.role}): expected telemetry field {name!r}, found {sorted(s.fields)}"
        )
    return arr


def _followers(run: RunData) -> list[AgentSeries]:
    ids = run.followers
    if not ids:
        raise RecordingError(f"run file {run.path}: expected telemetry of at least one follower, found none")
    return [run.agents[i] for i in ids]


def _leader(run: RunData) -> AgentSeries | None:
    lid = run.leader
    if lid is None:
        return None
    s = run.agents[lid]
    return s if len(s) > 0 else None


def _timeline(run: RunData) -> FloatArray:
    """Reference times: the first follower's sample times inside the span every agent covers."""
    series = [*_followers(run)]
    leader = _leader(run)
    if leader is not None:
        series.append(leader)
    spans = []
    for s in series:
        tt = s.t[_valid(s)]
        if tt.size == 0:
            raise RecordingError(f"run file {run.path}: agent {s.id}: expected telemetry samples, found none")
        spans.append((float(tt[0]), float(tt[-1])))
    lo = max(a for a, _ in spans)
    hi = min(b for _, b in spans)
    first = series[0]
    t0 = first.t[_valid(first)]
    t_ref = t0[(t0 >= lo - 1e-9) & (t0 <= hi + 1e-9)]
    if t_ref.size == 0:
        raise RecordingError(
            f"run file {run.path}: expected the agents' telemetry to overlap in time, "
            f"found spans {dict(zip([s.id for s in series], spans, strict=True))}"
        )
    return np.asarray(t_ref, dtype=np.float64)


def _at(s: AgentSeries, name: str, t_ref: FloatArray) -> FloatArray:
    m = _valid(s)
    return _interp(t_ref, s.t[m], _field(s, name)[m])


def formation_states(run: RunData, t_ref: FloatArray) -> FloatArray:
    """x̄_i = x_i − h_i of every follower at t_ref: (K, N, n)."""
    return np.stack([_at(s, "x", t_ref) - _at(s, "h", t_ref) for s in _followers(run)], axis=1)


def tracking_errors(run: RunData) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(t (K,), per-follower errors (K, N), max over followers (K,)).

    With a leader: e_i = ‖x_i − h_i − x_0‖, x_0 linearly interpolated at the sample times.
    Leaderless: the formation error e_i = ‖x̄_i − mean_j x̄_j‖, x̄ = x − h (the formation is reached up to
    a common trajectory, so the error is taken about the followers' mean).

    Followers and leader need not share sample times (networked runs): every series is interpolated
    onto the first follower's sample times that lie inside the span all agents cover (no extrapolation).
    """
    t_ref = _timeline(run)
    xbar = formation_states(run, t_ref)
    leader = _leader(run)
    if leader is not None:
        x0 = _at(leader, "x", t_ref)
        if x0.shape[1] != xbar.shape[2]:
            raise RecordingError(
                f"run file {run.path}: expected leader x of dimension {xbar.shape[2]}, got {x0.shape[1]}"
            )
        ref = x0[:, None, :]
    else:
        ref = np.mean(xbar, axis=1, keepdims=True)
    per = np.linalg.norm(xbar - ref, axis=2)
    return t_ref, per, np.max(per, axis=1)


def _coupling(run: RunData, t_ref: FloatArray) -> FloatArray:
    cols = []
    for s in _followers(run):
        if s.get("c") is None:
            return np.zeros((t_ref.shape[0], 0))
        cols.append(_at(s, "c", t_ref))
    return np.stack(cols, axis=1)


def _leader_estimation(run: RunData, t_ref: FloatArray | None = None) -> tuple[FloatArray, FloatArray] | None:
    """(t, ‖w_0 − x_0‖) of the leader (on its own times, or t_ref), None without leader or w_0."""
    leader = _leader(run)
    if leader is None:
        return None
    w = leader.get("w")
    if w is None or w.shape[1] == 0:
        return None
    m = _valid(leader)
    e = np.linalg.norm(w[m] - _field(leader, "x")[m], axis=1)
    t = leader.t[m]
    if t_ref is None:
        return t, e
    return t_ref, np.asarray(np.interp(t_ref, t, e), dtype=np.float64)


def _segment_starts(run: RunData) -> list[float]:
    segs = run.manifest.get("segments") or []
    if not isinstance(segs, list):
        raise RecordingError(
            f"run file {run.path}: manifest.segments: expected a list of times, got {segs!r}"
        )
    return [float(s) for s in segs]


def run_metrics(run: RunData) -> dict[str, Any]:
    """:func:`series_metrics` on the recorded samples (t_end = last aligned sample time), plus
    ``samples`` (aligned sample count), ``agents`` (agents with telemetry), ``truncated``."""
    t, _, err = tracking_errors(run)
    c = _coupling(run, t)
    le = _leader_estimation(run, t)
    m = series_metrics(t, err, c, None if le is None else le[1], _segment_starts(run), float(t[-1]))
    m["samples"] = int(t.shape[0])
    m["agents"] = len(run.agents)
    m["truncated"] = run.truncated
    return m


# ----------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------

_MARKERS = ["o", "s", "^", "D", "v", "P", "X", "<", ">", "h", "p", "8"]


def _new_figure(rows: int = 1, height: float = 4.0) -> Any:
    from matplotlib.figure import Figure  # Agg via Figure.savefig: no pyplot global state

    fig = Figure(figsize=(8.0, height * rows), layout="constrained")
    axes = fig.subplots(rows, 1, squeeze=False)[:, 0]
    return fig, list(axes)


def _mark_segments(ax: Any, starts: Sequence[float], t_end: float) -> None:
    for s in starts:
        if 0.0 < s < t_end:
            ax.axvline(s, color="0.6", linestyle="--", linewidth=0.8)


def _semilogy(ax: Any, t: FloatArray, y: FloatArray, **kw: Any) -> bool:
    """Plot y on a log axis, dropping non-positive samples; False when nothing positive."""
    yy = np.where(y > 0, y, np.nan)
    ax.plot(t, yy, **kw)
    return bool(np.any(yy > 0))


def _finish_log(ax: Any, any_positive: bool) -> None:
    if any_positive:
        ax.set_yscale("log")


def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=120)
    return path


def _snapshot_indices(run: RunData, t: FloatArray) -> list[int]:
    rep = run.manifest.get("report") or {}
    times = rep.get("snapshots") if isinstance(rep, dict) else None
    if times:
        idx = [int(np.argmin(np.abs(t - float(s)))) for s in times]
    else:
        idx = [0]
        for s in _segment_starts(run):
            before = np.nonzero(t < s - 1e-9)[0]
            if s > t[0] and before.size:
                idx.append(int(before[-1]))  # just before the switch
        late = np.nonzero(t <= t[-1] - 2.0 + 1e-9)[0]
        if late.size:
            idx.append(int(late[-1]))
        idx.append(t.shape[0] - 1)
    return sorted(set(idx))


def _position(run: RunData, n: int) -> tuple[int, int]:
    rep = run.manifest.get("report") or {}
    pos = rep.get("position", [0, 1]) if isinstance(rep, dict) else [0, 1]
    if not isinstance(pos, list) or len(pos) != 2 or not all(isinstance(v, int) and 0 <= v < n for v in pos):
        raise RecordingError(
            f"run file {run.path}: manifest.report.position: "
            f"expected two state indices in [0, {n}), got {pos!r}"
        )
    return int(pos[0]), int(pos[1])


_SNAPSHOT_COLS = 4
"""Panels per row of snapshots.png."""
_MARGIN = 1.12
"""Snapshot panel half-width over the largest offset from the centre it has to show."""


def _time_label(v: float) -> str:
    """A snapshot time for a panel title: enough digits to tell 199.95 from 200, no float noise."""
    return f"{v:.6g}"


def _snapshot_figure(
    run: RunData, t: FloatArray, followers: Sequence[AgentSeries], leader: AgentSeries | None
) -> Any:
    """snapshots.png: a grid of panels (up to :data:`_SNAPSHOT_COLS` per row), one per snapshot time.

    Each panel shows, on the position plane manifest.report.position, the followers (one marker per
    follower) joined by a closed polygon in follower order, the leader (black pentagram) and the desired
    shape h_i + x_0 (faint hollow markers). Leaderless runs use the followers' mean of x̄ = x − h in
    place of x_0. Every panel is centred on that reference with one common half-width, so the shapes
    are comparable across panels.
    """
    from matplotlib.figure import Figure  # Agg via Figure.savefig: no pyplot global state
    from matplotlib.lines import Line2D

    x_f = np.stack([_at(s, "x", t) for s in followers], axis=1)  # (K, N, n)
    i, j = _position(run, x_f.shape[2])
    h_f = np.stack([_at(s, "h", t) for s in followers], axis=1)  # (K, N, n)
    x_l = _at(leader, "x", t) if leader is not None else None
    idxs = _snapshot_indices(run, t)

    def centre(idx: int) -> FloatArray:
        if x_l is not None:
            return np.asarray(x_l[idx, [i, j]], dtype=np.float64)
        return np.asarray(np.mean(x_f[idx] - h_f[idx], axis=0)[[i, j]], dtype=np.float64)

    centres = {idx: centre(idx) for idx in idxs}
    desired = {idx: h_f[idx][:, [i, j]] + centres[idx][None, :] for idx in idxs}  # (N, 2)

    def spread(idx: int, with_followers: bool = True) -> float:
        pts = np.concatenate([x_f[idx][:, [i, j]], desired[idx]] if with_followers else [desired[idx]])
        d = np.abs(pts - centres[idx][None, :])
        d = d[np.isfinite(d)]
        return float(np.max(d)) if d.size else 0.0

    # One half-width for all panels. The followers of the initial sample (arbitrary initial states, no
    # formation yet) do not set it: if they do not fit, that one panel gets its own, wider half-width.
    common = max(spread(idx, with_followers=idx != 0) for idx in idxs)
    common_hw = _MARGIN * common if common > 0.0 else 1.0
    half = {idx: common_hw for idx in idxs}
    if 0 in half and spread(0) > common:
        half[0] = _MARGIN * spread(0)

    n_panels = len(idxs)
    cols = min(_SNAPSHOT_COLS, n_panels)
    rows = math.ceil(n_panels / cols)
    fig = Figure(figsize=(2.9 * cols + 0.4, 2.9 * rows + 0.9), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    for q in range(n_panels, rows * cols):
        axes[q // cols, q % cols].set_visible(False)
    n_f = len(followers)
    for q, idx in enumerate(idxs):
        ax = axes[q // cols, q % cols]
        cx, cy = (float(v) for v in centres[idx])
        pos = x_f[idx][:, [i, j]]
        ring = np.concatenate([pos, pos[:1]], axis=0)
        ax.plot(ring[:, 0], ring[:, 1], color="0.35", linewidth=1.0, zorder=2)
        for k in range(n_f):
            marker = _MARKERS[k % len(_MARKERS)]
            color = f"C{k % 10}"
            ax.plot(
                desired[idx][k, 0],
                desired[idx][k, 1],
                linestyle="none",
                marker=marker,
                markersize=9,
                markerfacecolor="none",
                markeredgecolor=color,
                markeredgewidth=1.0,
                alpha=0.45,
                zorder=1,
            )
            ax.plot(
                pos[k, 0], pos[k, 1], linestyle="none", marker=marker, markersize=6, color=color, zorder=3
            )
        if x_l is not None:
            ax.plot(cx, cy, linestyle="none", marker="*", markersize=12, color="k", zorder=4)
        hw = half[idx]
        ax.set_xlim(cx - hw, cx + hw)
        ax.set_ylim(cy - hw, cy + hw)
        ax.set_aspect("equal", adjustable="box")
        title = f"t = {_time_label(float(t[idx]))}"
        if hw != common_hw:
            title += " (wider view)"
        ax.set_title(title, fontsize="medium")
        ax.tick_params(labelsize="x-small")
        ax.grid(True, alpha=0.3)
        if q // cols == rows - 1 or q + cols >= n_panels:
            ax.set_xlabel(f"x[{i}]", fontsize="small")
        if q % cols == 0:
            ax.set_ylabel(f"x[{j}]", fontsize="small")

    handles: list[Any] = [
        Line2D(
            [],
            [],
            linestyle="none",
            marker=_MARKERS[k % len(_MARKERS)],
            color=f"C{k % 10}",
            label=f"follower {s.id}",
        )
        for k, s in enumerate(followers)
    ]
    if x_l is not None:
        handles.append(Line2D([], [], linestyle="none", marker="*", markersize=12, color="k", label="leader"))
    ref = "x_0" if x_l is not None else r"\mathrm{mean}_j \bar x_j"
    handles.append(
        Line2D(
            [],
            [],
            linestyle="none",
            marker="o",
            markersize=9,
            markerfacecolor="none",
            markeredgecolor="0.3",
            alpha=0.6,
            label=rf"desired $h_i + {ref}$",
        )
    )
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 8), fontsize="small")
    fig.suptitle("Formation snapshots")
    return fig


def make_plots(run: RunData, outdir: str | Path, *, progress: bool | None = None) -> list[Path]:
    """Write the figures of a run into outdir (created): tracking_error.png, estimation_error.png,
    coupling.png, snapshots.png (a figure without data to draw is skipped). Returns the paths."""
    out = Path(outdir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RecordingError(f"cannot create figure directory {out}: {e.strerror or e}") from e
    paths: list[Path] = []
    starts = _segment_starts(run)
    followers = _followers(run)
    leader = _leader(run)
    t, per, _ = tracking_errors(run)
    t_end = float(t[-1])
    with Progress(4, "report: plots", enabled=progress) as bar:
        # 1. tracking error
        fig, (ax,) = _new_figure()
        pos = False
        for k, s in enumerate(followers):
            pos |= _semilogy(ax, t, per[:, k], label=f"follower {s.id}", linewidth=1.0)
        _finish_log(ax, pos)
        _mark_segments(ax, starts, t_end)
        ax.set_xlabel("t (s)")
        if leader is not None:
            ax.set_ylabel(r"$\|x_i - h_i - x_0\|$")
            ax.set_title("Tracking error")
        else:
            ax.set_ylabel(r"$\|\bar x_i - \mathrm{mean}_j \bar x_j\|$")
            ax.set_title("Formation error (leaderless)")
        ax.legend(fontsize="small", ncol=2)
        ax.grid(True, which="both", alpha=0.3)
        paths.append(_save(fig, out / "tracking_error.png"))
        bar.update()

        # 2. estimation errors
        le = _leader_estimation(run)
        has_w = all(s.get("w") is not None and _field(s, "w").shape[1] > 0 for s in followers)
        rows = int(le is not None) + int(has_w)
        if rows:
            fig, axes = _new_figure(rows, 3.5)
            r = 0
            if le is not None:
                ax = axes[r]
                r += 1
                _finish_log(ax, _semilogy(ax, le[0], le[1], color="k", linewidth=1.0))
                ax.set_ylabel(r"$\|w_0 - x_0\|$")
                ax.set_title("Leader observer error")
                _mark_segments(ax, starts, t_end)
                ax.grid(True, which="both", alpha=0.3)
            if has_w:
                ax = axes[r]
                pos = False
                for s in followers:
                    m = _valid(s)
                    err_w = np.linalg.norm(
                        _field(s, "w")[m] - (_field(s, "x")[m] - _field(s, "h")[m]), axis=1
                    )
                    pos |= _semilogy(ax, s.t[m], err_w, label=f"follower {s.id}", linewidth=1.0)
                _finish_log(ax, pos)
                ax.set_ylabel(r"$\|w_i - \bar x_i\|$, $\bar x_i = x_i - h_i$")
                ax.set_title("Follower observer error")
                ax.legend(fontsize="small", ncol=2)
                _mark_segments(ax, starts, t_end)
                ax.grid(True, which="both", alpha=0.3)
            axes[-1].set_xlabel("t (s)")
            paths.append(_save(fig, out / "estimation_error.png"))
        bar.update()

        # 3. coupling gains
        if all(s.get("c") is not None for s in followers):
            fig, (ax,) = _new_figure()
            for s in followers:
                m = _valid(s)
                ax.plot(s.t[m], _field(s, "c")[m], label=f"follower {s.id}", linewidth=1.0)
            _mark_segments(ax, starts, t_end)
            ax.set_xlabel("t (s)")
            ax.set_ylabel(r"$c_i$")
            ax.set_title("Adaptive coupling gains")
            ax.legend(fontsize="small", ncol=2)
            ax.grid(True, alpha=0.3)
            paths.append(_save(fig, out / "coupling.png"))
        bar.update()

        # 4. formation snapshots on the position plane: one panel per snapshot time
        fig = _snapshot_figure(run, t, followers, leader)
        paths.append(_save(fig, out / "snapshots.png"))
        bar.update()
    return paths


__all__ = [
    "C_GROWTH",
    "WINDOW_S",
    "formation_states",
    "make_plots",
    "run_metrics",
    "series_metrics",
    "tracking_errors",
]
