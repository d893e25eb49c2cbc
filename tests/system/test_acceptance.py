"""Issue acceptance on the shipped scenarios, full horizons (each run takes a few seconds)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import scenario_and_gains
from tvf_mesh.sim.simulator import simulate


@pytest.mark.parametrize(("variant", "bound"), [("discontinuous", 0.10), ("continuous", 0.25)])
def test_example1_every_segment(variant, bound):
    sc, g = scenario_and_gains("example1")
    res = simulate(sc, g, duration=200.0, dt=1e-3, variant=variant, progress=False)
    s = res.summary
    segs = s["segments"]
    assert [seg["start"] for seg in segs] == [0.0, 50.0, 100.0, 150.0]
    for seg in segs:
        assert seg["max_last_10s"] <= bound, seg
    assert s["c_bounded"] is True
    assert np.all(np.isfinite(s["c_final"]))
    # leader estimation error -> 0 (exponentially, A + FC Hurwitz)
    assert s["leader_estimation_error_final"] < 1e-2
    assert res.leader_est[-1] < 1e-3 * res.leader_est[0]


def test_example2_unicycle_holds_decagon():
    sc, g = scenario_and_gains("example2")
    assert sc.dynamics.plant == "unicycle"
    res = simulate(sc, g, duration=200.0, dt=1e-3, progress=False)
    last = res.err[res.t >= 190.0]
    assert last.max() <= 0.05
    assert res.summary["c_bounded"] is True


@pytest.mark.parametrize(
    ("name", "bound"),
    [
        ("undirected_tracking", 0.05),
        ("undirected_stabilization", 0.05),
        ("directed_full_access", 0.05),
        ("directed_stabilization", 0.05),
        ("directed_stabilization_state", 0.1),
        ("directed_tracking", 0.05),
        ("directed_tracking_state", 0.05),
    ],
)
def test_other_protocols_converge(name, bound):
    sc, g = scenario_and_gains(name)
    res = simulate(sc, g, progress=False)
    s = res.summary
    assert s["protocol"] == name
    assert s["tracking_error_max_last_10s"] <= bound
    # it converged, it did not start there
    assert res.err[0] > 20 * bound
    assert s["c_bounded"] is True
