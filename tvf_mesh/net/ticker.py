"""Fixed-rate scheduling: a wall-clock-aligned periodic timer for asyncio, and tick statistics.

Ticks fall at ``epoch + k * period`` on CLOCK_REALTIME, so agents on one host (or on hosts whose
clocks are synchronised) tick at the same instants. On Linux the timer is a ``timerfd`` registered
with the event loop: the kernel's high-resolution timer wakes epoll when a tick is due, and a read
returns how many periods have elapsed (more than one = ticks were missed). asyncio's own timers round
their timeouts up to whole milliseconds, which alone would be a 0-1 ms jitter at 200 Hz.
Elsewhere a ``loop.call_at`` fallback is used (less precise).

:class:`TickStats` is pure bookkeeping: scheduled vs actual start times, durations, misses.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import errno
import logging
import math
import os
import time
from array import array
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from tvf_mesh.errors import TvfError

log = logging.getLogger(__name__)

_CLOCK_REALTIME = 0
_TFD_NONBLOCK = os.O_NONBLOCK
_TFD_CLOEXEC = 0o2000000
_TFD_TIMER_ABSTIME = 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _libc() -> Any:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        lib = ctypes.CDLL(name, use_errno=True)
        lib.timerfd_create  # noqa: B018 - probe
    except (OSError, AttributeError):
        return None
    return lib


_LIBC = _libc()


def timerfd_available() -> bool:
    return _LIBC is not None


class PeriodicTimer:
    """timerfd firing at ``first_ns + k * period_ns`` (CLOCK_REALTIME, absolute)."""

    def __init__(self, first_ns: int, period_ns: int) -> None:
        if _LIBC is None:
            raise TvfError("timerfd: expected Linux with timerfd_create in libc, found none")
        if period_ns <= 0:
            raise TvfError(f"tick period: expected > 0 ns, got {period_ns}")
        fd = int(_LIBC.timerfd_create(_CLOCK_REALTIME, _TFD_NONBLOCK | _TFD_CLOEXEC))
        if fd < 0:
            e = ctypes.get_errno()
            raise TvfError(f"timerfd_create failed: {os.strerror(e)}")
        self.fd = fd
        spec = _Itimerspec(
            _Timespec(period_ns // 1_000_000_000, period_ns % 1_000_000_000),
            _Timespec(first_ns // 1_000_000_000, first_ns % 1_000_000_000),
        )
        if _LIBC.timerfd_settime(fd, _TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
            e = ctypes.get_errno()
            os.close(fd)
            raise TvfError(f"timerfd_settime failed: {os.strerror(e)}")

    def read(self) -> int:
        """Expirations since the last read (0 if none yet)."""
        try:
            data = os.read(self.fd, 8)
        except OSError as e:
            if e.errno == errno.EAGAIN:
                return 0
            raise
        return int.from_bytes(data, "little")

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


async def run_periodic(
    epoch_ns: int,
    period_ns: int,
    first_k: int,
    on_tick: Callable[[int, int], bool],
    stop: asyncio.Event,
) -> None:
    """Call ``on_tick(k, wake_ns)`` for k = first_k, first_k + 1, ... at epoch + k period until it
    returns False or ``stop`` is set. Missed periods are caught up in order (each tick is called;
    the plant and observer stay on the tick grid)."""
    loop = asyncio.get_running_loop()
    k_next = first_k
    done = asyncio.Event()

    def fire(expired: int) -> None:
        nonlocal k_next
        wake = time.time_ns()
        for _ in range(max(1, expired)):
            if stop.is_set() or not on_tick(k_next, wake):
                done.set()
                return
            k_next += 1

    if timerfd_available():
        timer = PeriodicTimer(epoch_ns + first_k * period_ns, period_ns)

        def readable() -> None:
            n = timer.read()
            if n:
                fire(n)

        loop.add_reader(timer.fd, readable)
        try:
            waiter = asyncio.ensure_future(stop.wait())
            finished = asyncio.ensure_future(done.wait())
            await asyncio.wait({waiter, finished}, return_when=asyncio.FIRST_COMPLETED)
            waiter.cancel()
            finished.cancel()
        finally:
            loop.remove_reader(timer.fd)
            timer.close()
        return

    while not stop.is_set() and not done.is_set():  # fallback: asyncio timers (ms resolution)
        due = epoch_ns + k_next * period_ns
        delay = (due - time.time_ns()) / 1e9
        if delay > 0:
            try:
                await asyncio.wait_for(stop.wait(), timeout=delay)
                return
            except TimeoutError:
                pass
        behind = (time.time_ns() - due) // period_ns
        fire(int(behind) + 1)


def percentiles(v: np.ndarray, qs: tuple[float, ...]) -> list[float]:
    """np.percentile(v, qs) (its default, linear method, bit for bit) for a 1-D array without NaN,
    at a sort's cost: np.percentile's own overhead is ~40 us a call on this VM, and the 1 Hz
    statistics run on the real-time tick thread."""
    a = np.sort(v, kind="quicksort")
    n = a.size
    out = []
    for q in qs:
        f = q / 100.0
        virtual = (n - 1) * f  # numpy's index for the linear method
        lo = min(max(int(math.floor(virtual)), 0), n - 1)
        hi = min(lo + 1, n - 1)
        g = virtual - math.floor(virtual)
        if virtual < 0:
            g = 0.0
        elif virtual >= n - 1:
            lo, hi, g = n - 1, n - 1, 0.0
        x0, x1 = float(a[lo]), float(a[hi])
        d = x1 - x0
        out.append(x1 - d * (1.0 - g) if g >= 0.5 else x0 + d * g)  # numpy's _lerp
    return out


# Per-tick samples are kept bounded, so that an hour-long run does not grow (bench/soak.py): the
# newest RECENT_KEEP exactly (the periodic reports' last second), and for the whole run a uniform
# reservoir of RESERVOIR_KEEP (exact while the run is shorter: 82 s at 200 Hz), the extremes exact.
# 16384 samples put a p99 within 0.08 percentile points (one standard error); 131072 took 11 min at 200 Hz to fill, and
# the soak's RSS (verdict against minute 1) grew 1.2 MB per follower-minute until it had.
RECENT_KEEP = 8192  # >= a second of ticks at the fastest --rate (5000 Hz)
RESERVOIR_KEEP = 1 << 14
# TickStats folds its ticks into the series when read (1 Hz) or when this many wait (statistics
# not read for seconds): a second of ticks at the fastest rate, so the reads always come first
FOLD_TICKS = RECENT_KEEP


class Series:
    """One per-tick figure's samples, in bounded memory (see RESERVOIR_KEEP). Iterating, ``len``
    and ``values()`` give the run's kept samples (all of them while fewer than RESERVOIR_KEEP),
    ``tail(n)`` the newest n (n <= RECENT_KEEP), ``[-1]`` the newest; ``max``/``min`` are exact.
    ``extend`` adds a batch at numpy's speed and keeps what the same samples appended one by one
    would (one reservoir draw per sample past RESERVOIR_KEEP, in order), however they are batched."""

    __slots__ = ("_keep", "_recent", "_rng", "count", "max", "min")

    def __init__(self, seed: int = 0) -> None:
        self._keep = array("d")
        self._recent = array("d")
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self.count = 0
        self.max = -math.inf
        self.min = math.inf

    def append(self, x: float) -> None:
        self.count += 1
        if x > self.max:
            self.max = x
        if x < self.min:
            self.min = x
        if self.count <= RESERVOIR_KEEP:
            self._keep.append(x)
        else:  # reservoir sampling: every sample of the run is kept with the same probability
            j = int(self._rng.random() * self.count)
            if j < RESERVOIR_KEEP:
                self._keep[j] = x
        r = self._recent
        r.append(x)
        if len(r) > 2 * RECENT_KEEP:
            del r[: len(r) - RECENT_KEEP]

    def extend(self, xs: np.ndarray) -> None:
        """Append every sample of ``xs`` (float64, in order). The 1 Hz fold of a second of ticks,
        appended one by one, was most of the 2.5-3.5 ms the periodic statistics took on the tick
        thread (at SCHED_FIFO) on this VM."""
        x = np.ascontiguousarray(xs, dtype=np.float64).ravel()
        n = int(x.size)
        if n == 0:
            return
        c0 = self.count
        self.count = c0 + n
        hi, lo = float(np.fmax.reduce(x)), float(np.fmin.reduce(x))  # NaN ignored, as append does
        if hi > self.max:
            self.max = hi
        if lo < self.min:
            self.min = lo
        room = max(0, RESERVOIR_KEEP - c0)
        if room:
            self._keep.frombytes(x[:room].tobytes())
        if n > room:  # count at each later sample: c0 + room + 1, ..., c0 + n
            rest = x[room:]
            counts = np.arange(c0 + room + 1, c0 + n + 1, dtype=np.float64)
            j = (self._rng.random(rest.size) * counts).astype(np.int64)
            hit = j < RESERVOIR_KEEP
            if hit.any():
                idx, val = j[hit][::-1], rest[hit][::-1]
                slot, last = np.unique(idx, return_index=True)  # a slot drawn twice keeps the later
                keep = np.frombuffer(self._keep, dtype=np.float64)
                keep[slot] = val[last]
                del keep
        r = self._recent
        r.frombytes(x[-2 * RECENT_KEEP:].tobytes())
        if len(r) > 2 * RECENT_KEEP:
            del r[: len(r) - RECENT_KEEP]

    def values(self) -> np.ndarray:
        return np.frombuffer(self._keep, dtype=np.float64) if len(self._keep) else np.zeros(0)

    def tail(self, n: int) -> np.ndarray:
        v = np.frombuffer(self._recent, dtype=np.float64) if len(self._recent) else np.zeros(0)
        return v[-n:]

    def __len__(self) -> int:
        return len(self._keep)

    def __iter__(self) -> Iterator[float]:
        return iter(self._keep)

    def __getitem__(self, i: int) -> float:
        if i != -1:
            raise IndexError("Series: only [-1] (the newest sample) is indexable")
        if not self._recent:
            raise IndexError("Series: no samples")
        return self._recent[-1]


class TickStats:
    """Scheduling statistics of one agent. ``record`` is called once per tick.

    lateness = actual start - scheduled time; period = start - previous start; a deadline miss is a
    tick that ended after the next tick's scheduled time (its work spilled into the next period);
    cpu = the tick thread's CPU time over the tick (what the tick costs, unlike its wall-clock busy
    time, which grows with whatever preempts it).
    """

    def __init__(self, period_ns: int) -> None:
        self.period_ns = int(period_ns)
        self._late_us = Series(1)
        self._period_us = Series(2)
        self._busy_us = Series(3)
        self._cpu_us = Series(4)
        self.misses = 0
        self.ticks = 0
        self._last_start: int | None = None
        # the largest lateness of each second of ticks, kept as they complete (tiny: 1 value per s)
        self._per_s = max(1, round(1e9 / self.period_ns))
        self._late_max_s: list[float] = []
        self._late_max_cur = -math.inf
        self._late_n = 0
        # a tick only stores its four stamps; they go into the series when the statistics are read
        # (1 Hz) or FOLD_TICKS have waited: four Series.append a tick cost 4-8 us with cold caches
        self._raw = array("q")

    def record(self, scheduled_ns: int, start_ns: int, end_ns: int, cpu_ns: int | None = None) -> bool:
        """Add one tick; returns True when it missed its deadline."""
        self.ticks += 1
        raw = self._raw
        raw.extend((scheduled_ns, start_ns, end_ns, -1 if cpu_ns is None else cpu_ns))
        if len(raw) >= 4 * FOLD_TICKS:
            self._fold()
        miss = end_ns > scheduled_ns + self.period_ns
        if miss:
            self.misses += 1
        return miss

    def _fold(self) -> None:
        raw = self._raw
        if not raw:
            return
        self._raw = array("q")
        v = np.frombuffer(raw, dtype=np.int64).reshape(-1, 4)
        scheduled, start, end, cpu = v[:, 0], v[:, 1], v[:, 2], v[:, 3]
        cpu = cpu[cpu >= 0]
        if cpu.size:
            self._cpu_us.extend(cpu / 1e3)
        late = (start - scheduled) / 1e3
        self._late_us.extend(late)
        self._per_second_max(late)
        self._busy_us.extend((end - start) / 1e3)
        if self._last_start is not None:
            self._period_us.extend(np.diff(start, prepend=self._last_start) / 1e3)
        elif start.size > 1:
            self._period_us.extend(np.diff(start) / 1e3)
        self._last_start = int(start[-1])

    def _per_second_max(self, late: np.ndarray) -> None:
        """The largest lateness of each completed second of ticks (``_per_s`` ticks)."""
        i = 0
        while i < late.size:
            take = min(self._per_s - self._late_n, late.size - i)
            m = float(np.fmax.reduce(late[i:i + take]))
            if m > self._late_max_cur:
                self._late_max_cur = m
            self._late_n += take
            i += take
            if self._late_n == self._per_s:
                self._late_max_s.append(round(self._late_max_cur / 1e3, 3))
                self._late_max_cur, self._late_n = -math.inf, 0

    @property
    def late_us(self) -> Series:
        self._fold()
        return self._late_us

    @property
    def period_us(self) -> Series:
        self._fold()
        return self._period_us

    @property
    def busy_us(self) -> Series:
        self._fold()
        return self._busy_us

    @property
    def cpu_us(self) -> Series:
        self._fold()
        return self._cpu_us

    def summary(self, recent: int | None = None) -> dict[str, float | int | list[float]]:
        """Percentiles in ms: lateness, |period - nominal| (jitter), busy time; miss count/fraction.
        ``recent``: percentiles over the last that many ticks only (cheap periodic reports); counts
        always cover the whole run."""
        self._fold()

        def tail(a: Series) -> np.ndarray:
            return a.tail(recent) if recent else a.values()

        def pct(v: np.ndarray, qs: tuple[float, ...], scale: float = 1e-3) -> list[float]:
            return [x * scale for x in percentiles(v, qs)] if v.size else [0.0] * len(qs)

        late, busy, cpu = tail(self.late_us), tail(self.busy_us), tail(self.cpu_us)
        nominal = self.period_ns / 1e3
        jit = np.abs(tail(self.period_us) - nominal)
        late_p50, late_p99, late_top = pct(late, (50, 99, 100))
        jit_p50, jit_p99, jit_top = pct(jit, (50, 99, 100))
        busy_p50, busy_p99 = pct(busy, (50, 99))
        cpu_p50, cpu_p99, cpu_top = pct(cpu, (50, 99, 100), 1.0)
        if not recent:  # the maxima exact over the run (the reservoir may have dropped them)
            late_top = self.late_us.max * 1e-3 if self.late_us.count else 0.0
            cpu_top = self.cpu_us.max if self.cpu_us.count else 0.0
            jit_top = (max(self.period_us.max - nominal, nominal - self.period_us.min) * 1e-3
                       if self.period_us.count else 0.0)
        return {
            "ticks": self.ticks,
            "deadline_misses": self.misses,
            "deadline_miss_fraction": self.misses / self.ticks if self.ticks else 0.0,
            "late_p50_ms": late_p50,
            "late_p99_ms": late_p99,
            "late_max_ms": late_top,
            "jitter_p50_ms": jit_p50,
            "jitter_p99_ms": jit_p99,
            "jitter_max_ms": jit_top,
            "busy_p50_ms": busy_p50,
            "busy_p99_ms": busy_p99,
            "cpu_p50_us": cpu_p50,
            "cpu_p99_us": cpu_p99,
            "cpu_max_us": cpu_top,
            "period_ms": self.period_ns / 1e6,
            **({} if recent else {"late_max_ms_per_s": self.late_max_per_s()}),
        }

    def late_max_per_s(self) -> list[float]:
        """The largest lateness (ms) of each second of ticks, in tick order from the first (the
        final statistics carry it: a window whose periodic reports were lost, e.g. a cut link, is
        still accounted for)."""
        self._fold()
        out = list(self._late_max_s)
        if self._late_n:  # the second in progress
            out.append(round(self._late_max_cur / 1e3, 3))
        return out


__all__ = ["RECENT_KEEP", "RESERVOIR_KEEP", "PeriodicTimer", "Series", "TickStats", "percentiles", "run_periodic",
           "timerfd_available"]
