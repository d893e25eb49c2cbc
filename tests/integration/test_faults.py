"""Faults injected into real processes (issue 5): SIGKILL of the recorder and of a follower, each
restarted by the launcher's supervisor (``tvf swarm --restart``), the leader frozen, a clock skew,
and a full disk."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from tests.conftest import ROOT
from tests.hoststall import SlowHost
from tests.integration.test_swarm import _host_state, tvf, unique_topology
from tvf_mesh.agents.recorder import QUEUE_CAP
from tvf_mesh.reports.netreport import agent_stalls, common_stalls, network_metrics
from tvf_mesh.reports.report import formation_states, tracking_errors
from tvf_mesh.runfile.recording import RunData, part_paths, read_run

pytestmark = pytest.mark.timeout(240)


def _pid(pattern: str, deadline: float) -> int:
    while time.monotonic() < deadline:
        r = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True)
        pids = [int(x) for x in r.stdout.split()]
        if pids:
            return pids[0]
        time.sleep(0.1)
    raise AssertionError(f"no process matching {pattern!r}")


# A pause of the whole host (every process stopped at once: 15-165 ms seen on this VM, unaccounted as
# steal, docs/benchmarks.md) lifts Example 1's error for a moment whatever the fault under test:
# every agent stopped 75, 120, 160 ms took it from 0.12 to 0.56, 0.82, 0.96, back under 0.6 within
# 0.5 s. One process not scheduled does the same: a follower SIGSTOPped 160 ms took it from 0.24 to
# 0.78, back within 0.5 s (a CI run's lab cut failed on a tail of 0.622, followers 74-91 ms late).
# So the recovery criteria leave out STALL_EXCUSE_S after each common stall and after each stall of a
# single agent of AGENT_STALL_MS or more that the report finds (tvf_mesh.reports.netreport), and
# fail if there are more than MAX_EXCUSED common or MAX_AGENT_EXCUSED single ones or one is longer
# than MAX_EXCUSED_MS: that would be the swarm's own problem, not a passing pause.
STALL_EXCUSE_S = 1.0
MAX_EXCUSED = 3
MAX_AGENT_EXCUSED = 6
AGENT_STALL_MS = 60.0
MAX_EXCUSED_MS = 250.0


def excused(run: RunData, t: np.ndarray, since: float) -> np.ndarray:
    """Samples of ``t`` within STALL_EXCUSE_S after a common stall, or a single agent's stall of
    AGENT_STALL_MS or more, that ended after ``since``."""
    stalls = [x for x in common_stalls(run) if x["to_t"] > since]
    single = [x for x in agent_stalls(run, AGENT_STALL_MS) if x["to_t"] > since]
    assert len(stalls) <= MAX_EXCUSED and all(x["ms"] <= MAX_EXCUSED_MS for x in stalls), (since, stalls)
    assert len(single) <= MAX_AGENT_EXCUSED and all(x["ms"] <= MAX_EXCUSED_MS for x in single), (since, single)
    skip = np.zeros(t.shape, dtype=bool)
    for x in stalls + single:
        skip |= (t >= x["from_t"]) & (t <= x["to_t"] + STALL_EXCUSE_S)
    if stalls or single:
        print(f"excused {STALL_EXCUSE_S:g} s after each common stall (every agent behind at once): "
              + (", ".join(f"t = {x['from_t']:.2f} s, {x['ms']:.0f} ms" for x in stalls) or "none")
              + f"; and after each agent's own stall of {AGENT_STALL_MS:g} ms or more: "
              + (", ".join(f"{int(x['id'])} at t = {x['from_t']:.2f} s, {x['ms']:.0f} ms" for x in single) or "none")
              + f"; {skip.mean() * 100:.1f} % of the samples")
    return skip


def _recovery(
    t: np.ndarray, err: np.ndarray, since: float, bound: float = 0.6, skip: np.ndarray | None = None,
) -> tuple[float, float]:
    """(seconds after ``since`` until the error stays under bound, max error over the last 5 s),
    leaving out the samples ``skip`` marks (see ``excused``)."""
    keep = np.ones(t.shape, dtype=bool) if skip is None else ~skip
    above = (t > since) & (err > bound) & keep
    window = t > t.max() - 5.0
    last = window & keep
    # excuses may not hide the tail: at least half of it is held to the bound
    assert last.sum() >= 0.5 * window.sum(), (int(last.sum()), int(window.sum()))
    return (float(t[above].max() - since) if above.any() else 0.0), float(err[last].max())


def _swarm(topo: Path, out: Path, duration: float, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "tvf_mesh.cli", "swarm", str(topo), "--duration", repr(duration), "--out", str(out),
         *extra], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def test_recorder_sigkill_keeps_everything_but_the_last_flush_interval(tmp_path: Path) -> None:
    """SIGKILL the recorder mid-run: every sample it received more than its lag bound (1 s; it
    flushes every 0.1 s) before the kill is in its truncated file, contiguous by sequence numbers; the supervisor starts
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
        # and it reaches to within the lag bound (1 s) of the kill: every sample the recorder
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


def _newest_on_disk_ns(path: Path) -> tuple[int, int]:
    """(newest log_time, messages) of the agents' messages in a truncated MCAP file, read with the
    plain mcap stream reader (the recorder's own statistics, stamped when written, left out)."""
    newest, n = 0, 0
    own: set[int] = set()
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, emit_chunks=True).records:
                inner = breakup_chunk(rec) if isinstance(rec, Chunk) else [rec]
                for m in inner:
                    if isinstance(m, Channel) and m.topic.endswith("/recorder"):
                        own.add(m.id)
                    elif isinstance(m, Message) and m.channel_id not in own:
                        newest, n = max(newest, m.log_time), n + 1
        except Exception:  # the file ends mid-record: everything before it was read
            pass
    return newest, n


@pytest.mark.parametrize(("base", "duration", "kill_at", "extra"),
                         [("example1", 38.0, 30.0, ()), ("example2", 34.0, 26.0, ("--per-process", "2"))])
def test_recorder_sigkill_late_in_the_run_loses_at_most_its_lag_bound(
    tmp_path: Path, base: str, duration: float, kill_at: float, extra: tuple[str, ...],
) -> None:
    """SIGKILL the recorder late in the run (t >= kill_at, after the epoch), with every agent still
    sending: the killed file's newest message, read with mcap's own stream reader, is at most 1.5 s
    older than the kill (the recorder flushes every 0.1 s and stays within its 1 s lag bound: at the
    normal policy it once fell 23 s behind over a 30 s run). The report of the whole run (both
    parts) says the recorder's worst lag stayed within 1 s.

    Example 2 runs two followers per process (7 processes): with one each (12) it saturates a 2-core
    host (busy 0.92-0.96, the recorder 1.6-6.5 s behind), two per process ran it at 0.65-0.69 busy
    with the recorder 0.22-0.24 s behind (2026-12-22). Until then the 12-process run was held only to
    an honest degradation: a loss no larger than the recorder's own last lag figure said, a lag over
    the bound logged and printed as a WARNING by the report."""
    topo = unique_topology(tmp_path, base, "latekill")
    out = tmp_path / "run.mcap"
    log = tmp_path / "run.logs" / "recorder.log"
    host = SlowHost()
    swarm = _swarm(topo, out, duration, "--restart", "1", *extra)
    try:
        pid = _pid(f"tvf_mesh.cli record .*--out {out}", time.monotonic() + 90)
        deadline = time.monotonic() + 120
        epoch_ns = None
        while epoch_ns is None and time.monotonic() < deadline:
            text = log.read_text() if log.exists() else ""
            found = [ln.split("recorder: epoch ", 1)[1].split()[0] for ln in text.splitlines() if "recorder: epoch " in ln]
            epoch_ns = int(found[0]) if found else None
            time.sleep(0.2)
        assert epoch_ns is not None, f"no epoch in {log}"
        while time.time_ns() < epoch_ns + int(kill_at * 1e9):
            time.sleep(0.05)
        kill_ns = time.time_ns()
        os.kill(pid, signal.SIGKILL)
        newest_ns, n = _newest_on_disk_ns(out)  # before the restarted recorder writes anything
        stdout, err = swarm.communicate(timeout=150)
    finally:
        if swarm.poll() is None:
            swarm.kill()
    assert swarm.returncode == 0, err[-2000:]
    report = json.loads(out.with_suffix(".report.json").read_text())
    host.judge(report)
    state = f"{host.why}; common stalls {report.get('common_stalls')}"
    lost_s = (kill_ns - newest_ns) / 1e9
    first = read_run(out, parts=False)
    assert first.truncated and first.recorder
    said = max(float(r["lag_max_s"]) for r in first.recorder[-2:])  # its last figures before the kill
    lag = report.get("recorder_lag_max_s")
    figures = (f"{base} {' '.join(extra)}: host busy {report.get('host_busy')}, {report.get('processes')} processes; "
               f"newest message on disk {lost_s:.3f} s before the kill ({n} messages); recorder lag "
               f"max {lag} s (bound 1.0), last said {said:.2f} s, queue max {report.get('recorder_queue_max')}, "
               f"{report.get('recorder_cost_us')} us per message, dropped {report.get('recorder_dropped')}; {state}")
    assert n > 1000 and 0.0 <= lost_s <= 1.5, figures
    assert lag is not None and report.get("recorder_queue_max", 0) <= QUEUE_CAP + 100, figures  # + stats
    # drops are allowed (counted, logged, reported): they are how the bound holds on a busy day. A
    # slow host saturated all run starves even the real-time recorder at times (a suite run at loop 6 s:
    # 2.03 and 3.22 s, with the newest message on disk 0.18-0.19 s before the kill): held to 4 s
    # there, and the report must say it fell behind whenever it did
    assert lag <= host.bound(1.0, 4.0), figures
    assert ("WARNING: the recorder fell behind" in stdout) is (lag > 1.0), figures
    print(f"{base} recorder SIGKILL at t = {kill_at:g} s: newest message on disk {lost_s:.3f} s before the kill; "
          f"recorder lag max {lag:.3f} s, cost {report.get('recorder_cost_us')} us per message, "
          f"CPU {report.get('recorder_cpu_share')} of a core; {_host_state()}")


def test_follower_restart_leader_loss_and_clock_skew_in_one_run(tmp_path: Path) -> None:
    """Three faults in one 40 s Example 1 run (one run instead of three keeps the suite short):

    1. follower 3 killed with SIGKILL at t ~ 8 s, restarted by the supervisor: it rejoins (its
       out-neighbours see a new incarnation, not loss), takes its plant over from the state file,
       starts its observer from its own measurement, and the swarm is back under the Example 1
       steady-state bound (0.6) within 15 s (before phase 2); the others never stop ticking;
    2. the leader frozen for 3 s (SIGSTOP, SIGCONT) at t ~ 24 s: the followers hearing it (1, 4)
       declare it lost within the 0.2 s timeout and track its model, its input held at the last
       estimate (degraded mode in telemetry and statistics); the formation holds at its level before
       the outage, also over the 0.2 s before the detection, while the tracking error grows with
       the leader's input's change since its last sample; tracking resumes when it returns;
    3. follower 5's clock 20 ms ahead all along (within the 50 ms bound): the report measures it."""
    topo = unique_topology(tmp_path, "example1", "faults")
    out = tmp_path / "run.mcap"
    host = SlowHost()
    swarm = _swarm(topo, out, 40.0, "--restart", "1", "--skew", "5:20ms")
    log3 = tmp_path / "run.logs" / "follower-3.log"
    lead = None
    try:
        pid3 = _pid(f"tvf_mesh.cli agent {topo} --id 3 ", time.monotonic() + 90)
        lead = _pid(f"tvf_mesh.cli leader {topo} ", time.monotonic() + 90)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 90 and (not log3.exists() or "first tick" not in log3.read_text()):
            time.sleep(0.1)
        time.sleep(9.0)  # about t = 8 s of swarm time: the formation has converged
        os.kill(pid3, signal.SIGKILL)
        time.sleep(16.0)  # about t = 24 s: follower 3 is back and the swarm converged again
        os.kill(lead, signal.SIGSTOP)
        time.sleep(3.0)
        os.kill(lead, signal.SIGCONT)
        stdout, err = swarm.communicate(timeout=150)
    finally:
        if swarm.poll() is None:
            if lead is not None:
                os.kill(lead, signal.SIGCONT)
            swarm.kill()
    assert swarm.returncode == 0, err[-2000:]
    assert "follower-3 died 1 time(s) (exit -9) and was restarted" in stdout, stdout[-2000:]
    text = log3.read_text()
    assert "rejoining at t = " in text and "observer re-initialised from the own measurement" in text, text[-2000:]
    run = read_run(out)
    t, _, mx = tracking_errors(run)
    # 1. the follower restart
    tel3 = run.agents[3]
    assert np.unique(tel3.get("inc")).size == 2  # two incarnations of follower 3
    # the outage is where the incarnation changes (a fast restart need not be the longest gap)
    k = int(np.flatnonzero(np.diff(np.asarray(tel3.get("inc"), dtype=np.float64)) != 0)[0])
    down_from, down_to = float(tel3.t[k]), float(tel3.t[k + 1])
    downtime = down_to - down_from
    # a forked restart is back in ~0.5 s (an exec'd one took 2-5 s); 0.2 s is 10 telemetry periods
    assert 5.0 < down_from < 12.0 and 0.2 < downtime < 8.0, (down_from, downtime)
    gaps = {a: float(np.max(np.diff(run.agents[a].t))) for a in (1, 2, 4, 5, 6)}
    assert max(gaps.values()) < 0.05, gaps  # the others never stopped ticking, in either fault
    net = network_metrics(run)
    host.judge(net)
    from3 = {ln["dst"]: ln for ln in net["links"] if ln["src"] == 3}
    assert sorted(from3) == [1, 6]
    for ln in from3.values():  # 3's out-neighbours saw a restart, not loss
        assert ln["restarts"] == 1 and ln["lost"] == 0 and ln["delivery"] == 1.0, ln
    # the restarted follower's own in-link may miss a message or two while its session joins the
    # mesh (seen once: 2 of 5 946 on 2 -> 3, all in its first second; 0 in other runs); every other
    # link delivers everything
    into3 = [ln for ln in net["links"] if ln["dst"] == 3]
    assert all(ln["lost"] <= 5 for ln in into3), into3
    # every other follower's link delivers everything; the leader's two links lose samples of its
    # catch-up after the freeze (below): ~600 ticks run back to back, whose samples overflow its send
    # queue (16 batches) and are dropped, not queued (observer outputs are best-effort, DROP; the
    # newest is what a receiver uses). Seen: 409 and 416 of the 600. On a slow host saturated all
    # run a sender waiting for a CPU past its queue's depth drops a few too (a suite run at loop 6 s: 7
    # of ~8 000 on one link): 0.5 % there
    least = host.bound(1.0, 0.995)
    assert all(ln["delivery"] >= least for ln in net["links"] if ln["dst"] != 3 and ln["src"] != 0), (
        least, host.why, net["links"])
    from0 = [ln for ln in net["links"] if ln["src"] == 0]
    assert all(ln["lost"] <= 3.0 * 200 + 20 for ln in from0), from0
    assert net["recorded_fraction"] >= 0.98, net["recorded_fraction"]
    # 2. the leader lost
    finals = {a: [m for m in v if m.get("final")][-1] for a, v in run.stats.items() if a != 0}
    episodes = {a: f["leader_lost"] for a, f in finals.items()}
    for a in (1, 4):  # they hear the leader
        ep = episodes[a]
        assert ep["episodes"] >= 1 and not ep["degraded_now"], ep  # a late sample under load can add a short one
        last = ep["longest"]
        assert 0.2 <= last["detected_after_s"] <= 0.21, last  # the timeout plus at most one tick
        assert 2.5 < last["to_t"] - last["from_t"] < 3.6, last
    for a in (2, 3, 5, 6):  # they learn of it only from the token, which a frozen process keeps
        assert episodes[a]["episodes"] == 0, episodes[a]
    lost_from = min(episodes[a]["longest"]["from_t"] for a in (1, 4))
    lost_to = max(episodes[a]["longest"]["to_t"] for a in (1, 4))
    assert down_to + 8.0 < lost_from < 30.0, (down_to, lost_from)
    # follower 1's flag against its own episode (follower 4 may see the leader's return a tick or a
    # late sample apart: one CI run failed on comparing it with the union of both)
    own1 = episodes[1]["longest"]
    deg, tt = run.agents[1].get("degraded"), run.agents[1].t
    assert deg is not None and deg[(tt > own1["from_t"] + 0.05) & (tt < own1["to_t"] - 0.05)].min() == 1, own1
    assert deg[(tt < own1["from_t"] - 0.05) | (tt > own1["to_t"] + 0.05)].mean() < 0.01  # at most short hiccups
    # recovery from 1, before 2 starts
    before = float(mx[(t > down_from - 1.0) & (t < down_from)].max())
    above = (t > down_to) & (t < lost_from - 0.5) & (mx > 0.6)  # the freeze began 0.2 s before its detection
    back_restart = float(t[above].max() - down_to) if above.any() else 0.0
    assert back_restart < 15.0, back_restart
    # during 2: the formation holds on the predicted leader while it drifts from the real one
    xb = formation_states(run, t)
    form = np.linalg.norm(xb - xb.mean(axis=1, keepdims=True), axis=2).max(axis=1)
    # from the freeze (0.2 s before its detection) until the return's transient at the first fresh sample
    out_sel = (t > lost_from - 0.25) & (t < lost_to - 0.25)
    form_out, track_out = float(form[out_sel].max()), float(mx[out_sel].max())
    pre = (t > lost_from - 2.5) & (t < lost_from - 0.5)
    form_pre, track_pre = float(form[pre].max()), float(mx[pre].max())
    # seen: 0.067 (0.06 before). Holding the sample over the detection window instead of predicting
    # it by the model gave 0.29-0.39 here and 0.69 once in CI
    assert form_out < 0.25 and form_out < form_pre + 0.15, (form_out, form_pre)
    # the leader estimate drifts by u_0's change since the last sample: seen 1.6 (with u_0 taken as
    # 0 it was 3.7-4.8); an outage that changed nothing would leave it at its level before (0.1)
    assert 2.0 * track_pre < track_out < 3.0, (track_out, track_pre)
    steady = host.bound(0.6, 1.0)  # Example 1's steady state; a slow, saturated host's is higher
    back_lost, tail = _recovery(t, mx, lost_to, steady, skip=excused(run, t, lost_to))
    assert back_lost < 10.0, (back_lost, host.why)
    assert tail < steady, (tail, host.why)
    # 3. the clock skew, measured against the recorder (short by the minimum one-way delay)
    clock = net["clock_offset_ms"]
    assert 19.0 < clock["5"] <= 20.0 and all(abs(v) < 1.0 for a, v in clock.items() if a != "5"), clock
    print(f"follower SIGKILL: down {downtime:.2f} s (t = {down_from:.2f} -> {down_to:.2f} s); error before "
          f"{before:.3f}, peak {float(mx[(t > down_from) & (t < lost_from)].max()):.1f}, back under 0.6 "
          f"{back_restart:.1f} s after the rejoin.\nleader lost: detected after "
          f"{episodes[1]['longest']['detected_after_s']:.3f} s (followers 1, 4), degraded t = {lost_from:.2f} -> "
          f"{lost_to:.2f} s; formation error during the outage {form_out:.3f} ({form_pre:.3f} before), tracking error "
          f"up to {track_out:.2f} ({track_pre:.3f} before); "
          f"return transient: formation error {float(form[t > lost_to - 0.25].max()):.2f}; back under 0.6 "
          f"{back_lost:.1f} s after the return; last 5 s {tail:.3f}.\nothers' telemetry gap max "
          f"{max(gaps.values()) * 1e3:.0f} ms; clock of follower 5 (+20 ms) measured {clock['5']:+.2f} ms")


def test_recorder_on_a_full_disk_stops_cleanly_and_keeps_what_it_wrote(tmp_path: Path) -> None:
    """The run file hits a size limit mid-run (RLIMIT_FSIZE: writes fail with EFBIG, as on a full
    disk): the recorder says so, stops, and leaves a readable file with every chunk it finished;
    the launcher stops the swarm and names the recorder's error."""
    import resource

    limit = 3_000_000

    def small_disk() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    topo = unique_topology(tmp_path, "example1", "full")
    out = tmp_path / "run.mcap"
    swarm = subprocess.Popen(
        [sys.executable, "-m", "tvf_mesh.cli", "swarm", str(topo), "--duration", "30", "--out", str(out)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=small_disk,
    )
    _, err = swarm.communicate(timeout=150)
    assert swarm.returncode == 2, err[-2000:]
    assert "recorder (exit 2)" in err and "File too large" in err, err[-2000:]
    rec_log = (tmp_path / "run.logs" / "recorder.log").read_text()
    assert "stopping the recording" in rec_log and "Traceback" not in rec_log, rec_log[-2000:]
    assert out.stat().st_size <= limit
    run = read_run(out, parts=False)
    assert run.truncated and sorted(run.observers) == [0, 1, 2, 3, 4, 5, 6]
    # every sample the recorder received up to its stop is in the file, in order; observer outputs are
    # datagrams, so the wire itself may drop a few in a stall of the host (seen: 2 of 1 901 once, at
    # an hour when the VM ran 3.5x slower): allowed up to 0.5 % of a sender's stream, and printed
    for aid, obs in run.observers.items():
        seq = np.sort(np.asarray(obs.fields["seq"], dtype=np.int64))
        span = int(seq[-1]) + 1
        assert seq[0] == 0 and seq.size > 500 and np.unique(seq).size == seq.size, aid
        assert span - seq.size <= max(3, 0.005 * span), (aid, span - seq.size, span, _host_state())
    kept_s = max(float(obs.log_time_ns.max() - obs.log_time_ns.min()) / 1e9 for obs in run.observers.values())
    print(f"full disk: the recorder stopped at the {limit / 1e6:.0f} MB limit; the file keeps {kept_s:.1f} s "
          f"({sum(o.log_time_ns.size for o in run.observers.values())} observer samples, contiguous); the swarm "
          f"stopped with exit 2 naming it")
