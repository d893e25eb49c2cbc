"""What carried a run (tvf_mesh.net.transport.session_links, the report's data_plane): two real
Zenoh sessions on the product's plain data endpoint (QUIC with mixed reliability) list one
reliable link (the stream) and one best-effort link (the datagrams) each, and the report names an
agent left without a best-effort link."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.integration.test_security import _free_port
from tvf_mesh.deploy.plan import zenoh_client_config, zenoh_router_config
from tvf_mesh.net.transport import (
    DEFAULT_PEER_LISTEN,
    ONE_THREAD_RUNTIME,
    NetConfig,
    data_endpoint,
    open_session,
    plain_endpoints,
    session_links,
    zenoh_config,
)
from tvf_mesh.reports.netreport import data_plane


def test_default_peer_config_listens_on_the_mixed_reliability_endpoint() -> None:
    cfg = zenoh_config(NetConfig())
    (listen,) = json.loads(cfg.get_json("listen/endpoints"))  # zenoh orders an endpoint's parameters
    assert (data_endpoint("127.0.0.1", 0, secure=False),) == DEFAULT_PEER_LISTEN
    assert listen.startswith("udp/127.0.0.1:0?") and set(listen.split("?")[1].split(";")) == {"rel=1", "mixed_rel=1"}
    assert json.loads(cfg.get_json("transport/unicast/max_links")) == 1  # one QUIC connection per peer


def test_a_mixed_reliability_link_is_listed_as_its_stream_and_its_datagrams() -> None:
    ep = data_endpoint("127.0.0.1", _free_port(), secure=False)
    a = open_session(NetConfig(listen=(ep,), scouting=False))
    b = open_session(NetConfig(listen=(), connect=(ep,), scouting=False))
    try:
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not (session_links(a) and session_links(b)):
            time.sleep(0.05)
        time.sleep(0.2)
        assert session_links(a) == session_links(b) == {"udp": {"reliable": 1, "best_effort": 1}}, (
            session_links(a), session_links(b))
    finally:
        b.close()
        a.close()
    assert session_links(a) == {}  # a closed session has no links (and does not raise)


def test_data_plane_sums_links_and_names_agents_without_a_best_effort_link() -> None:
    timing = {
        "0": {"zenoh_links": {"udp": {"reliable": 7, "best_effort": 7}}},
        "1": {"zenoh_links": {"tcp": {"reliable": 1}}},
        "2": {"zenoh_links": None},
    }
    dp = data_plane(timing)
    assert dp == {"links": {"udp": {"reliable": 7, "best_effort": 7}, "tcp": {"reliable": 1}},
                  "agents_without_best_effort_link": ["1"], "agents_reported": 2, "zenoh_threads_max": {}}
    timing["0"]["zenoh_threads"] = {"app": 1}
    timing["1"]["zenoh_threads"] = {"app": 2, "rx": 2}
    dp = data_plane(timing)
    assert dp is not None and dp["zenoh_threads_max"] == {"app": 2, "rx": 2}
    assert data_plane({"0": {"zenoh_links": None}}) is None


_THREADS = """
import json
import time
from tvf_mesh.net.transport import NetConfig, data_endpoint, open_session, zenoh_threads
ep = data_endpoint("127.0.0.1", int({port}), secure=False)
a = open_session(NetConfig(listen=(ep,), scouting=False))
b = open_session(NetConfig(listen=(), connect=(ep,), scouting=False))
pub = b.declare_publisher("t/x")
sub = a.declare_subscriber("t/x", lambda s: None)
for _ in range(50):
    pub.put(b"x")
    time.sleep(0.01)
print(json.dumps(zenoh_threads()))
b.close()
a.close()
"""


@pytest.mark.parametrize("user_runtime, expected", [
    (None, {"app", "acc", "tx", "rx", "net"}),  # zenoh's own runtimes (the product's default)
    (ONE_THREAD_RUNTIME, {"app"}),  # one worker (and tokio's blocking threads, named like it)
    ("(app: (worker_threads: 2), rx: (worker_threads: 3))", None),  # any other setting of the user's
])
def test_zenoh_runs_on_the_runtime_threads_it_is_given(user_runtime: str | None, expected: set[str] | None) -> None:
    """A real process with two sessions that exchange samples: its Zenoh threads as the stats list them."""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if user_runtime is not None:
        env["ZENOH_RUNTIME"] = user_runtime
    out = subprocess.run([sys.executable, "-c", _THREADS.format(port=_free_port())], env=env,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    threads = json.loads(out.stdout.strip().splitlines()[-1])
    if expected is not None:
        assert set(threads) == expected, threads
        assert user_runtime is not None or threads["rx"] == 2, threads
    else:  # the user's runtimes: two app workers, three rx workers, the others at zenoh's defaults
        assert threads.get("app") == 2 and threads.get("rx") == 3, threads


def test_tvf_router_listens_where_its_config_file_says_and_clients_join_both_links(tmp_path: Path) -> None:
    """A plain plan's router config (plan.zenoh_router_config of transport.plain_endpoints) run by a
    real `tvf router` process: it listens on both, not on the product's default endpoint, and a
    client of the plan's config opens a reliable link and a best-effort link into one transport."""
    port = _free_port()
    router_cfg = tmp_path / "router.json5"
    router_cfg.write_text(zenoh_router_config(plain_endpoints("127.0.0.1", port)))
    client_cfg = tmp_path / "client.json5"
    client_cfg.write_text(zenoh_client_config(plain_endpoints("127.0.0.1", port)))
    proc = subprocess.Popen([sys.executable, "-m", "tvf_mesh.cli", "router", "--zenoh-config", str(router_cfg)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        # connect once the router says it listens (a client's open waits out its whole connect
        # timeout, 20 s, when it starts before the router)
        said_lines: list[str] = []
        assert proc.stdout is not None
        for line in proc.stdout:
            said_lines.append(line)
            if "listening on" in line:
                break
        deadline = time.monotonic() + 20.0
        c = open_session(NetConfig(mode="client", config_file=str(client_cfg), scouting=False))
        try:
            want = {"udp": {"reliable": 1, "best_effort": 1}}  # zenoh lists both links as udp
            links = session_links(c)
            while time.monotonic() < deadline and links != want:
                time.sleep(0.05)
                links = session_links(c)
            assert links == want, links
        finally:
            c.close()
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
    out = "".join(said_lines) + out
    assert proc.returncode == 0, out[-2000:]
    said = out.split("listening on", 1)[-1].split("\n")[0]  # the endpoints the router says it listens on
    assert f"udp/127.0.0.1:{port}?rel=1" in said and f"udp/127.0.0.1:{port + 1}'" in said, out[-2000:]
    assert "mixed_rel" not in said, out[-2000:]  # not the product's default (mixed-reliability QUIC)
