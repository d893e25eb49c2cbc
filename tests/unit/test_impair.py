"""The seeded impairment model: statistics for a seed, determinism across chunking, validation."""

from __future__ import annotations

import numpy as np
import pytest

from tvf_mesh.errors import SimulationError
from tvf_mesh.protocols.impair import Impairment, on_exchange_grid

COUNT = 200_000


def test_bernoulli_loss_rate() -> None:
    d = Impairment(loss=0.1, seed=7).sampler(0, 1).draw(COUNT)
    lost = np.isnan(d)
    assert abs(lost.mean() - 0.1) < 0.003
    assert np.all(d[~lost] == 0.0)


def _bursts(lost: np.ndarray) -> np.ndarray:
    edges = np.diff(np.concatenate([[0], lost.astype(np.int8), [0]]))
    return np.nonzero(edges == -1)[0] - np.nonzero(edges == 1)[0]


def test_gilbert_elliott_loss_rate_and_burst_length() -> None:
    lost = np.isnan(Impairment(loss=0.2, burst=5.0, seed=3).sampler(1, 2).draw(COUNT))
    assert abs(lost.mean() - 0.2) < 0.01
    b = _bursts(lost)
    assert abs(b.mean() - 5.0) < 0.25
    # Bernoulli at the same rate has bursts of 1 / (1 - p) = 1.25 on average
    bb = _bursts(np.isnan(Impairment(loss=0.2, seed=3).sampler(1, 2).draw(COUNT)))
    assert abs(bb.mean() - 1.25) < 0.03


def test_jitter_is_uniform_around_the_delay() -> None:
    d = Impairment(delay=0.02, jitter=0.005, seed=1).sampler(3, 4).draw(COUNT)
    assert d.min() >= 0.015 - 1e-12 and d.max() <= 0.025 + 1e-12
    assert abs(d.mean() - 0.02) < 5e-5
    assert abs(d.std() - 0.005 / np.sqrt(3.0)) < 5e-5


def test_jitter_larger_than_the_delay_is_clipped_at_zero() -> None:
    d = Impairment(delay=0.001, jitter=0.004, seed=1).sampler(3, 4).draw(COUNT)
    assert d.min() == 0.0 and abs((d == 0.0).mean() - 0.375) < 0.005


def test_reorder_fraction_and_extra_delay() -> None:
    d = Impairment(delay=0.005, reorder=0.25, reorder_delay=0.01, seed=2).sampler(0, 5).draw(COUNT)
    held = d > 0.01
    assert abs(held.mean() - 0.25) < 0.005
    assert np.allclose(d[held], 0.015) and np.allclose(d[~held], 0.005)


def test_a_links_draws_do_not_depend_on_chunking_or_other_links() -> None:
    imp = Impairment(delay=0.01, jitter=0.002, loss=0.3, burst=3.0, seed=11)
    whole = imp.sampler(2, 3).draw(1000)
    s = imp.sampler(2, 3)
    parts = np.concatenate([s.draw(7) for _ in range(142)] + [s.draw(6)])
    assert np.array_equal(np.isnan(whole), np.isnan(parts))
    assert np.allclose(whole[~np.isnan(whole)], parts[~np.isnan(parts)])
    other = imp.sampler(3, 2).draw(1000)
    assert not np.array_equal(np.isnan(whole), np.isnan(other))


def test_chosen_links_and_per_edge_overrides() -> None:
    imp = Impairment(delay=0.02, links=((0, 1),), per_edge=((2, 3, 0.005, 0.5),))
    assert imp.for_link(0, 1).delay == 0.02
    assert not imp.for_link(1, 2).receive_active()
    o = imp.for_link(2, 3)
    assert (o.delay, o.loss) == (0.005, 0.5)
    assert imp.max_delay() == pytest.approx(0.02)


def test_exchange_grid() -> None:
    assert [k for k in range(10) if on_exchange_grid(k, 0.005, 0.01)] == [0, 2, 4, 6, 8]
    assert all(on_exchange_grid(k, 0.005, 0.0) for k in range(5))


@pytest.mark.parametrize(
    ("kw", "msg"),
    [
        ({"loss": 1.0}, r"impairment loss: expected a loss fraction in \[0, 1\), got 1.0"),
        ({"delay": -0.01}, r"impairment delay: expected a delay >= 0 s, got -0.01"),
        ({"burst": 0.5}, r"impairment burst: expected a mean burst length >= 1 sample, got 0.5"),
        ({"jitter": float("nan")}, r"impairment jitter: expected a jitter >= 0 s, got nan"),
        ({"per_edge": ((1, 2, 0.0, 1.5),)}, r"impairment of link 1 -> 2: expected delay >= 0 and 0 <= loss < 1"),
    ],
)
def test_bad_profiles_are_rejected(kw: dict[str, object], msg: str) -> None:
    with pytest.raises(SimulationError, match=msg):
        Impairment(**kw)  # type: ignore[arg-type]


def test_json_round_trip_and_unknown_fields() -> None:
    imp = Impairment(delay=0.02, loss=0.1, burst=2.0, links=((0, 1),), per_edge=((1, 2, 0.01, 0.2),), seed=4)
    assert Impairment.from_json(imp.to_json()) == imp
    with pytest.raises(SimulationError, match=r"got unknown \['dleay'\]"):
        Impairment.from_json({"dleay": 0.02})
