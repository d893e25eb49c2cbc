"""Metric definitions on synthetic signals with known answers; report on real MCAP files."""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from tvf_mesh.errors import RecordingError, TvfError
from tvf_mesh.reports.report import make_plots, run_metrics, series_metrics, tracking_errors
from tvf_mesh.runfile.progress import Progress
from tvf_mesh.runfile.recording import FORMAT, RunWriter, read_run

pytestmark = pytest.mark.timeout(120)

F = NDArray[np.float64]


# ---------------------------------------------------------------- series_metrics


def test_exp_decay_final_last10_and_segments() -> None:
    t = np.linspace(0.0, 100.0, 10001)
    err = np.exp(-0.1 * t)
    c = np.ones((t.size, 3))
    m = series_metrics(t, err, c, None, [0.0, 50.0], 100.0)
    assert m["tracking_error_final"] == pytest.approx(math.exp(-10.0))
    assert m["tracking_error_max_last_10s"] == pytest.approx(math.exp(-9.0))  # at t = 90
    segs = m["segments"]
    assert [(s["start"], s["end"]) for s in segs] == [(0.0, 50.0), (50.0, 100.0)]
    assert segs[0]["max_last_10s"] == pytest.approx(math.exp(-4.0))  # at t = 40
    assert segs[1]["max_last_10s"] == pytest.approx(math.exp(-9.0))
    assert m["c_final"] == [1.0, 1.0, 1.0] and m["c_max"] == 1.0 and m["c_bounded"] is True
    assert m["leader_estimation_error_final"] is None


def test_segment_maxima_at_known_times_and_short_segments() -> None:
    t = np.linspace(0.0, 200.0, 20001)
    err = np.full_like(t, 0.01)
    for when, height in [(45.0, 1.0), (38.0, 9.0), (95.0, 2.0), (101.0, 7.0), (199.0, 3.0)]:
        err[np.argmin(np.abs(t - when))] = height
    m = series_metrics(t, err, np.ones((t.size, 1)), None, [0.0, 50.0, 100.0, 104.0, 150.0, 250.0], 200.0)
    got = [(s["start"], s["end"], s["max_last_10s"]) for s in m["segments"]]
    assert got == [
        (0.0, 50.0, pytest.approx(1.0)),  # 38 s is outside the last 10 s of [0, 50)
        (50.0, 100.0, pytest.approx(2.0)),
        (100.0, 104.0, pytest.approx(7.0)),  # shorter than 10 s: whole segment
        (104.0, 150.0, pytest.approx(0.01)),
        (150.0, 200.0, pytest.approx(3.0)),  # the start 250 ≥ t_end is dropped
    ]
    assert m["tracking_error_max_last_10s"] == pytest.approx(3.0)


def test_segments_default_and_prepended() -> None:
    t = np.linspace(0.0, 20.0, 201)
    err = 1.0 + t
    m = series_metrics(t, err, np.zeros((t.size, 0)), None, [], 20.0)
    assert [(s["start"], s["end"]) for s in m["segments"]] == [(0.0, 20.0)]
    assert m["segments"][0]["max_last_10s"] == pytest.approx(21.0)
    m = series_metrics(t, err, np.zeros((t.size, 0)), None, [5.0], 20.0)
    assert [(s["start"], s["end"]) for s in m["segments"]] == [(0.0, 5.0), (5.0, 20.0)]
    assert m["segments"][0]["max_last_10s"] == pytest.approx(1.0 + 4.9)  # [0, 5): end exclusive
    assert m["c_final"] == [] and m["c_max"] is None and m["c_bounded"] is True


def test_t_end_before_last_sample_ignores_later_samples() -> None:
    t = np.linspace(0.0, 30.0, 301)
    err = np.where(t > 20.0, 100.0, 1.0 / (1.0 + t))
    m = series_metrics(t, err, np.ones((t.size, 2)), np.exp(-t), [0.0], 20.0)
    assert m["tracking_error_final"] == pytest.approx(1.0 / 21.0)
    assert m["tracking_error_max_last_10s"] == pytest.approx(1.0 / 11.0)
    assert m["leader_estimation_error_final"] == pytest.approx(math.exp(-20.0))


@pytest.mark.parametrize(
    ("name", "make", "bounded"),
    [
        ("constant", lambda t: np.ones_like(t), True),
        ("saturating", lambda t: 2.0 - np.exp(-t), True),
        ("linear growth", lambda t: 1.0 + t, False),
        ("10 % growth is the limit", lambda t: np.where(t <= 50.0, 1.0, 1.1), True),
        ("11 % growth fails", lambda t: np.where(t <= 50.0, 1.0, 1.11), False),
        ("nan", lambda t: np.where(t > 70.0, np.nan, 1.0), False),
        ("inf", lambda t: np.where(t > 70.0, np.inf, 1.0), False),
    ],
)
def test_c_bounded_definition(name: str, make: Any, bounded: bool) -> None:
    t = np.linspace(0.0, 100.0, 1001)
    c = np.stack([np.ones_like(t), make(t)], axis=1)
    m = series_metrics(t, np.zeros_like(t), c, None, [0.0], 100.0)
    assert m["c_bounded"] is bounded, name
    assert len(m["c_final"]) == 2


def test_series_metrics_rejects_bad_shapes() -> None:
    t = np.linspace(0.0, 1.0, 11)
    with pytest.raises(TvfError, match="expected err of shape"):
        series_metrics(t, np.zeros(5), np.ones((11, 1)), None, [], 1.0)
    with pytest.raises(TvfError, match=r"expected c of shape \(11, N\)"):
        series_metrics(t, np.zeros(11), np.ones((5, 1)), None, [], 1.0)
    with pytest.raises(TvfError, match="expected t of shape"):
        series_metrics(np.zeros(0), np.zeros(0), np.ones((0, 1)), None, [], 1.0)


# ---------------------------------------------------------------- runs on disk

N_F = 6
R = 2.0
OMEGA = 2.0
SWITCHES = [0.0, 5.0, 10.0, 15.0]
T_END = 20.0


def shape_h(i: int, t: float) -> F:
    """Example-1-like rotating shapes on the plane (x[0], x[1]): hexagon, parallelogram, triangle,
    hexagon; h has n = 4 entries (position and velocity of a planar double integrator)."""
    phi = i * math.pi / 3
    seg = sum(1 for s in SWITCHES if t >= s) - 1
    if seg in (0, 3):
        p = np.array([math.cos(OMEGA * t + phi), math.sin(OMEGA * t + phi)])
    elif seg == 1:
        base = [(-1.5, -0.5), (-0.5, -0.5), (0.5, -0.5), (1.5, 0.5), (0.5, 0.5), (-0.5, 0.5)]
        p = np.array(base[i])
    else:
        base = [(-1.0, -0.6), (0.0, -0.6), (1.0, -0.6), (0.5, 0.3), (0.0, 1.2), (-0.5, 0.3)]
        p = np.array(base[i])
    return np.concatenate([R * p, np.zeros(2)])


def leader_x(t: float) -> F:
    return np.array([2.0 * t, 0.5 * t, 2.0, 0.5])  # linear in t: interpolation is exact


def write_synthetic(path: Path, *, with_leader: bool = True, decay: float = 1.0, dt: float = 0.05) -> None:
    """x_i = x_0 + h_i + e^{-decay t} d_i, so ‖x_i − h_i − x_0‖ = e^{-decay t} ‖d_i‖.

    The leader is sampled at times offset by dt/2 (as in a networked run)."""
    manifest = {
        "format": FORMAT,
        "source": "simulator",
        "scenario": {"name": "synthetic", "path": "", "toml": ""},
        "protocol": {},
        "gains": {},
        "settings": {"dt": dt, "duration": T_END, "variant": "continuous", "record_rate": 1 / dt},
        "segments": SWITCHES,
        "followers": list(range(1, N_F + 1)),
        "leader": 0 if with_leader else None,
        "report": {"position": [0, 1], "snapshots": []},
        "swarm": "syn",
        "versions": {},
    }
    d = [np.array([1.0, 0.0, 0.0, 0.0]) * (k + 1) for k in range(N_F)]
    ks = round(T_END / dt)
    with RunWriter(path, manifest) as w:
        for k in range(ks + 1):
            t = k * dt
            ns = round(t * 1e9)
            if with_leader:
                tl = min(t + dt / 2, T_END + dt)
                x0 = leader_x(tl)
                w.write_telemetry(
                    "syn",
                    0,
                    {
                        "id": 0,
                        "role": "leader",
                        "seq": k,
                        "t": tl,
                        "x": x0,
                        "y": x0[:2],
                        "w": x0 + math.exp(-tl),
                        "u": [0.0, 0.0],
                    },
                    ns,
                    ns,
                )
            for i in range(N_F):
                h = shape_h(i, t)
                base = leader_x(t) if with_leader else np.array([1.0, -1.0, 0.0, 0.0])
                x = base + h + math.exp(-decay * t) * d[i]
                w.write_telemetry(
                    "syn",
                    i + 1,
                    {
                        "id": i + 1,
                        "role": "follower",
                        "seq": k,
                        "t": t,
                        "x": x,
                        "y": x[:2],
                        "h": h,
                        "u": [0.0, 0.0],
                        "w": x - h + 0.1 * math.exp(-t),
                        "v": np.zeros(4),
                        "c": 1.0 + (1.0 - math.exp(-t)) * (i + 1) / N_F,
                        "tracking_error": None,
                    },
                    ns,
                    ns,
                )


def test_tracking_errors_with_leader_interpolated(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    write_synthetic(p)
    run = read_run(p)
    t, per, mx = tracking_errors(run)
    assert per.shape == (t.size, N_F) and mx.shape == t.shape
    assert t[0] == pytest.approx(0.05)  # the leader's first sample is at 0.025: no extrapolation
    expected = np.exp(-t)[:, None] * np.arange(1, N_F + 1)[None, :]
    np.testing.assert_allclose(per, expected, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(mx, N_F * np.exp(-t), rtol=1e-9, atol=1e-9)

    m = run_metrics(run)
    assert m["samples"] == t.size and m["agents"] == N_F + 1 and m["truncated"] is False
    assert m["tracking_error_final"] == pytest.approx(N_F * math.exp(-T_END))
    assert m["tracking_error_max_last_10s"] == pytest.approx(N_F * math.exp(-10.0))
    assert [s["start"] for s in m["segments"]] == SWITCHES
    assert m["segments"][1]["max_last_10s"] == pytest.approx(N_F * math.exp(-5.0))
    assert m["c_bounded"] is True
    assert m["c_final"] == pytest.approx(
        [1.0 + (1.0 - math.exp(-T_END)) * k / N_F for k in range(1, N_F + 1)]
    )
    assert m["leader_estimation_error_final"] == pytest.approx(2.0 * math.exp(-T_END), rel=1e-3)  # at t_end


def test_tracking_errors_leaderless_formation_error(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    write_synthetic(p, with_leader=False)
    run = read_run(p)
    assert run.leader is None
    t, per, mx = tracking_errors(run)
    offsets = np.arange(1, N_F + 1) - np.mean(np.arange(1, N_F + 1))
    np.testing.assert_allclose(per, np.exp(-t)[:, None] * np.abs(offsets)[None, :], atol=1e-9)
    np.testing.assert_allclose(mx, np.exp(-t) * 2.5, atol=1e-9)
    assert run_metrics(run)["leader_estimation_error_final"] is None


def _is_png(path: Path) -> bool:
    return path.stat().st_size > 1000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_make_plots_with_leader(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    write_synthetic(p)
    paths = make_plots(read_run(p), tmp_path / "fig")
    names = [q.name for q in paths]
    assert names == ["tracking_error.png", "estimation_error.png", "coupling.png", "snapshots.png"]
    assert all(_is_png(q) for q in paths)


def test_make_plots_leaderless_and_no_observer(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    write_synthetic(p, with_leader=False)
    run = read_run(p)
    assert [q.name for q in make_plots(run, tmp_path / "a")] == [
        "tracking_error.png",
        "estimation_error.png",
        "coupling.png",
        "snapshots.png",
    ]
    # strip the followers' w: the estimation figure has nothing to show and is skipped
    for s in run.agents.values():
        s.fields["w"] = np.zeros((len(s), 0))
    assert [q.name for q in make_plots(run, tmp_path / "b")] == [
        "tracking_error.png",
        "coupling.png",
        "snapshots.png",
    ]


def test_make_plots_rejects_bad_position(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    write_synthetic(p, dt=0.5)
    run = read_run(p)
    run.manifest["report"]["position"] = [0, 9]
    with pytest.raises(
        RecordingError, match=r"manifest.report.position: expected two state indices in \[0, 4\)"
    ):
        make_plots(run, tmp_path / "fig")


def test_truncated_run_still_reports(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    write_synthetic(p)
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 3000])  # summary and the last chunk's tail gone
    run = read_run(cut)
    assert run.truncated
    m = run_metrics(run)
    assert m["truncated"] is True and m["samples"] > 0


# ---------------------------------------------------------------- progress


def test_progress_bar_drawn_only_when_enabled_and_slow(monkeypatch: pytest.MonkeyPatch) -> None:
    out = io.StringIO()
    with Progress(10, "sim", enabled=True, stream=out, delay_s=0.0, min_interval_s=0.0) as bar:
        bar.update(5)
        bar.set(10)
    text = out.getvalue()
    assert "sim [" in text and "100.0%" in text and text.endswith("\n")

    quiet = io.StringIO()
    with Progress(10, "fast", enabled=True, stream=quiet) as bar:  # default 2 s delay: a fast job is silent
        bar.update(10)
    assert quiet.getvalue() == ""

    monkeypatch.delenv("TVF_PROGRESS", raising=False)
    off = io.StringIO()  # not a TTY
    with Progress(10, "x", stream=off, delay_s=0.0, min_interval_s=0.0) as bar:
        bar.update(3)
    assert off.getvalue() == "" and bar.enabled is False

    monkeypatch.setenv("TVF_PROGRESS", "1")
    on = io.StringIO()
    with Progress(10, "y", stream=on, delay_s=0.0, min_interval_s=0.0) as bar:
        bar.update(3)
    assert "y [" in on.getvalue()
