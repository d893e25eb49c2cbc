"""The secure routed deployment on loopback (no root): the plan `tvf compose` and `tvf lab` run,
with mutual TLS and the topology's access control, on 127.x addresses; rogue sessions against it.

The services are the plan's own command lines, started in the plan's order from one working
directory holding the plan's configs and certificates, like the lab does without namespaces.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from tests.conftest import ROOT, TOPOLOGIES
from tests.hoststall import SlowHost, note_windows, once_more_if_the_host_explains
from tests.integration.test_swarm import unique_topology
from tests.security_probe import check_rogue_outcome
from tvf_mesh.deploy.plan import Plan, make_plan, zenoh_client_config, zenoh_router_config
from tvf_mesh.deploy.security import (
    CA_KEY,
    Grant,
    Principal,
    acl,
    certificate_cn,
    make_certs,
    principals,
    tls_connect,
    tls_listen,
)
from tvf_mesh.errors import SecurityError
from tvf_mesh.model.topology import load_scenario
from tvf_mesh.net.transport import data_endpoint
from tvf_mesh.runfile.recording import read_run

pytestmark = pytest.mark.timeout(120)

PROBE = ROOT / "tests" / "security_probe.py"
OPENSSL = shutil.which("openssl") or "openssl"


def test_make_certs_signs_one_certificate_per_principal_and_keeps_them(tmp_path: Path) -> None:
    sc = load_scenario(TOPOLOGIES / "example1.toml")
    ps = principals(sc)
    out = tmp_path / "certs"
    t0 = time.monotonic()
    written = make_certs(out, ps, {"router": "10.213.0.2"}, sc.name)
    took = time.monotonic() - t0
    assert len(written) == 2 + 2 * 9 and took < 10.0  # EC P-256: measured 0.2-0.4 s for the 10 pairs
    for p in ps:
        assert certificate_cn(OPENSSL, out / f"{p.service}.pem") == p.common_name
        r = subprocess.run([OPENSSL, "verify", "-CAfile", str(out / "ca.pem"), str(out / f"{p.service}.pem")],
                           capture_output=True, text=True)
        assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stderr
        assert (out / f"{p.service}.key").stat().st_mode & 0o077 == 0  # private keys: owner only
    san = subprocess.run([OPENSSL, "x509", "-in", str(out / "router.pem"), "-noout", "-ext", "subjectAltName"],
                         capture_output=True, text=True).stdout
    assert "IP Address:10.213.0.2" in san
    # idempotent: nothing re-made; a new principal signed by the same CA
    assert make_certs(out, ps, {"router": "10.213.0.2"}, sc.name) == []
    extra = Principal("follower-7", "follower", 7, "tvf-example1-agent-7")
    assert make_certs(out, [*ps, extra], {"router": "10.213.0.2"}, sc.name) == [out / "follower-7.pem",
                                                                                   out / "follower-7.key"]
    # a certificate file that names someone else is refused, not used
    shutil.copyfile(out / "follower-1.pem", out / "follower-2.pem")
    with pytest.raises(SecurityError, match="expected a certificate of tvf-example1-agent-2, got one of "
                                            "tvf-example1-agent-1"):
        make_certs(out, ps, {"router": "10.213.0.2"}, sc.name)
    # an ephemeral CA signs and is gone
    eph = tmp_path / "eph"
    make_certs(eph, ps[:2], {"router": "127.0.0.1"}, sc.name, keep_ca_key=False)
    assert not (eph / CA_KEY).exists() and (eph / "recorder.pem").is_file()
    with pytest.raises(SecurityError, match=r"expected the CA key .* to sign a new certificate, got none"):
        make_certs(eph, ps[:3], {"router": "127.0.0.1"}, sc.name)


def test_make_certs_script(tmp_path: Path) -> None:
    r = subprocess.run([str(ROOT / "deploy" / "make_certs.sh"), str(TOPOLOGIES / "example1.toml"),
                        str(tmp_path / "c")], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHON": sys.executable})
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("wrote ") == 20 and (tmp_path / "c" / "follower-6.key").is_file()
    r = subprocess.run([str(ROOT / "deploy" / "make_certs.sh")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "usage:" in r.stderr


ROUTER = Principal("router", "router", None, "tvf-s-router")
A1 = Principal("follower-1", "follower", 1, "tvf-s-agent-1")
A2 = Principal("follower-2", "follower", 2, "tvf-s-agent-2")


def _deliveries(certs: Path, g1: Grant, g2: Grant, sub: str | None = None, watch: str | None = None) -> list[str]:
    """Through a router whose ACL is acl([g1, g2]): agent 1 declares tokens alive/1 and alive/7 and
    puts 3 times on obs/1; agent 2 subscribes to `sub` or watches `watch`. What agent 2 got."""
    ep = data_endpoint("127.0.0.1", _free_port(), secure=True)
    router = zenoh.open(zenoh.Config.from_json5(zenoh_router_config(ep, tls_listen(ROUTER, str(certs)), acl([g1, g2]))))
    a1 = zenoh.open(zenoh.Config.from_json5(zenoh_client_config(ep, tls_connect(A1, str(certs)))))
    a2 = zenoh.open(zenoh.Config.from_json5(zenoh_client_config(ep, tls_connect(A2, str(certs)))))
    got: list[str] = []
    try:
        tokens = [a1.liveliness().declare_token(f"tvf/s/alive/{i}") for i in (1, 7)]
        if sub is not None:
            a2.declare_subscriber(sub, lambda x: got.append(str(x.key_expr)))
        if watch is not None:
            a2.liveliness().declare_subscriber(watch, lambda x: got.append(str(x.key_expr)), history=True)
        time.sleep(0.3)
        pub = a1.declare_publisher("tvf/s/obs/1")
        time.sleep(0.3)
        for _ in range(3):
            pub.put(b"x")
        time.sleep(0.3)
        del tokens
        return list(got)  # before the sessions close (agent 1's tokens' DELETEs)
    finally:
        for x in (a1, a2, router):
            x.close()


def test_the_zenoh_acl_facts_the_grants_rely_on(tmp_path: Path) -> None:
    """Pins what the generated ACL relies on in the installed zenoh (see tvf_mesh.deploy.security)."""
    certs = tmp_path / "certs"
    make_certs(certs, [ROUTER, A1, A2], {"router": "127.0.0.1"}, "s", keep_ca_key=False)
    obs1, everything = ("tvf/s/obs/1",), ("tvf/s/**",)
    pub = Grant(A1, put=obs1, sees_subscribers=everything)
    # the generated grants: delivered
    assert _deliveries(certs, pub, Grant(A2, subscribe=obs1, receive=obs1), sub=obs1[0]) == [obs1[0]] * 3
    assert _deliveries(certs, pub, Grant(A2, subscribe=everything, receive=everything), sub=everything[0]) == [obs1[0]] * 3
    # a declaration is matched by inclusion: a rule on obs/1 does not admit a subscriber on tvf/s/**
    assert _deliveries(certs, pub, Grant(A2, subscribe=obs1, receive=everything), sub=everything[0]) == []
    # ... and the publisher must be told of it: without egress declare_subscriber nothing is sent
    assert _deliveries(certs, Grant(A1, put=obs1), Grant(A2, subscribe=obs1, receive=obs1), sub=obs1[0]) == []
    assert _deliveries(certs, Grant(A1, put=obs1, sees_subscribers=obs1), Grant(A2, subscribe=everything,
                                                                                   receive=everything),
                       sub=everything[0]) == []  # the recorder's case: hence sees_subscribers = tvf/s/**
    # liveliness: declare (ingress liveliness_token) and be told (egress liveliness_token), per key;
    # history=True needs no liveliness_query
    tok = Grant(A1, tokens=("tvf/s/alive/1",))
    watch = "tvf/s/alive/*"
    assert _deliveries(certs, tok, Grant(A2, watch=(watch,), sees_tokens=("tvf/s/alive/*",)), watch=watch) == [
        "tvf/s/alive/1"]  # alive/7: never declared
    assert _deliveries(certs, Grant(A1, tokens=("tvf/s/alive/*",)), Grant(A2, watch=(watch,), sees_tokens=(
        "tvf/s/alive/1",)), watch=watch) == ["tvf/s/alive/1"]  # alive/7 declared, not told
    assert _deliveries(certs, tok, Grant(A2, watch=("tvf/s/alive/1",), sees_tokens=("tvf/s/alive/*",)),
                       watch=watch) == []  # the watch itself is matched by inclusion


@dataclass
class Deployment:
    plan: Plan
    work: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    @property
    def certs(self) -> Path:
        return self.work / "certs"

    @property
    def endpoint(self) -> str:
        return self.plan.router_endpoint

    def log(self, name: str) -> str:
        p = self.work / f"{name}.log"
        return p.read_text(errors="replace") if p.exists() else ""

    def probe(self, what: str, out: Path, *args: str, prefix: tuple[str, ...] = ()) -> subprocess.Popen[bytes]:
        return subprocess.Popen([*prefix, sys.executable, str(PROBE), what, "--endpoint", self.endpoint,
                                 "--ca", str(self.certs / "ca.pem"), "--swarm", self.plan.swarm, "--out", str(out),
                                 *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)

    def identity(self, service: str) -> tuple[str, ...]:
        return ("--cert", str(self.certs / f"{service}.pem"), "--key", str(self.certs / f"{service}.key"))


def _free_port() -> int:
    """A free UDP port (the routers listen on QUIC)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def loopback_deployment(tmp: Path, topo: Path, duration: float) -> Iterator[Deployment]:
    """Start the secure plan of `topo` on a 127.x subnet; stops (SIGINT, in the lab's order) and
    reaps every process on exit."""
    from tvf_mesh.agents.launch import warm_compiled
    from tvf_mesh.agents.runtime import RunSettings
    from tvf_mesh.model.design import design

    sc = load_scenario(topo)
    octet = 16 + os.getpid() % 200
    plan = make_plan(sc, topo.name, duration=duration, secure=True, subnet=f"127.{octet}.{time.time_ns() % 250}.0/24",
                     port=_free_port(), recording="run.mcap", wait=30.0)
    work = tmp / "deploy"
    work.mkdir()
    shutil.copyfile(topo, work / topo.name)
    for name, text in plan.generated:
        (work / name).write_text(text)
    make_certs(work / "certs", plan.principals, plan.addresses, sc.name, keep_ca_key=False)
    warm_compiled(sc, design(sc), RunSettings())
    dep = Deployment(plan, work)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    try:
        for s in plan.services:
            with open(work / f"{s.name}.log", "wb") as fh:
                dep.procs[s.name] = subprocess.Popen([sys.executable, "-m", "tvf_mesh.cli", *s.args], cwd=work,
                                                     stdout=fh, stderr=subprocess.STDOUT, env=env,
                                                     start_new_session=True)
            if s.healthcheck is not None:
                end = time.monotonic() + 30
                while subprocess.run([sys.executable, "-c", s.healthcheck], capture_output=True).returncode != 0:
                    assert time.monotonic() < end and dep.procs[s.name].poll() is None, dep.log(s.name)
                    time.sleep(0.2)
            if s.role == "recorder":
                time.sleep(0.3)
        yield dep
    finally:
        order = [[n for n in dep.procs if n not in ("recorder", "router")], ["recorder"], ["router"]]
        for group in order:
            for n in group:
                p = dep.procs.get(n)
                if p is not None and p.poll() is None:
                    p.send_signal(signal.SIGINT)
            for n in group:
                p = dep.procs.get(n)
                if p is None:
                    continue
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
            time.sleep(0.3)


def _wait_for(cond: Any, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, f"expected {what} within {timeout:g} s"
        time.sleep(0.2)


def run_probes(dep: Deployment, out: Path, forged: Path, seconds: float, go_after: Callable[[], None],
               prefix: tuple[str, ...] = ()) -> dict[str, dict[str, Any]]:
    """Observers with agents 3's and 1's certificates, the rogue with agent 5's, and intruders
    without a certificate of the CA; returns each probe's JSON. All are started at once and set up
    (imports, TLS, subscriptions) before ``go_after`` returns (the caller's moment, e.g. t ~ 1 s of
    the swarm): at the normal policy on a host the swarm's real-time agents keep busy, a probe
    started then took 8 s to begin its window; and the intruders' start-up (a Python process
    importing Zenoh) fell inside the run, where only their attempts belong (in a CI run the worst
    second, 126 ms late ticks on a saturated host and a ratio to the twin of 4.04, came at about the
    time it would have finished importing: suggestive, not proven)."""
    n = ("--n", "6")
    go = out / "probes.go"
    go.unlink(missing_ok=True)
    procs = {
        "observer-3": dep.probe("observe", out / "observer-3.json", *dep.identity("follower-3"), *n, "--seconds",
                                str(seconds + 2), "--sub", "obs/2", "epoch", "--go", str(go), prefix=prefix),
        "observer-1": dep.probe("observe", out / "observer-1.json", *dep.identity("follower-1"), *n, "--seconds",
                                str(seconds + 2), "--sub", "obs/3", "--go", str(go), prefix=prefix),
        "rogue": dep.probe("rogue", out / "rogue.json", *dep.identity("follower-5"), *n, "--seconds", str(seconds),
                           "--go", str(go), prefix=prefix),
        "intruders": dep.probe("intruders", out / "intruders.json", "--forged-cert", str(forged / "follower-5.pem"),
                               "--forged-key", str(forged / "follower-5.key"), "--go", str(go), prefix=prefix),
    }
    end = time.monotonic() + 90
    for name, p in procs.items():
        while not (out / f"{name}.json.ready").exists():
            assert p.poll() is None and time.monotonic() < end, (name, p.communicate()[0].decode(errors="replace")[-2000:])
            time.sleep(0.05)
    go_after()
    go.write_text("go")
    res: dict[str, dict[str, Any]] = {}
    for name, p in procs.items():
        so, _ = p.communicate(timeout=seconds + 60)
        assert p.returncode == 0, (name, so.decode(errors="replace")[-2000:])
        res[name] = json.loads((out / f"{name}.json").read_text())
    return res


def forged_identity(tmp: Path, swarm: str) -> Path:
    """Agent 5's common name on a certificate of another CA (a rogue's own)."""
    out = tmp / "forged"
    make_certs(out, [Principal("follower-5", "follower", 5, f"tvf-{swarm}-agent-5")], {}, swarm)
    return out


def report(run: Path) -> dict[str, Any]:
    r = subprocess.run([sys.executable, "-m", "tvf_mesh.cli", "report", str(run), "--compare-sim", "--json"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    m: dict[str, Any] = json.loads(r.stdout[r.stdout.index("{"): r.stdout.rindex("}") + 1])
    return m


def test_rogue_sessions_cannot_reach_the_secure_routed_swarm(tmp_path: Path) -> None:
    """(i) no certificate, a forged one, plain TCP: refused; (ii) agent 5's valid certificate
    impersonating agents 2 and 3, joining as agent 99, forging records and the epoch: nothing
    reaches agent 3 or anyone else, and the tracking error matches the twin's."""
    once_more_if_the_host_explains(_rogues_against_the_routed_swarm, tmp_path)


def _rogues_against_the_routed_swarm(tmp_path: Path, seen: dict[str, Any]) -> None:
    topo = unique_topology(tmp_path, "example1", "sec")
    swarm = load_scenario(topo).name
    forged = forged_identity(tmp_path, swarm)
    host = SlowHost()
    t0 = time.monotonic()
    with loopback_deployment(tmp_path, topo, 18.0) as dep:
        def at_t1() -> None:
            _wait_for(lambda: "epoch" in dep.log("leader"), 60, "the leader's epoch")
            time.sleep(2.0)  # t ~ 1 s: converging

        probes = run_probes(dep, tmp_path, forged, 6.0, at_t1)
        _wait_for(lambda: all(dep.procs[s.name].poll() is not None for s in dep.plan.services
                              if s.role in ("leader", "follower")), 60, "the agents to finish")
    codes = {n: p.returncode for n, p in dep.procs.items()}
    assert set(codes.values()) == {0}, (codes, {n: dep.log(n)[-800:] for n, c in codes.items() if c})
    wall = time.monotonic() - t0
    run = read_run(dep.work / "run.mcap")
    m = report(dep.work / "run.mcap")
    note_windows(seen, m)
    check_rogue_outcome(swarm, probes, m, run, host)
    print(f"secure loopback: {wall:.1f} s; rogue sent {sum(probes['rogue']['sent'].values())} messages in "
          f"{probes['rogue']['rounds']} rounds, delivered 0; intruders {probes['intruders']}; observers accepted "
          f"{probes['observer-3']['accepted']} / {probes['observer-1']['accepted']} genuine; ratio_to_sim "
          f"{m['ratio_to_sim']:.3f}")
    assert wall < 60.0
