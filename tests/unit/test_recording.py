"""Run files: real MCAP written to tmp_path and read back."""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from tvf_mesh.errors import RecordingError
from tvf_mesh.runfile.recording import (
    FORMAT,
    MANIFEST_ATTACHMENT,
    MANIFEST_METADATA,
    RunWriter,
    clear_run,
    encode_message,
    link_topic,
    next_part_path,
    observer_topic,
    parse_topic,
    part_paths,
    read_run,
    recover,
    telemetry_topic,
)

pytestmark = pytest.mark.timeout(60)

SWARM = "ex1"
FOLLOWERS = [1, 2, 3]
LEADER = 0


def manifest() -> dict[str, Any]:
    return {
        "format": FORMAT,
        "source": "simulator",
        "scenario": {"name": "test", "path": "topologies/test.toml", "toml": "[graph]\n"},
        "protocol": {"name": "bounded_input_tracking"},
        "gains": {"beta": 4.0, "K1": [[-3.0, 0.0], [0.0, -3.0]]},
        "settings": {"dt": 0.001, "duration": 2.0, "variant": "continuous", "record_rate": 10.0},
        "segments": [0.0, 1.0],
        "followers": FOLLOWERS,
        "leader": LEADER,
        "report": {"position": [0, 1], "snapshots": []},
        "swarm": SWARM,
        "versions": {"tvf_mesh": "0.1.0"},
    }


def follower_msg(i: int, k: int, t: float) -> dict[str, Any]:
    return {
        "id": i,
        "role": "follower",
        "seq": k,
        "t": t,
        "x": np.array([t, 2 * t, i, -1.0]),
        "y": [t, 2 * t],
        "h": np.array([i, 0.0, 0.0, 0.0]),
        "u": np.array([0.5 * t]),
        "w": [],
        "v": np.full(4, float(k)),
        "c": 1.0 + 0.1 * k,
        "tracking_error": None,
    }


def leader_msg(k: int, t: float) -> dict[str, Any]:
    return {
        "id": 0,
        "role": "leader",
        "seq": k,
        "t": t,
        "x": [t, 0, 0, 0],
        "y": [t, 0],
        "w": [t, 0, 0, 1],
        "u": [1.0],
    }


def write_run(path: Path, n: int = 20, dt: float = 0.1) -> None:
    with RunWriter(path, manifest()) as w:
        for k in range(n):
            t = k * dt
            ns = round(t * 1e9)
            w.write_telemetry(SWARM, LEADER, leader_msg(k, t), ns, ns)
            for i in FOLLOWERS:
                w.write_telemetry(SWARM, i, follower_msg(i, k, t), ns + i, ns)


def test_round_trip_values_counts_manifest(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    write_run(p, n=20)
    run = read_run(p)
    assert not run.truncated and run.problems == ()
    assert run.manifest == manifest()
    assert run.counts == {telemetry_topic(SWARM, a): 20 for a in [LEADER, *FOLLOWERS]}
    assert sorted(run.agents) == [0, 1, 2, 3]
    assert run.followers == FOLLOWERS and run.leader == LEADER
    t = np.arange(20) * 0.1
    for i in FOLLOWERS:
        s = run.agents[i]
        assert s.role == "follower" and len(s) == 20
        np.testing.assert_allclose(s.t, t)
        np.testing.assert_array_equal(s.seq, np.arange(20))
        assert s["x"].shape == (20, 4) and s["y"].shape == (20, 2) and s["u"].shape == (20, 1)
        np.testing.assert_allclose(s["x"][:, 1], 2 * t)
        np.testing.assert_allclose(s["h"][:, 0], i)
        assert s["w"].shape == (20, 0)
        np.testing.assert_allclose(s["c"], 1.0 + 0.1 * np.arange(20))
        assert s["tracking_error"].shape == (20,) and np.all(np.isnan(s["tracking_error"]))
        np.testing.assert_array_equal(s.log_time_ns, np.round(t * 1e9).astype(np.int64) + i)
        np.testing.assert_array_equal(s.publish_time_ns, np.round(t * 1e9).astype(np.int64))
    lead = run.agents[LEADER]
    assert lead.role == "leader"
    np.testing.assert_allclose(lead["w"][:, 3], 1.0)
    with pytest.raises(RecordingError, match="expected telemetry field 'nope'"):
        lead["nope"]


def test_file_layout_schemas_channels_metadata_attachment(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    write_run(p, n=5)
    with open(p, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert [s.name for s in summary.schemas.values()] == ["tvf.Telemetry"]
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        json.loads(next(iter(summary.schemas.values())).data)  # the schema itself is JSON
        topics = sorted(c.topic for c in summary.channels.values())
        assert topics == sorted(telemetry_topic(SWARM, a) for a in [0, 1, 2, 3])
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        assert summary.statistics is not None and summary.statistics.message_count == 20
        meta = list(reader.iter_metadata())
        assert [m.name for m in meta] == [MANIFEST_METADATA]
        assert json.loads(meta[0].metadata["json"]) == manifest()
        att = list(reader.iter_attachments())
        assert [a.name for a in att] == [MANIFEST_ATTACHMENT]
        assert json.loads(att[0].data) == manifest()
        _, _channel, message = next(iter(reader.iter_messages()))
        assert json.loads(message.data)["t"] == 0.0


def test_nonfinite_encoded_as_null_and_counted(tmp_path: Path) -> None:
    data, n = encode_message({"a": float("nan"), "b": np.array([1.0, np.inf, -np.inf]), "c": np.float32(2)})
    assert n == 3
    assert json.loads(data) == {"a": None, "b": [1.0, None, None], "c": 2.0}
    assert b"NaN" not in data and b"Infinity" not in data

    p = tmp_path / "nan.mcap"
    with RunWriter(p, {"format": FORMAT, "swarm": SWARM, "bad": math.nan}) as w:
        msg = follower_msg(1, 0, 0.0)
        msg["c"] = float("nan")
        msg["x"] = np.array([np.nan, 1.0, np.inf, 2.0])
        w.write_telemetry(SWARM, 1, msg, 0, 0)
        assert w.nonfinite_count == 3
    with open(p, "rb") as f:
        raw = next(iter(make_reader(f).iter_messages()))[2].data
    obj = json.loads(raw)  # strict JSON parse succeeded
    assert obj["c"] is None and obj["x"] == [None, 1.0, None, 2.0]
    run = read_run(p)
    assert run.manifest["bad"] is None
    s = run.agents[1]
    assert np.isnan(s["c"][0]) and np.isnan(s["x"][0, 0]) and s["x"][0, 1] == 1.0


@pytest.mark.parametrize("kind", ["missing_dir", "directory"])
def test_unwritable_path_refused_naming_path_and_os_error(tmp_path: Path, kind: str) -> None:
    p = tmp_path / "no" / "such" / "run.mcap" if kind == "missing_dir" else tmp_path
    with pytest.raises(RecordingError) as info:
        RunWriter(p, manifest())
    text = str(info.value)
    assert str(p) in text
    assert ("No such file or directory" in text) if kind == "missing_dir" else ("Is a directory" in text)


def test_periodic_flush_puts_complete_chunks_on_disk(tmp_path: Path) -> None:
    p = tmp_path / "live.mcap"
    snap = tmp_path / "snap.mcap"
    w = RunWriter(p, manifest(), flush_interval_s=0.05)
    try:
        w.write_telemetry(SWARM, 1, follower_msg(1, 0, 0.0), 0, 0)
        shutil.copy(p, snap)  # interval not elapsed: the message is still in the open chunk
        early = read_run(snap)
        assert early.truncated and early.counts == {} and early.manifest == manifest()
        time.sleep(0.08)
        w.write_telemetry(SWARM, 1, follower_msg(1, 1, 0.1), 1, 1)  # triggers the flush
        shutil.copy(p, snap)  # what a killed writer leaves behind
        killed = read_run(snap)
        assert killed.truncated and killed.problems
        assert killed.counts == {telemetry_topic(SWARM, 1): 2}
        np.testing.assert_allclose(killed.agents[1].t, [0.0, 0.1])
    finally:
        w.close()
    assert not read_run(p).truncated


def test_a_writer_flushed_for_hours_keeps_its_chunk_indexes_on_disk_not_in_memory(tmp_path: Path) -> None:
    """The recorder finishes a chunk every flush (4 a second); mcap's Writer kept one ChunkIndex
    object per chunk for the summary (~2.7 KB each with 35 channels: 0.6 MB a minute, the hour
    soak's recorder grew 165 -> 189 MB). RunWriter keeps them in an anonymous file: traced memory
    stays flat over 1500 flushes (6 min of a recorder), and the summary still indexes every chunk
    (an indexed read finds every message, in order)."""
    import tracemalloc

    p = tmp_path / "long.mcap"
    topics = [telemetry_topic(SWARM, 1 + i % 7) for i in range(7)] + [link_topic(SWARM, d, s) for d in range(1, 5)
                                                                       for s in range(0, 7) if s != d]
    tracemalloc.start()
    try:
        w = RunWriter(p, manifest(), flush_interval_s=1e9)
        marks = []
        for f in range(1500):
            for j, tp in enumerate(topics):
                w.write(tp, "tvf.Link" if "/link/" in tp else "tvf.Telemetry", {"seq": f, "x": [0.5] * 4},
                        f * 10_000_000 + j, f * 10_000_000 + j)
            w.flush()
            if f in (100, 1499):
                marks.append(tracemalloc.get_traced_memory()[0])
        w.close()
    finally:
        tracemalloc.stop()
    per_chunk = (marks[1] - marks[0]) / 1399
    # seen: ~5 bytes a chunk (the record lengths); the writer's own list took ~2500 with these 31 channels
    assert per_chunk < 100, f"{per_chunk:.0f} bytes of memory per flushed chunk"
    with open(p, "rb") as fh:
        r = make_reader(fh)
        summary = r.get_summary()
        assert summary is not None and len(summary.chunk_indexes) == 1500
        assert [c.message_start_time for c in summary.chunk_indexes][:3] == [0, 10_000_000, 20_000_000]
        logs = [m.log_time for _, _, m in r.iter_messages()]
    assert len(logs) == 1500 * len(topics) and logs == sorted(logs)
    assert w.message_count == len(logs)


def test_truncated_file_recovers_complete_chunks(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    w = RunWriter(p, manifest(), flush_interval_s=1e6)
    for k in range(10):
        w.write_telemetry(SWARM, 1, follower_msg(1, k, 0.1 * k), k, k)
    w.flush()
    size_first = p.stat().st_size
    for k in range(10, 30):
        w.write_telemetry(SWARM, 1, follower_msg(1, k, 0.1 * k), k, k)
    w.flush()
    size_second = p.stat().st_size
    w.close()
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    for size, expect in [((size_first + size_second) // 2, 10), (size_second, 30), (size_first, 10)]:
        cut.write_bytes(data[:size])
        run = read_run(cut)
        assert run.truncated
        assert run.counts == {telemetry_topic(SWARM, 1): expect}
        np.testing.assert_array_equal(run.agents[1].seq, np.arange(expect))
    cut.write_bytes(data[:100])  # header complete, manifest metadata cut
    with pytest.raises(RecordingError, match=r"cut\.mcap.*expected metadata 'tvf.manifest'"):
        read_run(cut)


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"run file .*absent\.mcap: expected a readable MCAP file, got: No such file"):
        read_run(tmp_path / "absent.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(RecordingError, match=r"junk\.mcap: expected an MCAP file"):
        read_run(junk)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match=r"empty\.mcap: expected an MCAP file"):
        read_run(empty)


def test_writer_lifecycle_and_validation(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    w = RunWriter(p, manifest())
    with pytest.raises(RecordingError, match="expected id 2, got id 1"):
        w.write_telemetry(SWARM, 2, follower_msg(1, 0, 0.0), 0, 0)
    with pytest.raises(RecordingError, match="expected role"):
        w.write_telemetry(SWARM, 1, {"id": 1, "role": "boss", "seq": 0, "t": 0.0}, 0, 0)
    with pytest.raises(RecordingError, match="expected one of"):
        w.write("tvf/ex1/other", "tvf.Nope", {"a": 1}, 0, 0)
    with pytest.raises(RecordingError, match="JSON-able"):
        w.write_telemetry(SWARM, 1, {**follower_msg(1, 0, 0.0), "x": object()}, 0, 0)
    with pytest.raises(RecordingError, match="non-negative"):
        w.write_telemetry(SWARM, 1, follower_msg(1, 0, 0.0), -1, 0)
    w.write_metadata("tvf.metrics", {"final": 0.5})
    w.close()
    w.close()  # idempotent
    assert w.closed
    with pytest.raises(RecordingError, match="after close"):
        w.write_telemetry(SWARM, 1, follower_msg(1, 0, 0.0), 0, 0)
    run = read_run(p)
    assert run.counts == {} and json.loads(run.metadata["tvf.metrics"]["json"]) == {"final": 0.5}
    with pytest.raises(RecordingError, match="flush_interval_s"):
        RunWriter(tmp_path / "x.mcap", manifest(), flush_interval_s=0.0)


def test_write_many_writes_what_write_writes_byte_for_byte(tmp_path: Path) -> None:
    def obs(seq: int, w0: float) -> dict[str, Any]:
        return {"id": 2, "inc": 7, "seq": seq, "t": seq / 200, "sent_ns": 1000 + seq, "w": [w0, 1.0], "v": [0.0, -2.5]}

    batches = [[obs(0, 0.5), obs(1, math.nan)], [], [obs(2, 1e300), obs(3, -0.0), obs(4, 3.0)]]
    one, many = tmp_path / "one.mcap", tmp_path / "many.mcap"
    a, b = RunWriter(one, manifest()), RunWriter(many, manifest())
    for i, batch in enumerate(batches):
        for m in batch:
            a.write(observer_topic(SWARM, 2), "tvf.Observer", m, 5000 + i, m["sent_ns"])
        b.write_many(observer_topic(SWARM, 2), "tvf.Observer", batch, 5000 + i, "sent_ns")
    assert (b.message_count, b.counts, b.nonfinite_count) == (a.message_count, a.counts, a.nonfinite_count) == (
        5, {observer_topic(SWARM, 2): 5}, 1)
    assert b.unflushed_oldest_log_ns == a.unflushed_oldest_log_ns == 5000
    with pytest.raises(RecordingError, match="expected an int 'sent_ns' >= 0 and an int 'seq'"):
        b.write_many(observer_topic(SWARM, 2), "tvf.Observer", [obs(5, 0.0), {**obs(6, 0.0), "sent_ns": -1}], 6000, "sent_ns")
    assert b.message_count == 6 and b.counts[observer_topic(SWARM, 2)] == 6  # what went in before the bad one counts
    a.write(observer_topic(SWARM, 2), "tvf.Observer", obs(5, 0.0), 6000, 1005)
    a.close()
    b.close()
    with pytest.raises(RecordingError, match="after close"):
        b.write_many(observer_topic(SWARM, 2), "tvf.Observer", [obs(7, 0.0)], 0, "sent_ns")

    def records(p: Path) -> list[tuple[int, int, int, bytes]]:
        with p.open("rb") as f:
            return [(m.sequence, m.log_time, m.publish_time, m.data) for _, _, m in make_reader(f).iter_messages()]

    assert records(many) == records(one) and len(records(one)) == 6


def test_observer_and_link_series_and_reordering(tmp_path: Path) -> None:
    p = tmp_path / "net.mcap"
    with RunWriter(p, {**manifest(), "source": "network"}) as w:
        # telemetry received out of order: the reader sorts by swarm time t
        for k in [2, 0, 1]:
            w.write_telemetry(SWARM, 1, follower_msg(1, k, 0.1 * k), 10 + k, 10 + k)
        for k in range(3):
            w.write_observer(
                SWARM,
                1,
                {"id": 1, "seq": k, "t": 0.1 * k, "sent_ns": 100 + k, "w": [k, 0], "v": [0, k]},
                k,
                k,
            )
            w.write_link(SWARM, 2, 1, {"dst": 2, "src": 1, "received": k, "lost": 0, "age_ms": 1.5}, k, k)
        w.write("tvf/other_swarm/telemetry/9", "tvf.Telemetry", follower_msg(9, 0, 0.0), 0, 0)
    run = read_run(p)
    np.testing.assert_array_equal(run.agents[1].seq, [0, 1, 2])
    np.testing.assert_allclose(run.agents[1].t, [0.0, 0.1, 0.2])
    np.testing.assert_array_equal(run.agents[1].log_time_ns, [10, 11, 12])
    assert 9 not in run.agents  # another swarm's topic is counted but not read as an agent
    assert run.counts["tvf/other_swarm/telemetry/9"] == 1
    obs = run.observers[1]
    assert len(obs) == 3 and obs.topic == observer_topic(SWARM, 1)
    np.testing.assert_allclose(obs.fields["w"][:, 0], [0, 1, 2])
    np.testing.assert_allclose(obs.fields["sent_ns"], [100, 101, 102])
    link = run.links[(2, 1)]
    np.testing.assert_allclose(link.fields["received"], [0, 1, 2])
    np.testing.assert_allclose(link.fields["age_ms"], 1.5)


def test_topics() -> None:
    assert telemetry_topic("ex1", 3) == "tvf/ex1/telemetry/3"
    assert observer_topic("ex1", np.int64(3)) == "tvf/ex1/obs/3"  # type: ignore[arg-type]
    assert link_topic("ex1", 2, 1) == "tvf/ex1/link/2/1"
    info = parse_topic("tvf/ex1/link/2/1")
    assert info is not None and (info.kind, info.agent_id, info.src) == ("link", 2, 1)
    info = parse_topic("tvf/ex1/telemetry/7")
    assert info is not None and (info.swarm, info.kind, info.agent_id) == ("ex1", "telemetry", 7)
    assert parse_topic("foo/bar") is None
    with pytest.raises(RecordingError, match="swarm name"):
        telemetry_topic("a/b", 1)
    with pytest.raises(RecordingError, match="integer agent id"):
        telemetry_topic("ex1", 1.5)  # type: ignore[arg-type]


def test_parts_of_a_run_are_found_merged_and_recovered(tmp_path: Path) -> None:
    """A second recorder on the same --out writes part 1 instead of overwriting; read_run merges
    the parts; recover writes one finished file with every message."""
    out = tmp_path / "run.mcap"
    assert next_part_path(out) == (out, 0)
    with RunWriter(out, manifest()) as w:
        for k in range(3):
            w.write_observer(SWARM, 1, {"id": 1, "inc": 5, "seq": k, "t": k * 0.01, "w": [0.0], "v": [0.0]}, k, k)
    assert next_part_path(out) == (tmp_path / "run.part1.mcap", 1)
    with RunWriter(tmp_path / "run.part1.mcap", manifest()) as w:
        for k in range(4):
            w.write_observer(SWARM, 1, {"id": 1, "inc": 5, "seq": 10 + k, "t": 1 + k * 0.01, "w": [1.0], "v": [0.0]},
                             100 + k, 100 + k)
    (tmp_path / "run.partx.mcap").write_bytes(b"not a part")  # not <stem>.part<k>: ignored
    assert next_part_path(out) == (tmp_path / "run.part2.mcap", 2)
    assert part_paths(out) == [tmp_path / "run.part1.mcap"]
    run = read_run(out)
    assert run.parts == (tmp_path / "run.part1.mcap",)
    assert run.observers[1].fields["seq"].tolist() == [0, 1, 2, 10, 11, 12, 13]
    assert read_run(out, parts=False).observers[1].fields["seq"].tolist() == [0, 1, 2]
    res = recover(out, tmp_path / "fixed.mcap")
    assert res["messages"] == 7 and [f["messages"] for f in res["files"]] == [3, 4]
    fixed = read_run(tmp_path / "fixed.mcap", parts=False)
    assert fixed.observers[1].fields["seq"].tolist() == [0, 1, 2, 10, 11, 12, 13] and not fixed.truncated
    with pytest.raises(RecordingError, match="expected a new file, got one of the run's own files"):
        recover(out, tmp_path / "run.part1.mcap")


def test_a_new_run_clears_an_earlier_runs_file_and_parts_only(tmp_path: Path) -> None:
    """clear_run (called by `tvf swarm` and `tvf lab` before a run): the file and its parts go,
    anything else beside them stays."""
    out = tmp_path / "run.mcap"
    assert clear_run(out) == []
    for name in ("run.mcap", "run.part1.mcap", "run.part3.mcap", "run.partx.mcap", "run.report.json", "other.mcap"):
        (tmp_path / name).write_bytes(b"x")
    assert clear_run(out) == [out, tmp_path / "run.part1.mcap", tmp_path / "run.part3.mcap"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.mcap", "run.partx.mcap", "run.report.json"]
    assert next_part_path(out) == (out, 0)
    (tmp_path / "run.part1.mcap").mkdir()  # not a file: left alone (the recorder would refuse it)
    assert clear_run(out) == []
