"""follower_tick's C entry point (tvf_mesh.agents.tick_abi): generated from the compiled signature,
never stale, and bit for bit the dispatcher's tick through everything that replaces an array its
tables point at (the warm-up, a state file bound mid-run, a rejoin after a restart)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import scenario_and_gains
from tvf_mesh.agents import gen_tick_abi
from tvf_mesh.agents.step import FollowerStep
from tvf_mesh.model.local import local_view


def test_the_generated_entry_point_is_up_to_date() -> None:
    src = gen_tick_abi.source()
    assert gen_tick_abi.OUT.read_text() == src, "tick_abi.py is out of date: run python -m tvf_mesh.agents.gen_tick_abi"
    assert gen_tick_abi.main(["--check"]) == 0


@pytest.mark.parametrize(("name", "fid"), [("example1", 1), ("example1", 3), ("example2", 1)])
def test_the_entry_point_ticks_exactly_as_the_dispatcher(name: str, fid: int) -> None:
    sc, gains = scenario_and_gains(name)
    view = local_view(sc, gains, fid)
    steps = [FollowerStep(view, "continuous", 0.005, "derivative", abi=abi) for abi in (False, True)]
    assert steps[0]._abi is None and steps[1]._abi is not None
    for s in steps:
        s.warm()  # ticks on temporaries, then puts the plant's saved state back (new arrays)
    E, n = steps[0].E, steps[0].n
    rng = np.random.default_rng(fid)
    bufs = [(np.zeros((E, 2 * n)), np.zeros(E, dtype=np.bool_), np.zeros(E)) for _ in steps]
    files = [(np.zeros(4, dtype=np.int64), np.zeros(n + 5)) for _ in steps]
    saved = None
    for k in range(1500):
        h = rng.normal(size=n)
        m = rng.normal(size=(E, 2 * n)) * 0.1
        have = rng.random(E) > 0.1
        ts = (k - rng.integers(0, 3, E)) * 0.005
        if 400 <= k < 500:
            ts[0] = 400 * 0.005  # edge 0 stalls for 0.5 s (a lost leader where it is the leader's)
        for s, (bm, bh, bt), (head, vals) in zip(steps, bufs, files, strict=True):
            if k == 200:
                s.store_plant_state(head, vals, 123, 7)  # the state file bound mid-run
            if k == 900:
                saved = vals.copy() if saved is None else saved
                s.rejoin(saved, 10, h)  # a restart: the plant's arrays replaced
            bm[:] = m
            bh[:] = have
            bt[:] = ts
            s.tick(h, bm, bh, k, None if k % 97 == 0 else bt)  # and now and then no sample times
    a, b = steps
    for what in ("S", "EC", "U", "cnt", "stats", "RT", "RV", "ring", "PE"):
        assert np.array_equal(getattr(a, what), getattr(b, what), equal_nan=True), what
    assert np.array_equal(a.plant.x, b.plant.x) and np.array_equal(a.plant.q, b.plant.q)
    assert np.array_equal(files[0][0], files[1][0]) and np.array_equal(files[0][1], files[1][1])
    assert files[1][0][2] == 1500 and files[1][0][1] == 123, files[1][0]  # the file written through the tables
    assert np.isfinite(b.S).all() and b.c > 0, b.c


def test_an_argument_the_tables_cannot_hold_is_refused_by_name() -> None:
    sc, gains = scenario_and_gains("example1")
    s = FollowerStep(local_view(sc, gains, 1), "continuous", 0.005, "derivative")
    E, n = s.E, s.n
    with pytest.raises(TypeError, match=r"follower_tick's msgs: expected a C-contiguous float64 array of 2"):
        s.tick(np.zeros(n), np.zeros((2 * n, E)).T, np.ones(E, dtype=np.bool_), 0, np.zeros(E))
