"""Members of a deployment start in any order and at any pace (what compose does to them): a leader
whose wait for its members runs out says whom it started without, and a follower that comes after
the epoch still joins, at the running epoch, and converges. Real processes, one each, on loopback."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ROOT, scenario_and_gains
from tests.hoststall import SlowHost
from tests.integration.test_swarm import _host_state, unique_topology
from tvf_mesh.agents.launch import warm_compiled
from tvf_mesh.agents.runtime import RunSettings
from tvf_mesh.reports.report import tracking_errors
from tvf_mesh.runfile.recording import read_run

pytestmark = pytest.mark.timeout(240)

DURATION = 20.0
LATE_S = 3.0  # follower 3 starts this long after the leader fixed the epoch (its wait of 2 s ran out)


def _tvf(*args: str, log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as f:  # the child keeps its own descriptor
        return subprocess.Popen([sys.executable, "-m", "tvf_mesh.cli", *args], cwd=ROOT, stdout=f,
                                stderr=subprocess.STDOUT)


def _joined(recorder_log: Path, ids: list[int], timeout: float) -> None:
    """Until the recorder has seen the liveliness token of every agent in ``ids``: their sessions are
    up before the leader starts (on a slow host a follower's start-up alone took over the leader's
    2 s wait, and the leader started without 2 and 4 as well as 3)."""
    end = time.monotonic() + timeout
    want = [f"/alive/{i} joined" for i in ids]
    while not all(w in (text := recorder_log.read_text() if recorder_log.exists() else "") for w in want):
        assert time.monotonic() < end, f"the recorder saw no token of some of {ids} within {timeout:g} s: {text[-1500:]}"
        time.sleep(0.1)


def _epoch_fixed(log: Path, timeout: float) -> None:
    end = time.monotonic() + timeout
    while ": epoch " not in log.read_text():
        assert time.monotonic() < end, f"the leader fixed no epoch within {timeout:g} s: {log.read_text()[-1500:]}"
        time.sleep(0.1)


def test_a_leader_that_cannot_wait_says_whom_it_started_without_and_the_late_follower_joins(tmp_path: Path) -> None:
    topo = unique_topology(tmp_path, "example1", "order")
    sc, gains = scenario_and_gains("example1")
    warm_compiled(sc, gains, RunSettings(duration=DURATION))
    out = tmp_path / "run.mcap"
    members = ",".join([*(str(i) for i in sc.graph.followers), "recorder"])
    timed = ("--duration", repr(DURATION))
    host = SlowHost()
    procs = {"recorder": _tvf("record", str(topo), "--out", str(out), log=tmp_path / "recorder.log")}
    for i in sc.graph.followers:
        if i != 3:
            procs[f"follower-{i}"] = _tvf("agent", str(topo), "--id", str(i), *timed, "--wait", "60",
                                          log=tmp_path / f"follower-{i}.log")
    _joined(tmp_path / "recorder.log", [i for i in sc.graph.followers if i != 3], 90.0)
    procs["leader"] = _tvf("leader", str(topo), *timed, "--await", members, "--wait", "2", log=tmp_path / "leader.log")
    _epoch_fixed(tmp_path / "leader.log", 60.0)
    time.sleep(LATE_S)
    procs["follower-3"] = _tvf("agent", str(topo), "--id", "3", *timed, "--wait", "60", log=tmp_path / "follower-3.log")
    try:
        for name, p in procs.items():
            if name != "recorder":
                assert p.wait(timeout=DURATION + 90) == 0, (name, (tmp_path / f"{name}.log").read_text()[-2000:])
    finally:
        procs["recorder"].send_signal(2)  # SIGINT: it finishes the file once the agents' final stats are in
        procs["recorder"].wait(timeout=30)
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    r = subprocess.run([sys.executable, "-m", "tvf_mesh.cli", "report", str(out), "--json"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads(r.stdout)
    host.judge(m)
    # the leader waited its 2 s, bounded, and the report names the member it started without
    assert m["leader_awaited"] == members.split(","), m["leader_awaited"]
    assert [str(x).rsplit("/", 1)[-1] for x in m["leader_started_without"]] == ["3"], m["leader_started_without"]
    assert 1.9 <= float(m["leader_waited_s"]) <= 4.0, (m["leader_waited_s"], _host_state())
    # follower 3 came after t = 0 and joined at the running epoch: its first tick is late in swarm time
    run = read_run(out)
    f3 = run.agents[3]
    assert float(f3.t[0]) >= LATE_S - 1.0, float(f3.t[0])  # t = 0 is 1 s after the epoch is fixed
    assert float(f3.t[-1]) == pytest.approx(DURATION, abs=0.1)
    assert m["agents_with_final_stats"] == [0, 1, 2, 3, 4, 5, 6]
    # ... and the formation, 3 included, converges after it joined
    t, _, e = tracking_errors(run)
    tail = float(np.max(e[t >= DURATION - 3.0]))
    # (a suite run at a slow hour: 1.17 at 87 % busy; a slow host saturated all run converges later)
    assert tail < host.bound(1.0, 2.0), (tail, float(f3.t[0]), host.why)
