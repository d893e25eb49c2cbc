"""The metric definitions a run is judged by: :func:`series_metrics` on time series. The simulator
calls it on its full-rate arrays, the reports (:func:`tvf_mesh.reports.report.run_metrics`) on the
samples read back from a run file, so the twin and the networked run are measured by one
definition. Pure: arrays in, a dict out."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tvf_mesh.errors import TvfError

FloatArray = NDArray[np.float64]

WINDOW_S = 10.0
"""Length of the "last 10 s" windows of the metrics."""
C_GROWTH = 1.1
"""c_bounded: allowed growth of max_i c_i from the first to the second half of the run."""


# ----------------------------------------------------------------------------------------------
# Metric definitions
# ----------------------------------------------------------------------------------------------


def _max_or_none(values: FloatArray) -> float | None:
    """Max of the non-NaN values (±inf kept), None when there are none."""
    v = values[~np.isnan(values)]
    return float(np.max(v)) if v.size else None


def _last_or_none(values: FloatArray) -> float | None:
    v = values[~np.isnan(values)]
    return float(v[-1]) if v.size else None


def series_metrics(
    t: FloatArray,
    err: FloatArray,
    c: FloatArray,
    leader_est: FloatArray | None,
    segment_starts: Sequence[float],
    t_end: float,
) -> dict[str, Any]:
    """The run metrics from time series sampled at ``t`` (K,), increasing.

    Arguments: ``err`` (K,) the tracking (or formation) error to judge, usually max over followers;
    ``c`` (K, N) the followers' coupling gains (N may be 0); ``leader_est`` (K,) ‖w_0 − x_0‖ or None;
    ``segment_starts`` the start times of the shape segments; ``t_end`` the end of the run. Samples after
    ``t_end`` are ignored; NaN samples of err are ignored (e.g. no aligned data yet).

    Returns a dict:

    * ``tracking_error_final``: err at the last sample (last non-NaN sample with t ≤ t_end);
    * ``tracking_error_max_last_10s``: max of err over t ∈ [t_end − 10, t_end];
    * ``segments``: one ``{"start", "end", "max_last_10s"}`` per shape segment
      [start_k, start_{k+1}) ∩ [0, t_end] (the last one ends at t_end, inclusive): max of err over the
      last 10 s of the segment, [max(start_k, end_k − 10), end_k); a segment shorter than 10 s uses the
      whole segment; None when no sample falls in the window. Starts ≥ t_end are dropped; when the first
      start is > 0 a segment [0, first start) is prepended; no starts means one segment [0, t_end];
    * ``c_final``: c_i at the last sample (list, one per follower), ``c_max``: max of all c_i(t)
      (None when N = 0);
    * ``c_bounded``: all c samples are finite AND max_i c_i grows by less than 10 % over the second half
      of the run: max over t ∈ [t_end/2, t_end] ≤ 1.1 × max over t ∈ [0, t_end/2] + 1e-9 (True when
      N = 0: nothing to bound). An adaptive gain that keeps integrating a persistent error fails this;
      one that has settled (ċ_i → 0) passes;
    * ``c_max_first_half``, ``c_max_second_half``: max_i c_i over t ≤ t_end/2 and t ≥ t_end/2, and
      ``c_growth`` their ratio (None when N = 0): the drift of a long run, without a plot;
    * ``tracking_error_max_last_10pct``: max of err over the last tenth of the run;
    * ``leader_estimation_error_final``: leader_est at the last sample (None without it).
    """
    t = np.asarray(t, dtype=np.float64)
    err = np.asarray(err, dtype=np.float64)
    c = np.asarray(c, dtype=np.float64)
    if t.ndim != 1 or t.size == 0:
        raise TvfError(f"series_metrics: expected t of shape (K,) with K ≥ 1, got shape {t.shape}")
    k = t.shape[0]
    if err.shape != (k,):
        raise TvfError(f"series_metrics: expected err of shape ({k},), got {err.shape}")
    if c.ndim == 1 and c.shape[0] == k:
        c = c[:, None]
    if c.ndim != 2 or c.shape[0] != k:
        raise TvfError(f"series_metrics: expected c of shape ({k}, N), got {c.shape}")
    if leader_est is not None:
        leader_est = np.asarray(leader_est, dtype=np.float64)
        if leader_est.shape != (k,):
            raise TvfError(f"series_metrics: expected leader_est of shape ({k},), got {leader_est.shape}")
    t_end = float(t_end)
    if not math.isfinite(t_end):
        raise TvfError(f"series_metrics: expected a finite t_end, got {t_end}")

    keep = t <= t_end + 1e-9
    if not keep.any():
        keep[0] = True  # every sample after t_end: judge the first one rather than nothing
    t, err, c = t[keep], err[keep], c[keep]
    if leader_est is not None:
        leader_est = leader_est[keep]

    def window_max(lo: float, hi: float, closed: bool) -> float | None:
        m = (t >= lo - 1e-9) & ((t <= hi + 1e-9) if closed else (t < hi - 1e-9))
        return _max_or_none(err[m])

    last10 = window_max(t_end - WINDOW_S, t_end, True)
    if last10 is None:
        last10 = _last_or_none(err)

    starts = sorted({max(float(s), 0.0) for s in segment_starts if float(s) < t_end})
    if not starts or starts[0] > 0.0:
        starts.insert(0, 0.0)
    segments: list[dict[str, Any]] = []
    for idx, start in enumerate(starts):
        last = idx == len(starts) - 1
        end = t_end if last else starts[idx + 1]
        lo = max(start, end - WINDOW_S)
        segments.append({"start": start, "end": end, "max_last_10s": window_max(lo, end, last)})

    # long horizons: the error over the last tenth of the run, and c's growth from one half to the
    # other, so that a slow drift shows in the summary without a plot
    last10pct = window_max(t[0] + 0.9 * (t_end - t[0]), t_end, True)
    if last10pct is None:
        last10pct = _last_or_none(err)
    n = c.shape[1]
    c_finite = bool(np.all(np.isfinite(c)))
    c_first: float | None = None
    c_second: float | None = None
    if n == 0:
        c_final: list[float] = []
        c_max: float | None = None
        c_bounded = True
    else:
        c_final = [float(v) for v in c[-1]]
        c_max = float(np.max(c)) if c_finite else _max_or_none(c.ravel())
        half = t_end / 2.0
        cmax_t = np.max(c, axis=1)
        first = cmax_t[t <= half + 1e-9]
        second = cmax_t[t >= half - 1e-9]
        c_first, c_second = _max_or_none(first), _max_or_none(second)
        if not c_finite:
            c_bounded = False
        elif first.size == 0 or second.size == 0:
            c_bounded = True  # not enough samples to see growth
        else:
            c_bounded = bool(np.max(second) <= C_GROWTH * np.max(first) + 1e-9)

    return {
        "tracking_error_final": _last_or_none(err),
        "tracking_error_max_last_10s": last10,
        "segments": segments,
        "c_final": c_final,
        "c_max": c_max,
        "c_bounded": c_bounded,
        "c_max_first_half": c_first,
        "c_max_second_half": c_second,
        "c_growth": None if c_first is None or c_second is None or c_first <= 0 else c_second / c_first,
        "tracking_error_max_last_10pct": last10pct,
        "leader_estimation_error_final": None if leader_est is None else _last_or_none(leader_est),
    }


__all__ = ["C_GROWTH", "WINDOW_S", "series_metrics"]
