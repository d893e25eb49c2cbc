"""The Foxglove scene (SceneUpdate, FrameTransform, the formation's errors) and the layout: built from
positions, written by RunWriter, read back with mcap's own protobuf decoder against Foxglove's
published schemas."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import pytest

from tests.conftest import ROOT, TOPOLOGIES
from tests.foxglove_check import channel_topics, check_schema, decoded
from tvf_mesh.model.topology import load_scenario
from tvf_mesh.runfile.layout import layout_for_scenario, layout_topics
from tvf_mesh.runfile.recording import RunWriter, link_topic, read_run, telemetry_topic
from tvf_mesh.runfile.scene import SCENE_PERIOD_S, SceneBuilder, formation_topic, scene_topic, transform_topic

H = {1: (1.0, 0.0), 2: (0.0, 2.0), 3: (-3.0, 0.0)}


def _flat(points: list[tuple[float, float]]) -> list[float]:
    return [c for p in points for c in p]


def _builder() -> SceneBuilder:
    return SceneBuilder(swarm="sc", followers=(1, 2, 3), leader=0, edges=((0, 1), (1, 2), (2, 3)))


def _feed(b: SceneBuilder, t: float, x0: tuple[float, float], miss: float = 0.0) -> bool:
    due = b.update(0, t, [x0[0], x0[1], 9.0], None)
    for a, h in H.items():
        # followers at h_i + x_0, follower 3 off its target by `miss` along x
        x = [x0[0] + h[0] + (miss if a == 3 else 0.0), x0[1] + h[1], 0.0]
        due = b.update(a, t, x, [h[0], h[1], 0.0]) or due
    return due


def test_the_scene_is_due_at_its_rate_of_swarm_time_and_names_each_error() -> None:
    b = _builder()
    emitted = []
    for k in range(0, 501):  # 5 s at 100 Hz
        t = k / 100
        if _feed(b, t, (t, 0.5 * t), miss=0.25):
            msgs = b.build(t, 1_000_000_000 + k * 10_000_000)
            emitted.append((t, msgs))
    assert len(emitted) == pytest.approx(5.0 / SCENE_PERIOD_S + 1, abs=1)
    gaps = [b2[0] - b1[0] for b1, b2 in itertools.pairwise(emitted)]
    assert all(g == pytest.approx(SCENE_PERIOD_S, abs=0.011) for g in gaps), gaps
    topics = [m.topic for m in emitted[-1][1]]
    assert topics == [scene_topic("sc"), transform_topic("sc"), formation_topic("sc")]
    errs = json.loads(emitted[-1][1][2].data)
    assert errs["e1"] == pytest.approx(0.0, abs=1e-12) and errs["e2"] == pytest.approx(0.0, abs=1e-12)
    assert errs["e3"] == pytest.approx(0.25) and errs["error_max"] == pytest.approx(0.25)


def test_a_written_scene_decodes_with_mcaps_protobuf_decoder_against_foxgloves_schemas(tmp_path: Path) -> None:
    b = _builder()
    p = tmp_path / "scene.mcap"
    n = 0
    with RunWriter(p, {"swarm": "sc"}) as w:
        for k in range(0, 101):
            t = k / 50
            x0 = (2.0 * t, -t)
            if _feed(b, t, x0):
                for m in b.build(t, 10**18 + k):
                    w.write_encoded(m.topic, m.schema_name, m.schema_encoding, m.schema_data, m.message_encoding,
                                    m.data, 10**18 + k, 10**18 + k)
                n += 1
            w.write(telemetry_topic("sc", 1), "tvf.Telemetry", {"id": 1, "role": "follower", "seq": k, "t": t,
                                                                "x": [0.0], "y": [0.0]}, 10**18 + k, 10**18 + k)
    got = decoded(p, [scene_topic("sc"), transform_topic("sc")])
    assert len(got[scene_topic("sc")]) == n and len(got[transform_topic("sc")]) == n
    for schema, channel, _ in got[scene_topic("sc")][:1] + got[transform_topic("sc")][:1]:
        check_schema(schema)
        assert channel.message_encoding == "protobuf"
    _, _, last = got[scene_topic("sc")][-1]
    ents = {e.id: e for e in last.entities}
    assert set(ents) == {"agents", "targets", "edges"} and all(e.frame_id == "world" for e in ents.values())
    x0 = (4.0, -2.0)  # t = 2
    spheres = [(s.pose.position.x, s.pose.position.y) for s in ents["agents"].spheres]
    assert _flat(spheres) == pytest.approx(_flat([(x0[0] + h[0], x0[1] + h[1]) for h in H.values()]))
    goals = [(s.pose.position.x, s.pose.position.y) for s in ents["targets"].spheres]
    assert _flat(goals) == pytest.approx(_flat(spheres))  # every follower on its target
    (cube,) = ents["agents"].cubes
    assert (cube.pose.position.x, cube.pose.position.y) == pytest.approx(x0)
    assert [t.text for t in ents["agents"].texts] == ["1", "2", "3", "leader"]
    assert all(s.pose.orientation.w == 1.0 for s in ents["agents"].spheres)  # a valid rotation
    (edges,) = ents["edges"].lines
    assert edges.type == 2 and len(edges.points) == 2 * 3  # LINE_LIST, one segment per edge
    _, _, tf = got[transform_topic("sc")][-1]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "leader")
    assert (tf.translation.x, tf.translation.y) == pytest.approx(x0)
    # the run's own reader still reads the file (it skips the protobuf channels)
    run = read_run(p)
    assert not run.truncated and len(run.agents[1]) == 101


def test_non_finite_positions_are_left_out_of_the_scene_not_drawn_at_nan() -> None:
    b = _builder()
    b.update(0, 0.0, [0.0, 0.0], None)
    b.update(1, 0.0, [math.nan, 0.0], [1.0, 0.0])
    b.update(2, 0.0, [0.0, 2.0], [0.0, 2.0])
    scene = b.build(0.0, 1)[0]
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    ents = {e.id: e for e in SceneUpdate.FromString(scene.data).entities}
    assert len(ents["agents"].spheres) == 1  # follower 2 only; 3 never seen, 1 not finite
    assert all(math.isfinite(s.pose.position.x) for e in ents.values() for s in e.spheres)


def test_the_shipped_layout_is_the_generated_one_and_names_the_recorders_topics() -> None:
    sc = load_scenario(TOPOLOGIES / "example1.toml")
    lay = layout_for_scenario(sc)
    shipped = json.loads((ROOT / "deploy" / "foxglove-layout.json").read_text())
    assert shipped == lay, "deploy/foxglove-layout.json is stale: regenerate it with `tvf layout topologies/example1.toml`"
    s = sc.name
    want = {scene_topic(s), formation_topic(s)} | {telemetry_topic(s, a) for a in sc.graph.followers} | {
        link_topic(s, e.dst, e.src) for e in sc.graph.edges}
    assert layout_topics(lay) == want
    panels = lay["configById"]
    assert {k.split("!")[0] for k in panels} == {"3D", "Plot"}


def test_layout_topics_reads_unquoted_paths_too() -> None:
    lay = {"configById": {"Plot!a": {"paths": [{"value": "/a/b.c"}, {"value": '"x/y".z'}]}, "3D!b": {"topics": {"s": {}}}}}
    assert layout_topics(lay) == {"/a/b", "x/y", "s"}


def test_channel_topics_lists_a_written_file(tmp_path: Path) -> None:
    p = tmp_path / "t.mcap"
    with RunWriter(p, {"swarm": "sc"}) as w:
        w.write(telemetry_topic("sc", 1), "tvf.Telemetry", {"id": 1, "role": "follower", "seq": 0, "t": 0.0,
                                                            "x": [0.0], "y": [0.0]}, 1, 1)
    assert channel_topics(p) == {telemetry_topic("sc", 1)}


def test_recover_keeps_the_scene_as_it_was(tmp_path: Path) -> None:
    from tvf_mesh.runfile.recording import recover

    b = _builder()
    p = tmp_path / "run.mcap"
    sent = []
    with RunWriter(p, {"swarm": "sc"}) as w:
        for k in range(0, 60):
            t = k / 50
            w.write(telemetry_topic("sc", 1), "tvf.Telemetry", {"id": 1, "role": "follower", "seq": k, "t": t,
                                                                "x": [0.0], "y": [0.0]}, 10**18 + k, 10**18 + k)
            if _feed(b, t, (t, t)):
                for m in b.build(t, 10**18 + k):
                    w.write_encoded(m.topic, m.schema_name, m.schema_encoding, m.schema_data, m.message_encoding,
                                    m.data, 10**18 + k, 10**18 + k)
                    sent.append((m.topic, m.data))
    res = recover(p, tmp_path / "rec.mcap")
    topics = [scene_topic("sc"), transform_topic("sc"), formation_topic("sc")]
    before, after = decoded(p, topics[:2]), decoded(tmp_path / "rec.mcap", topics[:2])
    assert [m.SerializeToString() for _, _, m in after[topics[0]]] == [d for t, d in sent if t == topics[0]]
    assert len(after[topics[1]]) == len(before[topics[1]]) > 0
    assert channel_topics(tmp_path / "rec.mcap") == set(topics) | {telemetry_topic("sc", 1)}
    assert res["messages"] == 60 + len(sent)
