"""The formation as Foxglove understands it without user scripts: ``foxglove.SceneUpdate`` and
``foxglove.FrameTransform`` (protobuf, Foxglove's published schemas) and a small JSON channel of
per-follower tracking errors for the Plot panel.

Pure: positions in, encoded messages out (no clock, no I/O). The recorder feeds it the telemetry it
records and writes what it returns at a decimated rate (:data:`SCENE_PERIOD_S`), so the scene costs a
few percent of the file, not a second copy of it.

What the 3D panel shows, in frame ``world`` (the plane ``manifest.report.position`` of the state):
each follower (coloured sphere, labelled), its target h_i + x_0 (a translucent sphere and a thin line
from the follower to it), the leader (a black cube) and the graph's edges (src -> dst lines). The
transform ``world -> leader`` lets a user follow the formation (display frame ``leader``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from tvf_mesh.errors import RecordingError

SCENE_PERIOD_S = 0.1  # 10 Hz: smooth enough to watch, ~4 % of the run file
SCHEMA_ENCODING = "protobuf"
MESSAGE_ENCODING = "protobuf"
FORMATION_SCHEMA = "tvf.Formation"


def scene_topic(swarm: str) -> str:
    return f"tvf/{swarm}/scene"


def transform_topic(swarm: str) -> str:
    return f"tvf/{swarm}/tf"


def formation_topic(swarm: str) -> str:
    return f"tvf/{swarm}/formation"


def _pb() -> Any:
    try:
        from foxglove_schemas_protobuf import FrameTransform_pb2, SceneUpdate_pb2
    except ImportError as e:  # a dependency of the package: only a broken install lands here
        raise RecordingError(
            "scene: expected the package foxglove-schemas-protobuf (Foxglove's published schemas), "
            f"found none: {e}"
        ) from e
    return SceneUpdate_pb2, FrameTransform_pb2


def file_descriptor_set(message_cls: Any) -> bytes:
    """The FileDescriptorSet of a protobuf message class, dependencies first: an MCAP protobuf schema."""
    from google.protobuf.descriptor_pb2 import FileDescriptorProto, FileDescriptorSet  # type: ignore[import-untyped]

    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: Any) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        proto = FileDescriptorProto()
        fd.CopyToProto(proto)
        fds.file.append(proto)

    add(message_cls.DESCRIPTOR.file)
    return bytes(fds.SerializeToString())


class SceneMessage(NamedTuple):
    """One encoded message for the run file (and the live server)."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    data: bytes


# follower colours: a qualitative palette (tab10), cycled
_PALETTE = (
    (0.12, 0.47, 0.71), (1.00, 0.50, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.40, 0.74),
    (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.50, 0.50, 0.50), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81),
)


@dataclass
class SceneBuilder:
    """Latest positions of every agent; :meth:`due` and :meth:`build` emit the scene at a fixed rate
    of swarm time (the telemetry's ``t``), whichever agent's sample crosses the next emission time.

    ``position``: the two state indices of the plane; ``edges``: (src, dst) agent ids; ``size``: the
    spheres' diameter in the plane's units (chosen from the shape's extent by the caller)."""

    swarm: str
    followers: Sequence[int]
    leader: int | None
    edges: Sequence[tuple[int, int]]
    position: tuple[int, int] = (0, 1)
    size: float | None = None  # None: a tenth of the shape's extent on the plane, once seen
    period_s: float = SCENE_PERIOD_S
    _pos: dict[int, tuple[float, float]] = field(default_factory=dict)
    _offset: dict[int, tuple[float, float]] = field(default_factory=dict)  # h_i on the plane
    _t0: float | None = None  # swarm time of the first scene; the n-th is due at t0 + n * period
    _n: int = 0
    emitted: int = 0

    def __post_init__(self) -> None:
        self._followers = set(self.followers)
        self._schema_cache: dict[str, bytes] = {}
        self._formation_schema: bytes | None = None

    def update(self, agent_id: int, t: float, x: Sequence[float] | Any, h: Sequence[float] | Any | None) -> bool:
        """Take one agent's sample (its state x and, for a follower, its shape h); True when a scene is
        due at t. Samples with too short a state or non-finite positions are ignored (the recording
        keeps them; the scene just does not draw them)."""
        i, j = self.position
        try:
            p = (float(x[i]), float(x[j]))
        except (IndexError, TypeError, ValueError):
            return False
        if math.isfinite(p[0]) and math.isfinite(p[1]):
            self._pos[agent_id] = p
        if h is not None and agent_id in self._followers:
            try:
                o = (float(h[i]), float(h[j]))
            except (IndexError, TypeError, ValueError):
                o = (math.nan, math.nan)
            if math.isfinite(o[0]) and math.isfinite(o[1]):
                self._offset[agent_id] = o
        return self.due(t)

    def due(self, t: float) -> bool:
        if not math.isfinite(t):
            return False
        if self._t0 is None:
            self._t0 = t
        # on the grid t0 + n * period, with a tolerance: sums of float periods drift past it
        return t >= self._t0 + self._n * self.period_s - 1e-9

    def _reference(self) -> tuple[float, float] | None:
        """x_0 on the plane; leaderless: the followers' mean of x_i - h_i."""
        if self.leader is not None:
            return self._pos.get(self.leader)
        pts = [(p[0] - self._offset[a][0], p[1] - self._offset[a][1])
               for a, p in self._pos.items() if a in self._offset]
        if not pts:
            return None
        return (sum(p[0] for p in pts) / len(pts), sum(p[1] for p in pts) / len(pts))

    def errors(self) -> dict[int, float]:
        """‖x_i − h_i − x_0‖ on the plane for every follower seen (the Plot panel's tracking error)."""
        ref = self._reference()
        if ref is None:
            return {}
        out: dict[int, float] = {}
        for a in self.followers:
            p, o = self._pos.get(a), self._offset.get(a)
            if p is not None and o is not None:
                out[a] = math.hypot(p[0] - o[0] - ref[0], p[1] - o[1] - ref[1])
        return out

    def build(self, t: float, stamp_ns: int) -> list[SceneMessage]:
        """The messages due at swarm time t, stamped ``stamp_ns``: the scene, the leader's transform
        and the formation's errors. Advances the next emission time by whole periods past t."""
        SU, FT = _pb()
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        ref = self._reference()
        upd = SU.SceneUpdate()

        def entity(eid: str) -> Any:
            e = upd.entities.add()
            e.timestamp.seconds, e.timestamp.nanos = sec, nsec
            e.frame_id = "world"
            e.id = eid
            return e

        def pose(prim: Any, p: tuple[float, float], z: float = 0.0) -> None:
            prim.pose.position.x, prim.pose.position.y, prim.pose.position.z = p[0], p[1], z
            prim.pose.orientation.w = 1.0

        def colour(prim: Any, rgb: tuple[float, float, float], a: float = 1.0) -> None:
            prim.color.r, prim.color.g, prim.color.b, prim.color.a = rgb[0], rgb[1], rgb[2], a

        s = self.size if self.size is not None else scene_size(c for o in self._offset.values() for c in o)
        agents, targets = entity("agents"), entity("targets")
        for k, a in enumerate(self.followers):
            rgb = _PALETTE[k % len(_PALETTE)]
            p = self._pos.get(a)
            if p is not None:
                sp = agents.spheres.add()
                pose(sp, p)
                sp.size.x = sp.size.y = sp.size.z = s
                colour(sp, rgb)
                tx = agents.texts.add()
                pose(tx, p, s)
                tx.billboard, tx.scale_invariant, tx.font_size, tx.text = True, True, 14.0, f"{a}"
                colour(tx, (0.1, 0.1, 0.1))
            o = self._offset.get(a)
            if ref is not None and o is not None:
                goal = (o[0] + ref[0], o[1] + ref[1])
                sp = targets.spheres.add()
                pose(sp, goal)
                sp.size.x = sp.size.y = sp.size.z = s
                colour(sp, rgb, 0.3)
                if p is not None:
                    ln = targets.lines.add()
                    ln.type = 2  # LINE_LIST
                    ln.pose.orientation.w = 1.0
                    ln.thickness, ln.scale_invariant = 1.0, True
                    for q in (p, goal):
                        pt = ln.points.add()
                        pt.x, pt.y = q
                    colour(ln, rgb, 0.6)
        if self.leader is not None and self.leader in self._pos:
            cb = agents.cubes.add()
            pose(cb, self._pos[self.leader])
            cb.size.x = cb.size.y = cb.size.z = s
            colour(cb, (0.0, 0.0, 0.0))
            tx = agents.texts.add()
            pose(tx, self._pos[self.leader], s)
            tx.billboard, tx.scale_invariant, tx.font_size, tx.text = True, True, 14.0, "leader"
            colour(tx, (0.0, 0.0, 0.0))
        edges = entity("edges")
        ln = edges.lines.add()
        ln.type = 2  # LINE_LIST: one segment per edge
        ln.pose.orientation.w = 1.0
        ln.thickness, ln.scale_invariant = 1.0, True
        colour(ln, (0.4, 0.4, 0.4), 0.5)
        for src, dst in self.edges:
            if src in self._pos and dst in self._pos:
                for q in (self._pos[src], self._pos[dst]):
                    pt = ln.points.add()
                    pt.x, pt.y = q
        out = [SceneMessage(scene_topic(self.swarm), "foxglove.SceneUpdate", SCHEMA_ENCODING,
                            self._schema("scene", SU.SceneUpdate), MESSAGE_ENCODING, upd.SerializeToString())]
        if ref is not None:
            tf = FT.FrameTransform()
            tf.timestamp.seconds, tf.timestamp.nanos = sec, nsec
            tf.parent_frame_id, tf.child_frame_id = "world", "leader" if self.leader is not None else "formation"
            tf.translation.x, tf.translation.y = ref
            tf.rotation.w = 1.0
            out.append(SceneMessage(transform_topic(self.swarm), "foxglove.FrameTransform", SCHEMA_ENCODING,
                                    self._schema("tf", FT.FrameTransform), MESSAGE_ENCODING, tf.SerializeToString()))
        errs = self.errors()
        if errs:
            import orjson

            body: dict[str, Any] = {"t": t, "error_max": max(errs.values())}
            body.update({f"e{a}": e for a, e in errs.items()})
            if self._formation_schema is None:
                self._formation_schema = orjson.dumps(formation_schema(self.followers))
            out.append(SceneMessage(formation_topic(self.swarm), FORMATION_SCHEMA, "jsonschema",
                                    self._formation_schema, "json", orjson.dumps(body)))
        self.emitted += 1
        t0 = t if self._t0 is None else self._t0
        self._t0 = t0
        self._n = max(self._n + 1, math.floor((t - t0) / self.period_s + 1e-9) + 1)
        return out

    def _schema(self, key: str, cls: Any) -> bytes:
        data = self._schema_cache.get(key)
        if data is None:
            data = self._schema_cache[key] = file_descriptor_set(cls)
        return data


def scene_size(extents: Iterable[float]) -> float:
    """Sphere diameter for a formation whose offsets span ``extents`` on the plane: a tenth of the
    largest, at least a small positive size."""
    m = max((abs(e) for e in extents if math.isfinite(e)), default=0.0)
    return max(0.1 * m, 0.05)


def formation_schema(followers: Iterable[int]) -> dict[str, Any]:
    """JSON schema of the formation channel (t, error_max, e<id> per follower)."""
    num = {"type": ["number", "null"]}
    props: dict[str, Any] = {"t": {**num, "description": "swarm time (s)"},
                             "error_max": {**num, "description": "largest tracking error on the plane"}}
    for a in followers:
        props[f"e{a}"] = {**num, "description": f"follower {a}: |x - h - x0| on the position plane"}
    return {"$schema": "http://json-schema.org/draft-07/schema#", "title": FORMATION_SCHEMA,
            "description": "Tracking errors on the position plane at the scene's rate.",
            "type": "object", "properties": props, "required": ["t"]}


def builder_for(swarm: str, followers: Sequence[int], leader: int | None, edges: Iterable[Any],
                position: Sequence[int]) -> SceneBuilder:
    """A SceneBuilder for a scenario's graph (edges with .src and .dst)."""
    return SceneBuilder(swarm=swarm, followers=tuple(followers), leader=leader,
                        edges=tuple((int(e.src), int(e.dst)) for e in edges),
                        position=(int(position[0]), int(position[1])))


__all__ = [
    "FORMATION_SCHEMA", "SCENE_PERIOD_S", "SceneBuilder", "SceneMessage", "builder_for", "file_descriptor_set",
    "formation_schema", "formation_topic", "scene_size", "scene_topic", "transform_topic",
]
