"""A timing measurement spoiled by its host, told from a regression: measured once more.

A networked run on this VM can meet a pause of the whole machine (steal), a stall of every process
at once (a common stall) or a host with no CPU to spare (the VM runs up to 3x slower at some hours,
with no steal to show for it); its figures then fail bounds that hold on every other run. The report
names the run's worst second, whether the host explains it (`worst_window.host_explains`) and
whether the host was saturated in it (`worst_window.saturated`, tvf_mesh.reports.netreport). A test
wrapped here runs once more when, and only when, its first attempt failed and either holds for that
attempt's worst second; the second attempt must pass on its own, so a regression still fails (both
times: a tick that costs too much saturates the second attempt as well), and the first attempt's
failure, worst second and host state are printed.

A host that is both slow and saturated for a whole run is another matter: on a day when this VM
runs three times slower, Example 1 at 200 Hz (eight processes; eleven with the lab's router and
queue) needs more CPU than its two cores have, and every attempt that day meets the same host.
Such a run is held to the bounds the product keeps on a saturated host (SlowHost.bound: what
degrades, and by how much at most; the run's own report must name the saturation), and only
when a plain Python loop timed outside the run measured the host slow as well: a regression that
makes the product heavier saturates a host of normal speed, and that run is still held to the
goals."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tvf_mesh.reports.netreport import REFERENCE_LOOP_NS


def host_state() -> str:
    """Load average and the CPUs' steal time so far."""
    cpu = Path("/proc/stat").read_text().splitlines()[0].split()
    steal_s = int(cpu[8]) / os.sysconf("SC_CLK_TCK") if len(cpu) > 8 else float("nan")
    return f"load average {Path('/proc/loadavg').read_text().split()[:3]}, steal {steal_s:.1f} s since boot"


# A plain Python loop of 20 M additions on this VM: ~2 s on a normal day, 1.1-1.5 s at a fast hour,
# 4-6 s at the slow hours whose suites failed on saturation (docs/benchmarks.md). A host this much
# slower than a normal day is slow. (The agents time the same loop in every run: the report's
# host_speed, against the same reference.)
NORMAL_LOOP_S = REFERENCE_LOOP_NS * 20e6 / 1e9  # 2.0 s
SLOW_FACTOR = 1.25
QUIET_FACTOR = 1.1
QUIET_BUSY = 0.8
LOOP_N = 2_000_000


# the loop of docs/benchmarks.md's `loop`, as `python3 -c` runs it: at module level, its names
# globals (a function's locals run it 2.3x faster)
_LOOP = compile(f"s = 0\nfor i in range({LOOP_N}):\n    s += i\n", "<loop>", "exec")


def loop_slowdown() -> float:
    """This host's speed now against a normal day: the best of two runs of 2 M additions, scaled to
    20 M, over NORMAL_LOOP_S (> 1: slower)."""
    best = float("inf")
    for _ in range(2):
        t0 = time.perf_counter()
        exec(_LOOP, {})
        best = min(best, time.perf_counter() - t0)
    return best * (20_000_000 / LOOP_N) / NORMAL_LOOP_S


class SlowHost:
    """Which bounds a networked run is held to: made before the run (its loop is timed then) and
    judged with the run's report. ``slow`` when the host was slow before, during or after the run
    (the loop, outside the run, and the run's own probes, its report's ``host_speed``) AND saturated over it (the report's ``hosts_saturated``: at least 0.9
    of its CPUs busy); ``bound(goal, saturated)`` is then the second. ``why`` says which and why,
    for every assertion message."""

    def __init__(self) -> None:
        self.before = loop_slowdown()
        self.after: float | None = None
        self.slow = False
        self.quiet = False
        self.why = f"host at {self.before:.2f}x a normal day's loop, not judged yet"

    def judge(self, net: dict[str, Any]) -> bool:
        self.after = loop_slowdown()
        # the run's own probes (its report's host_speed: the same loop, timed inside the run by every agent)
        during = max((float(h["vs_reference"]) for h in (net.get("host_speed") or {}).values()), default=0.0)
        slowdown = max(self.before, self.after, during)
        busy = net.get("host_busy") or {}
        means = [float(b["mean"]) for b in busy.values() if isinstance(b, dict) and "mean" in b]
        saturated = bool(net.get("hosts_saturated"))
        self.slow = slowdown >= SLOW_FACTOR and saturated
        # quiet: neither slower than a normal day nor busy (the bounds a loaded host moves most)
        self.quiet = slowdown < QUIET_FACTOR and max(means, default=1.0) < QUIET_BUSY
        self.why = (f"host {self.before:.2f}x / {during:.2f}x / {self.after:.2f}x a normal day's loop (before / during / "
                    "after the run), "
                    f"busy {max(means, default=float('nan')):.3f} over the run, saturated {saturated}: "
                    + ("held to the saturated host's bounds" if self.slow else "held to the goals")
                    + ("" if self.quiet else " (the busy host's where a test says so)") + f"; {host_state()}")
        print(f"slow host? {self.why}")
        return self.slow

    def bound(self, goal: float, saturated: float) -> float:
        return saturated if self.slow else goal

    def unless_busy(self, goal: float, busy: float) -> float:
        """`goal` on a quiet host (QUIET_FACTOR, QUIET_BUSY), else `busy`: for figures that move
        with any load, not only with saturation (a latency's tail)."""
        return goal if self.quiet else busy


def note_windows(seen: dict[str, Any], report: dict[str, Any]) -> None:
    """Keep what once_more_if_the_host_explains judges by: the report's worst second after the start
    and the start-up's own (``worst_window``, ``startup_window``)."""
    seen["worst_window"] = report.get("worst_window")
    seen["startup_window"] = report.get("startup_window")


def _host_part(w: Any) -> str | None:
    """What of the host a window shows (None: nothing; the swarm's own)."""
    if not isinstance(w, dict):
        return None
    return ("the host explains" if w.get("host_explains") else "spent on a saturated host" if w.get("saturated")
            else "spent on a slow host" if w.get("slow_host") else None)


def once_more_if_the_host_explains(body: Callable[[Path, dict[str, Any]], None], tmp_path: Path) -> None:
    """``body(workdir, seen)`` runs and checks one attempt, storing its report's windows in ``seen``
    (note_windows) as soon as it has them. Measured once more when either window shows the host:
    steal or a common stall, saturation, or a slow CPU (the run's own probes)."""
    seen: dict[str, Any] = {}
    first = tmp_path / "attempt-1"
    first.mkdir()
    try:
        body(first, seen)
        return
    except AssertionError as e:
        parts = [(name, w, _host_part(w)) for name, w in (("worst second", seen.get("worst_window")),
                                                          ("start-up", seen.get("startup_window")))]
        shown = [(name, w, why) for name, w, why in parts if why is not None]
        if not shown:
            raise
        name, w, why = shown[0]
        print(f"attempt 1 failed in a run {why} ({name} {w}; {host_state()}): {e!r:.2000}; measuring once more")
    second = tmp_path / "attempt-2"
    second.mkdir()
    body(second, {})


def assert_matches_its_replay(m: dict[str, Any], exact: float) -> None:
    """A linear swarm's error is its replay twin's (the simulator given the run's own sample ages,
    tick by tick), whatever the host did: to `exact` when every tick's ages arrived; when the
    recorder shed telemetry rows (a host far behind), their ticks take the link's usual age and
    the two agree to 5 % only (coverage >= 0.95 is asserted first: a run that lost more is not
    judged by its replay)."""
    cov, ratio = m.get("replay_coverage"), m.get("ratio_to_replay")
    fig = (ratio, cov, m.get("ratio_to_sim"), m.get("worst_window"), m.get("host_busy"), host_state())
    assert isinstance(cov, float) and cov >= 0.95, fig
    assert isinstance(ratio, float) and abs(ratio - 1.0) <= (exact if cov >= 1.0 - 1e-12 else 0.05), fig
