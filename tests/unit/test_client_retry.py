"""Client sessions retry their router every 0.1-0.5 s (transport.CLIENT_RETRY): the default of
`--mode client` and of the routed deployment's generated configs; a config file's own connect/retry
wins, and peers are left alone."""

from __future__ import annotations

import json
from pathlib import Path

from tvf_mesh.deploy.plan import zenoh_client_config
from tvf_mesh.net.transport import CLIENT_RETRY, NetConfig, zenoh_config


def retry_of(net: NetConfig) -> object:
    return json.loads(zenoh_config(net).get_json("connect/retry"))


def test_clients_retry_fast_unless_their_config_says_otherwise(tmp_path: Path) -> None:
    assert CLIENT_RETRY["period_max_ms"] <= 500
    assert retry_of(NetConfig(mode="client", connect=("tcp/127.0.0.1:7447",))) == CLIENT_RETRY
    assert retry_of(NetConfig(mode="peer")) is None
    own = tmp_path / "own.json5"
    own.write_text('{"mode": "client", "connect": {"endpoints": ["tcp/127.0.0.1:7447"], '
                   '"retry": {"period_init_ms": 2000, "period_max_ms": 8000, "period_increase_factor": 2}}}')
    assert retry_of(NetConfig(mode="client", config_file=str(own)))["period_max_ms"] == 8000  # type: ignore[index]
    generated = tmp_path / "gen.json5"
    generated.write_text(zenoh_client_config("tcp/10.213.0.2:7447"))
    assert retry_of(NetConfig(mode="client", config_file=str(generated))) == CLIENT_RETRY
