"""Faults injected into real processes (issue 5): SIGKILL of the recorder and of a follower, each
restarted by the launcher's supervisor (``tvf swarm --restart``)."""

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
from tests.integration.test_swarm import tvf, unique_topology
from tvf_mesh.netreport import network_metrics
from tvf_mesh.recording import part_paths, read_run
from tvf_mesh.report import tracking_errors

pytestmark = pytest.mark.timeout(240)


def _pid(pattern: str, deadline: float) -> int:
    while time.monotonic() < deadline:
        r = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True)
        pids = [int(x) for x in r.stdout.split()]
        if pids:
            return pids[0]
        time.sleep(0.1)
    raise AssertionError(f"no process matching {pattern!r}")


def _swarm(topo: Path, out: Path, duration: float, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "tvf_mesh.cli", "swarm", str(topo), "--duration", repr(duration), "--out", str(out),
         *extra], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def test_recorder_sigkill_keeps_everything_but_the_last_flush_interval(tmp_path: Path) -> None:
    """SIGKILL the recorder mid-run: every sample it received more than a flush interval (1 s)
    before the kill is in its truncated file, contiguous by sequence numbers; the supervisor starts
    a new recorder, which writes the run's next part; read_run merges both and `tvf recover` turns
    them into one finished file."""
    topo = unique_topology(tmp_path, "example1", "kill")
    out = tmp_path / "run.mcap"
    swarm = _swarm(topo, out, 16.0, "--restart", "1")
    try:
        pid = _pid(f"tvf_mesh.cli record .*--out {out}", time.monotonic() + 60)
        # let the run reach steady recording: the epoch is out and samples flow
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60 and (not out.exists() or out.stat().st_size < 2_000_000):
            time.sleep(0.1)
        kill_ns = time.time_ns()
        os.kill(pid, signal.SIGKILL)
        stdout, err = swarm.communicate(timeout=120)
    finally:
        if swarm.poll() is None:
            swarm.kill()
    # the supervisor restarted the recorder; the agents never noticed
    assert swarm.returncode == 0, err[-2000:]
    assert "recorder died 1 time(s) (exit -9) and was restarted" in stdout, stdout[-2000:]
    first = read_run(out, parts=False)
    assert first.truncated and first.problems
    assert sorted(first.observers) == [0, 1, 2, 3, 4, 5, 6]
    lags: list[float] = []
    for aid, obs in first.observers.items():
        seq = np.asarray(obs.fields["seq"], dtype=np.int64)
        # nothing missing in what was kept: a contiguous run of sequence numbers
        assert seq.size > 200 and np.array_equal(np.diff(np.sort(seq)), np.ones(seq.size - 1)), aid
        # and it reaches to within one flush interval (1 s) of the kill: every sample the recorder
        # received more than 1 s before it died is in the file
        lag_s = (kill_ns - int(obs.log_time_ns.max())) / 1e9
        assert 0.0 <= lag_s <= 1.1, (aid, lag_s)
        lags.append(lag_s)
    # the restarted recorder wrote part 1 of the same run (the first file is never overwritten)
    parts = part_paths(out)
    assert [q.name for q in parts] == ["run.part1.mcap"]
    run = read_run(out)
    assert run.parts == tuple(parts) and run.manifest["part"] == {"index": 0, "run_file": "run.mcap"}
    gaps: list[float] = []
    for aid, obs in run.observers.items():
        seq = np.sort(np.asarray(obs.fields["seq"], dtype=np.int64))
        # part 1 picks up each stream where the recording resumed, up to the last sample sent
        assert seq[0] == 0 and seq.size > first.observers[aid].log_time_ns.size + 200, aid
        gaps.append(float(np.max(np.diff(np.sort(obs.log_time_ns)))) / 1e9)
    downtime = max(gaps)
    assert downtime < 10.0
    # the final statistics of every agent are in part 1: the report's accounting works on the merge
    net = network_metrics(run)
    assert net["agents_with_final_stats"] == [0, 1, 2, 3, 4, 5, 6]
    assert net["observer_delivery_min"] == 1.0
    lost = net["messages_sent"] - net["messages_recorded"]
    # what was not recorded is what was sent while no recorder ran (200 Hz x 7 senders + telemetry)
    assert 0 < lost < (downtime + 1.5) * 7 * (200 + 50 + 1), (lost, downtime)
    # tvf recover: one finished file with every message of both
    rec = tvf("recover", str(out), "--json")
    assert rec.returncode == 0, rec.stderr
    fixed = read_run(tmp_path / "run.recovered.mcap", parts=False)
    assert not fixed.truncated and sum(fixed.counts.values()) == sum(run.counts.values())
    assert fixed.manifest["recovered_from"] == ["run.mcap", "run.part1.mcap"]
    print(f"recorder SIGKILL: newest sample kept {min(lags):.3f}-{max(lags):.3f} s before the kill; "
          f"{sum(o.log_time_ns.size for o in first.observers.values())} observer samples in the first file; "
          f"recorder down {downtime:.2f} s ({lost} messages sent meanwhile, not recorded); "
          f"{sum(fixed.counts.values())} messages in the recovered file")


def test_follower_sigkill_restart_rejoins_and_recovers(tmp_path: Path) -> None:
    """SIGKILL follower 3 mid-run; the supervisor restarts it. It rejoins (its in- and
    out-neighbours see a new incarnation, not loss), takes its plant over from the state file,
    re-initialises its observer from its own measurement, and the swarm is back within the
    Example 1 steady-state bound (0.6) within 15 s; the other followers never stop ticking."""
    topo = unique_topology(tmp_path, "example1", "fkill")
    out = tmp_path / "run.mcap"
    swarm = _swarm(topo, out, 30.0, "--restart", "1")
    log3 = tmp_path / "run.logs" / "follower-3.log"
    try:
        pid = _pid(f"tvf_mesh.cli agent {topo} --id 3 ", time.monotonic() + 90)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 90 and (not log3.exists() or "first tick" not in log3.read_text()):
            time.sleep(0.1)
        time.sleep(9.0)  # about t = 8 s of swarm time: the formation has converged
        os.kill(pid, signal.SIGKILL)
        stdout, err = swarm.communicate(timeout=150)
    finally:
        if swarm.poll() is None:
            swarm.kill()
    assert swarm.returncode == 0, err[-2000:]
    assert "follower-3 died 1 time(s) (exit -9) and was restarted" in stdout, stdout[-2000:]
    text = log3.read_text()
    assert "rejoining at t = " in text and "observer re-initialised from the own measurement" in text, text[-2000:]
    run = read_run(out)
    tel3 = run.agents[3]
    assert np.unique(tel3.get("inc")).size == 2  # two incarnations of follower 3
    d = np.diff(tel3.t)
    down_from, down_to = float(tel3.t[np.argmax(d)]), float(tel3.t[np.argmax(d) + 1])
    downtime = down_to - down_from
    assert 5.0 < down_from < 12.0 and 0.5 < downtime < 8.0, (down_from, downtime)
    # the others never stopped ticking: telemetry every 20 ms throughout
    for aid in (1, 2, 4, 5, 6):
        assert float(np.max(np.diff(run.agents[aid].t))) < 0.05, aid
    # 3's out-neighbours (1 and 6) saw a restart, not loss; everything sent was recorded
    net = network_metrics(run)
    from3 = {ln["dst"]: ln for ln in net["links"] if ln["src"] == 3}
    assert sorted(from3) == [1, 6]
    for ln in from3.values():
        assert ln["restarts"] == 1 and ln["lost"] == 0 and ln["delivery"] == 1.0, ln
    assert net["observer_delivery_min"] == 1.0 and net["recorded_fraction"] >= 0.999
    # recovery: the swarm's error after the rejoin falls back under the steady-state bound
    t, _, mx = tracking_errors(run)
    before = float(mx[(t > down_from - 1.0) & (t < down_from)].max())
    after = (t > down_to) & (mx > 0.6)
    back_s = float(t[after].max() - down_to) if after.any() else 0.0
    assert back_s < 15.0, back_s
    tail = float(mx[t > t.max() - 5.0].max())
    assert tail < 0.6, tail
    print(f"follower SIGKILL: down {downtime:.2f} s (t = {down_from:.2f} -> {down_to:.2f} s); error before "
          f"{before:.3f}, peak {float(mx[t > down_from].max()):.1f}, back under 0.6 {back_s:.1f} s after the rejoin, "
          f"{tail:.3f} over the last 5 s; others' telemetry gap max "
          f"{max(float(np.max(np.diff(run.agents[a].t))) for a in (1, 2, 4, 5, 6)) * 1e3:.0f} ms")
