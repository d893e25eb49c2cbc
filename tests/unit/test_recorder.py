"""The recorder's hot path and its bounds, on real parts: real MCAP files read back (also with the
plain mcap reader), real Zenoh sessions on loopback, real wire messages.

- the writer's fast encoding (orjson, direct chunk appends) round-trips NaN -> null -> NaN and counts
  non-finite values; files in the earlier encoding still read;
- the flush is driven by the caller's clock (maybe_flush) and the lag figure is what a kill -9 loses;
- a recorder fed faster than its cap allows drops telemetry first, then observer samples, never
  statistics or the epoch, counts every drop by kind and says so in its statistics and metadata.
"""

from __future__ import annotations

import asyncio
import dataclasses
import io
import json
import logging
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer

from tvf_mesh.agents.recorder import Recorder, RecordSink
from tvf_mesh.agents.runtime import RunSettings
from tvf_mesh.model.design import Gains
from tvf_mesh.model.scenario import Scenario
from tvf_mesh.net.keys import SwarmKeys
from tvf_mesh.net.transport import BoundedInbox, NetConfig, close_session, open_session
from tvf_mesh.net.wire import Decoder, encode_obs_log, encode_observer, encode_record
from tvf_mesh.runfile.recording import (
    MANIFEST_METADATA,
    RECORDER_LAG_BOUND_S,
    SCHEMAS,
    RunWriter,
    observer_topic,
    parse_topic,
    read_run,
    recorder_topic,
    telemetry_topic,
)

pytestmark = pytest.mark.timeout(90)

SWARM = "rec"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _plain_messages(path: Path) -> list[tuple[str, int, dict[str, Any]]]:
    """(topic, log_time, message) by mcap's own indexed reader (summary, chunk and message indexes)."""
    with open(path, "rb") as f:
        return [(ch.topic, m.log_time, json.loads(m.data)) for _, ch, m in make_reader(f).iter_messages()]


def test_fast_encoding_round_trips_nonfinite_and_counts_them(tmp_path: Path) -> None:
    p = tmp_path / "fast.mcap"
    w = np.array([1.0, np.nan, np.inf, -np.inf, 2.5])
    with RunWriter(p, {"swarm": SWARM}) as wr:
        assert wr.fast_path  # messages go straight into mcap's open chunk (this mcap version)
        for k in range(300):
            wr.write(observer_topic(SWARM, 1), "tvf.Observer",
                     {"id": 1, "seq": k, "t": k * 0.005, "sent_ns": k, "w": w, "v": np.arange(5.0) + k}, 1000 + k, k)
        wr.write(telemetry_topic(SWARM, 2), "tvf.Telemetry",
                 {"id": 2, "role": "follower", "seq": 0, "t": 0.0, "x": [1.0, float("nan")], "y": [0.5],
                  "c": np.float64("inf"), "tracking_error": None}, 5000, 1)
        assert wr.nonfinite_count == 300 * 3 + 2  # the None is not counted: it was never a number
    run = read_run(p)
    obs = run.observers[1]
    assert len(obs) == 300 and np.array_equal(obs.fields["seq"], np.arange(300.0))
    assert np.isnan(obs.fields["w"][:, 1:4]).all() and (obs.fields["w"][:, [0, 4]] == [1.0, 2.5]).all()
    assert np.array_equal(obs.fields["v"][7], np.arange(5.0) + 7)
    tel = run.agents[2]
    assert np.isnan(tel["x"][0, 1]) and np.isnan(tel["c"][0]) and np.isnan(tel["tracking_error"][0])
    # any MCAP reader: the indexed reader, JSON with null where the values were not finite
    plain = _plain_messages(p)
    assert len(plain) == 301 and [t for _, t, _ in plain] == sorted(t for _, t, _ in plain)
    assert plain[0][2]["w"] == [1.0, None, None, None, 2.5]
    with open(p, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 301
        assert sorted(summary.statistics.channel_message_counts.values()) == [1, 300]
        schemas = {s.name: s for s in summary.schemas.values()}
        assert schemas["tvf.Observer"].encoding == "jsonschema"
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}


def test_files_in_the_earlier_encoding_still_read(tmp_path: Path) -> None:
    """A file as RunWriter wrote it before (json.dumps, Writer.add_message) reads as before."""
    p = tmp_path / "old.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="tvf_mesh/tvf_mesh.run/1")
        w.add_metadata(MANIFEST_METADATA, {"json": json.dumps({"swarm": SWARM, "followers": [1]})})
        sid = w.register_schema("tvf.Telemetry", "jsonschema", json.dumps(SCHEMAS["tvf.Telemetry"]).encode())
        cid = w.register_channel(telemetry_topic(SWARM, 1), "json", sid)
        for k in range(10):
            msg = {"id": 1, "role": "follower", "seq": k, "t": k * 0.1, "x": [k, None], "y": [1.5]}
            w.add_message(cid, 100 + k, json.dumps(msg, separators=(",", ":")).encode(), 100 + k, k)
        w.finish()
    run = read_run(p)
    assert run.recorder == [] and not run.truncated
    assert np.array_equal(run.agents[1]["x"][:, 0], np.arange(10.0)) and np.isnan(run.agents[1]["x"][:, 1]).all()


def test_flush_by_the_callers_clock_and_what_is_on_disk(tmp_path: Path) -> None:
    p = tmp_path / "flush.mcap"
    wr = RunWriter(p, {"swarm": SWARM}, flush_interval_s=0.2)
    assert not wr.maybe_flush()  # nothing to flush
    wr.write(observer_topic(SWARM, 1), "tvf.Observer", {"id": 1, "seq": 0, "t": 0.0, "w": [1.0], "v": [2.0]}, 7, 7)
    assert wr.unflushed_oldest_log_ns == 7 and wr.flushed_log_ns is None
    assert not wr.maybe_flush()  # too soon
    time.sleep(0.25)
    assert wr.maybe_flush()  # no further write needed
    assert wr.flushed_log_ns == 7 and wr.unflushed_oldest_log_ns is None and wr.flush_count >= 1
    # on disk, the writer still open: the stream reader finds the message in a complete chunk
    found = []
    try:
        for rec in StreamReader(io.BytesIO(p.read_bytes()), emit_chunks=True).records:
            if isinstance(rec, Chunk):
                found += [m.log_time for m in breakup_chunk(rec) if isinstance(m, Message)]
    except Exception:  # the end of a file still being written
        pass
    assert found == [7]
    wr.close()


def test_recorder_topic_and_schema() -> None:
    t = recorder_topic(SWARM)
    assert t == "tvf/rec/recorder"
    info = parse_topic(t)
    assert info is not None and info.kind == "recorder" and info.swarm == SWARM
    assert parse_topic("tvf/rec/recorder/3") is None
    assert parse_topic("tvf/rec/obs/3") is not None and parse_topic("tvf/rec/obs/3").kind == "obs"  # type: ignore[union-attr]
    assert SCHEMAS["tvf.RecorderStats"]["properties"]["lag_s"]


def test_record_sink_writes_what_the_decoder_accepts(tmp_path: Path) -> None:
    keys = SwarmKeys(SWARM)
    p = tmp_path / "sink.mcap"
    with RunWriter(p, {"swarm": SWARM}) as wr:
        sink = RecordSink(wr, Decoder(keys, 2), SWARM)
        sink.write(keys.obs(1), encode_observer(1, 0, 0.0, 5, np.array([1.0, 2.0]), np.array([3.0, 4.0])), 10)
        sink.write(keys.obs(1), encode_observer(1, 0, 0.0, 5, np.array([1.0, 2.0]), np.array([3.0, 4.0])), 11)  # replay
        sink.write(keys.obs(2), encode_observer(1, 1, 0.0, 5, np.array([1.0, 2.0]), np.array([3.0, 4.0])), 12)  # wrong key
        sink.write(keys.telemetry(1), encode_record("tel", 1, 0, 0.0, 6, {"role": "follower", "x": [1.0], "y": [2.0]}), 13)
        sink.write(keys.telemetry(1), encode_record("tel", 1, 1, 0.0, 6, {"role": "pilot", "x": [1.0], "y": [2.0]}), 14)
        sink.write(keys.stats(1), encode_record("stats", 1, 0, 0.0, 7, {
            "final": True, "links": {"0": {"src": 0, "received": 3, "age_rx_ms": {"p50": 0.5}}}}), 15)
        assert sink.decoder.rejected == {"replayed": 1, "wrong_key": 1, "role": 1}
        assert sink.final_seen == {1} and sink.heard == {1}
        # an observer log: its samples as if put on obs/1, at the log's receive time; a bad entry
        # is counted and skipped, a log that is not one is refused whole
        def obs(seq: int, sender: int = 1) -> bytes:
            return encode_observer(sender, seq, seq * 0.005, 20 + seq, np.array([1.0, 2.0]), np.array([3.0, float(seq)]))
        assert sink.write(keys.obslog(1), encode_obs_log([obs(1), obs(1), b"\xc1", obs(2)]), 16) == 2
        assert sink.write(keys.obslog(1), b"\x01", 17) == 1  # an int, not a log
        assert sink.write(keys.obslog(2), encode_obs_log([obs(3)]), 18) == 1  # 1's sample in 2's log
        assert sink.decoder.rejected == {"replayed": 2, "wrong_key": 2, "role": 1, "msgpack": 1, "type": 1}
    run = read_run(p)
    o = run.observers[1]
    assert len(o) == 3 and o.fields["w"].tolist() == [[1.0, 2.0]] * 3 and o.fields["v"][:, 1].tolist() == [4.0, 1.0, 2.0]
    assert o.log_time_ns.tolist() == [10, 16, 16] and o.publish_time_ns.tolist() == [5, 21, 22]
    assert len(run.agents[1]) == 1 and run.stats[1][0]["final"] is True
    assert run.links[(1, 0)].fields["age_rx_ms_p50"].tolist() == [0.5]


def _flood(inbox: BoundedInbox, pub_session: zenoh.Session, keys: SwarmKeys, n_tel: int, n_obs: int, n_stats: int) -> None:
    """Interleaved telemetry, observer samples and statistics, then wait until all arrived."""
    pubs = {k: pub_session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
            for k in (keys.telemetry(1), keys.obs(1), keys.stats(1))}
    time.sleep(0.5)  # the subscription is known to the publishers' session
    total = n_tel + n_obs + n_stats + len(inbox.items) + sum(inbox.dropped.values())
    sent = {"tel": 0, "obs": 0, "stats": 0}
    for i in range(max(n_tel, n_obs, n_stats)):
        if i < n_tel:
            pubs[keys.telemetry(1)].put(encode_record("tel", 1, i, i * 0.02, time.time_ns(),
                                                      {"role": "follower", "x": [1.0, 2.0], "y": [1.0]}))
            sent["tel"] += 1
        if i < n_obs:
            pubs[keys.obs(1)].put(encode_observer(1, i, i * 0.005, time.time_ns(), np.ones(2), np.zeros(2)))
            sent["obs"] += 1
        if i < n_stats:
            pubs[keys.stats(1)].put(encode_record("stats", 1, i, i * 1.0, time.time_ns(), {"final": False}))
            sent["stats"] += 1
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and len(inbox.items) + sum(inbox.dropped.values()) < total:
        time.sleep(0.05)
    for p in pubs.values():
        p.undeclare()


def _pair(port: int) -> tuple[zenoh.Session, zenoh.Session]:
    rx = open_session(NetConfig(listen=(f"tcp/127.0.0.1:{port}",), scouting=False))
    tx = open_session(NetConfig(connect=(f"tcp/127.0.0.1:{port}",), scouting=False))
    return rx, tx


def test_inbox_cap_drops_telemetry_first_then_observer_samples_never_statistics() -> None:
    keys = SwarmKeys(f"{SWARM}cap")
    rx, tx = _pair(_free_port())
    inbox = BoundedInbox(rx, keys.everything, cap=100, on_rx=True)  # on Zenoh's receive thread
    try:
        _flood(inbox, tx, keys, n_tel=150, n_obs=150, n_stats=20)  # nobody drains: a starved recorder
        got = list(inbox.items)
    finally:
        inbox.close()
        close_session(tx)
        close_session(rx)
    by_kind = {k: sum(1 for key, _, _ in got if f"/{k}/" in key) for k in ("telemetry", "obs", "stats")}
    assert by_kind["stats"] == 20  # never dropped
    assert inbox.dropped["telemetry"] > 0 and by_kind["telemetry"] + inbox.dropped["telemetry"] == 150
    assert by_kind["obs"] + inbox.dropped["obs"] == 150
    assert inbox.dropped["obs"] > 0 and inbox.dropped["obs"] < inbox.dropped["telemetry"]  # telemetry went first
    # memory bounded: the cap, plus what is never dropped
    assert by_kind["telemetry"] <= 50 and by_kind["telemetry"] + by_kind["obs"] <= 100
    assert len(got) <= 100 + 20 and inbox.queue_max == len(got)
    # telemetry stops being queued at half the cap, observer samples at the cap
    first_tel_dropped = next(i for i in range(150) if i not in {
        json_seq(payload) for key, payload, _ in got if "/telemetry/" in key})
    assert first_tel_dropped <= 50


def json_seq(payload: bytes) -> int:
    import msgpack

    return int(msgpack.unpackb(payload)["seq"])


def test_recorder_fed_faster_than_its_cap_drops_counts_and_says_so(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, example1: tuple[Scenario, Gains],
) -> None:
    """A real Recorder (Zenoh session, polling thread, RunWriter) not drained while the flood comes
    in: the drop policy, the lag figure, the warning, the statistics and the final metadata."""
    sc0, gains = example1
    sc = dataclasses.replace(sc0, name=f"recflood{os.getpid()}")
    keys = SwarmKeys(sc.name)
    port = _free_port()
    settings = RunSettings(net=NetConfig(listen=(f"tcp/127.0.0.1:{port}",), scouting=False), realtime="off")
    out = tmp_path / "flood.mcap"
    n = sc.dynamics.n

    async def main() -> Recorder:
        rec = Recorder(sc, gains, out, settings, queue_cap=200)
        tx = open_session(NetConfig(connect=(f"tcp/127.0.0.1:{port}",), scouting=False))
        try:
            pubs = {k: tx.declare_publisher(k) for k in (keys.telemetry(1), keys.obslog(1), keys.stats(1), keys.epoch)}
            await asyncio.sleep(0.5)
            pubs[keys.epoch].put(encode_record("epoch", 0, 0, 0.0, time.time_ns(), {"epoch_ns": time.time_ns()}))
            for j in range(6):
                pubs[keys.stats(1)].put(encode_record("stats", 1, j, 0.0, time.time_ns(), {"final": False}))

            def obs(i: int) -> bytes:  # each sample in an observer log of its own (the recorder takes them from the logs)
                return encode_obs_log([encode_observer(1, i, i * 0.005, time.time_ns(), np.ones(n), np.zeros(n))])

            async def settle(total: int) -> None:
                deadline = time.monotonic() + 10
                while time.monotonic() < deadline and len(rec.inbox.items) + sum(rec.inbox.dropped.values()) < total:
                    await asyncio.sleep(0.05)

            # in two phases, nobody draining: zenoh-python runs each subscription's callbacks on a
            # thread of its own, so the order in which the kinds reach the cap is the scheduler's
            # (a busy host ran one kind's whole backlog first); past half the cap it is not
            for i in range(150):
                pubs[keys.obslog(1)].put(obs(i))
            await settle(157)
            n0 = len(rec.inbox.items)
            assert n0 == 157 and not any(rec.inbox.dropped.values()), (n0, rec.inbox.dropped)
            for i in range(100):  # then 0.5 s of one agent's streams at once, past half the cap
                pubs[keys.telemetry(1)].put(encode_record("tel", 1, i, i * 0.02, time.time_ns(),
                                                          {"role": "follower", "x": [0.0] * n, "y": [0.0]}))
                pubs[keys.obslog(1)].put(obs(150 + i))
            await settle(357)
            oldest = rec.inbox.items[0][2]
            lag = rec.lag_s()
            assert abs(lag - (time.time_ns() - oldest) / 1e9) < 0.05 and lag > 0
            with caplog.at_level(logging.WARNING, logger="tvf_mesh.agents.recorder"):
                rec.observe()  # drops seen: the warning at once
            assert any("falling behind" in r.getMessage() and "dropped" in r.getMessage() for r in caplog.records)
            while rec.inbox.items:
                rec.drain()
            rec.writer.flush()
            assert rec.lag_s() == 0.0  # everything received is on disk
            rec._sec_start -= 1.0  # a second has passed for the statistics
            rec.observe()
        finally:
            close_session(tx)
            rec.close()
        return rec

    rec = asyncio.run(main())
    dropped = rec.inbox.dropped
    # past half the cap every telemetry row is dropped and observer samples fill the rest of it
    assert dropped == {"telemetry": 100, "obs": 100 - (200 - 157)}, dropped
    run = read_run(out)
    assert len(run.stats[1]) == 6  # statistics are never dropped
    assert run.metadata.get("tvf.epoch") is not None
    assert not run.agents.get(1) and len(run.observers[1]) + dropped["obs"] == 250
    assert run.recorder and run.recorder[-1]["final"] is True
    assert run.recorder[-1]["dropped"] == dropped and run.recorder[-1]["dropped_total"] == sum(dropped.values())
    assert max(s["queue_max"] for s in run.recorder) <= 200 + 6 + 1
    md = json.loads(run.metadata["tvf.recorder"]["json"])
    assert md["dropped"] == dropped and md["queue_cap"] == 200 and md["lag_bound_s"] == RECORDER_LAG_BOUND_S
    assert md["lag_max_s"] > 0 and md["cost_us_mean"] > 0
    assert run.manifest["recorder"]["queue_cap"] == 200


def test_recorder_metrics_over_a_run_with_a_restarted_recorder(tmp_path: Path) -> None:
    """netreport.recorder_metrics reads the 1 Hz statistics back from the file: worst lag against the
    bound, largest queue, median cost, drops added up over both recorders (each counts from 0)."""
    from tvf_mesh.reports.netreport import recorder_metrics

    p = tmp_path / "m.mcap"
    rows = [  # (seq, lag_max_s, queue_max, cost_us, dropped telemetry): a first recorder, then a second
        (0, 0.3, 10, 20.0, 0), (1, 1.4, 900, 40.0, 5), (2, 0.4, 20, 30.0, 7),
        (0, 0.2, 5, 25.0, 0), (1, 0.3, 8, 22.0, 2),
    ]
    with RunWriter(p, {"swarm": SWARM}) as wr:
        for i, (seq, lag, q, cost, tel) in enumerate(rows):
            wr.write(recorder_topic(SWARM), "tvf.RecorderStats", {
                "seq": seq, "final": False, "lag_s": lag, "lag_max_s": lag, "queue": 0, "queue_max": q,
                "cost_us": cost, "dropped": {"telemetry": tel, "obs": 0}, "cpu_share": 0.1, "rss_mb": 50.0 + i,
            }, 1_000 + i, 1_000 + i)
    run = read_run(p)
    assert [r["seq"] for r in run.recorder] == [0, 1, 2, 0, 1]
    m = recorder_metrics(run)
    assert m["recorder_lag_max_s"] == 1.4 and m["recorder_lag_exceeded"] and m["recorder_lag_bound_s"] == 1.0
    assert m["recorder_queue_max"] == 900 and m["recorder_cost_us"] == 25.0
    assert m["recorder_dropped"] == {"telemetry": 9, "obs": 0} and m["recorder_rss_mb_max"] == 54.0
    assert recorder_metrics(dataclasses.replace(run, recorder=[]))["recorder_lag_max_s"] is None


@pytest.mark.parametrize("obs_age_s", [None, 0.3])
def test_inbox_sheds_telemetry_then_observer_samples_while_its_backlog_is_too_old(obs_age_s: float | None) -> None:
    keys = SwarmKeys(f"{SWARM}age")
    rx, tx = _pair(_free_port())
    inbox = BoundedInbox(rx, keys.everything, cap=10_000, on_rx=True, telemetry_age_s=0.3, obs_age_s=obs_age_s)
    try:
        _flood(inbox, tx, keys, n_tel=0, n_obs=100, n_stats=0)  # a backlog nobody drains ...
        time.sleep(0.4)  # ... grows older than the limit
        _flood(inbox, tx, keys, n_tel=40, n_obs=40, n_stats=3)
        got = list(inbox.items)
    finally:
        inbox.close()
        close_session(tx)
        close_session(rx)
    # far below the count cap: the age did it; statistics always get in
    assert inbox.dropped == {"telemetry": 40, "obs": 0 if obs_age_s is None else 40}
    assert sum(1 for key, _, _ in got if "/obs/" in key) == (140 if obs_age_s is None else 100)
    assert sum(1 for key, _, _ in got if "/stats/" in key) == 3


_STARVED = r"""
import asyncio, dataclasses, json, os, sys, threading, time
import numpy as np
from tvf_mesh.agents.recorder import Recorder
from tvf_mesh.agents.runtime import RunSettings
from tvf_mesh.model.design import design_cached
from tvf_mesh.model.topology import load_scenario
from tvf_mesh.net.keys import SwarmKeys
from tvf_mesh.net.transport import NetConfig, close_session, open_session
from tvf_mesh.net.wire import encode_record

topo, out, port = sys.argv[1], sys.argv[2], int(sys.argv[3])
sc0 = load_scenario(topo)
sc = dataclasses.replace(sc0, name=f"recstarved{os.getpid()}")
keys = SwarmKeys(sc.name)
settings = RunSettings(net=NetConfig(listen=(f"tcp/127.0.0.1:{port}",), scouting=False), realtime="on")

def prio():
    return os.sched_getscheduler(0) == os.SCHED_FIFO, os.sched_getparam(0).sched_priority

async def main():
    rec = Recorder(sc, design_cached(sc), out, settings)
    res = {"realtime": rec.realtime, "start": prio()}
    tx = open_session(NetConfig(connect=(f"tcp/127.0.0.1:{port}",), scouting=False))
    pub = tx.declare_publisher(keys.telemetry(1))
    await asyncio.sleep(0.5)
    def put(i):
        pub.put(encode_record("tel", 1, i, i * 0.02, time.time_ns(), {"role": "follower", "x": [0.0]}))
    for i in range(80):  # a backlog the drain loop never takes: this thread is busy elsewhere
        put(i)
    time.sleep(0.6)  # older than BOOST_LAG_S, the drain thread blocked without a drain
    res["before"] = prio()
    for i in range(80, 90):  # the receive thread sees the old backlog
        put(i)
    time.sleep(0.3)
    res["raised"] = prio()
    res["boosted"], res["boosts"], res["from_rx"] = rec.boosted, rec.boosts, rec.boosts_from_rx
    res["lag_s"] = rec.lag_s()
    while rec.inbox.items:
        rec.drain()
    rec.writer.flush()
    rec.observe()  # caught up: the drain thread lowers itself
    res["after"], res["boosted_after"] = prio(), rec.boosted
    close_session(tx)
    rec.close()
    print(json.dumps(res))

asyncio.run(main())
"""


def test_a_starved_drain_thread_is_raised_by_the_receive_thread(tmp_path: Path) -> None:
    """The drain thread cannot notice its own backlog when it gets no CPU (real-time agents on a slow
    host): Zenoh's receive thread, which still runs, raises it to RECORDER_BOOST_PRIORITY once the
    oldest waiting sample is older than BOOST_LAG_S; caught up, the drain thread lowers itself.
    In a process of its own: it is real-time."""
    from tvf_mesh.agents.recorder import BOOST_LAG_S
    from tvf_mesh.net.sched import RECORDER_BOOST_PRIORITY, RECORDER_PRIORITY

    topo = Path(__file__).resolve().parents[2] / "topologies" / "example1.toml"
    r = subprocess.run([sys.executable, "-c", _STARVED, str(topo), str(tmp_path / "s.mcap"), str(_free_port())],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["realtime"] is True, res  # this machine permits SCHED_FIFO (the suite runs as root)
    assert res["start"] == [True, RECORDER_PRIORITY] and res["before"] == [True, RECORDER_PRIORITY], res
    assert res["lag_s"] > BOOST_LAG_S, res
    assert res["raised"] == [True, RECORDER_BOOST_PRIORITY], res
    assert res["boosted"] is True and res["boosts"] == 1 and res["from_rx"] == 1, res
    assert res["after"] == [True, RECORDER_PRIORITY] and res["boosted_after"] is False, res
