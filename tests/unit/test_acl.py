"""The access-control generator (tvf_mesh.deploy.security) on Example 1: the exact keys each principal may
use, default deny, the recorder subscribe-only; and the generated ACL evaluated with zenoh's own
key-expression inclusion (how the router matches a message against a rule)."""

from __future__ import annotations

import json
from typing import Any

import pytest
import zenoh

from tests.conftest import TOPOLOGIES
from tvf_mesh.deploy.security import (
    MESSAGES,
    access_control,
    common_name,
    grants,
    openssl_config,
    principals,
    subject_alt_names,
)
from tvf_mesh.errors import SecurityError, TopologyError
from tvf_mesh.model.topology import load_scenario

pytestmark = pytest.mark.timeout(60)

SC = load_scenario(TOPOLOGIES / "example1.toml")
P = "tvf/example1/"


def K(*names: str) -> tuple[str, ...]:
    return tuple(P + n for n in names)


def test_principals_and_common_names_of_example1() -> None:
    ps = principals(SC)
    assert [(p.service, p.common_name) for p in ps] == [
        ("router", "tvf-example1-router"), ("recorder", "tvf-example1-recorder"),
        *((f"follower-{i}", f"tvf-example1-agent-{i}") for i in range(1, 7)), ("leader", "tvf-example1-agent-0")]
    assert ps[4].files == ("certs/ca.pem", "certs/follower-3.pem", "certs/follower-3.key")
    assert common_name("s.1_x", 12) == "tvf-s.1_x-agent-12"
    with pytest.raises(SecurityError, match=r"expected an agent id >= 0, 'recorder' or 'router', got -1"):
        common_name("s", -1)
    with pytest.raises(SecurityError, match="got True"):
        common_name("s", True)
    with pytest.raises(TopologyError, match=r"swarm name: expected \[A-Za-z0-9_.-\]\+, got 'a/b'"):
        common_name("a/b", 1)
    with pytest.raises(SecurityError, match="expected a scenario with a leader"):
        principals(load_scenario(TOPOLOGIES / "directed_stabilization.toml"))


def test_exact_grants_of_every_principal_of_example1() -> None:
    g = {gr.principal.service: gr for gr in grants(SC)}
    assert set(g) == {"recorder", "leader", *(f"follower-{i}" for i in range(1, 7))}  # the router: none
    # in-neighbours of Example 1: 1 <- {0, 3}, 2 <- 1, 3 <- 2, 4 <- {0, 6}, 5 <- 4, 6 <- {3, 5}
    ins = {1: (0, 3), 2: (1,), 3: (2,), 4: (0, 6), 5: (4,), 6: (3, 5)}
    for i, js in ins.items():
        gr = g[f"follower-{i}"]
        assert gr.put == K(f"obs/{i}", f"obslog/{i}", f"telemetry/{i}", f"stats/{i}")
        assert gr.tokens == K(f"alive/{i}")
        assert gr.subscribe == gr.receive == (*K(*(f"obs/{j}" for j in js)), P + "epoch")
        assert gr.watch == K("alive/*")
        assert gr.sees_tokens == K(*(f"alive/{j}" for j in js))
        assert gr.sees_subscribers == K("**")  # the recorder's tvf/example1/** must reach every publisher
    lead = g["leader"]
    assert lead.put == K("obs/0", "obslog/0", "telemetry/0", "stats/0", "epoch") and lead.tokens == K("alive/0")
    assert lead.subscribe == lead.receive == ()
    assert lead.sees_tokens == K(*(f"alive/{i}" for i in range(1, 7)), "alive/recorder")  # whom it awaits
    rec = g["recorder"]
    assert rec.put == () and rec.sees_subscribers == ()  # subscribe-only ...
    assert rec.tokens == K("alive/recorder")  # ... but for its liveliness token (the leader awaits it)
    assert rec.subscribe == rec.receive == K("**") and rec.watch == rec.sees_tokens == K("alive/*")


def _allows(acl: dict[str, Any], cn: str, flow: str, message: str, key: str) -> bool:
    """What the router decides with `acl` (zenoh 1.x): allow iff a rule of a policy of a subject
    with this common name names the flow and message and a key expression including `key`."""
    subjects = {s["id"] for s in acl["subjects"] if cn in s["cert_common_names"]}
    rules = {r["id"]: r for r in acl["rules"]}
    for pol in acl["policies"]:
        if not subjects & set(pol["subjects"]):
            continue
        for rid in pol["rules"]:
            r = rules[rid]
            if (r["permission"] == "allow" and flow in r["flows"] and message in r["messages"]
                    and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"])):
                return True
    return acl["default_permission"] == "allow"


KEYS = [f"{P}{kind}/{i}" for kind in ("obs", "telemetry", "stats", "alive") for i in (0, 1, 2, 3, 4, 5, 6, 99)]
KEYS += [P + "epoch", P + "alive/recorder", P + "**", P + "alive/*", P + "obs/*", "tvf/other/obs/3", "**"]


def _allowed(acl: dict[str, Any], cn: str, flow: str, message: str) -> set[str]:
    return {k for k in KEYS if _allows(acl, cn, flow, message, k)}


def test_generated_acl_denies_by_default_and_allows_exactly_the_grants() -> None:
    acl = access_control(SC)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" and set(r["messages"]) <= set(MESSAGES) for r in acl["rules"])
    assert all(s["link_protocols"] == ["quic"] and len(s["cert_common_names"]) == 1 for s in acl["subjects"])
    assert "tvf-example1-router" not in {cn for s in acl["subjects"] for cn in s["cert_common_names"]}
    assert len(acl["subjects"]) == len(acl["policies"]) == 8 and len({r["id"] for r in acl["rules"]}) == len(acl["rules"])
    a5, a3, rec, lead = (f"tvf-example1-{x}" for x in ("agent-5", "agent-3", "recorder", "agent-0"))
    # agent 5 (the rogue's stolen certificate in the integration tests)
    assert _allowed(acl, a5, "ingress", "put") == set(K("obs/5", "telemetry/5", "stats/5"))
    assert _allowed(acl, a5, "ingress", "liveliness_token") == set(K("alive/5"))  # not alive/99, not alive/3
    assert _allowed(acl, a5, "ingress", "declare_subscriber") == set(K("obs/4", "epoch"))  # not obs/2, not **
    assert _allowed(acl, a5, "egress", "put") == set(K("obs/4", "epoch"))
    assert _allowed(acl, a5, "egress", "liveliness_token") == set(K("alive/4"))
    # agent 3 hears 2: nothing else of the swarm reaches it
    assert _allowed(acl, a3, "egress", "put") == set(K("obs/2", "epoch"))
    assert _allowed(acl, a3, "ingress", "declare_liveliness_subscriber") == {k for k in KEYS if k.startswith(P + "alive/")}
    # the epoch is the leader's alone
    assert {cn for cn in (a5, a3, rec, lead) if _allows(acl, cn, "ingress", "put", P + "epoch")} == {lead}
    # the recorder may only subscribe (and declare its own token)
    assert _allowed(acl, rec, "ingress", "put") == set()
    assert _allowed(acl, rec, "ingress", "declare_subscriber") == {k for k in KEYS if k.startswith(P)}
    assert _allowed(acl, rec, "ingress", "liveliness_token") == set(K("alive/recorder"))
    # nothing for an unknown certificate, for any message, flow or key
    for flow in ("ingress", "egress"):
        for m in MESSAGES:
            assert _allowed(acl, "tvf-example1-agent-99", flow, m) == set()
            assert _allowed(acl, "tvf-example1-router", flow, m) == set()
        # queries, replies, deletes and queryables: nobody
        for cn in (a5, a3, rec, lead):
            for m in ("delete", "query", "reply", "declare_queryable", "liveliness_query"):
                assert _allowed(acl, cn, flow, m) == set()


def test_zenoh_accepts_the_generated_acl() -> None:
    cfg = zenoh.Config()
    cfg.insert_json5("access_control", json.dumps(access_control(SC)))
    assert json.loads(cfg.get_json("access_control/default_permission")) == "deny"
    with pytest.raises(zenoh.ZError, match="unknown variant"):
        cfg.insert_json5("access_control/rules", json.dumps([{**access_control(SC)["rules"][0], "messages": ["publish"]}]))


def test_certificate_names_and_extensions() -> None:
    ps = principals(SC)
    addrs = {"router": "10.213.0.2"}
    assert subject_alt_names(ps[0], addrs) == ("IP:10.213.0.2", "DNS:tvf-example1-router")
    assert subject_alt_names(ps[4], addrs) == ("DNS:tvf-example1-agent-3",)
    with pytest.raises(SecurityError, match="expected the router's address"):
        subject_alt_names(ps[0], {})
    cnf = openssl_config(ps, addrs)
    assert "[ext_ca]" in cnf and "basicConstraints = critical,CA:TRUE,pathlen:0" in cnf
    assert cnf.count("extendedKeyUsage = serverAuth,clientAuth") == 9
    assert "[ext_follower-3]" in cnf
