"""Rogue and observer Zenoh sessions against a secure routed deployment (tests/integration/
test_security.py on loopback, tests/system/test_lab_security.py in the netns lab).

Run as a script so the lab can start it inside a network namespace::

    python tests/security_probe.py rogue     --endpoint E --ca CA --cert C --key K --swarm S --n 6 --seconds T --out J
    python tests/security_probe.py observe   --endpoint E --ca CA --cert C --key K --swarm S --n 6 --seconds T --out J --sub obs/2 ...
    python tests/security_probe.py intruders --endpoint E --ca CA --forged-cert C --forged-key K --out J

Every rogue message is marked (swarm time ROGUE_T, w = 1e3, or the bytes GARBAGE) so an observer can
tell it from the swarm's own traffic; :func:`check_rogue_outcome` holds the shared assertions.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tvf_mesh.net.keys import SwarmKeys
from tvf_mesh.net.wire import Decoder, ObserverMsg, RecordMsg, Rejection, encode_observer, encode_record

ROGUE_T = 12345.5  # no run of these tests reaches this swarm time
GARBAGE = b"\xc1rogue-garbage"
UNKNOWN = 99  # an agent id of no topology here


def client_config(endpoint: str, tls: dict[str, Any]) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    if tls:
        cfg.insert_json5("transport/link/tls", json.dumps(tls))
    return cfg


def mtls(ca: str, cert: str, key: str) -> dict[str, Any]:
    return {"root_ca_certificate": ca, "connect_certificate": cert, "connect_private_key": key,
            "enable_mtls": True, "verify_name_on_connect": True}


T0 = time.monotonic()
WHEN: dict[str, float] = {}  # phase -> seconds since the probe started (printed on failure)


def _mark(what: str) -> None:
    WHEN[what] = round(time.monotonic() - T0, 3)


def _ready_then_wait(a: argparse.Namespace) -> None:
    """Set up before the swarm loads the host (imports and TLS at the normal policy crawl on a host
    its real-time agents keep busy: 8 s in one run), say so, then wait for the test's go."""
    if a.go is None:
        return
    Path(a.out + ".ready").write_text("ready")
    _mark("ready")
    end = time.monotonic() + 120
    while not Path(a.go).exists():
        if time.monotonic() > end:
            raise SystemExit(f"no go file {a.go} within 120 s")
        time.sleep(0.02)
    _mark("go")


def _watch(session: zenoh.Session, pattern: str, seen: list[str]) -> Any:
    def on(s: zenoh.Sample) -> None:
        seen.append(f"{'PUT' if s.kind == zenoh.SampleKind.PUT else 'DELETE'}:{s.key_expr}")
        _mark(seen[-1])

    return session.liveliness().declare_subscriber(pattern, on, history=True)


def rogue(a: argparse.Namespace) -> dict[str, Any]:
    """A session with a valid certificate of another agent: eavesdrops, impersonates, joins as an
    unknown agent, forges records and the epoch."""
    k = SwarmKeys(a.swarm)
    _mark("start")
    s = zenoh.open(client_config(a.endpoint, mtls(a.ca, a.cert, a.key)))
    _mark("open")
    # a second session listens: a session delivers its own puts and tokens to itself, not via the router
    spy = zenoh.open(client_config(a.endpoint, mtls(a.ca, a.cert, a.key)))
    heard: Counter[str] = Counter()
    tokens: list[str] = []
    try:
        subs = [spy.declare_subscriber(key, lambda x: heard.update([str(x.key_expr)]))
                for key in (k.obs(2), k.obs(3), k.everything)]
        watch = _watch(spy, k.alive_all, tokens)
        forged = [s.liveliness().declare_token(k.alive(UNKNOWN)), s.liveliness().declare_token(k.alive(3))]
        pubs = {key: s.declare_publisher(key) for key in (k.obs(2), k.obs(3), k.obs(UNKNOWN), k.telemetry(3),
                                                          k.stats(3), k.epoch)}
        _ready_then_wait(a)
        big = np.full(a.n, 1e3)
        zero = np.zeros(a.n)
        sent: Counter[str] = Counter()
        end = time.monotonic() + a.seconds
        _mark("sending")
        r = 0
        while time.monotonic() < end:
            now = time.time_ns()
            seq = 10**9 + r
            msgs = {
                k.obs(2): [encode_observer(2, seq, ROGUE_T, now, big, zero), GARBAGE],  # what agent 3 reads
                k.obs(3): [encode_observer(3, seq, ROGUE_T, now, big, zero)],  # agent 3 impersonated
                k.obs(UNKNOWN): [encode_observer(UNKNOWN, r, ROGUE_T, now, big, zero)],  # an unknown agent
                k.telemetry(3): [encode_record("tel", 3, seq, ROGUE_T, now, {"role": "follower", "rogue": 1})],
                k.stats(3): [encode_record("stats", 3, seq, ROGUE_T, now, {"final": True, "rogue": 1})],
                k.epoch: [encode_record("epoch", 0, seq, 0.0, now, {"epoch_ns": 1, "rate": 200.0, "leader": 0})],
            }
            for key, payloads in msgs.items():
                for p in payloads:
                    pubs[key].put(p)
                    sent[key] += 1
            r += 1
            time.sleep(0.005)
        _mark("sent")
        time.sleep(0.5)  # anything in flight
        out = {"connected": True, "rounds": r, "sent": dict(sent), "heard": dict(heard),
               "tokens_seen": sorted(set(tokens)), "when": WHEN}
        for x in (*subs, watch, *forged, *pubs.values()):
            with contextlib.suppress(Exception):
                x.undeclare()
        _mark("undeclared")
        return out
    finally:
        s.close()
        spy.close()
        _mark("closed")


def observe(a: argparse.Namespace) -> dict[str, Any]:
    """A plain session with an agent's certificate, subscribed where that agent may: counts the
    swarm's messages and any rogue one."""
    k = SwarmKeys(a.swarm)
    _mark("start")
    s = zenoh.open(client_config(a.endpoint, mtls(a.ca, a.cert, a.key)))
    _mark("open")
    got: list[tuple[str, bytes]] = []
    tokens: list[str] = []
    try:
        subs = [s.declare_subscriber(f"tvf/{a.swarm}/{key}", lambda x: got.append((str(x.key_expr), x.payload.to_bytes())))
                for key in a.sub]
        watch = _watch(s, k.alive_all, tokens)
        _mark("listening")
        _ready_then_wait(a)
        time.sleep(a.seconds)
        _mark("listened")
        for x in (*subs, watch):
            with contextlib.suppress(Exception):
                x.undeclare()
    finally:
        s.close()
        _mark("closed")
    dec = Decoder(k, a.n)
    per_key: Counter[str] = Counter()
    rogue_n = 0
    for key, payload in got:
        per_key[key] += 1
        if payload == GARBAGE:
            rogue_n += 1
            continue
        try:
            m = dec.decode(key, payload)
        except Rejection:
            continue
        if m.t == ROGUE_T or (isinstance(m, ObserverMsg) and float(m.w[0]) == 1e3) or (
                isinstance(m, RecordMsg) and (m.body.get("epoch_ns") == 1 or "rogue" in m.body)):
            rogue_n += 1
    return {"connected": True, "received": dict(per_key), "rogue": rogue_n, "accepted": dec.accepted,
            "rejected": dict(dec.rejected), "tokens_seen": sorted(set(tokens)), "when": WHEN}


def _attempt(endpoint: str, tls: dict[str, Any], swarm: str) -> str:
    """'refused: ...' if no session opens; else what the open session could do."""
    try:
        s = zenoh.open(client_config(endpoint, tls))
    except Exception as e:  # zenoh.ZError
        return f"refused: {str(e).split(' at /')[0][:160]}"
    try:
        s.put(SwarmKeys(swarm).obs(3), GARBAGE)
        return "connected"
    finally:
        s.close()


def intruders(a: argparse.Namespace) -> dict[str, Any]:
    """Sessions without a certificate of the deployment's CA (with --go: from the test's go on, its
    imports done before, so that the swarm meets the attempts and not a process starting)."""
    host = a.endpoint.split("/", 1)[1].split("?", 1)[0]
    _ready_then_wait(a)
    return {
        "no_certificate": _attempt(a.endpoint, {"root_ca_certificate": a.ca}, a.swarm),
        "forged_certificate": _attempt(a.endpoint, mtls(a.ca, a.forged_cert, a.forged_key), a.swarm),
        "plain_tcp": _attempt(f"tcp/{host}", {}, a.swarm),
        # QUIC without TLS on the router's very port (the plain deployment's link)
        "plain_udp": _attempt(f"udp/{host}?rel=1;mixed_rel=1", {}, a.swarm),
    }


def _token_keys(probe: dict[str, Any]) -> set[str]:
    return {t.split(":", 1)[1] for t in probe["tokens_seen"]}


def check_rogue_outcome(swarm: str, probes: dict[str, dict[str, Any]], metrics: dict[str, Any], run: Any,
                        host: Any) -> None:
    """The shared assertions: nothing a rogue sent reached anyone, and the swarm did not notice.
    `probes`: the JSON of each probe; `metrics`: `tvf report --compare-sim --json`; `run`: the
    recording (tvf_mesh.runfile.recording.read_run); `host`: the run's tests.hoststall.SlowHost,
    judged here with `metrics`."""
    host.judge(metrics)
    p = f"tvf/{swarm}/"
    intr = probes["intruders"]
    assert all(v.startswith("refused") for v in intr.values()), intr  # (i) no session without our CA
    rg = probes["rogue"]
    # (ii) a valid certificate of agent 5: it ran (a round is 7 forged messages, one every 5 ms when
    # the host lets it: 250-500 rounds on loopback; 68 in one lab run, where the probe runs at the
    # normal policy beside nine real-time processes on a 96 % busy host),
    assert rg["connected"] and rg["rounds"] >= 50, rg
    assert sum(rg["sent"].values()) >= 7 * 50, rg
    assert rg["heard"] == {}, rg  # heard nothing of what it may not read (obs/2, obs/3, everything),
    # and saw only its in-neighbour's token (its DELETE too when the swarm ended first: a slow host)
    assert f"PUT:{p}alive/4" in rg["tokens_seen"] and _token_keys(rg) == {f"{p}alive/4"}, rg
    ob3, ob1 = probes["observer-3"], probes["observer-1"]
    for name, ob in (("observer-3", ob3), ("observer-1", ob1)):
        assert ob["rogue"] == 0 and ob["rejected"] == {}, (name, ob)  # no rogue message, nothing rejected
        assert ob["accepted"] >= 500, (name, ob)  # while the genuine stream flowed (200 Hz)
        assert not any(t.endswith(("/alive/99", "/alive/5")) for t in ob["tokens_seen"]), (name, ob)
    assert set(ob3["received"]) <= {f"{p}obs/2", f"{p}epoch"}, ob3
    assert f"PUT:{p}alive/2" in ob3["tokens_seen"] and _token_keys(ob3) == {f"{p}alive/2"}, ob3
    assert set(ob1["received"]) == {f"{p}obs/3"}, ob1  # agent 3's key as its readers see it: genuine only
    assert metrics["rejected"] == {}, metrics["rejected"]  # every agent's decoder: zero rejections
    rec = json.loads(run.metadata["tvf.recorder"]["json"])
    assert rec["rejected"] == {}, rec["rejected"]  # and the recorder's
    assert sorted(run.observers) == [0, 1, 2, 3, 4, 5, 6]  # no observer stream of agent 99 in the file
    joined = {m["key"].rsplit("/", 1)[1] for m in rec["members"] if m["alive"]}
    assert joined <= {"0", "1", "2", "3", "4", "5", "6", "recorder"}, joined  # alive/99 never seen
    for sender, series in run.observers.items():
        assert float(np.max(series.fields["t"])) < ROGUE_T, sender  # no rogue sample recorded
    assert not any("rogue" in st for st in run.stats[3]), "a forged statistics record was recorded"
    assert float(np.max(run.agents[3].t)) < ROGUE_T
    # observer outputs are datagrams: a few may drop when the probes' sessions join (the router
    # redeclares; seen once 4 of 3 600 on one link, in an 85 ms gap, 0 in other runs); a slow host
    # saturated all run loses more at the senders (their queues full while they wait for a CPU)
    least = host.bound(0.99, 0.97)
    assert metrics["observer_delivery_min"] >= least and metrics["recorded_fraction"] >= least, (
        metrics["observer_delivery_min"], metrics["recorded_fraction"], least, host.why, metrics["links"])
    assert metrics["agents_with_final_stats"] == [0, 1, 2, 3, 4, 5, 6]
    from tests.hoststall import assert_matches_its_replay  # here: this file also runs as the probes' script

    fig = (metrics["ratio_to_replay"], metrics["replay_coverage"], metrics["ratio_to_sim"], metrics.get("worst_window"),
           host.why)
    # the error is unaffected: it is what the simulator computes from the run's own sample ages (so
    # every value every follower used was genuine), to rounding, however busy the host was
    assert_matches_its_replay(metrics, 1e-3)
    # and against the link model: 1.0-1.1 on a quiet host, a saturated one adds its stalls (1.82 and
    # 2.41 at 97-98 % busy, 4.04 in a CI run at a slow hour); 4x still catches a swarm the probes
    # threw off, and 8x on a slow host saturated all run (a swarm thrown off stays near its ~20 at t = 0)
    assert 0.67 <= float(metrics["ratio_to_sim"]) <= host.bound(4.0, 8.0), fig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["rogue", "observe", "intruders"])
    ap.add_argument("--endpoint", required=True)
    ap.add_argument("--ca", required=True)
    ap.add_argument("--cert")
    ap.add_argument("--key")
    ap.add_argument("--forged-cert")
    ap.add_argument("--forged-key")
    ap.add_argument("--swarm", required=True)
    ap.add_argument("--n", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--sub", nargs="*", default=[])
    ap.add_argument("--out", required=True)
    ap.add_argument("--go", help="set up, write OUT.ready, then wait for this file before the window")
    a = ap.parse_args(argv)
    result = {"rogue": rogue, "observe": observe, "intruders": intruders}[a.what](a)
    Path(a.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
