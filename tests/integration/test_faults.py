"""Faults on real processes (issue 5, first of them): the recorder killed with SIGKILL mid-run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ROOT
from tests.integration.test_swarm import unique_topology
from tvf_mesh.recording import read_run

pytestmark = pytest.mark.timeout(240)


def _recorder_pid(out: Path, deadline: float) -> int:
    while time.monotonic() < deadline:
        r = subprocess.run(["pgrep", "-f", f"tvf_mesh.cli record .*--out {out}"], capture_output=True, text=True)
        pids = [int(x) for x in r.stdout.split()]
        if pids:
            return pids[0]
        time.sleep(0.1)
    raise AssertionError(f"no recorder process for {out}")


def test_recorder_sigkill_keeps_everything_but_the_last_flush_interval(tmp_path: Path) -> None:
    topo = unique_topology(tmp_path, "example1", "kill")
    out = tmp_path / "run.mcap"
    swarm = subprocess.Popen(
        [sys.executable, "-m", "tvf_mesh.cli", "swarm", str(topo), "--duration", "12", "--out", str(out)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        pid = _recorder_pid(out, time.monotonic() + 60)
        # let the run reach steady recording: the epoch is out and samples flow
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60 and (not out.exists() or out.stat().st_size < 2_000_000):
            time.sleep(0.1)
        kill_ns = time.time_ns()
        os.kill(pid, signal.SIGKILL)
        _, err = swarm.communicate(timeout=120)
    finally:
        if swarm.poll() is None:
            swarm.kill()
    # the launcher reports the recorder's death and fails; the followers ran to the end
    assert swarm.returncode != 0
    assert "recorder (exit -9)" in err, err[-2000:]
    run = read_run(out)
    assert run.truncated and run.problems
    assert sorted(run.observers) == [0, 1, 2, 3, 4, 5, 6]
    lags: list[float] = []
    for aid, obs in run.observers.items():
        seq = np.asarray(obs.fields["seq"], dtype=np.int64)
        # nothing missing in what was kept: a contiguous run of sequence numbers
        assert seq.size > 200 and np.array_equal(np.diff(np.sort(seq)), np.ones(seq.size - 1)), aid
        # and it reaches to within one flush interval (1 s) of the kill: every sample the recorder
        # received more than 1 s before it died is in the file
        lag_s = (kill_ns - int(obs.log_time_ns.max())) / 1e9
        assert 0.0 <= lag_s <= 1.1, (aid, lag_s)
        lags.append(lag_s)
    print(f"recorder SIGKILL: newest sample kept {min(lags):.3f}-{max(lags):.3f} s before the kill; "
          f"{sum(o.log_time_ns.size for o in run.observers.values())} observer samples recovered")
