"""Run settings of the networked processes: validation messages and the tick-phase spread."""

from __future__ import annotations

import itertools

import pytest

from tvf_mesh.agents.runtime import PHASE_SPAN, RunSettings, check_settings, phase_of, stats_slot
from tvf_mesh.errors import AgentError


def test_phases_are_spread_without_knowing_the_swarm_size() -> None:
    ph = sorted(phase_of(i, None) for i in range(7))
    assert all(0.0 <= p < PHASE_SPAN for p in ph)
    gaps = [b - a for a, b in itertools.pairwise(ph)]
    assert min(gaps) > 0.05  # seven agents: no two within 5 % of a period
    many = sorted(phase_of(i, None) for i in range(100))
    assert len(set(many)) == 100 and min(b - a for a, b in itertools.pairwise(many)) > 1e-4
    assert phase_of(3, 0.25) == 0.25  # an explicit phase wins


def test_periodic_statistics_slots_are_spread_over_the_second() -> None:
    """All agents' statistics in one tick made every tick of the swarm 1-4 ms late once a second."""
    every, slot = stats_slot(0, 200.0)
    assert (every, slot) == (200, 0)
    slots = sorted(stats_slot(i, 200.0)[1] for i in range(12))  # Example 2's twelve processes
    assert all(0 <= s < 200 for s in slots) and min(b - a for a, b in itertools.pairwise(slots)) >= 8, slots
    assert stats_slot(5, 1.0) == (1, 0)  # one tick a second: every tick
    assert stats_slot(5, 1000.0)[0] == 1000


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        (RunSettings(rate=0.5), "--rate: expected a tick rate in [1, 5000] Hz, got 0.5"),
        (RunSettings(duration=-1.0), "--duration: expected a positive number of seconds, got -1.0"),
        (RunSettings(wait=0.0), "--wait: expected a positive number of seconds, got 0.0"),
        (RunSettings(phase=0.95), "--phase: expected a fraction of the period in [0, 0.9), got 0.95"),
        (RunSettings(telemetry_rate=0.0), "--telemetry-rate: expected a positive rate in Hz, got 0.0"),
        (RunSettings(realtime="max"), "--realtime: expected auto, on or off, got 'max'"),
        (RunSettings(net_priority=10),
         "--net-priority: expected 0 (normal policy) or 1-9, below the tick's 10, got 10"),
        (RunSettings(linger=-0.5), "--linger: expected seconds in [0, 60], got -0.5"),
        (RunSettings(net_priority=-1),
         "--net-priority: expected 0 (normal policy) or 1-9, below the tick's 10, got -1"),
    ],
)
def test_bad_settings_are_refused_with_what_was_expected(settings: RunSettings, message: str) -> None:
    with pytest.raises(AgentError) as e:
        check_settings(settings)
    assert str(e.value) == message


def test_telemetry_decimation_and_period() -> None:
    s = RunSettings(rate=200.0, telemetry_rate=50.0)
    assert s.period_ns == 5_000_000 and s.telemetry_every == 4
    assert RunSettings(rate=50.0, telemetry_rate=200.0).telemetry_every == 1
