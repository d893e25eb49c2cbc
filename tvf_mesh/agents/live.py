"""`--live`: the recorder's channels served over the Foxglove WebSocket protocol (foxglove-sdk).

The recorder tees every message it writes to the run file into a Foxglove channel of the same topic,
schema and encoding, so Foxglove's live view and the recording show the same data. It runs in the
recorder's process (never in an agent's tick): the SDK serialises to connected clients on its own
(Rust) threads; a ``log`` call with no client subscribed costs a lookup.
"""

from __future__ import annotations

import logging
from typing import Any

from tvf_mesh.errors import RecordingError

log = logging.getLogger(__name__)

DEFAULT_LIVE = "127.0.0.1:8765"  # Foxglove's default connection string, on this host only


def parse_live(spec: str) -> tuple[str, int]:
    """``HOST:PORT`` or ``PORT`` -> (host, port); RecordingError naming what was found."""
    host, sep, port = spec.rpartition(":")
    if not sep:
        host, port = "127.0.0.1", spec
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not host or not 0 <= p <= 65535:
        raise RecordingError(f"--live: expected HOST:PORT (e.g. {DEFAULT_LIVE}) or a port, got {spec!r}")
    return host, p


class LiveServer:
    """A Foxglove WebSocket server and one channel per topic, created on first use."""

    def __init__(self, spec: str, name: str) -> None:
        try:
            import foxglove
        except ImportError as e:
            raise RecordingError(f"--live: expected the package foxglove-sdk, found none: {e}") from e
        host, port = parse_live(spec)
        self._fg = foxglove
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port)
        except Exception as e:  # the SDK raises its own error types (port in use, bad host)
            raise RecordingError(f"--live {spec}: cannot start the Foxglove WebSocket server: {e}") from e
        self.port = int(self.server.port)
        self.host = host
        self._channels: dict[str, Any] = {}
        self.logged = 0
        log.info("recorder: live at ws://%s:%d (Foxglove: Open connection, Foxglove WebSocket)", host, self.port)

    def log(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes, message_encoding: str,
            data: bytes, log_ns: int) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            fg = self._fg
            ch = self._channels[topic] = fg.Channel(
                topic, message_encoding=message_encoding,
                schema=fg.Schema(name=schema_name, encoding=schema_encoding, data=schema_data))
        ch.log(data, log_time=log_ns)
        self.logged += 1

    def close(self) -> None:
        for ch in self._channels.values():
            ch.close()
        self.server.stop()


__all__ = ["DEFAULT_LIVE", "LiveServer", "parse_live"]
