"""Real processes, real Zenoh sessions on loopback, real MCAP files read back.

Every run uses a copy of a shipped topology under a unique swarm name, so runs (and anything a
previous run left behind) never hear each other.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from tests.conftest import ROOT, TOPOLOGIES, scenario_and_gains
from tests.foxglove_check import channel_topics, check_schema, decoded
from tests.hoststall import SlowHost, assert_matches_its_replay, note_windows, once_more_if_the_host_explains
from tests.hoststall import host_state as _host_state  # the name the other tests import from here
from tvf_mesh.agents.launch import warm_compiled
from tvf_mesh.agents.runtime import RunSettings
from tvf_mesh.model.local import agent_initial
from tvf_mesh.model.topology import load_scenario
from tvf_mesh.reports.netreport import common_stalls
from tvf_mesh.reports.report import tracking_errors
from tvf_mesh.runfile.layout import layout_for_scenario, layout_topics
from tvf_mesh.runfile.recording import RunData, part_paths, read_run
from tvf_mesh.runfile.scene import SCENE_PERIOD_S, scene_topic, transform_topic

pytestmark = pytest.mark.timeout(240)


def unique_topology(tmp: Path, base: str, tag: str) -> Path:
    src = (TOPOLOGIES / f"{base}.toml").read_text()
    name = f"it_{tag}_{os.getpid()}_{time.monotonic_ns() % 10**8}"
    text = src.replace(f'name = "{base}"', f'name = "{name}"', 1)
    assert name in text
    p = tmp / f"{name}.toml"
    p.write_text(text)
    return p


def tvf(*args: str, timeout: float = 200.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tvf_mesh.cli", *args], capture_output=True, text=True, timeout=timeout,
        cwd=ROOT,
    )


def swarm(topo: Path, out: Path, duration: float, *extra: str) -> dict[str, object]:
    r = tvf("swarm", str(topo), "--duration", str(duration), "--out", str(out), "--compare-sim", "--json", *extra)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    m = json.loads(r.stdout)  # with --json, standard output is the report alone
    assert isinstance(m, dict)
    assert "swarm: " in r.stderr and "report: " in r.stderr, r.stderr[-1000:]
    return m


def test_example1_swarm_converges_accounts_and_matches_its_twin(tmp_path: Path) -> None:
    topo = unique_topology(tmp_path, "example1", "ex1")
    out = tmp_path / "run.mcap"
    # the start-up bound below is for warm caches: a fresh clone's one numba compilation happens here
    sc, gains = scenario_and_gains("example1")
    warm_compiled(sc, gains, RunSettings(duration=16.0))
    # what an earlier run on the same --out left (its file and a restarted recorder's part): a new
    # run replaces it (before, its recorder wrote part 2 and the report merged the two runs)
    out.write_bytes(b"an earlier run")
    earlier_part = tmp_path / "run.part1.mcap"
    earlier_part.write_bytes(b"its second part")
    steal0 = _host_state()
    host = SlowHost()
    m = swarm(topo, out, 16.0)
    host.judge(m)
    assert part_paths(out) == [] and not earlier_part.exists(), part_paths(out)
    # command -> t = 0: the children are forked from the warmed launcher (measured 3.5-4 s on 2 busy
    # cores; exec'd interpreters took 18-23 s); 15 s is the margin of a 3x slower day
    assert m["startup_s"] is not None and 0.0 < float(m["startup_s"]) <= 15.0, (  # type: ignore[arg-type]
        f"startup_s {m['startup_s']}; host before: {steal0}; after: {_host_state()}")
    # 1 leader + 6 followers + 1 recorder, each its own process
    assert m["processes"] == 8
    # the tick's own CPU, per agent (thread time over the tick, everything included): live on this
    # machine 73-145 us for a follower at a fast hour (loop 45-50 ns), 250-306 us at 127 ns
    # (docs/benchmarks.md says where it goes); 1.2 ms leaves a 3x slower day its margin and still
    # catches the 1.1-1.75 ms of the code of issue 13
    timing = m["agent_timing"]
    assert isinstance(timing, dict) and sorted(timing) == [str(i) for i in range(7)], timing
    # the report says whether every tick ran real-time (as root here it does)
    assert m["realtime_all"] is (os.geteuid() == 0) and all(t["realtime"] is m["realtime_all"] for t in timing.values()), timing
    cpu = {a: t["tick_cpu_us"] for a, t in timing.items()}
    assert all(c is not None and 0.0 < c["median"] <= c["p99"] for c in cpu.values()), cpu
    assert max(c["median"] for c in cpu.values()) <= 1200.0, (
        f"tick CPU medians {({a: round(c['median']) for a, c in cpu.items()})} us; worst second "
        f"{m['worst_window']}; host busy {m['host_busy']}; {_host_state()}")
    # no put waits on the network (every publisher drops on a full queue after zenoh's 1 ms
    # wait_before_drop; seen 0.2-3.9 ms on a busy host, which a preempted put includes); with
    # BLOCK a stalled link could hold one for 5 s
    # the 1 Hz statistics, run on the tick thread one step under the ticks and on each agent's own
    # slot of the second: 0.9-1.5 ms of CPU each at 1.1x a normal day; all in one tick and at the
    # tick's priority they made every tick 1-4 ms late once a second (jitter p99 1.1-1.5 ms; now
    # 0.12-0.14 ms at the same speed)
    stats_cpu = {a: t["stats_cpu_us"] for a, t in timing.items()}
    assert all(c is not None and 0.0 < c["median"] <= c["max"] for c in stats_cpu.values()), stats_cpu
    jit = float(m["tick_jitter_p99_ms"])  # type: ignore[arg-type]
    assert jit < (1.0 if host.quiet else host.bound(2.5, 10.0)), (
        f"tick jitter p99 {jit:.3f} ms, lateness p99 {m['tick_lateness_p99_ms']} ms; statistics' CPU "
        f"{({a: round(c['median']) for a, c in stats_cpu.items()})} us; worst second {m['worst_window']}; {host.why}")
    puts = {a: t["put_max_ms"] for a, t in timing.items()}
    assert all(p is not None and 0.0 < p <= 50.0 for p in puts.values()), (puts, m["worst_window"], _host_state())
    assert all(t["tick_lateness_max_ms"] is not None for t in timing.values())
    # the default data plane, as every agent found it at its end: each of its seven peers (the six
    # other agents and the recorder) on one QUIC connection (plain mode: zenoh's `udp` links), its
    # stream for reliable traffic and its datagrams for observer outputs; two processes that find
    # each other at once may each open one (zenoh limits inbound links only), so 7-14 of each
    for a, t in timing.items():
        links = t["zenoh_links"]
        assert set(links) == {"udp"} and links["udp"]["reliable"] == links["udp"]["best_effort"], (a, links)
        assert 7 <= links["udp"]["reliable"] <= 14, (a, links)
    assert m["data_plane"]["agents_without_best_effort_link"] == [] and m["data_plane"]["agents_reported"] == 7, m["data_plane"]
    # ... and ran its network on zenoh's own runtimes (tx, rx and net among them), as each process
    # listed its threads at its end
    threads = {a: t["zenoh_threads"] for a, t in timing.items()}
    assert all({"tx", "rx", "net"} <= set(th) for th in threads.values()), threads
    assert {"tx", "rx", "net"} <= set(m["data_plane"]["zenoh_threads_max"]), m["data_plane"]
    ww = m["worst_window"]  # named, with the host's share of it
    assert isinstance(ww, dict) and ww["to_t"] > ww["from_t"] and isinstance(ww["host_explains"], bool), ww
    # ... after the start (statistics from t = 1 s on); the start-up's own second apart from it
    # (None only if no statistics went out before t = 1 s: agents send their first one a second
    # after they start, well before the epoch in every run seen)
    sw = m["startup_window"]
    assert ww["to_t"] >= 1.0 and (sw is None or sw["to_t"] < 1.0), (ww, sw)
    busy = m["host_busy"]
    assert isinstance(busy, dict) and len(busy) == 1, busy
    assert all(0.0 < b["mean"] <= b["max_1s"] <= 1.0 for b in busy.values()), busy
    # the host's speed, timed by every agent each second (a plain loop: 45-55 ns an iteration at a
    # fast hour, ~100 normal, 200-300 slow): one host, the run's own probes, the worst second's among them
    speed = m["host_speed"]
    assert sorted(speed) == sorted(busy), (speed, busy)
    assert all(10.0 < s["loop_ns"] <= s["loop_ns_max_1s"] < 5000.0 for s in speed.values()), speed
    assert ww["host_loop_ns"] is not None and 10.0 < ww["host_loop_ns"] < 5000.0 and isinstance(ww["slow_host"], bool), ww
    assert m["agents_with_final_stats"] == [0, 1, 2, 3, 4, 5, 6]
    # loopback accounting
    assert m["observer_delivery_min"] is not None and m["observer_delivery_min"] >= 0.999
    assert m["recorded_fraction"] is not None and m["recorded_fraction"] >= 0.999
    # convergence: the error over [6, 16] is the decay from ~20 at t = 0; the twin predicts it
    e = float(m["tracking_error_max_last_10s"])  # type: ignore[arg-type]
    sim = float(m["sim_tracking_error_max_last_10s"])  # type: ignore[arg-type]
    assert e < 6.0
    assert 0.67 <= e / sim <= 1.5
    assert m["c_bounded"] is True
    # the replay twin (every link's sample ages as the receivers used them, from the telemetry):
    # the simulator given the run's own ages computes the run's error, on a busy host too (a
    # saturated run with 625 ms late ticks and 3 % misses: 5.5e-11 apart); whatever the host did,
    # only a defect on the way (wire, step, telemetry, recorder) can move this ratio off 1
    assert_matches_its_replay(m, 1e-6)
    # the finished file reads back whole, with every channel
    run = read_run(out)
    assert not run.truncated
    assert sorted(run.agents) == [0, 1, 2, 3, 4, 5, 6]
    assert sorted(run.observers) == [0, 1, 2, 3, 4, 5, 6]
    assert (6, 3) in run.links and (1, 0) in run.links
    t, _, err = tracking_errors(run)
    assert float(t[-1]) == pytest.approx(16.0, abs=0.05)
    assert float(np.max(err[t >= 14.0])) < float(np.max(err[t <= 2.0])) / 4
    # log_time = receive time >= publish_time = sender's stamp, within a second on loopback
    for o in run.observers.values():
        lag = (o.log_time_ns - o.publish_time_ns) / 1e9
        assert float(np.min(lag)) > -0.01 and float(np.median(lag)) < 0.05
    # as root every agent ticks SCHED_FIFO 10 and its Zenoh threads (at least tx, rx, net) run at 5 by default
    root = os.geteuid() == 0
    for aid, rows in run.stats.items():
        fin = [s for s in rows if s.get("final")][-1]
        assert fin["realtime"] is root, aid
        assert fin["net_priority"] == (5 if root else 0) and (fin["net_threads_raised"] >= 3) is root, (aid, fin)
        assert fin["rt_demotions"] == 0, (aid, fin)  # no real-time thread spun (tvf_mesh.net.sched)
        steal = [s["host_steal_ms"] for s in rows]  # the host's steal counter: present, never decreasing
        assert all(v is not None and v >= 0 for v in steal) and steal == sorted(steal), (aid, steal)
    man = run.manifest
    assert man["source"] == "network" and man["settings"]["rate"] == 200.0
    assert man["settings"]["variant"] == "continuous"
    assert "K2" in man["gains"] and "toml" in man["scenario"]
    _check_foxglove(topo, out, run)


def _check_foxglove(topo: Path, out: Path, run: RunData) -> None:
    """The scene the recorder wrote: every message decodes with mcap's protobuf decoder against
    Foxglove's published schemas, at 10 Hz, with every agent where its telemetry put it; the
    layout names only topics the file has."""
    sc = load_scenario(topo)
    s = sc.name
    got = decoded(out, [scene_topic(s), transform_topic(s)])
    scenes, tfs = got[scene_topic(s)], got[transform_topic(s)]
    for schema, channel, _ in scenes[:1] + tfs[:1]:
        check_schema(schema)
        assert channel.message_encoding == "protobuf"
    span = (run.agents[1].log_time_ns[-1] - run.agents[1].log_time_ns[0]) / 1e9
    assert 0.8 * span / SCENE_PERIOD_S <= len(scenes) <= span / SCENE_PERIOD_S + 5, (len(scenes), span)
    # the first scenes may come before the leader's first telemetry (no transform, no cube yet)
    assert 0 <= len(scenes) - len(tfs) <= 2, (len(scenes), len(tfs))
    i, j = sc.report.position
    for _, _, upd in scenes[2:]:  # every message decoded, each follower drawn where its telemetry said
        ents = {e.id: e for e in upd.entities}
        assert set(ents) == {"agents", "targets", "edges"}
        assert len(ents["agents"].spheres) == len(sc.graph.followers) and len(ents["agents"].cubes) == 1
    # each sphere of a scene is exactly one of that follower's recorded samples received around then
    for _, _, upd in scenes[2 :: max(1, len(scenes) // 10)]:
        ents = {e.id: e for e in upd.entities}
        stamp = ents["agents"].timestamp.seconds * 10**9 + ents["agents"].timestamp.nanos
        for a, p in zip(sc.graph.followers, ents["agents"].spheres, strict=True):
            ag = run.agents[a]
            near = np.abs(ag.log_time_ns - stamp) <= 500_000_000
            xs = ag["x"][near]
            assert np.any((xs[:, i] == p.pose.position.x) & (xs[:, j] == p.pose.position.y)), (a, stamp)
    assert layout_topics(layout_for_scenario(sc)) <= channel_topics(out)


def test_row_only_agent_behaves_like_the_full_file_agent(tmp_path: Path) -> None:
    topo = unique_topology(tmp_path, "example1", "row")
    out = tmp_path / "row.mcap"
    m = swarm(topo, out, 12.0, "--row-only", "2,6")
    row = tmp_path / "row.rows" / "follower-2.toml"
    doc = tomllib.loads(row.read_text())
    assert doc["agents"] == {"followers": [2], "leader": 0, "external": [1]}
    assert doc["graph"] == {"edges": [[1, 2, 1.0]]}  # only its own row
    run = read_run(out)
    sc = load_scenario(topo)
    for fid in (2, 6):
        s = run.agents[fid]
        # same initial condition as the full file's follower (and the simulator's)
        assert np.array_equal(s["x"][0], agent_initial(sc, fid).x)
    # and the same closed loop: the networked error matches the full-file digital twin
    ratio = float(m["ratio_to_sim"])  # type: ignore[arg-type]
    assert 0.67 <= ratio <= 1.5
    assert m["observer_delivery_min"] is not None and m["observer_delivery_min"] >= 0.999


def _agent_pids(parent: int) -> list[int]:
    """The leader and follower processes `tvf swarm` (pid ``parent``) started."""
    pids = []
    for d in Path("/proc").iterdir():
        try:
            if not d.name.isdigit() or int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) != parent:
                continue
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"agent" in argv or b"leader" in argv:
            pids.append(int(d.name))
    return pids


def test_sigint_stops_every_process_with_a_finished_mcap(tmp_path: Path) -> None:
    """Interrupted mid-run, every process finishes cleanly. Before that, every agent process is
    stopped (SIGSTOP) for 150 ms at once, as a pause of the host would: the report finds that one
    common stall where it was (tvf_mesh.reports.netreport.common_stalls)."""
    topo = unique_topology(tmp_path, "example1", "int")
    out = tmp_path / "int.mcap"
    p = subprocess.Popen(
        [sys.executable, "-m", "tvf_mesh.cli", "swarm", str(topo), "--duration", "120", "--out", str(out)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        # wait until the run is under way (telemetry in the file), then interrupt
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and (not out.exists() or out.stat().st_size < 200_000):
            time.sleep(0.5)
        assert out.exists() and out.stat().st_size >= 200_000
        pids = _agent_pids(p.pid)
        assert len(pids) == 7, pids
        for pid in pids:
            os.kill(pid, signal.SIGSTOP)
        stop_ns = time.time_ns()
        time.sleep(0.15)
        cont_ns = time.time_ns()  # before: once resumed, the agents' real-time catch-up can delay this process
        for pid in pids:
            os.kill(pid, signal.SIGCONT)
        time.sleep(1.5)
        p.send_signal(signal.SIGINT)
        so, se = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, so[-1000:] + se[-2000:]
    run = read_run(out)
    assert not run.truncated  # footer written: the recorder finished the file
    finals = {a for a, msgs in run.stats.items() if any(x.get("final") for x in msgs)}
    assert finals == {0, 1, 2, 3, 4, 5, 6}  # every agent stopped through its shutdown path
    logs = tmp_path / "int.logs"
    for f in logs.glob("*.log"):
        assert "Traceback" not in f.read_text(), f
    # the stop in swarm time: telemetry's receive time minus its swarm time is the epoch (+ ~0.3 ms)
    tel = run.agents[1]
    epoch_s = float(np.median(tel.log_time_ns / 1e9 - tel.t))
    t_stop, t_cont = stop_ns / 1e9 - epoch_s, cont_ns / 1e9 - epoch_s
    stalls = common_stalls(run)
    hit = [x for x in stalls if x["from_t"] - 0.03 < t_stop < x["to_t"]]
    assert len(hit) == 1, (t_stop, stalls)
    # it ends when the first process resumed; it starts at the latest first late telemetry row (one
    # row every 20 ms), so it shows 0-20 ms short (and longer by the signals' spread)
    assert -0.005 < hit[0]["to_t"] - t_cont < 0.03 and 120.0 < hit[0]["ms"] < 200.0, (t_stop, t_cont, hit)


def test_follower_waits_bounded_and_names_who_is_missing(tmp_path: Path) -> None:
    topo = unique_topology(tmp_path, "example1", "wait")
    r = tvf("agent", str(topo), "--id", "2", "--wait", "2", timeout=60)
    assert r.returncode == 2
    assert "follower 2: waited 2 s; still missing in-neighbours [1]" in r.stderr
    assert "alive/1" in r.stderr and "the epoch" in r.stderr


def test_recorder_refuses_an_unwritable_path_at_start(tmp_path: Path) -> None:
    topo = unique_topology(tmp_path, "example1", "unw")
    r = tvf("record", str(topo), "--out", "/proc/tvf_cannot_write/run.mcap", timeout=60)
    assert r.returncode == 2
    assert "cannot write run file /proc/tvf_cannot_write/run.mcap" in r.stderr or "run.mcap" in r.stderr


def test_garbage_and_impostors_are_counted_and_the_swarm_keeps_converging(tmp_path: Path) -> None:
    """A rogue peer on the swarm's keys: garbage bytes, a wrong-sender message and a replay on
    follower 1's observer key. Receivers reject them (counted by reason) and keep their state."""
    from tvf_mesh.net.keys import SwarmKeys
    from tvf_mesh.net.wire import encode_observer

    topo = unique_topology(tmp_path, "example1", "rogue")
    sc = load_scenario(topo)
    keys = SwarmKeys(sc.name)
    out = tmp_path / "rogue.mcap"
    p = subprocess.Popen(
        [sys.executable, "-m", "tvf_mesh.cli", "swarm", str(topo), "--duration", "14", "--out", str(out),
         "--compare-sim", "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    cfg = zenoh.Config()
    cfg.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    rogue = zenoh.open(cfg)
    sent = 0
    try:
        time.sleep(10)  # the swarm is running by now
        key = keys.obs(1)
        for i in range(200):
            rogue.put(key, b"\xc1garbage" + bytes([i % 256]))
            rogue.put(key, encode_observer(3, 10**9 + i, 1.0, time.time_ns(), np.full(6, 1e3), np.zeros(6)))
            rogue.put(key, encode_observer(1, 0, 0.0, time.time_ns(), np.full(6, 1e3), np.zeros(6)))
            sent += 3
            time.sleep(0.005)
        so, se = p.communicate(timeout=120)
    finally:
        rogue.close()
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, se[-3000:]
    m = json.loads(so[so.index("{"): so.rindex("}") + 1])
    rej = m["rejected"]
    assert rej.get("msgpack", 0) >= 150  # garbage bytes, at receivers 2 (and the recorder)
    assert rej.get("wrong_key", 0) >= 150  # sender 3's message on 1's key
    assert rej.get("replayed", 0) >= 150  # seq 0 of sender 1 again
    assert m["c_bounded"] is True
    assert 0.67 <= float(m["ratio_to_sim"]) <= 1.5  # the impostor changed nothing
    assert sent == 600


def test_several_followers_per_process(tmp_path: Path) -> None:
    topo = unique_topology(tmp_path, "example1", "pack")
    out = tmp_path / "pack.mcap"
    m = swarm(topo, out, 10.0, "--per-process", "3", "--net-priority", "0")
    assert m["processes"] == 4  # recorder, leader, two processes of three followers
    assert m["agents_with_final_stats"] == [0, 1, 2, 3, 4, 5, 6]
    assert m["observer_delivery_min"] >= 0.999 and m["recorded_fraction"] >= 0.999  # type: ignore[operator]
    assert 0.67 <= float(m["ratio_to_sim"]) <= 1.5  # type: ignore[arg-type]
    # --net-priority 0: Zenoh's threads left at the normal policy (the default, 5, is checked above);
    # the tick still real-time as root
    root = os.geteuid() == 0
    for aid, rows in read_run(out).stats.items():
        fin = [s for s in rows if s.get("final")][-1]
        assert fin["realtime"] is root and fin["net_priority"] == 0 and fin["net_threads_raised"] == 0, (aid, fin)
        assert fin["rt_demotions"] == 0, (aid, fin)
    # no --cpus: every process may run on every CPU the launcher may
    allowed = sorted(os.sched_getaffinity(0))
    assert all(t["cpus"] == allowed for t in m["agent_timing"].values()), m["agent_timing"]  # type: ignore[attr-defined]
    assert m["recorder_cpus"] == allowed, m["recorder_cpus"]


def test_cpus_spread_puts_each_process_on_one_cpu_round_robin(tmp_path: Path) -> None:
    """`--cpus spread`: every process on one CPU of its own, in start order (recorder, followers,
    leader) round-robin, as each agent's statistics say (`agent_timing[id].cpus`, read by the process
    itself); the run as good as ever. A CPU this process may not use is refused by name."""
    allowed = sorted(os.sched_getaffinity(0))
    bad = tvf("agent", str(ROOT / "topologies" / "example1.toml"), "--id", "1", "--cpu", str(max(allowed) + 64),
              "--duration", "1")
    assert bad.returncode != 0 and f"--cpu: expected one of the CPUs this process may run on {allowed}, got " \
        f"{max(allowed) + 64}" in bad.stderr, bad.stderr[-2000:]
    topo = unique_topology(tmp_path, "example1", "spread")
    out = tmp_path / "spread.mcap"
    m = swarm(topo, out, 8.0, "--cpus", "spread")
    timing: dict[str, Any] = m["agent_timing"]  # type: ignore[assignment]
    order = ["recorder", *(str(i) for i in range(1, 7)), "0"]  # the launcher's start order
    want = {who: [allowed[j % len(allowed)]] for j, who in enumerate(order)}
    got = {aid: t["cpus"] for aid, t in timing.items()}
    got["recorder"] = m["recorder_cpus"]  # type: ignore[assignment]  # the recorder's own statistics
    print(f"cpus by process: {got}; busy {m['host_busy']}")
    assert got == want and len(got) == 8, (got, want)
    assert m["observer_delivery_min"] >= 0.999 and m["recorded_fraction"] >= 0.999, m  # type: ignore[operator]
    assert m["c_bounded"] is True and 0.67 <= float(m["ratio_to_sim"]) <= 1.5, m  # type: ignore[arg-type]


def test_routed_swarm_through_the_python_router(tmp_path: Path) -> None:
    """`tvf router` + every process in client mode, multicast scouting off: the deployment shape."""
    once_more_if_the_host_explains(_routed_swarm, tmp_path)


def _routed_swarm(tmp_path: Path, seen: dict[str, Any]) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "tvf_mesh.cli", "router", "--listen", ep],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(2.0)
        assert router.poll() is None
        topo = unique_topology(tmp_path, "example1", "routed")
        host = SlowHost()
        m = swarm(topo, tmp_path / "routed.mcap", 8.0, "--mode", "client", "--connect", ep, "--no-scouting")
        note_windows(seen, m)
        host.judge(m)
        fig = (m["observer_delivery_min"], m["recorded_fraction"], m["ratio_to_sim"], m.get("worst_window"), host.why)
        assert m["processes"] == 8
        # a slow host saturated all run: samples dropped at senders waiting for a CPU, and late ones
        least = host.bound(0.999, 0.99)
        assert m["observer_delivery_min"] >= least and m["recorded_fraction"] >= least, fig  # type: ignore[operator]
        assert 0.67 <= float(m["ratio_to_sim"]) <= host.bound(1.5, 3.0), fig  # type: ignore[arg-type]
    finally:
        router.send_signal(signal.SIGINT)
        _, err = router.communicate(timeout=20)
    assert router.returncode == 0, err[-2000:]
    assert f"listening on ['{ep}']" in err
