"""A timing measurement spoiled by its host, told from a regression: measured once more.

A networked run on this VM can meet a pause of the whole machine (steal), a stall of every process
at once (a common stall) or a host with no CPU to spare (the VM runs up to 3x slower at some hours,
with no steal to show for it); its figures then fail bounds that hold on every other run. The report
names the run's worst second, whether the host explains it (`worst_window.host_explains`) and
whether the host was saturated in it (`worst_window.saturated`, tvf_mesh.reports.netreport). A test
wrapped here runs once more when, and only when, its first attempt failed and either holds for that
attempt's worst second; the second attempt must pass on its own, so a regression still fails (both
times: a tick that costs too much saturates the second attempt as well), and the first attempt's
failure, worst second and host state are printed."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any


def host_state() -> str:
    """Load average and the CPUs' steal time so far."""
    cpu = Path("/proc/stat").read_text().splitlines()[0].split()
    steal_s = int(cpu[8]) / os.sysconf("SC_CLK_TCK") if len(cpu) > 8 else float("nan")
    return f"load average {Path('/proc/loadavg').read_text().split()[:3]}, steal {steal_s:.1f} s since boot"


def once_more_if_the_host_explains(body: Callable[[Path, dict[str, Any]], None], tmp_path: Path) -> None:
    """``body(workdir, seen)`` runs and checks one attempt, storing its report's ``worst_window`` in
    ``seen`` as soon as it has it."""
    seen: dict[str, Any] = {}
    first = tmp_path / "attempt-1"
    first.mkdir()
    try:
        body(first, seen)
        return
    except AssertionError as e:
        ww = seen.get("worst_window")
        if not (isinstance(ww, dict) and (ww.get("host_explains") or ww.get("saturated"))):
            raise
        why = "the host explains" if ww.get("host_explains") else "spent on a saturated host"
        print(f"attempt 1 failed in a run {why} (worst second {ww}; {host_state()}): {e!r:.2000}; "
              "measuring once more")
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
