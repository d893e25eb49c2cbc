"""Real-time priorities of an agent process's threads, and the guard against one that spins (no
heavy imports: the CLI checks flags with it).

The tick thread runs SCHED_FIFO ``TICK_PRIORITY`` when permitted, and by default (``--net-priority
NET_PRIORITY``) Zenoh's runtime threads (and a ``tvf router``'s) run SCHED_FIFO 5: below the tick,
above everything at the normal policy; ``--net-priority 0`` leaves them at the normal policy.
Measured on Example 1, 8 processes at 200 Hz (docs/benchmarks.md): observer age p99 from 2.7-3.3 ms
down to 0.82-1.4 ms; at 15, above the tick, jitter p99 rose to 1.1 ms for no gain in age.

Why 5 is the default: Example 2 (12 processes at 200 Hz) keeps both cores 92-99 % busy. At 0 the
ticks at SCHED_FIFO 10 took the CPU from the normal-policy threads that hold their own process's
GIL, and then waited for that GIL: ticks 30 ms to 1.3 s late every few seconds, last-10-s error
0.21-24.5 over six 60 s runs (c unbounded in two). At 5: 0.207-0.211 in three of three, clusters of late
ticks only at the machine's own pauses. (Before the callbacks moved to the receive thread, 5 as the
default failed the routed router-restart test in three of three fresh-clone suite runs.)

A follower's observer subscriptions run their callback (stamp the receive time, queue the sample:
~5 us of Python) on Zenoh's receive thread itself when it is raised (``transport.on_receive_thread``),
so a sample meets no thread at the normal policy on its way: Example 1 age p99 0.48-0.95 ms against
0.82-1.28 ms through zenoh-python's callback thread (docs/benchmarks.md). zenoh-python's callback
threads, which run the other callbacks (liveliness, epoch), stay at the normal policy. Raised, they
run Python work whose volume the network decides:
- at 5, under the tick (measured before the observer callbacks moved to the receive thread), a ring
  of 30 followers at 50 Hz missed 2.6-3.1 % of its deadlines (0.4 % left alone): another agent's
  tick preempts a callback that holds the GIL this agent's tick needs;
- at the tick's 10 (Zenoh's at 5) one suite run froze every agent of a swarm for 13-18 s;
- every network thread at 10 gave the best figures (age p99 0.42-0.51 ms, ring of 30 0.19 %), but
  in both integration runs tried, the secure routed deployment's followers could not start while
  its leader lived (they joined 50 s late, the moment it stopped). The guard below, armed in the
  second, did not fire: no thread spun without a pause. Likely the leader's real-time callback work
  starved the starting processes; not traced further.
"""

from __future__ import annotations

import logging
import os
import resource
import signal
from collections.abc import Callable

log = logging.getLogger(__name__)

TICK_PRIORITY = 10
# The tick thread while it assembles its 1 Hz statistics (0.5-1.5 ms of CPU on this VM): under every
# tick, so another agent's tick that wakes on this CPU preempts it at once instead of waiting for
# it; above Zenoh's threads and the recorder's, as the tick is.
STATS_PRIORITY = TICK_PRIORITY - 1
NET_PRIORITY = 5  # the measured choice for --net-priority
# The recorder's drain thread: above every normal-policy process, so the agents it
# records (ticks at 10, Zenoh at 5, both cores busy on Example 2) cannot starve its writer (at the
# normal policy its lag grew to 23 s over a 30 s run); below NET_PRIORITY, so writing never delays
# a sample on its way between agents. Its Zenoh threads run at --net-priority like an agent's.
RECORDER_PRIORITY = 3
# ... and while its lag is past half its bound, above Zenoh's threads (below the ticks): in the lab
# (eight real-time agents, the router and the queue on two cores, 96 % busy) the drain thread at 3
# got too little CPU and lagged 25 s, shedding telemetry; at 7 throughout it kept 0.39 s, but
# preempting the agents' Zenoh threads raised Example 1's link age p99 from ~2 ms to ~6 ms. So it
# is raised only while behind, and goes back to 3 once caught up.
RECORDER_BOOST_PRIORITY = 7
DEFAULT_NET_PRIORITY = NET_PRIORITY  # module docstring


def net_priority_problem(value: object) -> str | None:
    """Why ``value`` is not a valid --net-priority (None when it is)."""
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < TICK_PRIORITY:
        return None
    return (f"--net-priority: expected 0 (normal policy) or 1-{TICK_PRIORITY - 1}, below the tick's "
            f"{TICK_PRIORITY}, got {value!r}")


# How long a SCHED_FIFO thread of ours may run without blocking (RLIMIT_RTTIME, soft) before the
# process puts every real-time thread of its own back at the normal policy, and how long before the
# kernel kills a process that could not (hard). A tick or a Zenoh thread blocks every few ms (a
# catch-up of a 5 s hold is ~0.3 s of ticks, with GIL hand-offs that count as blocking); one that
# does not is spinning, and at a real-time priority it starves every process at the normal policy
# on its CPU. A bounded stall, then the normal policy, instead of a frozen host.
RT_BUDGET_S = 1.0
RT_KILL_S = 10.0


def allowed_cpus() -> list[int]:
    """The CPUs this process may run on (its affinity mask), in order."""
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


def cpu_problem(cpu: object) -> str | None:
    """Why ``cpu`` is not a CPU this process may be placed on (None when it is)."""
    allowed = allowed_cpus()
    if isinstance(cpu, int) and not isinstance(cpu, bool) and cpu in allowed:
        return None
    return f"--cpu: expected one of the CPUs this process may run on {allowed}, got {cpu!r}"


def pin_to_cpu(cpu: int) -> None:
    """Run this process on ``cpu`` alone, before it starts a thread: Zenoh's threads, created when
    the session opens, inherit the mask. Why it is an option (``tvf swarm --cpus spread``) and not the
    default: docs/network.md, "CPU placement"."""
    os.sched_setaffinity(0, {cpu})


def spread_cpus(count: int) -> list[int]:
    """One CPU for each of ``count`` processes, round-robin over the allowed CPUs (the launcher's
    start order: recorder, followers, leader, so the two heaviest land on different CPUs)."""
    allowed = allowed_cpus()
    return [allowed[j % len(allowed)] for j in range(count)] if allowed else []


def set_own_fifo(priority: int, only_from: int) -> bool:
    """SCHED_FIFO ``priority`` for the calling thread if it runs SCHED_FIFO ``only_from`` now (a
    thread RealtimeGuard demoted stays demoted); True when changed."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_FIFO or os.sched_getparam(0).sched_priority != only_from:
            return False
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError:
        return False
    return True


def demote_realtime_threads() -> int:
    """Every SCHED_FIFO/SCHED_RR thread of this process back to SCHED_OTHER; returns how many."""
    n = 0
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return 0
    for tid in tids:
        try:
            if os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                n += 1
        except OSError:  # the thread ended meanwhile
            continue
    return n


class RealtimeGuard:
    """RLIMIT_RTTIME for a process that runs threads SCHED_FIFO: the kernel sends SIGXCPU when one
    of them has run ``budget_s`` without blocking, and the handler demotes every real-time thread of
    the process (``demote_realtime_threads``); past ``kill_s`` the kernel kills the process. Arm it
    (from the main thread) before raising anything."""

    def __init__(self, budget_s: float = RT_BUDGET_S, kill_s: float = RT_KILL_S) -> None:
        self.budget_s = budget_s
        self.kill_s = kill_s
        self.armed = False
        self.demotions = 0  # SIGXCPUs handled
        self.threads_demoted = 0
        self.on_demote: list[Callable[[], None]] = []  # e.g. stop raising network threads

    def arm(self) -> bool:
        if self.armed:
            return True
        rttime = getattr(resource, "RLIMIT_RTTIME", None)
        if rttime is None:
            return False
        signal.signal(signal.SIGXCPU, self._on_xcpu)  # before the limit: SIGXCPU's default is to die
        try:
            resource.setrlimit(rttime, (int(self.budget_s * 1e6), int(self.kill_s * 1e6)))
        except (OSError, ValueError) as e:
            log.info("RLIMIT_RTTIME not set (%s): a spinning real-time thread would not be stopped", e)
            return False
        self.armed = True
        return True

    def _on_xcpu(self, _sig: int, _frame: object) -> None:
        n = demote_realtime_threads()
        self.demotions += 1
        self.threads_demoted += n
        for f in self.on_demote:
            f()
        log.warning("a real-time thread ran %.2f s without blocking (SIGXCPU): %d threads of this process back "
                    "at the normal policy", self.budget_s, n)
