"""K1 from a formation shape and the residual of eq:h_dynamic, ḣ_i = (A + B K1) h_i.

The paper designs K1 by hand from the shape. Here it is fitted: h_i is an average of base shapes b_k,
so ḣ = (A + B K1) h holds for every h_i iff it holds for every base shape used by some segment; the fit
runs on b_k(t) at sample times strictly inside the segments, with central differences for ḃ_k.

Why not plain least squares alone: the paper's shapes span a small subspace of the state space (the
Example 1 hexagon: 2 of 6 dimensions), so the data fix K1 only on that subspace and the minimum-norm
solution is an arbitrary member of a large family. We pick the member for which A + B K1 has only the
shape's own modes: if m(s) is the characteristic polynomial of the shape's generator on its span
(s^2 + w^2 for a rotating shape), we solve m(A + B K1) = 0 together with the data fit (Levenberg-
Marquardt from the minimum-norm solution). For the paper's examples this makes K1 unique and equal to
the printed -3 [I3 0] (Example 1) and -w^2 [I2 0] (Example 2). If it fails to fit the data at least as
well as the minimum-norm solution, the minimum-norm solution is returned.

`shape_residual` reports the absolute max ‖ḣ_i − (A + B K1) h_i‖ and, via `shape_residual_report`,
the relative one (divided by max(1, max ‖ḣ_i‖)). The assumption checker uses the RELATIVE residual
with tolerance `SHAPE_RESIDUAL_TOL` = 1e-4.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from tvf_mesh.errors import DesignError
from tvf_mesh.model.scenario import Shape

FloatArray = NDArray[np.float64]

DIFF_STEP = 1e-5  # central-difference step for ḣ
SHAPE_RESIDUAL_TOL = 1e-4  # relative tolerance used by tvf_mesh.model.checks


def sample_times(
    shape: Shape, t_end: float, samples: int = 400, margin: float = 10 * DIFF_STEP
) -> FloatArray:
    """`samples` times in (0, t_end), spread over the segments in proportion to their length, each at
    least `margin` away from every segment start (so central differences never straddle a switch)."""
    starts = [s for s in shape.segment_starts() if s < t_end]
    edges = [*starts, t_end]
    spans = [(a + margin, b - margin) for a, b in itertools.pairwise(edges) if b - a > 2 * margin]
    if not spans:
        shown = ", ".join(f"{s:g}" for s in starts[:5]) + (", ..." if len(starts) > 5 else "")
        raise DesignError(
            f"shape samples: expected a segment longer than {2 * margin:g} s inside [0, {t_end:g}], got segment "
            f"starts {shown}"
        )
    lengths = np.array([b - a for a, b in spans])
    counts = np.maximum(1, np.round(samples * lengths / lengths.sum()).astype(int))
    # midpoints of equal sub-intervals: strictly inside each span
    parts = [a + (b - a) * (np.arange(c) + 0.5) / c for (a, b), c in zip(spans, counts, strict=True)]
    return np.concatenate(parts).astype(np.float64)


def _used_bases(shape: Shape) -> list[int]:
    return sorted({b - 1 for seg in shape.segments for grp in seg.groups for b in grp})


def _base_data(shape: Shape, t_end: float, samples: int) -> tuple[FloatArray, FloatArray]:
    """States H and derivatives Hd of the used base shapes, columns = (time, base) samples: (n, M)."""
    t = sample_times(shape, t_end, samples)
    used = _used_bases(shape)
    b = shape.base(t)[:, used, :]
    bd = (shape.base(t + DIFF_STEP)[:, used, :] - shape.base(t - DIFF_STEP)[:, used, :]) / (2 * DIFF_STEP)
    n = b.shape[2]
    return b.reshape(-1, n).T.copy(), bd.reshape(-1, n).T.copy()


def _matpoly(coeffs: FloatArray, M: FloatArray) -> FloatArray:
    """m(M) by Horner, coeffs highest degree first (np.poly convention)."""
    out = np.zeros_like(M)
    eye = np.eye(M.shape[0])
    for c in coeffs:
        out = out @ M + c * eye
    return out


def fit_k1(shape: Shape, A: FloatArray, B: FloatArray, t_end: float, samples: int = 400) -> FloatArray:
    """K1 (p, n) such that ḃ_k = (A + B K1) b_k for the used base shapes b_k (see module docstring)."""
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    # Overflow (huge but finite A, B or shape values) shows as non-finite data, refused below.
    with np.errstate(all="ignore"):
        return _fit_k1(shape, A, B, t_end, samples)


def _fit_k1(shape: Shape, A: FloatArray, B: FloatArray, t_end: float, samples: int) -> FloatArray:
    n, p = B.shape
    H, Hd = _base_data(shape, t_end, samples)
    R = Hd - A @ H  # want B K1 H = R
    for name, M in (("b_k(t)", H), ("db_k/dt", Hd), ("db_k/dt - A b_k", R)):
        if not np.all(np.isfinite(M)):
            raise DesignError(
                f"K1 from the shape: expected finite values of {name} on {H.shape[1]} samples, got non-finite "
                f"ones (max |A| = {np.abs(A).max():g}, max finite |b_k| = {np.abs(H[np.isfinite(H)]).max(initial=0):g})"
            )
    Bp, Hp = np.linalg.pinv(B), np.linalg.pinv(H, rcond=1e-10)
    k_ls = np.asarray(Bp @ R @ Hp, dtype=np.float64)  # minimum-norm least squares: min ||B K1 H - R||_F
    if not np.all(np.isfinite(k_ls)):
        raise DesignError(
            f"K1 from the shape: expected a finite least-squares K1, got non-finite entries "
            f"(max |B| = {np.abs(B).max():g}, max |b_k| = {np.abs(H).max():g})"
        )
    scale = max(1.0, float(np.abs(Hd).max(initial=0.0)))

    def data_res(K: FloatArray) -> float:
        return float(np.abs(B @ K @ H - R).max(initial=0.0)) / scale

    # Generator of the shape on its span: coordinates in an orthonormal basis U of range(H).
    U, sv, _ = np.linalg.svd(H, full_matrices=False)
    r = int(np.sum(sv > 1e-10 * max(1.0, float(sv[0]) if sv.size else 1.0)))
    if r == 0 or r == n:
        return k_ls  # zero shape, or data already fix K1 uniquely
    U = U[:, :r]
    Z, Zd = U.T @ H, U.T @ Hd
    G = Zd @ np.linalg.pinv(Z, rcond=1e-10)
    coeffs = np.real(np.poly(G)).astype(np.float64)
    wd = 1.0 / max(1.0, float(np.abs(R).max(initial=0.0)))
    wp = 1.0 / max(1.0, float(np.abs(coeffs).max()))
    # A modest number of columns keeps the LM problem small; the data are smooth.
    cols = np.linspace(0, H.shape[1] - 1, min(H.shape[1], 8 * n)).astype(int)
    Hs, Rs = H[:, cols], R[:, cols]

    def residuals(x: FloatArray) -> FloatArray:
        K = x.reshape(p, n)
        return np.concatenate([((B @ K @ Hs - Rs) * wd).ravel(), (_matpoly(coeffs, A + B @ K) * wp).ravel()])

    if not (np.all(np.isfinite(coeffs)) and np.all(np.isfinite(residuals(k_ls.ravel())))):
        return k_ls  # the mode condition overflows: keep the data fit
    sol = least_squares(
        residuals, k_ls.ravel(), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000
    )
    k_mode = np.asarray(sol.x, dtype=np.float64).reshape(p, n)
    if not np.all(np.isfinite(k_mode)):
        return k_ls
    poly_ok = float(np.abs(_matpoly(coeffs, A + B @ k_mode)).max()) * wp < 1e-8
    if poly_ok and data_res(k_mode) <= data_res(k_ls) + 1e-9:
        return k_mode
    return k_ls


@dataclass(frozen=True)
class ShapeResidual:
    absolute: float  # max_i,t ‖ḣ_i − (A + B K1) h_i‖
    relative: float  # absolute / scale  (what tvf_mesh.model.checks compares with SHAPE_RESIDUAL_TOL)
    scale: float  # max(1, max_i,t ‖ḣ_i‖)
    t: float  # time of the worst sample
    follower: int  # follower index (0..N-1) of the worst sample


def shape_residual_report(
    shape: Shape, A: FloatArray, B: FloatArray, K1: FloatArray, t_end: float, samples: int = 400
) -> ShapeResidual:
    """Residual of ḣ_i = (A + B K1) h_i over samples strictly inside the segments of [0, t_end]."""
    t = sample_times(shape, t_end, samples)
    # Overflow (huge but finite A, B, K1 or shape values) gives an infinite residual, not a warning.
    with np.errstate(all="ignore"):
        M = np.asarray(A, dtype=np.float64) + np.asarray(B, dtype=np.float64) @ np.asarray(K1, dtype=np.float64)
        h = shape.evaluate(t)  # (T, N, n)
        hd = (shape.evaluate(t + DIFF_STEP) - shape.evaluate(t - DIFF_STEP)) / (2 * DIFF_STEP)
        err = np.linalg.norm(hd - np.einsum("mn,tin->tim", M, h), axis=2)  # (T, N)
        scale = max(1.0, float(np.linalg.norm(hd, axis=2).max()))
    err = np.where(np.isnan(err), np.inf, err)
    ti, fi = np.unravel_index(int(np.argmax(err)), err.shape)
    absolute = float(err[ti, fi])
    relative = absolute / scale if np.isfinite(absolute / scale) else float("inf")
    return ShapeResidual(absolute=absolute, relative=relative, scale=scale, t=float(t[ti]), follower=int(fi))


def shape_residual(
    shape: Shape, A: FloatArray, B: FloatArray, K1: FloatArray, t_end: float, samples: int = 400
) -> tuple[float, float, int]:
    """(absolute max residual, time of the worst sample, follower index of the worst sample)."""
    rep = shape_residual_report(shape, A, B, K1, t_end, samples)
    return rep.absolute, rep.t, rep.follower
