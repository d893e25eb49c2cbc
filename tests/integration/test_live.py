"""`tvf swarm --live`: the recorder serves its channels over the Foxglove WebSocket protocol (the
official foxglove-sdk); a client written here from the published protocol (websockets, JSON control
messages, binary message data) subscribes and decodes, and what it got must be what was recorded."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import ROOT
from tests.foxglove_check import SUBPROTOCOLS, free_port, ws_collect
from tests.hoststall import SlowHost
from tests.integration.test_swarm import _host_state, unique_topology
from tvf_mesh.model.topology import load_scenario
from tvf_mesh.runfile.recording import read_run, telemetry_topic
from tvf_mesh.runfile.scene import scene_topic

pytestmark = pytest.mark.timeout(240)

def test_live_serves_what_the_recorder_records_over_the_foxglove_protocol(tmp_path: Path) -> None:
    topo = unique_topology(tmp_path, "example1", "live")
    sc = load_scenario(topo)
    out = tmp_path / "run.mcap"
    port = free_port()
    followers = list(sc.graph.followers)
    wanted = {telemetry_topic(sc.name, a) for a in followers} | {scene_topic(sc.name)}
    so, se = tmp_path / "swarm.out", tmp_path / "swarm.err"
    host = SlowHost()
    with so.open("w") as fo, se.open("w") as fe:  # files, not pipes: nobody reads them during the run
        proc = subprocess.Popen(
            [sys.executable, "-m", "tvf_mesh.cli", "swarm", str(topo), "--duration", "10", "--out", str(out), "--json",
             "--live", f"127.0.0.1:{port}"], cwd=ROOT, stdout=fo, stderr=fe, text=True)
        try:
            info = asyncio.run(ws_collect(port, wanted, proc, time.monotonic() + 150))
            proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
    stdout, stderr = so.read_text(), se.read_text()
    assert proc.returncode == 0, stderr[-3000:]
    m = json.loads(stdout)
    assert info["subprotocol"] in SUBPROTOCOLS
    adv = info["advertised"]
    # the same channels as the file: JSON telemetry with its JSON schema, the scene in protobuf
    tel = adv[telemetry_topic(sc.name, followers[0])]
    assert tel["encoding"] == "json" and tel["schemaName"] == "tvf.Telemetry", tel
    assert adv[scene_topic(sc.name)]["encoding"] == "protobuf"
    assert adv[scene_topic(sc.name)]["schemaName"] == "foxglove.SceneUpdate"
    # what arrived is what was recorded: every follower's positions, sample by sample
    run = read_run(out)
    live: dict[tuple[int, int], list[float]] = {}
    scenes = 0
    for topic, _log_ns, payload in info["messages"]:
        if topic == scene_topic(sc.name):
            from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

            assert {e.id for e in SceneUpdate.FromString(payload).entities} == {"agents", "targets", "edges"}
            scenes += 1
            continue
        body = json.loads(payload)
        live[(int(body["id"]), int(body["seq"]))] = body["x"]
    per = {a: sum(1 for k in live if k[0] == a) for a in followers}
    # 50 Hz telemetry for ~10 s, subscribed from its first advertisement: most of it
    assert all(n >= 300 for n in per.values()), (per, _host_state())
    assert scenes >= 50, scenes
    matched = 0
    for a in followers:
        s = run.agents[a]
        xs = s["x"]
        rec = {int(q): xs[k] for k, q in enumerate(s.seq)}
        for (aid, seq), x in live.items():
            if aid == a:
                assert seq in rec, (a, seq)
                assert x == pytest.approx(list(rec[seq]), rel=0, abs=1e-12), (a, seq)
                matched += 1
    assert matched == len(live)
    # the live server does not hold the recorder back nor the agents' ticks; on a slow host that the
    # run saturated every process waits for a CPU (an emulated one, 97 % busy: jitter p99 7.8 ms)
    host.judge(m)
    lag = float(m["recorder_lag_max_s"])
    assert lag <= host.bound(1.0, 4.0) and m["recorder_lag_exceeded"] is (lag > 1.0), (lag, host.why)
    jit = m["tick_jitter_p99_ms"]
    assert jit is not None and float(jit) <= host.bound(5.0, 25.0), (jit, m.get("worst_window"), host.why)
