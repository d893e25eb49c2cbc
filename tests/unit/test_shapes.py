"""K1 fitted from the shape, and the residual of dh/dt = (A + B K1) h."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tvf_mesh.errors import DesignError
from tvf_mesh.model.scenario import Scenario
from tvf_mesh.model.shapes import (
    DIFF_STEP,
    SHAPE_RESIDUAL_TOL,
    fit_k1,
    sample_times,
    shape_residual,
    shape_residual_report,
)
from tvf_mesh.model.topology import load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[2]
TOPOLOGIES = sorted((ROOT / "topologies").glob("*.toml"))


def load(name: str) -> Scenario:
    return load_scenario(ROOT / "topologies" / f"{name}.toml")


def fitted(s: Scenario) -> np.ndarray:
    return fit_k1(s.shape, s.dynamics.A, s.dynamics.B, s.simulation.duration)


def test_fit_k1_example1_is_the_papers() -> None:
    K1 = fitted(load("example1"))
    expected = -3.0 * np.hstack([np.eye(3), np.zeros((3, 3))])
    assert K1.shape == (3, 6)
    np.testing.assert_allclose(K1, expected, atol=1e-6, rtol=0)


def test_fit_k1_example2_is_the_papers() -> None:
    K1 = fitted(load("example2"))
    np.testing.assert_allclose(K1, -0.25 * np.hstack([np.eye(2), np.zeros((2, 2))]), atol=1e-6, rtol=0)


@pytest.mark.parametrize("path", TOPOLOGIES, ids=lambda p: p.stem)
def test_shipped_residual_is_tiny(path: Path) -> None:
    s = load_scenario(path)
    K1 = fitted(s)
    res, t, i = shape_residual(s.shape, s.dynamics.A, s.dynamics.B, K1, s.simulation.duration)
    assert res < 1e-6
    assert 0.0 < t < s.simulation.duration and 0 <= i < s.graph.N


def test_wrong_k1_gives_a_large_located_residual() -> None:
    s = load("example1")
    A, B = s.dynamics.A, s.dynamics.B
    rep = shape_residual_report(s.shape, A, B, np.zeros((3, 6)), s.simulation.duration)
    # with K1 = 0 the velocity rows miss exactly 3 * position: |3 p_i| is largest where |p_i| is
    h = s.shape.evaluate(np.array([rep.t]))[0, rep.follower]
    assert rep.absolute == pytest.approx(3 * np.linalg.norm(h[:3]), rel=1e-6)
    assert rep.relative == pytest.approx(rep.absolute / rep.scale)
    assert rep.relative > SHAPE_RESIDUAL_TOL
    assert shape_residual(s.shape, A, B, np.zeros((3, 6)), s.simulation.duration) == (
        rep.absolute,
        rep.t,
        rep.follower,
    )


def test_quadratic_shape_cannot_be_fitted_in_a_harmonic_system() -> None:
    text = (
        '[dynamics]\npreset = "example1"\n[agents]\nleader = 0\nfollowers = [1]\n[graph]\nedges = [[0, 1, '
        "1.0]]\n"
        '[shape]\ncomponents = ["t**2", "0", "0", "2*t", "0", "0"]\nphases = ["0"]\n'
        '[protocol]\nname = "directed_tracking"\n[simulation]\nduration = 10.0\ndt = 0.01\n'
    )
    s = parse_scenario(text, "q.toml")
    K1 = fitted(s)
    rep = shape_residual_report(s.shape, s.dynamics.A, s.dynamics.B, K1, s.simulation.duration)
    assert rep.relative > SHAPE_RESIDUAL_TOL
    assert rep.follower == 0


def test_static_shape_in_a_double_integrator_needs_no_k1() -> None:
    text = (
        '[dynamics]\npreset = "example2"\n[agents]\nfollowers = [1, 2, 3]\n[graph]\nedges = [[1, 2, 1.0]]\n'
        '[shape]\ncomponents = ["cos(phi)", "sin(phi)", "0", "0"]\nphases = ["0", "2*pi/3", "4*pi/3"]\n'
        '[protocol]\nname = "directed_stabilization"\n[simulation]\nduration = 10.0\ndt = 0.01\n'
    )
    s = parse_scenario(text, "s.toml")
    K1 = fitted(s)
    res, _, _ = shape_residual(s.shape, s.dynamics.A, s.dynamics.B, K1, s.simulation.duration)
    assert res < 1e-8
    # positions are fixed: K1 must not act on them
    np.testing.assert_allclose(K1[:, :2] @ np.array([[1.0, -0.5], [0.0, np.sqrt(3) / 2]]), 0.0, atol=1e-8)


def test_sample_times_avoid_switches() -> None:
    s = load("example1")
    t = sample_times(s.shape, 200.0, 400)
    assert abs(len(t) - 400) <= 4
    assert np.all((t > 0) & (t < 200))
    starts = np.array(s.shape.segment_starts())
    assert np.min(np.abs(t[:, None] - starts[None, :])) > 2 * DIFF_STEP
    # samples in every segment
    seg = np.searchsorted(starts, t, side="right") - 1
    assert set(seg.tolist()) == {0, 1, 2, 3}
    # horizons shorter than a later segment just drop it
    assert np.all(sample_times(s.shape, 60.0, 50) < 60.0)


# Found by tests/unit/test_fuzz_topology.py (pytest turns the RuntimeWarnings they used to raise into errors).


def test_horizon_too_short_to_sample_is_a_design_error() -> None:
    s = load("example1")  # was a ValueError out of design()
    with pytest.raises(DesignError, match=r"shape samples: expected a segment longer than 0\.0002 s inside "
                                          r"\[0, 0\.0001\], got segment starts 0$"):
        fit_k1(s.shape, s.dynamics.A, s.dynamics.B, 1e-4)


def test_overflowing_a_is_a_design_error_not_a_warning() -> None:
    s = load("example1")
    A = np.array(s.dynamics.A)
    A[0, 0] = 1e308  # A b_k overflows: was "RuntimeWarning: overflow encountered in matmul"
    with pytest.raises(DesignError, match=r"K1 from the shape: expected finite values of db_k/dt - A b_k"):
        fit_k1(s.shape, A, s.dynamics.B, 10.0)


def test_overflowing_residual_is_infinite_not_a_warning() -> None:
    s = load("example1")
    K1 = np.zeros((3, 6))
    K1[0, 0] = 1e308
    rep = shape_residual_report(s.shape, s.dynamics.A, s.dynamics.B, K1, 10.0)
    assert rep.absolute == np.inf and rep.relative == np.inf
