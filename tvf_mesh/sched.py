"""Real-time priorities of an agent process's threads (no heavy imports: the CLI checks flags with it).

The tick thread runs SCHED_FIFO ``TICK_PRIORITY`` when permitted. Zenoh's runtime threads (and a
``tvf router``'s) run SCHED_FIFO ``NET_PRIORITY``: below the tick, above everything at the normal
policy. Measured on Example 1, 8 processes at 200 Hz (docs/benchmarks.md): observer age p99 from
2.7-3.3 ms down to 0.85-1.4 ms; at 15, above the tick, jitter p99 rose to 1.1 ms for no gain in age.
zenoh-python's callback threads stay at the normal policy: at 5 a ring of 30 followers at 50 Hz
missed 2.6-3.1 % of its deadlines (0.4 % with them left alone), and at the tick's 10 one suite run
froze every agent of a swarm for 13-18 s.
"""

from __future__ import annotations

TICK_PRIORITY = 10
NET_PRIORITY = 5


def net_priority_problem(value: object) -> str | None:
    """Why ``value`` is not a valid --net-priority (None when it is)."""
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < TICK_PRIORITY:
        return None
    return (f"--net-priority: expected 0 (normal policy) or 1-{TICK_PRIORITY - 1}, below the tick's "
            f"{TICK_PRIORITY}, got {value!r}")
