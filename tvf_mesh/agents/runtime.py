"""Leader and follower processes: one Zenoh session, one asyncio loop, a fixed-rate tick.

Lifecycle of an agent process:
  1. open the session, declare the liveliness token ``alive/<id>``, subscribe (a follower: only its
     in-neighbours' observer keys and the epoch);
  2. wait (bounded by ``--wait``) for what it needs: a follower for its in-neighbours' tokens and the
     epoch, the leader for the members it was told to await; then the leader fixes the epoch;
  3. tick at ``epoch + k / rate`` until ``--duration`` (swarm time) or SIGINT/SIGTERM;
  4. publish final statistics, undeclare, close the session.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import math
import os
import signal
import socket
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from tvf_mesh.agents import inlinks
from tvf_mesh.agents.inlinks import InLinks, SampleWriter
from tvf_mesh.agents.step import FollowerStep, LeaderStep, Prefetch
from tvf_mesh.errors import AgentError, TvfError
from tvf_mesh.model.local import LocalView
from tvf_mesh.net.keys import SwarmKeys
from tvf_mesh.net.sched import (
    DEFAULT_NET_PRIORITY,
    STATS_PRIORITY,
    TICK_PRIORITY,
    RealtimeGuard,
    allowed_cpus,
    net_priority_problem,
    set_own_fifo,
)
from tvf_mesh.net.ticker import Series, TickStats, percentiles, run_periodic
from tvf_mesh.net.transport import (
    Inbox,
    Liveliness,
    NetConfig,
    NetThreads,
    close_session,
    on_receive_thread,
    open_session,
    session_links,
    undeclare,
    zenoh_threads,
)
from tvf_mesh.net.wire import (
    Decoder,
    ObserverEncoder,
    RecordEncoder,
    RecordMsg,
    Rejection,
    encode_obs_log,
    encode_record,
)
from tvf_mesh.protocols.core import ADAPTATIONS
from tvf_mesh.protocols.impair import Impairment, LinkSampler, on_exchange_grid
from tvf_mesh.protocols.params import default_adaptation, exchange_age
from tvf_mesh.protocols.predict import DEFAULT_LEADER_TIMEOUT, DEFAULT_STALE, MODES

log = logging.getLogger(__name__)

STATS_INTERVAL_S = 1.0
STATS_KEPT = 60  # the periodic statistics' own costs summarised (the last minute's)
# observer logs a second at most (every round(rate / this) ticks): what the recorder receives of the
# observer samples, and with FLUSH_INTERVAL_S how old its newest recorded sample can be
OBS_LOG_RATE_HZ = 50.0
DEFAULT_COMPENSATION = "derivative"  # wins in every case measured (docs/delay.md); "none" is the paper's
# the tick's and the network threads' SCHED_FIFO priorities: tvf_mesh.net.sched says why
# GIL switch interval of an agent process: Python's 5 ms. A thread that waits longer than this
# for the GIL makes its holder drop it, and the holder then sleeps until the waiter has run. The
# waiters here (a callback stamping a sample, ~5 us of Python) need the GIL only briefly, and the
# one long holder is the tick: at 0.5 ms every sample that arrived during a long tick preempted it
# and had to be scheduled again (the likely mechanism, not traced). Example 1, 200 Hz, 15 s: tick
# jitter p99 0.20-0.46 ms and misses 0.005-0.024 % at 5 ms against 0.72-1.22 ms and 0.02-0.65 % at
# 0.5 ms (callbacks on the receive thread); 0.38 against 0.90 ms at --net-priority 0.
SWITCH_INTERVAL_S = 0.005
PHASE_SPAN = 0.9  # tick phases spread over [0, 0.9) periods (see phase_of)
EPOCH_INTERVAL_S = 0.5
DEFAULT_LINGER_S = 0.5
DEFAULT_MAX_CLOCK_OFFSET = 0.05  # s; the delay compensation's useful range is ~25 ms
CLOCK_BEACONS = 3  # epoch beacons whose best offset must exceed the bound before a follower refuses


@dataclass(frozen=True)
class RunSettings:
    rate: float = 200.0  # Hz
    variant: str | None = "continuous"  # real-time default: the discontinuous z(.) chatters at 1/rate
    duration: float | None = None  # swarm seconds; None = until a signal
    wait: float = 30.0  # s to wait for in-neighbours / the epoch / awaited members
    telemetry_rate: float = 50.0  # Hz of telemetry samples (every k-th tick, k = round(rate / this))
    realtime: str = "auto"  # SCHED_FIFO for the tick thread: auto (when permitted), on, off
    # SCHED_FIFO priority of Zenoh's threads when the tick is real-time (0: the normal policy;
    # tvf_mesh.net.sched.NET_PRIORITY is the measured choice, opt-in)
    net_priority: int = DEFAULT_NET_PRIORITY
    start_lead: float = 1.0  # s between fixing the epoch and t = 0 (leader)
    await_members: tuple[str, ...] = ()  # leader: members ("3", "recorder") whose tokens it awaits
    # Tick phase as a fraction of the period (None: spread by id). Agents computing at the same
    # instant queue up on the CPUs; the phase only moves when the work is done, not the swarm time
    # a sample belongs to; a sample still has at least a tenth of a period (0.5 ms at 200 Hz) to
    # reach a receiver, and a late one is a one-tick hold that the digital twin replays.
    phase: float | None = None
    net: NetConfig = field(default_factory=NetConfig)
    # delay compensation of received samples (tvf_mesh.protocols.predict) and its staleness limit
    compensation: str = DEFAULT_COMPENSATION
    stale: float = DEFAULT_STALE
    # in-process, seeded impairment of every received sample (tvf_mesh.protocols.impair); exchange_period
    # thins what senders publish
    impairment: Impairment = field(default_factory=Impairment)
    # where each follower keeps its plant's state (a memory-mapped file per agent) so that a restarted
    # process takes the plant over where the dead one left it (None: no persistence)
    state_dir: str | None = None
    # a follower hearing the leader declares it lost when its newest sample is older than this, and
    # tracks the leader's model meanwhile (degraded mode)
    leader_timeout: float = DEFAULT_LEADER_TIMEOUT
    # clock skew: an injected offset of this agent's wall clock (testing, the lab), and the largest
    # apparent offset to the leader's clock (from the epoch beacon's stamps) a follower accepts
    # before it closes the loop
    clock_offset: float = 0.0
    max_clock_offset: float = DEFAULT_MAX_CLOCK_OFFSET
    # seconds the session stays open after the final statistics (their put returns when queued: a
    # lossy link retransmits them after it); the lab sets LOSSY_LINGER_S where its hosts lose packets
    linger: float = DEFAULT_LINGER_S
    # the adaptive law of c_i (None: protocols.params.default_adaptation for the compensation) and
    # the age of neighbour data it is sized for (None: the in-process delay and jitter, and half a
    # period of holding; on a real network pass the link's delay)
    adaptation: str | None = None
    adaptation_delay: float | None = None
    # the recorder's Foxglove WebSocket server, HOST:PORT (None: off; tvf_mesh.agents.live)
    live: str | None = None

    def adaptation_mode(self) -> str:
        return self.adaptation or default_adaptation(self.compensation)

    def adaptation_tau(self) -> float:
        if self.adaptation_delay is not None:
            return self.adaptation_delay
        imp = self.impairment
        return exchange_age(imp.delay, imp.jitter, max(1.0 / self.rate, imp.exchange_period))

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate))

    @property
    def telemetry_every(self) -> int:
        return max(1, int(round(self.rate / self.telemetry_rate)))

    def to_json(self) -> dict[str, Any]:
        return {
            "rate": self.rate, "variant": self.variant, "duration": self.duration, "wait": self.wait,
            "telemetry_rate": self.telemetry_rate, "realtime": self.realtime,
            "net_priority": self.net_priority, "start_lead": self.start_lead,
            "await_members": list(self.await_members), "phase": self.phase, "net": self.net.to_json(),
            "compensation": self.compensation, "stale": self.stale, "impairment": self.impairment.to_json(),
            "state_dir": self.state_dir, "leader_timeout": self.leader_timeout,
            "clock_offset": self.clock_offset, "max_clock_offset": self.max_clock_offset, "linger": self.linger,
            "adaptation": self.adaptation_mode(), "adaptation_delay": self.adaptation_tau(), "live": self.live,
        }


def check_settings(s: RunSettings) -> None:
    if not (math.isfinite(s.rate) and 1.0 <= s.rate <= 5000.0):
        raise AgentError(f"--rate: expected a tick rate in [1, 5000] Hz, got {s.rate}")
    if s.duration is not None and not (math.isfinite(s.duration) and s.duration > 0):
        raise AgentError(f"--duration: expected a positive number of seconds, got {s.duration}")
    if not (math.isfinite(s.wait) and s.wait > 0):
        raise AgentError(f"--wait: expected a positive number of seconds, got {s.wait}")
    if s.phase is not None and not (0.0 <= s.phase < PHASE_SPAN):
        raise AgentError(f"--phase: expected a fraction of the period in [0, {PHASE_SPAN:g}), got {s.phase}")
    if not (math.isfinite(s.telemetry_rate) and s.telemetry_rate > 0):
        raise AgentError(f"--telemetry-rate: expected a positive rate in Hz, got {s.telemetry_rate}")
    if s.realtime not in ("auto", "on", "off"):
        raise AgentError(f"--realtime: expected auto, on or off, got {s.realtime!r}")
    if (problem := net_priority_problem(s.net_priority)) is not None:
        raise AgentError(problem)
    if s.compensation not in MODES:
        raise AgentError(f"--compensation: expected one of {', '.join(MODES)}, got {s.compensation!r}")
    if not (math.isfinite(s.stale) and s.stale > 0):
        raise AgentError(f"--stale: expected a positive number of seconds, got {s.stale}")
    if not (math.isfinite(s.clock_offset) and abs(s.clock_offset) <= 3600.0):
        raise AgentError(f"--clock-offset: expected seconds in [-3600, 3600], got {s.clock_offset}")
    if not (math.isfinite(s.max_clock_offset) and s.max_clock_offset > 0):
        raise AgentError(f"--max-clock-offset: expected a positive number of seconds, got {s.max_clock_offset}")
    if not (math.isfinite(s.linger) and 0 <= s.linger <= 60):
        raise AgentError(f"--linger: expected seconds in [0, 60], got {s.linger}")
    if s.live is not None:
        from tvf_mesh.agents.live import parse_live

        parse_live(s.live)
    if s.adaptation is not None and s.adaptation not in ADAPTATIONS:
        raise AgentError(f"--adaptation: expected one of {', '.join(ADAPTATIONS)}, got {s.adaptation!r}")
    if s.adaptation_delay is not None and not (math.isfinite(s.adaptation_delay) and 0 <= s.adaptation_delay <= 10):
        raise AgentError(f"--adaptation-delay: expected seconds in [0, 10], got {s.adaptation_delay}")
    if not (math.isfinite(s.leader_timeout) and s.leader_timeout > 0):
        raise AgentError(f"--leader-timeout: expected a positive number of seconds, got {s.leader_timeout}")
    xp = s.impairment.exchange_period
    if xp > 0 and abs(xp * s.rate - round(xp * s.rate)) > 1e-6:
        raise AgentError(f"--exchange-period: expected a whole number of tick periods (1/{s.rate:g} s), got {xp:g} s")


class PlantStateFile:
    """A follower's plant state in a memory-mapped file: int64 header [magic, epoch_ns, k, size],
    then the float64 state at swarm tick k. Stores go to the page cache, so they survive a SIGKILL
    of the process; the values are written before k, so a reader never pairs a new k with old
    values."""

    MAGIC = 0x7476665F706C6E74  # "tvf_plnt"

    def __init__(self, path: Path, size: int) -> None:
        self.path = path
        self.size = int(size)
        self.saved: tuple[int, int, np.ndarray] | None = None  # (epoch_ns, k, values) found at start
        nbytes = 32 + 8 * self.size
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            if path.is_file() and path.stat().st_size == nbytes:
                head = np.fromfile(path, dtype=np.int64, count=4)
                vals = np.fromfile(path, dtype=np.float64, count=self.size, offset=32)
                if int(head[0]) == self.MAGIC and int(head[3]) == self.size and int(head[2]) >= 0 and np.all(np.isfinite(vals)):
                    self.saved = (int(head[1]), int(head[2]), vals)
            with open(path, "wb") as f:
                f.truncate(nbytes)
            # plain ndarray views of the mapping: np.memmap's subclass hooks cost ~15 us a store
            self.head = np.asarray(np.memmap(path, dtype=np.int64, mode="r+", shape=(4,)))
            self.vals = np.asarray(np.memmap(path, dtype=np.float64, mode="r+", shape=(self.size,), offset=32))
        except OSError as e:
            raise AgentError(f"--state-dir: expected a writable directory for {path.name}, got: {e}") from e
        self.head[0] = -1  # invalid until the first save
        self.head[3] = self.size

    def save(self, epoch_ns: int, k: int, values: np.ndarray) -> None:
        self.vals[:] = values
        self.head[1] = epoch_ns
        self.head[2] = k
        self.head[0] = self.MAGIC


def install_signals(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)


def golden_fraction(agent_id: int) -> float:
    """The id's golden-ratio fraction in [0, 1): any number of ids well spread, none known."""
    return (agent_id * 0.6180339887498949) % 1.0


def phase_of(agent_id: int, phase: float | None) -> float:
    """Golden-ratio spread of ids over [0, PHASE_SPAN) periods: well spread for any number of
    agents, and computable without knowing how many there are. Measured on Example 1 (8 processes,
    200 Hz): spreading over 0.9 instead of 0.5 periods leaves Zenoh's (normal-priority) threads gaps
    between the real-time ticks: message age median 0.55 -> 0.28 ms, p99 2.6 -> 1.5 ms, tick jitter
    p99 0.98 -> 0.49 ms; late samples (one-tick holds) stay at 0.1-0.4 % of ticks."""
    if phase is not None:
        return phase
    return golden_fraction(agent_id) * PHASE_SPAN


def stats_slot(agent_id: int, rate: float) -> tuple[int, int]:
    """(every, slot): an agent sends its periodic statistics on the ticks k with k % every == slot,
    once per STATS_INTERVAL_S, the agents' slots golden-ratio spread over the second (as phase_of,
    computable without knowing the others). Timed from each agent's start instead, every agent's
    statistics fell in the same one or two ticks, and their 2.5-3.5 ms of CPU each at the tick's
    priority made every agent's tick 1-4 ms late at once, once a second: Example 1's tick jitter
    p99 1.1-1.5 ms at 1.1-1.2x a normal day."""
    every = max(1, int(round(rate * STATS_INTERVAL_S)))
    return every, int(golden_fraction(agent_id) * every)


# one per process: RLIMIT_RTTIME and its SIGXCPU handler are the process's (tvf_mesh.net.sched)
RT_GUARD = RealtimeGuard()


def make_realtime(mode: str, priority: int = TICK_PRIORITY, what: str = "ticking") -> bool:
    """SCHED_FIFO ``priority`` for the calling (tick) thread only: called after the Zenoh session has
    started its own threads (net_threads raises those). The tick then preempts ordinary work at once
    instead of waiting for a CFS time slice; it sleeps in epoll between ticks, and RT_GUARD puts the
    process back at the normal policy should one of its real-time threads spin. ``mode`` as
    --realtime: off, auto (when permitted), on (or fail); ``what`` names the thread in the log."""
    if mode == "off" or not hasattr(os, "sched_setscheduler"):
        return False
    RT_GUARD.arm()
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as e:
        if mode == "on":
            raise AgentError(f"--realtime on: expected permission for SCHED_FIFO (root or CAP_SYS_NICE), got: {e}") from e
        log.info("SCHED_FIFO not permitted (%s); %s at the normal policy", e, what)
        return False
    return True


_PROC_STAT: list[int] = []  # /proc/stat kept open: a pread of it costs half an open, read and close


def _proc_stat_line() -> bytes:
    if not _PROC_STAT:
        _PROC_STAT.append(os.open("/proc/stat", os.O_RDONLY | os.O_CLOEXEC))
    try:
        return os.pread(_PROC_STAT[0], 256, 0).split(b"\n", 1)[0]
    except OSError:
        os.close(_PROC_STAT.pop())
        raise


def host_stat() -> tuple[list[int] | None, float | None]:
    """The host's CPU since boot from one read of /proc/stat's first line: [busy, total] jiffies of
    all CPUs (busy = total - idle - iowait; two statistics give the busy fraction between them),
    and the time the hypervisor took ("steal", in ms: successive statistics tell a paused VM from
    a stall of our own)."""
    try:
        v = [int(x) for x in _proc_stat_line().split()[1:]]
    except (OSError, ValueError):
        return None, None
    if len(v) < 8:
        return None, None
    total = sum(v[:8])  # guest time is already in user
    return [total - v[3] - v[4], total], float(v[7]) * 10.0


def host_cpu_jiffies() -> list[int] | None:
    """host_stat's [busy, total] jiffies alone."""
    return host_stat()[0]


def host_steal_ms() -> float | None:
    """host_stat's steal (ms since boot) alone."""
    return host_stat()[1]


# The host-speed probe: a plain Python loop of HOST_LOOP_N additions at module level (the loop of
# docs/benchmarks.md's `loop`, which takes 20 M of them), timed in this thread's CPU time, so a
# preempted probe still measures the CPU's speed and not the queue for it. This VM runs it at
# 45-55 ns an iteration at a fast hour, ~100 on a normal day and 200-300 at its slow hours, with no
# steal to show for it: what tells a slow CPU from a heavy swarm. It times the core, not the memory
# (contention there shows in the ticks' CPU alone: docs/network.md). 0.2-1.2 ms a second.
HOST_LOOP_N = 4000
# ... in every other periodic statistics of an agent, alternating between agents (ids), so every
# second still has probes: at 4000 iterations it was a third of the statistics' CPU, which runs on
# the tick thread at its priority (fewer iterations read up to 6 % slow: the loop's set-up)
PROBE_EVERY = 2
_HOST_LOOP = compile(f"s = 0\nfor i in range({HOST_LOOP_N}):\n    s += i\n", "<host-speed>", "exec")


def host_loop_ns() -> float:
    """Thread CPU ns per iteration of the host-speed loop (HOST_LOOP_N additions), measured now."""
    c0 = time.thread_time_ns()
    exec(_HOST_LOOP, {})  # a constant, compiled above: globals, as `python3 -c` runs it
    return (time.thread_time_ns() - c0) / HOST_LOOP_N


def quiet_gc() -> None:
    """No full collections while the loop runs. A gen-2 pass over a process's objects holds the GIL
    for tens of ms; the agent's Zenoh callbacks wait, its sockets fill, and the reliable publishers
    of every agent that sends to it block: one agent's collection stalled the whole swarm (measured:
    40-100 ms stalls of all seven agents at t = 3 s). Setup objects are frozen; young generations
    (the tick's short-lived garbage, mostly freed by reference counting anyway) are still collected."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(700, 10, 1_000_000)


def _host() -> str:
    return socket.gethostname()


class _Agent:
    """What leader and follower processes share: session, publishers, counters, stats."""

    def __init__(self, view: LocalView, settings: RunSettings, session: zenoh.Session | None = None) -> None:
        check_settings(settings)
        self.view = view
        self.s = settings
        self.keys = SwarmKeys(view.swarm)
        self.id = view.agent_id
        self.dt = 1.0 / settings.rate
        self.period_ns = settings.period_ns
        self.tel_every = settings.telemetry_every
        self.phase_ns = int(phase_of(view.agent_id, settings.phase) * self.period_ns)
        self.xp = settings.impairment.exchange_period
        self.stop = asyncio.Event()
        # several agents in one process (--per-process) share one session; each keeps its own keys,
        # publishers, subscriptions, timer and state
        self.own_session = session is None
        self.session = open_session(settings.net) if session is None else session
        self.loop = asyncio.get_running_loop()
        self.token = self.session.liveliness().declare_token(self.keys.alive(self.id))
        # Nothing put from the loop thread (the ticks' thread) may wait on the network: every
        # publisher drops on a full queue (after zenoh's wait_before_drop, 1 ms) rather than block.
        # Observer outputs are latest-value data: best-effort, so they travel as datagrams on a
        # mixed-reliability link (transport.data_endpoint) and a lost one is a sequence gap; the
        # rest is reliable (retransmitted) unless the queue itself is full.
        drop = zenoh.CongestionControl.DROP
        self.pub_obs = self.session.declare_publisher(self.keys.obs(self.id), express=True, congestion_control=drop,
                                                      reliability=zenoh.Reliability.BEST_EFFORT,
                                                      priority=zenoh.Priority.DATA_HIGH)
        self.pub_tel = self.session.declare_publisher(self.keys.telemetry(self.id), congestion_control=drop,
                                                      reliability=zenoh.Reliability.RELIABLE)
        self.pub_stats = self.session.declare_publisher(self.keys.stats(self.id), congestion_control=drop,
                                                        reliability=zenoh.Reliability.RELIABLE)
        # The recorder takes the observer samples from a log of them sent every few ticks
        # (OBS_LOG_RATE_HZ), reliable, instead of from obs/<id>: one message instead of four to
        # receive and one datagram fewer per tick to send (Example 2: the recorder 0.35-0.41 ->
        # 0.28-0.29 of a core). A log goes out right after the tick's sample, so its newest sample
        # is as fresh as the stream's (the report's clock-offset estimate takes the freshest).
        self.pub_obslog = self.session.declare_publisher(self.keys.obslog(self.id), congestion_control=drop,
                                                         reliability=zenoh.Reliability.RELIABLE)
        self.obs_log: list[bytes] = []
        self.log_every = max(1, int(round(settings.rate / OBS_LOG_RATE_HZ)))
        self.seq = {"obs": 0, "tel": 0, "stats": 0}
        # incarnation: this process's start (us; exact in JSON and float64). A restarted agent sends
        # a larger one, so receivers take its seq restarting at 0 as a new sequence, not a replay.
        # this agent's wall clock = the host's + an injected offset (0 but in skew tests); every stamp
        # and schedule below is on it, the kernel timer gets real times
        self.off_ns = int(round(settings.clock_offset * 1e9))
        self.inc = time.time_ns() // 1000
        self.obs_enc = ObserverEncoder(self.id, view.scenario.dynamics.n, inc=self.inc)
        self.rec_enc = RecordEncoder(self.id, inc=self.inc)
        self.writer: SampleWriter | None = None  # set by the roles whose sample has a fixed home
        self.put_max_ns = 0  # the longest publisher put (wall clock): a put must never wait on the network
        self.realtime = False  # set by run_agent once every subscription exists
        self.net_threads: NetThreads | None = None  # set with it (shared by a process's agents)
        self.ticks = TickStats(self.period_ns)
        self.epoch_ns: int | None = None
        self.k_last = -1
        self.guard_trips = 0
        self.k0 = 1
        self.failure: BaseException | None = None
        self.stats_every, self.stats_slot = stats_slot(view.agent_id, settings.rate)
        # the periodic statistics' own CPU on the tick thread (at the tick's priority), us: a
        # second's bookkeeping done in one go must stay well under a period
        self.stats_cpu = Series(5)
        self.closed = False

    def sample(self) -> tuple[np.ndarray, np.ndarray]:
        """The (w, v) this agent sends, for the time its state is at."""
        raise NotImplementedError

    def step(self, k: int, t: float, tel: bool) -> dict[str, Any] | None:
        """One period from t_k: returns the telemetry of t_k (before the step) when ``tel``."""
        raise NotImplementedError

    def now_ns(self) -> int:
        """This agent's wall clock (the host's plus the injected offset)."""
        return time.time_ns() + self.off_ns

    def on_tick(self, k: int, wake_ns: int) -> bool:
        """Pre-tick (initial sample), or one step; the observer sample goes out last, so the tick
        ends at once and Zenoh's sending thread gets the CPU. wake_ns is the host's clock."""
        assert self.epoch_ns is not None
        cpu0 = time.thread_time_ns()  # the tick's own CPU: what it costs, whatever else runs
        start = time.time_ns()
        sched = self.epoch_ns - self.off_ns + self.phase_ns + k * self.period_ns  # on the host's clock
        if k == self.k0 - 1:  # pre-tick: send the initial sample for t_{k0}
            self.put_obs(self.k0 * self.dt, *self.sample())
            self.put_obs_log()
            return True
        if self.done(k):
            return False
        t = k * self.dt
        want_tel = k % self.tel_every == 0
        tel = self.step(k, t, want_tel)
        if tel is not None:
            tel["late_ms"] = (wake_ns - sched) / 1e6
            self.put_record("tel", t, tel)
        if self.xp <= 0 or on_exchange_grid(k + 1, self.dt, self.xp):
            self.put_obs((k + 1) * self.dt, *self.sample())
        if (k + 1) % self.log_every == 0:
            self.put_obs_log()
        self.maybe_stats(k, t)
        self.k_last = k
        self.ticks.record(sched, start, time.time_ns(), time.thread_time_ns() - cpu0)
        return True

    def safe_tick(self, k: int, wake_ns: int) -> bool:
        """Timer callback: an exception ends the loop and is re-raised by :meth:`periodic`."""
        try:
            return self.on_tick(k, wake_ns)
        except Exception as e:
            self.failure = e
            return False

    async def periodic(self) -> None:
        assert self.epoch_ns is not None
        await run_periodic(self.epoch_ns - self.off_ns + self.phase_ns, self.period_ns, self.k0 - 1, self.safe_tick,
                           self.stop)
        if self.failure is not None:
            raise self.failure

    # -- publishing ----------------------------------------------------------------------------
    def put_obs(self, t: float, w: np.ndarray, v: np.ndarray) -> None:
        payload = self.encode_obs(self.seq["obs"], t, self.now_ns(), w, v)
        self._put(self.pub_obs, payload)
        self.obs_log.append(payload)
        self.seq["obs"] += 1

    def encode_obs(self, seq: int, t: float, sent_ns: int, w: np.ndarray, v: np.ndarray) -> bytes:
        """w, v: sample()'s. With a writer, compiled code writes them from where the step keeps
        them (the writer's array, which sample() returns views of)."""
        if self.writer is not None:
            return self.writer.encode(seq, t, sent_ns)
        return self.obs_enc.encode(seq, t, sent_ns, w, v)

    def put_obs_log(self) -> None:
        """The samples put since the last log, to the recorder (none waiting: nothing to send)."""
        if self.obs_log:
            self._put(self.pub_obslog, encode_obs_log(self.obs_log))
            self.obs_log = []

    def put_record(self, kind: str, t: float, body: dict[str, Any]) -> None:
        pub = self.pub_tel if kind == "tel" else self.pub_stats
        self._put(pub, self.rec_enc.encode(kind, self.seq[kind], t, self.now_ns(), body))
        self.seq[kind] += 1

    def _put(self, pub: Any, payload: bytes) -> None:
        p0 = time.perf_counter_ns()
        pub.put(payload)
        took = time.perf_counter_ns() - p0
        if took > self.put_max_ns:
            self.put_max_ns = took

    def recent(self, final: bool) -> int | None:
        """Periodic reports summarise the last second (cheap); the final one the whole run."""
        return None if final else max(1, int(self.s.rate))

    def stats_body(self, final: bool) -> dict[str, Any]:
        cpu_jiffies, steal_ms = host_stat()
        body: dict[str, Any] = {
            "role": self.view.role, "final": final, "pid": os.getpid(), "host": _host(),
            "zid": str(self.session.zid()), "epoch_ns": self.epoch_ns, "rate": self.s.rate,
            "window": "run" if final else "last 1 s",
            "tick": self.ticks.summary(self.recent(final)), "sent": dict(self.seq), "k_last": self.k_last,
            "k0": self.k0,
            "put_max_ms": self.put_max_ns / 1e6, "stats_cpu_us": self.stats_cpu_summary(),
            "host_cpu": cpu_jiffies,
            "cpu_s": time.process_time(), "realtime": self.realtime,
            "net_priority": self.net_threads.priority if self.net_threads else 0,
            "net_threads_raised": self.net_threads.raised if self.net_threads else 0,
            "rt_demotions": RT_GUARD.demotions,
            "host_steal_ms": steal_ms,
            # the host's speed (HOST_LOOP_N): slow or busy, told apart; every PROBE_EVERY-th second
            "host_loop_ns": host_loop_ns() if final or (self.seq["stats"] + self.id) % PROBE_EVERY == 0 else None,
            "guard_trips": self.guard_trips,
            "cpus": allowed_cpus(),  # where this process may run (--cpu: one)
        }
        if final:  # what carried this run's traffic, by protocol and reliability (the report's data_plane)
            body["zenoh_links"] = session_links(self.session)
            body["zenoh_threads"] = zenoh_threads()
        return body

    def stats_cpu_summary(self) -> dict[str, float] | None:
        """The periodic statistics' CPU: median of the last minute's, and the run's worst (the first
        ones, at the start-up, are the slowest)."""
        c = self.stats_cpu
        if not c.count:
            return None
        return {"median": percentiles(c.tail(STATS_KEPT), (50,))[0], "max": c.max}

    def maybe_stats(self, k: int, t: float) -> None:
        if k % self.stats_every == self.stats_slot:
            # after the tick (outside its timing), on the loop
            self.loop.call_soon(self._periodic_stats, t)

    def _periodic_stats(self, t: float) -> None:
        if self.closed:  # scheduled by the last tick, run after close(): its publisher is gone
            return
        c0 = time.thread_time_ns()
        lowered = self.realtime and set_own_fifo(STATS_PRIORITY, TICK_PRIORITY)
        try:
            if self.net_threads is not None:
                self.net_threads.scan()
            self.put_record("stats", t, self.stats_body(False))
        finally:
            if lowered:
                set_own_fifo(TICK_PRIORITY, STATS_PRIORITY)
        self.stats_cpu.append((time.thread_time_ns() - c0) / 1e3)

    def first_tick(self) -> int:
        """First tick k0: 0 when ready before the epoch, else the first slot at least half a period
        ahead. The pre-tick k0 - 1 sends the initial sample stamped t_{k0}."""
        assert self.epoch_ns is not None
        ahead = self.now_ns() + self.period_ns // 2 - self.epoch_ns
        k_pre = max(-1, -(-ahead // self.period_ns))
        return int(k_pre) + 1

    def done(self, k: int) -> bool:
        return self.s.duration is not None and k * self.dt > self.s.duration + 1e-9

    def close(self, t: float) -> None:
        self.closed = True
        # the final statistics (the whole run's percentiles, the links: a few ms) under the ticks:
        # the other agents' last ticks, on later phases, come first (at the tick's priority they
        # were 3-5 ms late, and the report's worst second was the run's last)
        if self.realtime:
            set_own_fifo(STATS_PRIORITY, TICK_PRIORITY)
        try:
            self.put_obs_log()  # the last ticks' samples
            # after the last tick: the final statistics may wait for room (they must arrive)
            self.session.put(
                self.keys.stats(self.id),
                encode_record("stats", self.id, self.seq["stats"], t, self.now_ns(), self.stats_body(True), inc=self.inc),
                congestion_control=zenoh.CongestionControl.BLOCK,  # session puts are reliable
            )
            self.seq["stats"] += 1
            # let the last samples leave before the session closes: a lossy link (the lab) can hold a
            # retransmitted segment for 0.3-0.7 s (seconds at 30 % loss), and closing drops what is
            # still queued
            time.sleep(self.s.linger)
        except Exception as e:
            log.warning("agent %s: final statistics not sent: %s", self.id, e)
        undeclare(self.token, self.pub_obs, self.pub_obslog, self.pub_tel, self.pub_stats)
        if self.own_session:
            close_session(self.session)


class Follower(_Agent):
    def __init__(self, view: LocalView, settings: RunSettings, session: zenoh.Session | None = None) -> None:
        # the compiled step is loaded before the token is declared: ready means ready to tick
        self.core = FollowerStep(view, settings.variant, 1.0 / settings.rate, settings.compensation, settings.stale,
                                 settings.leader_timeout, adaptation=settings.adaptation_mode(),
                                 adaptation_tau=settings.adaptation_tau(),
                                 abi=os.environ.get("TVF_TICK_ABI", "1") != "0")  # 0: the dispatcher, for A/B
        self.core.warm()
        inlinks.load()
        super().__init__(view, settings, session)
        self.h = Prefetch(view.signal, self.dt)
        self.h.at(0)
        ins = view.in_neighbours
        self.decoder = Decoder(self.keys, self.core.n, senders=set(ins))
        self.order = list(ins)
        self.inbox = Inbox()
        on_rx = settings.net_priority > 0  # the receive thread is raised: stamp there (on_receive_thread)
        self.subs = [self.session.declare_subscriber(self.keys.obs(j), on_receive_thread(self.inbox.callback, on_rx))
                     for j in ins]
        self.epoch_inbox = Inbox()
        self.epoch_sub = self.session.declare_subscriber(self.keys.epoch, self.epoch_inbox.callback)
        self.epoch_decoder = Decoder(self.keys, self.core.n)
        # the leader's token: every follower learns of the leader's loss from it, not only those
        # hearing the leader (whose samples go stale first)
        lid = view.scenario.graph.leader
        self.leader_key = self.keys.alive(lid) if lid is not None else None
        self.leader_token_seen = False
        self.leader_token_gone = False
        self.alive = Liveliness(self.session, self.keys.alive_all, self.loop, self._member)
        self.degraded = False
        self.degraded_since: float | None = None
        self.leader_episodes: list[dict[str, Any]] = []
        # every tick's sample age per in-link (whole ticks; None: no sample yet) goes with the next
        # telemetry row: the replay twin (reports.netreport.replay_trace) re-runs the run on them
        self.tick_ages_width = self.tel_every * len(ins)
        imp = settings.impairment
        # receive-path impairment only where it does something beyond the sender's exchange grid
        self.samplers: list[LinkSampler] | None = None
        if any(imp.for_link(j, self.id).receive_active() for j in ins):
            self.samplers = [imp.sampler(j, self.id) for j in ins]
        # the receive path, compiled (decode, order, hold, select): the step's msgs / have / t_samples
        self.inlinks = InLinks(ins, self.core.n, self.dt, self.decoder, self.keys.obs,
                               tick_ages_cap=4 * self.tick_ages_width + len(ins),
                               max_delay_s=imp.max_delay() if self.samplers is not None else 0.0)
        self.msgs, self.have, self.t_samples = self.inlinks.msgs, self.inlinks.have, self.inlinks.t_samples
        # the samples it sends, written by compiled code from the step's state row (w, v)
        n = self.core.n
        self.writer = (SampleWriter(self.id, n, self.inc, self.core.S[0, : 2 * n])
                       if SampleWriter.available(n) else None)
        self.epoch_body: dict[str, Any] = {}
        self.state_file: PlantStateFile | None = None
        if settings.state_dir:
            self.state_file = PlantStateFile(Path(settings.state_dir) / f"follower-{self.id}.state",
                                             self.core.plant_state().size)
        self.rejoined: dict[str, Any] | None = None
        self.clock_apparent: float | None = None  # s: min |receive - send| of the epoch beacons
        self.clock_beacons = 0

    def _member(self, key: str, up: bool) -> None:
        if key != self.leader_key:
            return
        if up:
            if self.leader_token_gone:
                log.warning("follower %s: the leader's token is back", self.id)
                self._note_token("token_back_t")
            self.leader_token_seen, self.leader_token_gone = True, False
        elif self.leader_token_seen:
            self.leader_token_gone = True
            log.warning("follower %s: the leader's token is gone (%s)", self.id, key)
            self._note_token("token_gone_t")

    def _note_token(self, what: str) -> None:
        """On the current degraded episode, the swarm time the leader's token went or came back.
        When Zenoh replaces the leader's session after an outage, the old token's removal and the new
        one can arrive after the new session's first samples: the episode then ends with the token,
        and the record says so."""
        if self.degraded and self.leader_episodes:
            self.leader_episodes[-1][what] = max(self.k_last, 0) * self.dt

    def _track_degraded(self, t: float) -> None:
        """Degraded mode = the leader predicted by the model (its samples stale) or its token gone."""
        now = self.core.leader_lost or self.leader_token_gone
        if now == self.degraded:
            return
        self.degraded = now
        if now:
            ages = [t - float(self.t_samples[e]) for e in self.core.leader_edges if self.have[e]]
            why = (f"no leader sample for {max(ages):.3f} s" if self.core.leader_lost and ages
                   else "the leader's token is gone")
            self.degraded_since = t
            self.leader_episodes.append({"from_t": t, "detected_after_s": max(ages) if ages else None, "why": why})
            log.warning("follower %s: leader lost at t = %.3f s (%s); degraded: the formation tracks the leader's "
                        "model from its last sample", self.id, t, why)
        else:
            since = self.degraded_since if self.degraded_since is not None else t
            if self.leader_episodes:
                self.leader_episodes[-1]["to_t"] = t
            log.warning("follower %s: leader back at t = %.3f s after %.3f s; tracking resumed", self.id, t, t - since)

    def _poll_epoch(self) -> None:
        for key, payload, rx in self.epoch_inbox.drain():
            try:
                m = self.epoch_decoder.decode(key, payload)
            except Rejection:
                continue
            if isinstance(m, RecordMsg) and m.kind == "epoch":
                # receive - send on two clocks: the leader's offset plus the delay (>= 0); its
                # smallest value over the beacons is the best estimate of the clock offset
                apparent = (rx + self.off_ns - m.sent_ns) / 1e9
                self.clock_beacons += 1
                if self.clock_apparent is None or abs(apparent) < abs(self.clock_apparent):
                    self.clock_apparent = apparent
                e = int(m.body["epoch_ns"])
                if self.epoch_ns is not None and e != self.epoch_ns:
                    log.warning("follower %s: epoch changed from %d to %d; keeping the first", self.id, self.epoch_ns, e)
                    continue
                self.epoch_ns = e
                self.epoch_body = m.body

    def _clock_ok(self) -> bool:
        """Refuse to close the loop on a clock that disagrees with the leader's beyond the bound: the
        epoch (t = 0) is a wall-clock instant, so a skewed follower would tick early or late. One
        beacon delayed by a busy start can look like skew: beyond the bound, wait for more beacons,
        and refuse only when the best of CLOCK_BEACONS still is."""
        off = self.clock_apparent
        if off is not None and abs(off) > self.s.max_clock_offset and self.clock_beacons < CLOCK_BEACONS:
            return False
        if off is not None and abs(off) > self.s.max_clock_offset:
            raise AgentError(
                f"follower {self.id}: clock offset to the leader {off * 1e3:+.1f} ms (the smallest receive - send "
                f"of {self.clock_beacons} epoch beacons, delay included): expected within +-{self.s.max_clock_offset * 1e3:g} ms "
                f"(--max-clock-offset); synchronise the hosts' clocks (NTP/PTP) before closing the loop")
        if off is not None:
            log.info("follower %s: clock offset to the leader %+.3f ms (delay included)", self.id, off * 1e3)
        return True

    async def wait_ready(self) -> None:
        need = [self.keys.alive(j) for j in self.order]
        deadline = time.monotonic() + self.s.wait
        last_note = 0.0
        while True:
            self._poll_epoch()
            missing = [j for j, k in zip(self.order, need, strict=True) if k not in self.alive.alive]
            if not missing and self.epoch_ns is not None and self._clock_ok():
                return
            now = time.monotonic()
            if now >= deadline:
                parts = []
                if missing:
                    parts.append(f"in-neighbours {missing} (no liveliness token on {', '.join(self.keys.alive(j) for j in missing)})")
                if self.epoch_ns is None:
                    parts.append(f"the epoch (no message on {self.keys.epoch})")
                raise AgentError(f"follower {self.id}: waited {self.s.wait:g} s; still missing " + " and ".join(parts))
            if now - last_note > 2.0:
                last_note = now
                log.info("follower %s: waiting for in-neighbours %s%s", self.id, missing, "" if self.epoch_ns else " and the epoch")
            try:
                await asyncio.wait_for(self.stop.wait(), timeout=0.02)
                raise AgentError(f"follower {self.id}: stopped while waiting for in-neighbours {missing}")
            except TimeoutError:
                pass

    def _delay(self, e: int) -> float:
        """The in-process impairment's extra delay of a sample of in-link e (NaN: dropped)."""
        assert self.samplers is not None
        return float(self.samplers[e].draw(1)[0])

    def sample(self) -> tuple[np.ndarray, np.ndarray]:
        return self.core.w, self.core.v

    def step(self, k: int, t: float, want_tel: bool) -> dict[str, Any] | None:
        # an impaired sample is released to the tick only once its extra delay has passed
        now_ns = self.now_ns() if self.samplers is not None else None
        self.inlinks.tick(self.inbox.drain(), t, now_ns, self.off_ns, self._delay if self.samplers is not None else None)
        h = self.h.at(k)
        # telemetry of t_k, before the step; built only on the ticks that send it (every k-th)
        tel: dict[str, Any] | None = None
        if want_tel:
            ages_tick, ages_rx = self.inlinks.ages_ms()
            tel = {
                "role": "follower", "x": self.core.x.tolist(), "h": h.tolist(), "w": self.core.w.tolist(),
                "v": self.core.v.tolist(), "c": self.core.c, "src": self.order, "age_tick_ms": ages_tick,
                "age_rx_ms": ages_rx, "tick_ages": self.inlinks.take_tick_ages(self.tick_ages_width),
            }
        refused = self.core.guard_rejects
        finite = self.core.tick(h, self.msgs, self.have, k, self.t_samples)
        if self.core.guard_rejects != refused:
            log.warning("follower %s: observer step at t = %.3f s came out non-finite; refused, state kept "
                        "(%d so far)", self.id, t, self.core.guard_rejects)
        if not finite:
            # Divergence guard: never put non-finite numbers on the wire; stop this agent loudly.
            self.guard_trips += 1
            log.error("follower %s: non-finite observer/plant state at t = %.3f s; stopping, nothing published", self.id, t)
            raise AgentError(f"follower {self.id}: state diverged (non-finite) at t = {t:.3f} s")
        self._track_degraded(t)
        if tel is not None:
            # plain lists: the record encoder's fast path (wire.RecordEncoder)
            tel["y"], tel["u"], tel["degraded"] = self.core.y.tolist(), self.core.u.tolist(), int(self.degraded)
        # the plant-state file is written by the compiled tick itself (FollowerStep.store_plant_state)
        return tel

    def stats_body(self, final: bool) -> dict[str, Any]:
        body = super().stats_body(final)
        body["links"] = {str(j): {**self.inlinks.summary(j, self.recent(final)), "impaired_lost": self.inlinks.impaired_lost(j)}
                         for j in self.order}
        body["compensation"] = self.core.compensation
        body["stale_edge_ticks"] = self.core.stale_edges
        body["guard_refused_ticks"] = self.core.guard_rejects
        body["rejected"] = dict(self.decoder.rejected)
        body["restarts_seen"] = {str(j): n for j, n in self.inlinks.restarts_seen().items()}
        body["clock_offset_to_leader_ms"] = None if self.clock_apparent is None else self.clock_apparent * 1e3
        body["leader_lost"] = {"episodes": len(self.leader_episodes), "degraded_ticks": self.core.degraded_ticks,
                               "degraded_now": self.degraded}
        if self.leader_episodes:
            def span(ep: dict[str, Any]) -> float:
                return float(ep.get("to_t", self.k_last * self.dt)) - float(ep["from_t"])

            last = self.leader_episodes[-1]
            body["leader_lost"]["last"] = {k: v for k, v in last.items() if v is not None}
            # the outage itself, when short hiccups (a late sample under load) come after it
            longest = max(self.leader_episodes, key=span)
            body["leader_lost"]["longest"] = {k: v for k, v in longest.items() if v is not None}
        if self.rejoined is not None:
            body["rejoined"] = self.rejoined
        return body

    async def run(self) -> None:
        await self.wait_ready()
        self.k0 = self.first_tick()
        log.info("follower %s: epoch %d, first tick %d, in-neighbours %s", self.id, self.epoch_ns, self.k0, self.order)
        self._maybe_rejoin()
        if self.state_file is not None:
            assert self.epoch_ns is not None
            sf = self.state_file
            self.core.store_plant_state(sf.head, sf.vals, self.epoch_ns, sf.MAGIC)
        await self.periodic()

    def _maybe_rejoin(self) -> None:
        """A plant state left by an earlier process of this run: take the plant over from it."""
        sf = self.state_file
        if sf is None or sf.saved is None:
            return
        epoch, k_saved, vals = sf.saved
        if epoch != self.epoch_ns:
            log.info("follower %s: state file %s is from another run (epoch %d); starting afresh", self.id, sf.path, epoch)
            return
        steps = max(0, self.k0 - k_saved)
        self.core.rejoin(vals, steps, self.h.at(self.k0))
        self.rejoined = {"from_t": k_saved * self.dt, "at_t": self.k0 * self.dt, "uncontrolled_s": steps * self.dt}
        log.warning("follower %s: rejoining at t = %.3f s; plant taken over from %s (t = %.3f s, %.3f s without "
                    "control), observer re-initialised from the own measurement", self.id, self.k0 * self.dt,
                    sf.path, k_saved * self.dt, steps * self.dt)

    def shutdown(self) -> None:
        t = max(0, self.k_last) * self.dt
        self.alive.close()
        undeclare(*self.subs, self.epoch_sub)
        self.close(t)


class Leader(_Agent):
    def __init__(self, view: LocalView, settings: RunSettings, session: zenoh.Session | None = None) -> None:
        self.core = LeaderStep(view, settings.variant, 1.0 / settings.rate, settings.compensation)
        inlinks.load()
        super().__init__(view, settings, session)
        self.u0 = Prefetch(view.signal, self.dt)
        self.u0.at(0)
        n = self.core.n
        self.zero_v = self.core.wv[n:]  # the leader runs no v observer: its half of the sample stays 0
        self.writer = SampleWriter(self.id, n, self.inc, self.core.wv) if SampleWriter.available(n) else None
        # reliable, and a beacon (repeated every second): dropping one on a full queue beats
        # holding the leader's loop, and with it its ticks
        self.pub_epoch = self.session.declare_publisher(self.keys.epoch, congestion_control=zenoh.CongestionControl.DROP,
                                                        reliability=zenoh.Reliability.RELIABLE)
        self.alive = Liveliness(self.session, self.keys.alive_all, self.loop)
        self.epoch_seq = 0
        self.k0 = 1
        # the members it awaited before fixing the epoch, those it started without, and how long it
        # waited (the report says so: a deployment whose followers came too late ran without them)
        self.awaited: dict[str, Any] = {"members": list(settings.await_members), "missing": [], "waited_s": 0.0}

    def stats_body(self, final: bool) -> dict[str, Any]:
        return {**super().stats_body(final), "awaited": self.awaited}

    def put_epoch(self) -> None:
        assert self.epoch_ns is not None
        body = {"epoch_ns": self.epoch_ns, "rate": self.s.rate, "duration": self.s.duration, "leader": self.id}
        self.pub_epoch.put(encode_record("epoch", self.id, self.epoch_seq, 0.0, self.now_ns(), body, inc=self.inc))
        self.epoch_seq += 1

    async def _epoch_beacon(self) -> None:
        while not self.stop.is_set():
            self.put_epoch()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop.wait(), timeout=EPOCH_INTERVAL_S)

    def sample(self) -> tuple[np.ndarray, np.ndarray]:
        return self.core.w, self.zero_v

    def step(self, k: int, t: float, want_tel: bool) -> dict[str, Any] | None:
        tel = {"role": "leader", "x": self.core.x.tolist(), "w": self.core.w.tolist()} if want_tel else None
        self.core.tick(self.u0.at(k))
        if tel is not None:
            tel["y"], tel["u"] = self.core.y.tolist(), self.core.u.tolist()
        return tel

    async def run(self) -> None:
        want = [self.keys.alive(int(m) if m.isdigit() else m) for m in self.s.await_members]
        if want:
            t0 = time.monotonic()
            missing = await self.alive.wait_for(want, self.s.wait)
            self.awaited["waited_s"] = time.monotonic() - t0
            self.awaited["missing"] = sorted(missing)
            if missing:
                log.warning("leader %s: after %g s still missing %s; starting without them", self.id, self.s.wait, sorted(missing))
        # t = 0 a little ahead, on a whole millisecond, so every member has the epoch before it
        now = self.now_ns()
        self.epoch_ns = ((now + int(self.s.start_lead * 1e9)) // 1_000_000) * 1_000_000
        beacon = asyncio.ensure_future(self._epoch_beacon())
        try:
            self.k0 = self.first_tick()
            log.info("leader %s: epoch %d (t = 0 in %.2f s), first tick %d", self.id, self.epoch_ns, (self.epoch_ns - now) / 1e9, self.k0)
            await self.periodic()
        finally:
            beacon.cancel()

    def shutdown(self) -> None:
        self.alive.close()
        undeclare(self.pub_epoch)
        self.close(max(0, self.k_last) * self.dt)


async def run_agent(view: LocalView, settings: RunSettings, ready: Callable[[], None] | None = None) -> int:
    """Run one agent process until its duration ends or a signal arrives. Returns an exit code."""
    stop_ext = asyncio.Event()
    install_signals(stop_ext)
    agent: Leader | Follower = Leader(view, settings) if view.role == "leader" else Follower(view, settings)
    # a signal sets stop_ext; forward it to the agent's own event (run_periodic watches that)
    async def forward() -> None:
        await stop_ext.wait()
        agent.stop.set()

    fwd = asyncio.ensure_future(forward())
    agent.realtime = make_realtime(settings.realtime)
    agent.net_threads = net_threads(agent.realtime, settings)
    quiet_gc()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    code = 0
    try:
        if ready is not None:
            ready()
        await agent.run()
    except TvfError:
        code = 3
        raise
    finally:
        fwd.cancel()
        agent.shutdown()
        log.info("agent %s: stopped after %d ticks (%d deadline misses)", view.agent_id, agent.ticks.ticks, agent.ticks.misses)
    return code


async def run_agents(views: Sequence[LocalView], settings: RunSettings) -> int:
    """Several followers in one process (one session, one loop): for swarms larger than the machine
    holds as one process per agent. Each agent still uses only its own view."""
    stop_ext = asyncio.Event()
    install_signals(stop_ext)
    session = open_session(settings.net)
    agents: list[Leader | Follower] = []
    try:
        for v in views:
            agents.append(Leader(v, settings, session) if v.role == "leader" else Follower(v, settings, session))

        async def forward() -> None:
            await stop_ext.wait()
            for a in agents:
                a.stop.set()

        fwd = asyncio.ensure_future(forward())
        rt = make_realtime(settings.realtime)
        nt = net_threads(rt, settings)
        for a in agents:
            a.realtime, a.net_threads = rt, nt
        quiet_gc()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        try:
            results = await asyncio.gather(*(a.run() for a in agents), return_exceptions=True)
        finally:
            fwd.cancel()
        failed = [(a.id, r) for a, r in zip(agents, results, strict=True) if isinstance(r, BaseException)]
        if failed:
            raise AgentError("; ".join(f"agent {i}: {r}" for i, r in failed))
    finally:
        for a in agents:
            a.shutdown()
        close_session(session)
    return 0


def net_threads(realtime: bool, settings: RunSettings) -> NetThreads | None:
    """Raise the network threads now (every subscription exists) when the tick is real-time."""
    if not realtime or not settings.net_priority:
        return None
    nt = NetThreads(settings.net_priority)
    RT_GUARD.on_demote.append(nt.stop_raising)
    nt.scan()
    log.info("Zenoh's threads at SCHED_FIFO %d: %d", nt.priority, nt.raised)
    return nt


def members_of(ids: Sequence[int], recorder: bool) -> tuple[str, ...]:
    return tuple(str(i) for i in ids) + (("recorder",) if recorder else ())


__all__ = ["Follower", "Leader", "RunSettings", "check_settings", "install_signals", "members_of", "run_agent", "run_agents"]
