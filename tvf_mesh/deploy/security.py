"""Mutual TLS and Zenoh access control of the routed deployment, both derived from the topology.

Principals: the router, the recorder, the leader and every follower; each has one certificate signed
by the deployment's CA, whose common name names it (:func:`common_name`)::

    tvf-<swarm>-router    tvf-<swarm>-recorder    tvf-<swarm>-agent-<id>   (the leader too: agent-<leader>)

The router listens on QUIC (TLS 1.3) only and requires a client certificate from the CA (``enable_mtls``);
clients verify the router's certificate, whose subject alternative name is its address. Its
``access_control`` denies by default and allows, per principal (bound by ``cert_common_names`` and
``link_protocols: ["quic"]``), exactly the :class:`Grant` computed here:

* an agent puts only on its own keys (obs, obslog, telemetry, stats; the leader also the epoch) and declares
  only its own liveliness token;
* a follower subscribes only to its in-neighbours' observer keys and the epoch, and of the tokens it
  watches (``alive/*``) receives only its in-neighbours'; the leader receives the tokens of every
  member it awaits (followers and recorder) and subscribes to nothing;
* the recorder puts nothing: it may subscribe to everything of the swarm (it takes the observer
  logs, telemetry, statistics and the epoch) and declares its own token
  (the leader awaits it before fixing the epoch).

Zenoh's ACL facts this relies on, found by experiment with eclipse-zenoh 1.10.2 and pinned by
tests/integration/test_security.py::test_the_zenoh_acl_facts_the_grants_rely_on: a declaration
(subscriber, liveliness subscriber) is allowed when a rule's key expression *includes* the declared
one, so the recorder's ``tvf/<swarm>/**`` needs a rule on that very expression; a publisher only
sends when the router has told it of a matching subscriber (egress ``declare_subscriber``), so each
agent must be told of the recorder's ``tvf/<swarm>/**`` (declarations carry no data); liveliness
needs ``liveliness_token`` (ingress: declare, egress: be told of one) and
``declare_liveliness_subscriber``, and ``history=True`` needs no ``liveliness_query``.

Everything here is pure except the file and subprocess edge at the bottom (:func:`make_certs`) and
``python -m tvf_mesh.deploy.certs``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from tvf_mesh.errors import SecurityError
from tvf_mesh.model.scenario import Scenario
from tvf_mesh.net.keys import RECORDER, SwarmKeys

CERTS_DIR = "certs"  # the certificates' folder, relative to every service's working directory
CA_CERT = f"{CERTS_DIR}/ca.pem"
CA_KEY = "ca.key"  # in the certificates' folder; never mounted into a service
CERT_DAYS = 365
CURVE = "P-256"
# every message type zenoh 1.x's ACL knows (a rule naming another is refused at config load)
MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
            "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")

Role = Literal["router", "recorder", "leader", "follower"]


def common_name(swarm: str, member: int | str) -> str:
    """The certificate common name of a member: an agent id, ``"recorder"`` or ``"router"``."""
    SwarmKeys(swarm)  # validates the swarm name ([A-Za-z0-9_.-]+)
    if member in (RECORDER, "router") and isinstance(member, str):
        return f"tvf-{swarm}-{member}"
    if isinstance(member, int) and not isinstance(member, bool) and member >= 0:
        return f"tvf-{swarm}-agent-{member}"
    raise SecurityError(f"principal: expected an agent id >= 0, {RECORDER!r} or 'router', got {member!r}")


@dataclass(frozen=True)
class Principal:
    """One certificate holder; `service` is its service name in the deployment plan."""

    service: str
    role: Role
    agent_id: int | None
    common_name: str

    @property
    def cert(self) -> str:
        return f"{CERTS_DIR}/{self.service}.pem"

    @property
    def key(self) -> str:
        return f"{CERTS_DIR}/{self.service}.key"

    @property
    def files(self) -> tuple[str, str, str]:
        """What the service reads: the CA certificate, its certificate, its private key."""
        return (CA_CERT, self.cert, self.key)


def principals(scenario: Scenario) -> tuple[Principal, ...]:
    """Router, recorder, followers (topology order), leader: the plan's services."""
    g = scenario.graph
    if g.leader is None:
        raise SecurityError(f"{scenario.name}: expected a scenario with a leader (the routed deployment runs "
                            f"tracking protocols), got none")
    name = scenario.name
    return (Principal("router", "router", None, common_name(name, "router")),
            Principal("recorder", "recorder", None, common_name(name, RECORDER)),
            *(Principal(f"follower-{i}", "follower", i, common_name(name, i)) for i in g.followers),
            Principal("leader", "leader", g.leader, common_name(name, g.leader)))


@dataclass(frozen=True)
class Grant:
    """What one principal may do, as key expressions; the ACL denies everything else.

    Ingress (what the principal sends): ``put``, ``tokens`` (liveliness tokens it declares),
    ``subscribe`` (subscribers it declares), ``watch`` (liveliness subscribers it declares).
    Egress (what the router sends it): ``receive`` (puts), ``sees_tokens`` (others' tokens),
    ``sees_subscribers`` (subscriber declarations, which a publisher needs before it sends)."""

    principal: Principal
    put: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    watch: tuple[str, ...] = ()
    receive: tuple[str, ...] = ()
    sees_tokens: tuple[str, ...] = ()
    sees_subscribers: tuple[str, ...] = ()

    def rules(self) -> tuple[tuple[str, str, str, tuple[str, ...]], ...]:
        """(name, flow, message, key expressions) of every non-empty permission."""
        table = (("put", "ingress", "put", self.put), ("token", "ingress", "liveliness_token", self.tokens),
                 ("subscribe", "ingress", "declare_subscriber", self.subscribe),
                 ("watch", "ingress", "declare_liveliness_subscriber", self.watch),
                 ("receive", "egress", "put", self.receive),
                 ("sees-tokens", "egress", "liveliness_token", self.sees_tokens),
                 ("sees-subscribers", "egress", "declare_subscriber", self.sees_subscribers))
        return tuple(row for row in table if row[3])


def grants(scenario: Scenario) -> tuple[Grant, ...]:
    """The grant of every principal but the router (the ACL governs the router's remote faces)."""
    k = SwarmKeys(scenario.name)
    g = scenario.graph
    out: list[Grant] = []
    for p in principals(scenario):
        if p.role == "router":
            continue
        if p.role == "recorder":
            out.append(Grant(p, tokens=(k.alive(RECORDER),), subscribe=(k.everything,), watch=(k.alive_all,),
                             receive=(k.everything,), sees_tokens=(k.alive_all,)))
            continue
        i = p.agent_id
        assert i is not None
        own = (k.obs(i), k.obslog(i), k.telemetry(i), k.stats(i))
        if p.role == "leader":
            members = (*(k.alive(f) for f in g.followers), k.alive(RECORDER))
            out.append(Grant(p, put=(*own, k.epoch), tokens=(k.alive(i),), watch=(k.alive_all,),
                             sees_tokens=members, sees_subscribers=(k.everything,)))
            continue
        ins = sorted({e.src for e in g.in_edges(i)})
        out.append(Grant(p, put=own, tokens=(k.alive(i),), subscribe=(*(k.obs(j) for j in ins), k.epoch),
                         watch=(k.alive_all,), receive=(*(k.obs(j) for j in ins), k.epoch),
                         sees_tokens=tuple(k.alive(j) for j in ins), sees_subscribers=(k.everything,)))
    return tuple(out)


def access_control(scenario: Scenario) -> dict[str, Any]:
    """Zenoh's ``access_control`` object of the router of `scenario`'s deployment."""
    return acl(grants(scenario))


def acl(gs: Sequence[Grant]) -> dict[str, Any]:
    """Zenoh's ``access_control`` object for grants `gs`: default deny, one subject per principal
    (its certificate's common name, over TLS links only), one allow rule per permission."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for gr in gs:
        p = gr.principal
        ids = []
        for name, flow, message, keys in gr.rules():
            rid = f"{p.service}/{name}"
            ids.append(rid)
            rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": [message],
                          "key_exprs": list(keys)})
        subjects.append({"id": p.service, "cert_common_names": [p.common_name], "link_protocols": ["quic"]})
        policies.append({"id": p.service, "rules": ids, "subjects": [p.service]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def tls_listen(p: Principal, certs: str = CERTS_DIR) -> dict[str, Any]:
    """``transport/link/tls`` of the router: its certificate, and a client certificate required."""
    return {"root_ca_certificate": f"{certs}/ca.pem", "listen_private_key": f"{certs}/{p.service}.key",
            "listen_certificate": f"{certs}/{p.service}.pem", "enable_mtls": True,
            "close_link_on_expiration": True}


def tls_connect(p: Principal, certs: str = CERTS_DIR) -> dict[str, Any]:
    """``transport/link/tls`` of a client: its certificate (sent because ``enable_mtls``), and the
    router's certificate checked against the CA and the address connected to."""
    return {"root_ca_certificate": f"{certs}/ca.pem", "connect_private_key": f"{certs}/{p.service}.key",
            "connect_certificate": f"{certs}/{p.service}.pem", "enable_mtls": True,
            "verify_name_on_connect": True, "close_link_on_expiration": True}


# --- certificates (openssl) -------------------------------------------------------------------

def subject_alt_names(p: Principal, addresses: Mapping[str, str]) -> tuple[str, ...]:
    """The router's certificate names its address (clients verify it); others name their CN."""
    if p.role == "router":
        if p.service not in addresses:
            raise SecurityError(f"router certificate: expected the router's address, got addresses for "
                                f"{sorted(addresses)}")
        return (f"IP:{addresses[p.service]}", f"DNS:{p.common_name}")
    return (f"DNS:{p.common_name}",)


def openssl_config(ps: Sequence[Principal], addresses: Mapping[str, str]) -> str:
    """The openssl config (request defaults, CA and per-principal extensions) of `ps`."""
    lines = ["# generated by tvf_mesh.deploy.security; extensions of the deployment's CA and principals",
             "[req]", "distinguished_name = dn", "prompt = no", "[dn]", "",
             "[ext_ca]", "basicConstraints = critical,CA:TRUE,pathlen:0", "keyUsage = critical,keyCertSign,cRLSign",
             "subjectKeyIdentifier = hash", ""]
    for p in ps:
        lines += [f"[ext_{p.service}]", "basicConstraints = critical,CA:FALSE",
                  "keyUsage = critical,digitalSignature", "extendedKeyUsage = serverAuth,clientAuth",
                  f"subjectAltName = {','.join(subject_alt_names(p, addresses))}",
                  "subjectKeyIdentifier = hash", "authorityKeyIdentifier = keyid", ""]
    return "\n".join(lines)


def ca_command(openssl: str, out: Path, cnf: Path, swarm: str, days: int) -> list[str]:
    return [openssl, "req", "-x509", "-new", "-newkey", "ec", "-pkeyopt", f"ec_paramgen_curve:{CURVE}", "-noenc",
            "-keyout", str(out / CA_KEY), "-out", str(out / "ca.pem"), "-days", str(days),
            "-subj", f"/CN=tvf-{swarm}-ca", "-config", str(cnf), "-extensions", "ext_ca"]


def cert_command(openssl: str, out: Path, cnf: Path, p: Principal, days: int) -> list[str]:
    """One command: a new key and its certificate, signed by the CA (openssl >= 3.0 `req -CA`)."""
    return [openssl, "req", "-x509", "-new", "-newkey", "ec", "-pkeyopt", f"ec_paramgen_curve:{CURVE}", "-noenc",
            "-keyout", str(out / f"{p.service}.key"), "-out", str(out / f"{p.service}.pem"), "-days", str(days),
            "-subj", f"/CN={p.common_name}", "-config", str(cnf), "-extensions", f"ext_{p.service}",
            "-CA", str(out / "ca.pem"), "-CAkey", str(out / CA_KEY)]


def _openssl(argv: Sequence[str]) -> str:
    try:
        r = subprocess.run(list(argv), capture_output=True, text=True, timeout=60)
    except OSError as e:
        raise SecurityError(f"{argv[0]}: expected a runnable openssl, got {e}") from e
    if r.returncode != 0:
        raise SecurityError(f"{' '.join(argv[:3])} ...: expected exit 0, got {r.returncode}: {r.stderr.strip()[-400:]}")
    return r.stdout


def certificate_cn(openssl: str, cert: Path) -> str:
    out = _openssl([openssl, "x509", "-in", str(cert), "-noout", "-subject", "-nameopt", "multiline"])
    for ln in out.splitlines():
        name, _, value = ln.strip().partition("=")
        if name.strip() == "commonName":
            return value.strip()
    raise SecurityError(f"{cert}: expected a certificate with a common name, got subject {out.strip()!r}")


def make_certs(
    out: Path, ps: Sequence[Principal], addresses: Mapping[str, str], swarm: str, *, days: int = CERT_DAYS,
    keep_ca_key: bool = True, openssl: str | None = None,
) -> list[Path]:
    """Make the CA (unless `out` has one) and the certificate of every principal that has none;
    an existing certificate must name its principal. Returns the files written. With
    `keep_ca_key` False (an ephemeral deployment: the lab) the CA's key is deleted afterwards, so
    nothing can be signed for it later."""
    exe = openssl or shutil.which("openssl")
    if exe is None:
        raise SecurityError("certificates: expected openssl on PATH (apt-get install openssl), got none")
    out.mkdir(parents=True, exist_ok=True)
    cnf = out / "openssl.cnf"
    cnf.write_text(openssl_config(ps, addresses))
    written: list[Path] = []
    if not (out / "ca.pem").is_file():
        _openssl(ca_command(exe, out, cnf, swarm, days))
        written += [out / "ca.pem", out / CA_KEY]
    for p in ps:
        cert = out / f"{p.service}.pem"
        if cert.is_file() and (out / f"{p.service}.key").is_file():
            cn = certificate_cn(exe, cert)
            if cn != p.common_name:
                raise SecurityError(f"{cert}: expected a certificate of {p.common_name}, got one of {cn} (delete "
                                    f"{out} to make a new CA and certificates)")
            continue
        if not (out / CA_KEY).is_file():
            raise SecurityError(f"{cert}: expected the CA key {out / CA_KEY} to sign a new certificate, got none")
        _openssl(cert_command(exe, out, cnf, p, days))
        written += [cert, out / f"{p.service}.key"]
    for f in out.iterdir():
        if f.suffix == ".key":
            os.chmod(f, 0o600)
    if not keep_ca_key:
        (out / CA_KEY).unlink(missing_ok=True)
    return written


__all__ = ["CA_CERT", "CERTS_DIR", "MESSAGES", "Grant", "Principal", "access_control", "acl", "common_name", "grants",
           "make_certs", "openssl_config", "principals", "tls_connect", "tls_listen"]

