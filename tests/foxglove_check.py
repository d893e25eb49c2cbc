"""Reading what the recorder writes for Foxglove with readers no one here wrote: the ``mcap`` package's
reader with ``mcap-protobuf-support``'s decoder (it builds message classes from the schema in the
file), against the schema definitions Foxglove publishes (``foxglove-schemas-protobuf``)."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import subprocess
import time
from pathlib import Path
from typing import Any

import websockets
from google.protobuf.descriptor_pb2 import FileDescriptorProto, FileDescriptorSet
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

PUBLISHED = {
    "foxglove.SceneUpdate": "foxglove_schemas_protobuf.SceneUpdate_pb2",
    "foxglove.FrameTransform": "foxglove_schemas_protobuf.FrameTransform_pb2",
}


def published_file(schema_name: str) -> FileDescriptorProto:
    """Foxglove's own .proto file of a well-known schema, as its package ships it."""
    import importlib

    mod = importlib.import_module(PUBLISHED[schema_name])
    fd = FileDescriptorProto()
    mod.DESCRIPTOR.CopyToProto(fd)
    return fd


def decoded(path: Path, topics: list[str]) -> dict[str, list[tuple[Any, Any, Any]]]:
    """(schema, channel, decoded message) per topic, every message of it, in log-time order."""
    out: dict[str, list[tuple[Any, Any, Any]]] = {t: [] for t in topics}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, _message, msg in reader.iter_decoded_messages(topics=topics):
            out[channel.topic].append((schema, channel, msg))
    return out


def check_schema(schema: Any) -> None:
    """The file's schema is Foxglove's published definition: protobuf, the well-known name, and a
    FileDescriptorSet whose file for it equals the one Foxglove's package ships (every field)."""
    assert schema.encoding == "protobuf", schema.encoding
    fds = FileDescriptorSet.FromString(schema.data)
    want = published_file(schema.name)
    files = {f.name: f for f in fds.file}
    assert want.name in files, (want.name, sorted(files))
    assert files[want.name] == want, f"{schema.name}: the file's {want.name} differs from Foxglove's published one"


def channel_topics(path: Path) -> set[str]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return {c.topic for c in summary.channels.values()}


SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01  # server -> client binary opcode: subscription id u32, log time u64, payload


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def ws_collect(port: int, wanted: set[str] | None, proc: subprocess.Popen[str], deadline: float,
                     keep: bool = True) -> dict[str, Any]:
    """A client of the Foxglove WebSocket protocol as published (JSON control messages, binary
    message data): connect (retrying while the recorder starts), subscribe to the ``wanted`` topics
    (None: every one) as they are advertised, collect (topic, log time, payload) until ``proc``
    exits; ``keep=False`` counts messages per topic instead of keeping them."""
    got: list[tuple[str, int, bytes]] = []
    counts: dict[str, int] = {}
    info: dict[str, Any] = {}
    ws = None
    while ws is None:
        if time.monotonic() > deadline or proc.poll() is not None:
            raise AssertionError(f"no Foxglove server on port {port} (swarm exit {proc.poll()})")
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,  # type: ignore[arg-type]
                                          max_size=None, open_timeout=2)
        except (OSError, websockets.exceptions.InvalidHandshake, TimeoutError):
            await asyncio.sleep(0.3)
    info["subprotocol"] = ws.subprotocol
    subs: dict[int, str] = {}
    advertised: dict[int, dict[str, Any]] = {}
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=0.5)
            except TimeoutError:
                continue
            except websockets.exceptions.ConnectionClosed:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "serverInfo":
                    info["server"] = msg
                elif msg.get("op") == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        advertised[ch["id"]] = ch
                        if (wanted is None or ch["topic"] in wanted) and ch["topic"] not in subs.values():
                            sid = len(subs) + 1
                            subs[sid] = ch["topic"]
                            new.append({"id": sid, "channelId": ch["id"]})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            elif frame and frame[0] == MESSAGE_DATA:
                sid, log_ns = struct.unpack_from("<IQ", frame, 1)
                if keep:
                    got.append((subs[sid], log_ns, bytes(frame[13:])))
                counts[subs[sid]] = counts.get(subs[sid], 0) + 1
    finally:
        await ws.close()
    info["advertised"] = {ch["topic"]: ch for ch in advertised.values()}
    info["messages"] = got
    info["counts"] = counts
    return info
