"""tvf_mesh.net.ticker: tick statistics (exact, synthetic times) and the periodic scheduler (real event
loop; timing bounds are loose on purpose: this runs on loaded CI machines)."""

from __future__ import annotations

import asyncio
import time

import pytest

from tvf_mesh.errors import TvfError
from tvf_mesh.net import ticker
from tvf_mesh.net.ticker import PeriodicTimer, TickStats, run_periodic, timerfd_available

pytestmark = pytest.mark.timeout(60)

MS = 1_000_000  # ns
PERIOD_NS = 10 * MS


# -- TickStats -----------------------------------------------------------------------------------


def test_tick_stats_fold_their_ticks_when_read_or_when_too_many_wait() -> None:
    """A tick stores its stamps; the series get them when read, or every FOLD_TICKS ticks when
    nothing reads them: the same figures either way, none lost, the per-second maxima in order."""
    n = 2 * ticker.FOLD_TICKS + 37
    per_s = 100  # 10 ms ticks
    read, unread = TickStats(PERIOD_NS), TickStats(PERIOD_NS)
    for k in range(n):
        t = (k * PERIOD_NS, k * PERIOD_NS + (k % 7) * 1_000, k * PERIOD_NS + 2 * MS + k, 50_000 + k)
        assert read.record(*t) is False and unread.record(*t) is False
        if k % 150 == 0:
            read.summary(recent=100)
        assert len(unread._raw) < 4 * ticker.FOLD_TICKS  # bounded while nothing reads it
    for st in (read, unread):
        assert st.cpu_us.count == n and st.late_us.count == n and st.period_us.count == n - 1
        assert st.cpu_us[-1] == 50.0 + (n - 1) / 1e3 and st.late_us.max == 6.0
        assert st.late_max_per_s() == [0.006] * (n // per_s) + [0.006]
    assert read.summary() == unread.summary()


def test_tick_stats_summary_of_synthetic_ticks() -> None:
    st = TickStats(PERIOD_NS)
    # (scheduled, start, end, the tick thread's CPU) in ns
    ticks = [
        (0, 100_000, 2_100_000, 150_000),  # 0.1 ms late, 2 ms busy
        (10 * MS, 10_300_000, 11_300_000, 100_000),  # 0.3 ms late, 1 ms busy
        (20 * MS, 21_000_000, 30_000_000, 400_000),  # ends exactly at the next tick's time: not a miss
        (30 * MS, 35_000_000, 40_000_001, 200_000),  # 1 ns past the next tick's time: a miss
        (40 * MS, 40_000_000, 40_500_000, 120_000),  # on time
    ]
    misses = [st.record(*t) for t in ticks]
    assert misses == [False, False, False, True, False]
    assert st.ticks == 5 and st.misses == 1
    assert list(st.late_us) == [100.0, 300.0, 1000.0, 5000.0, 0.0]
    assert list(st.period_us) == [10200.0, 10700.0, 14000.0, 5000.0]
    assert list(st.busy_us) == pytest.approx([2000.0, 1000.0, 9000.0, 5000.001, 500.0], abs=1e-9)
    s = st.summary()
    assert set(s) == {
        "ticks", "deadline_misses", "deadline_miss_fraction", "late_p50_ms", "late_p99_ms", "late_max_ms",
        "jitter_p50_ms", "jitter_p99_ms", "jitter_max_ms", "busy_p50_ms", "busy_p99_ms", "period_ms",
        "cpu_p50_us", "cpu_p99_us", "cpu_max_us", "late_max_ms_per_s",
    }
    # one second = 100 ticks at 10 ms: the five ticks are one (partial) second
    assert s["late_max_ms_per_s"] == [5.0]
    assert "late_max_ms_per_s" not in st.summary(recent=3)  # periodic reports stay small
    assert s["cpu_p50_us"] == pytest.approx(150.0) and s["cpu_max_us"] == pytest.approx(400.0)
    assert list(st.cpu_us) == [150.0, 100.0, 400.0, 200.0, 120.0]
    assert s["ticks"] == 5
    assert s["deadline_misses"] == 1
    assert s["deadline_miss_fraction"] == 0.2
    assert s["period_ms"] == 10.0
    # lateness [0, 0.1, 0.3, 1, 5] ms (linear-interpolated percentiles)
    assert s["late_p50_ms"] == pytest.approx(0.3, abs=1e-12)
    assert s["late_p99_ms"] == pytest.approx(1.0 + 0.96 * 4.0, abs=1e-12)
    assert s["late_max_ms"] == pytest.approx(5.0, abs=1e-12)
    # jitter |period - 10 ms| = [0.2, 0.7, 4, 5] ms
    assert s["jitter_p50_ms"] == pytest.approx(2.35, abs=1e-12)
    assert s["jitter_p99_ms"] == pytest.approx(4.0 + 0.97 * 1.0, abs=1e-12)
    assert s["jitter_max_ms"] == pytest.approx(5.0, abs=1e-12)
    # busy [0.5, 1, 2, 5.000001, 9] ms
    assert s["busy_p50_ms"] == pytest.approx(2.0, abs=1e-12)
    assert s["busy_p99_ms"] == pytest.approx(5.000001 + 0.96 * (9.0 - 5.000001), abs=1e-12)


def test_tick_stats_empty_and_single() -> None:
    st = TickStats(5 * MS)
    s = st.summary()
    assert s == {
        "ticks": 0, "deadline_misses": 0, "deadline_miss_fraction": 0.0, "late_p50_ms": 0.0,
        "late_p99_ms": 0.0, "late_max_ms": 0.0, "jitter_p50_ms": 0.0, "jitter_p99_ms": 0.0,
        "jitter_max_ms": 0.0, "busy_p50_ms": 0.0, "busy_p99_ms": 0.0, "period_ms": 5.0,
        "cpu_p50_us": 0.0, "cpu_p99_us": 0.0, "cpu_max_us": 0.0, "late_max_ms_per_s": [],
    }
    assert st.record(1_000 * MS, 1_000 * MS + 20 * MS, 1_000 * MS + 21 * MS) is True  # started after its deadline
    s = st.summary()
    assert s["ticks"] == 1 and s["deadline_misses"] == 1 and s["deadline_miss_fraction"] == 1.0
    assert s["late_p50_ms"] == 20.0 and s["late_max_ms"] == 20.0
    assert s["busy_p50_ms"] == 1.0
    assert s["jitter_max_ms"] == 0.0  # no period yet
    assert len(st.period_us) == 0
    # per second: 200 ticks at 5 ms each; the 201st opens the second second
    for k in range(1, 201):
        st.record(1_000 * MS + k * 5 * MS, 1_000 * MS + k * 5 * MS + (7 * MS if k == 150 else 0), 1_000 * MS + k * 5 * MS + MS)
    assert st.summary()["late_max_ms_per_s"] == [20.0, 0.0]
    st2 = TickStats(5 * MS)
    for k in range(400):
        st2.record(k * 5 * MS, k * 5 * MS + (3 * MS if k == 250 else 0), k * 5 * MS + MS)
    assert st2.summary()["late_max_ms_per_s"] == [0.0, 3.0]


def test_tick_stats_all_ticks_miss_fraction() -> None:
    st = TickStats(PERIOD_NS)
    for k in range(8):
        sched = k * PERIOD_NS
        end = sched + (PERIOD_NS + 1 if k % 4 == 0 else PERIOD_NS // 2)
        st.record(sched, sched, end)
    s = st.summary()
    assert s["deadline_misses"] == 2
    assert s["deadline_miss_fraction"] == 0.25
    assert s["jitter_max_ms"] == 0.0  # perfectly periodic starts
    assert s["late_max_ms"] == 0.0


# -- PeriodicTimer -------------------------------------------------------------------------------


@pytest.mark.parametrize("period", [0, -1, -10 * MS])
def test_periodic_timer_rejects_non_positive_period(period: int) -> None:
    assert timerfd_available()  # Linux CI: the timerfd path is the one in use
    with pytest.raises(TvfError, match=rf"tick period: expected > 0 ns, got {period}"):
        PeriodicTimer(time.time_ns(), period)


def test_periodic_timer_counts_expirations() -> None:
    period = 2 * MS
    first = time.time_ns() + 20 * MS
    timer = PeriodicTimer(first, period)

    def due(t_ns: int) -> int:  # expirations by t_ns
        return 0 if t_ns < first else (t_ns - first) // period + 1

    try:
        before = time.time_ns()
        n0 = timer.read()  # nonblocking: 0 unless this process stalled for 20 ms
        assert n0 <= due(time.time_ns())
        assert n0 == 0 or due(before) >= n0 - 1
        time.sleep(0.05)
        before = time.time_ns()
        n = timer.read()
        after = time.time_ns()
        assert n0 + n >= 10  # >= (50 - 20) / 2 periods have passed, loosely
        assert due(before) - 1 <= n0 + n <= due(after)
    finally:
        timer.close()
    assert timer.fd == -1
    timer.close()  # idempotent


# -- run_periodic --------------------------------------------------------------------------------


class Recorder:
    def __init__(self, epoch_ns: int, period_ns: int, stop_after: int | None = None) -> None:
        self.epoch_ns = epoch_ns
        self.period_ns = period_ns
        self.stop_after = stop_after
        self.ks: list[int] = []
        self.wakes: list[int] = []
        self.calls_ns: list[int] = []

    def __call__(self, k: int, wake_ns: int) -> bool:
        self.ks.append(k)
        self.wakes.append(wake_ns)
        self.calls_ns.append(time.time_ns())
        return self.stop_after is None or len(self.ks) < self.stop_after

    def check_schedule(self, first_k: int) -> None:
        assert self.ks == list(range(first_k, first_k + len(self.ks)))
        for k, wake, call in zip(self.ks, self.wakes, self.calls_ns, strict=True):
            scheduled = self.epoch_ns + k * self.period_ns
            assert wake >= scheduled - 100_000, (k, wake - scheduled)
            assert call >= scheduled - 100_000, (k, call - scheduled)


def _grid() -> tuple[int, int]:
    """An epoch in the past and the first k whose tick is one to two periods ahead."""
    now = time.time_ns()
    epoch = (now // PERIOD_NS) * PERIOD_NS - 1000 * PERIOD_NS
    first_k = (now - epoch) // PERIOD_NS + 2
    return epoch, first_k


@pytest.fixture(params=["timerfd", "fallback"])
def scheduler(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    if request.param == "fallback":
        monkeypatch.setattr(ticker, "timerfd_available", lambda: False)
    else:
        assert timerfd_available()
    return str(request.param)


async def test_run_periodic_ticks_at_100hz_until_stop(scheduler: str) -> None:
    epoch, first_k = _grid()
    rec = Recorder(epoch, PERIOD_NS)
    stop = asyncio.Event()
    set_ns: list[int] = []

    def set_stop() -> None:
        set_ns.append(time.time_ns())
        stop.set()

    asyncio.get_running_loop().call_later(0.3, set_stop)
    await asyncio.wait_for(run_periodic(epoch, PERIOD_NS, first_k, rec, stop), timeout=10)
    returned_ns = time.time_ns()
    assert stop.is_set()

    def due(t_ns: int) -> int:  # ticks due by t_ns
        return max(0, (t_ns - epoch) // PERIOD_NS - first_k + 1)

    count = len(rec.ks)
    # 0.3 s at 100 Hz, the first tick 1-2 periods in: 28-30 ticks on an idle machine. The upper end
    # is bounded by the clock (a late stop on a loaded machine means more ticks, all of them due).
    assert count >= 20, count
    assert due(set_ns[0]) - 2 <= count <= due(set_ns[0] + 100_000) <= due(returned_ns), (count, set_ns, returned_ns)
    assert all(c <= set_ns[0] for c in rec.calls_ns)  # no tick after the stop
    if set_ns[0] - (epoch + first_k * PERIOD_NS) < 300 * MS:
        assert count <= 31, count
    rec.check_schedule(first_k)
    n = len(rec.ks)
    await asyncio.sleep(0.05)
    assert len(rec.ks) == n  # nothing fires after run_periodic returned


async def test_run_periodic_stops_when_on_tick_returns_false(scheduler: str) -> None:
    epoch, first_k = _grid()
    rec = Recorder(epoch, PERIOD_NS, stop_after=5)
    stop = asyncio.Event()
    t0 = time.monotonic()
    await asyncio.wait_for(run_periodic(epoch, PERIOD_NS, first_k, rec, stop), timeout=10)
    assert not stop.is_set()
    assert len(rec.ks) == 5
    assert rec.ks == [first_k + j for j in range(5)]
    rec.check_schedule(first_k)
    assert time.monotonic() - t0 < 5.0
    await asyncio.sleep(0.05)
    assert len(rec.ks) == 5


async def test_run_periodic_stop_set_inside_a_tick(scheduler: str) -> None:
    epoch, first_k = _grid()
    stop = asyncio.Event()
    ks: list[int] = []

    def on_tick(k: int, wake_ns: int) -> bool:
        ks.append(k)
        if len(ks) == 3:
            stop.set()
        return True

    await asyncio.wait_for(run_periodic(epoch, PERIOD_NS, first_k, on_tick, stop), timeout=10)
    assert ks == [first_k, first_k + 1, first_k + 2]
    await asyncio.sleep(0.05)
    assert len(ks) == 3


async def test_run_periodic_with_stop_already_set_never_ticks(scheduler: str) -> None:
    epoch, first_k = _grid()
    rec = Recorder(epoch, PERIOD_NS)
    stop = asyncio.Event()
    stop.set()
    await asyncio.wait_for(run_periodic(epoch, PERIOD_NS, first_k, rec, stop), timeout=10)
    await asyncio.sleep(0.05)
    assert rec.ks == []


async def test_run_periodic_catches_up_missed_ticks_in_order() -> None:
    # the first tick is 5 periods in the past: the timer reports them at once, each is called
    now = time.time_ns()
    epoch = now - 5 * PERIOD_NS - PERIOD_NS // 2
    rec = Recorder(epoch, PERIOD_NS, stop_after=8)
    stop = asyncio.Event()
    await asyncio.wait_for(run_periodic(epoch, PERIOD_NS, 0, rec, stop), timeout=10)
    assert rec.ks == list(range(8))
    rec.check_schedule(0)
    # ticks 0..5 were all due at the first wake-up and share its wake time
    assert len(set(rec.wakes[:6])) == 1


async def test_run_periodic_stop_set_during_a_catch_up_burst(scheduler: str) -> None:
    # six ticks are due at the first wake-up; the third sets stop: the rest of the burst is dropped
    epoch = time.time_ns() - 5 * PERIOD_NS - PERIOD_NS // 2
    stop = asyncio.Event()
    ks: list[int] = []

    def on_tick(k: int, wake_ns: int) -> bool:
        ks.append(k)
        if k == 2:
            stop.set()
        return True

    await asyncio.wait_for(run_periodic(epoch, PERIOD_NS, 0, on_tick, stop), timeout=10)
    await asyncio.sleep(0.03)
    assert ks == [0, 1, 2]


async def test_run_periodic_false_during_a_catch_up_burst(scheduler: str) -> None:
    epoch = time.time_ns() - 5 * PERIOD_NS - PERIOD_NS // 2
    rec = Recorder(epoch, PERIOD_NS, stop_after=2)
    stop = asyncio.Event()
    await asyncio.wait_for(run_periodic(epoch, PERIOD_NS, 0, rec, stop), timeout=10)
    await asyncio.sleep(0.03)
    assert rec.ks == [0, 1]
    assert rec.wakes[0] == rec.wakes[1]


def test_series_is_bounded_exact_at_the_extremes_and_unbiased_in_between() -> None:
    """An hour at 200 Hz must not grow (bench/soak.py): past RESERVOIR_KEEP samples a uniform
    reservoir stands for the run; the newest RECENT_KEEP and the extremes stay exact."""
    import numpy as np

    from tvf_mesh.net.ticker import RECENT_KEEP, RESERVOIR_KEEP, Series

    s = Series(7)
    n = 3 * RESERVOIR_KEEP
    rng = np.random.default_rng(1)
    xs = rng.normal(size=n)
    for x in xs:
        s.append(float(x))
    assert s.count == n and len(s) == RESERVOIR_KEEP
    assert s.max == xs.max() and s.min == xs.min() and s[-1] == xs[-1]
    np.testing.assert_array_equal(s.tail(RECENT_KEEP), xs[-RECENT_KEEP:])
    assert len(s._recent) <= 2 * RECENT_KEEP
    # the reservoir's percentile is the run's to within its sampling error: the run's rank of the
    # estimate within 4 standard errors of q (for 16384 kept: 0.31 percentile points at p99)
    for q in (50, 99):
        p = q / 100.0
        rank = float(np.mean(xs <= np.percentile(s.values(), q)))
        assert abs(rank - p) < 4.0 * np.sqrt(p * (1.0 - p) / RESERVOIR_KEEP), (q, rank)


def test_series_extend_keeps_what_appending_one_by_one_keeps_however_batched() -> None:
    """TickStats and InLinks fold a second of samples with one ``extend`` (the 1 Hz fold appended
    one by one cost 2.5-3.5 ms of the real-time tick thread); the kept samples, the reservoir's
    draws past RESERVOIR_KEEP included, must not depend on how the samples were batched."""
    import numpy as np

    from tvf_mesh.net.ticker import RECENT_KEEP, RESERVOIR_KEEP, Series

    rng = np.random.default_rng(3)
    xs = rng.normal(size=3 * RESERVOIR_KEEP + 17)
    one, batched = Series(5), Series(5)
    for x in xs:
        one.append(float(x))
    i = 0
    while i < xs.size:  # batches of 0 to 3000, across the reservoir's edge
        n = int(rng.integers(0, 3000))
        batched.extend(xs[i:i + n])
        i += n
    assert batched.count == one.count == xs.size
    assert (batched.max, batched.min, batched[-1]) == (one.max, one.min, one[-1])
    np.testing.assert_array_equal(batched.values(), one.values())
    np.testing.assert_array_equal(batched.tail(RECENT_KEEP), one.tail(RECENT_KEEP))
    assert len(batched._recent) <= 2 * RECENT_KEEP
    # more replacements happened than a batch holds: a slot drawn twice in one batch kept the later
    assert not np.array_equal(batched.values(), xs[:RESERVOIR_KEEP])
