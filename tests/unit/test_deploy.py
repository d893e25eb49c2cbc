"""The deployment plan, its docker-compose rendering (read back with a real YAML parser) and the
lab's rendering of the same plan: same services, commands, endpoints and configs."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.conftest import ROOT, TOPOLOGIES
from tvf_mesh import cli
from tvf_mesh.deploy.lab import (
    Netem,
    impair_commands,
    impairment_profile,
    impairments,
    layout,
    queue_argv,
    setup_commands,
    spawn_argv,
)
from tvf_mesh.deploy.netqueue import QueueProfile
from tvf_mesh.deploy.plan import (
    AGENT_RT_PERIOD_US,
    AGENT_RT_RUNTIME_US,
    BASE_IMAGE,
    CLIENT_CONFIG,
    ENGINE_RT_BUDGET_US,
    IMAGE,
    IMPAIRMENT_CONFIG,
    ROUTER_CONFIG,
    ROUTER_RT_RUNTIME_US,
    WORKDIR,
    agent_rt_runtime,
    client_config_name,
    compose_document,
    compose_files,
    make_plan,
    to_yaml,
)
from tvf_mesh.errors import DeployError, LabError
from tvf_mesh.model.topology import load_scenario

pytestmark = pytest.mark.timeout(60)

EX1 = TOPOLOGIES / "example1.toml"
# the plan's router endpoints: QUIC with observer outputs as datagrams (transport.data_endpoint)
UDP = "udp/10.213.0.2:7447?rel=1;mixed_rel=1"
QUIC = "quic/10.213.0.2:7447?mixed_rel=1"


def json5_body(text: str) -> Any:
    """Our generated JSON5 is a comment line over plain JSON."""
    return json.loads("\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("//")))


@pytest.fixture(scope="module")
def ex1_plan() -> Any:
    return make_plan(load_scenario(EX1), "example1.toml", duration=60.0)


def test_plan_of_example1_has_router_recorder_leader_and_one_service_per_follower(ex1_plan: Any) -> None:
    p = ex1_plan
    assert [s.name for s in p.services] == ["router", "recorder", *(f"follower-{i}" for i in range(1, 7)), "leader"]
    assert [s.role for s in p.services] == ["router", "recorder", *["follower"] * 6, "leader"]
    addrs = [s.address for s in p.services]
    assert len(set(addrs)) == 9 and all(a.startswith("10.213.0.") for a in addrs)
    assert p.router_endpoint == f"udp/{p.service('router').address}:7447?rel=1;mixed_rel=1" == UDP
    assert p.service("router").args == ("router", "--zenoh-config", ROUTER_CONFIG)
    for i in range(1, 7):
        assert p.service(f"follower-{i}").args == (
            "agent", "example1.toml", "--id", str(i), "--duration", "60.0", "--mode", "client",
            "--zenoh-config", CLIENT_CONFIG)
    assert p.service("leader").args == ("leader", "example1.toml", "--duration", "60.0", "--await",
                                        "1,2,3,4,5,6,recorder", "--mode", "client", "--zenoh-config", CLIENT_CONFIG)
    assert p.service("leader").agent_id == 0
    assert p.service("recorder").args == ("record", "example1.toml", "--out", "data/run.mcap", "--mode", "client",
                                          "--zenoh-config", CLIENT_CONFIG)
    # every client's config connects to the router's address and nothing else; no scouting anywhere
    gen = dict(p.generated)
    client, router = json5_body(gen[CLIENT_CONFIG]), json5_body(gen[ROUTER_CONFIG])
    assert client["mode"] == "client" and client["connect"]["endpoints"] == [UDP]
    assert router["mode"] == "router" and router["listen"]["endpoints"] == ["udp/0.0.0.0:7447?rel=1;mixed_rel=1"]
    assert not client["scouting"]["multicast"]["enabled"] and not router["scouting"]["multicast"]["enabled"]
    # start order: router healthy first, recorder before followers, leader last
    assert p.service("recorder").depends_on == (("router", "service_healthy"),)
    assert p.service("follower-3").depends_on == (("router", "service_healthy"), ("recorder", "service_started"))
    assert {d for d, _ in p.service("leader").depends_on} == {"router", "recorder", *(f"follower-{i}" for i in range(1, 7))}
    assert p.configs == ("zenoh-router.json5", "example1.toml", "zenoh-client.json5")


def test_plan_options_reach_the_right_commands() -> None:
    sc = load_scenario(EX1)
    p = make_plan(sc, "example1.toml", compensation="exp", rate=100.0, impairment={"delay_ms": 10.0},
                  recording="../lab.mcap", start_lead=2.0)
    for s in p.services:
        assert ("--compensation" in s.args) == (s.role == "follower")
        assert ("--rate" in s.args) == (s.role != "router")
    f2 = p.service("follower-2").args
    assert f2[f2.index("--compensation") + 1] == "exp" and "--duration" not in f2  # until stopped
    rec = p.service("recorder")
    assert rec.args[rec.args.index("--impairment-json") + 1] == IMPAIRMENT_CONFIG
    assert IMPAIRMENT_CONFIG in rec.configs and rec.args[rec.args.index("--out") + 1] == "../lab.mcap"
    assert json.loads(dict(p.generated)[IMPAIRMENT_CONFIG]) == {"delay_ms": 10.0}
    assert p.service("leader").args[p.service("leader").args.index("--start-lead") + 1] == "2.0"


def test_plan_injects_a_clock_skew_into_the_named_agent_only() -> None:
    sc = load_scenario(EX1)
    p = make_plan(sc, "example1.toml", skews={"follower-3": 0.2, "leader": -0.01})
    f3 = p.service("follower-3").args
    assert f3[f3.index("--clock-offset") + 1] == "0.2"
    lead = p.service("leader").args
    assert lead[lead.index("--clock-offset") + 1] == "-0.01"
    assert all("--clock-offset" not in s.args for s in p.services if s.name not in ("follower-3", "leader"))
    with pytest.raises(DeployError, match=r"clock skew: expected agent services \(leader, follower-1.*got recorder"):
        make_plan(sc, "example1.toml", skews={"recorder": 0.1})


def test_plan_refusals_say_expected_and_got() -> None:
    sc = load_scenario(EX1)
    with pytest.raises(DeployError, match=r"expected room for 9 services, got 1 addresses"):
        make_plan(sc, "example1.toml", subnet="10.213.0.0/30")
    with pytest.raises(DeployError, match="expected an IPv4 network"):
        make_plan(sc, "example1.toml", subnet="nonsense")
    with pytest.raises(DeployError, match="expected a file name in the working directory"):
        make_plan(sc, "topologies/example1.toml")
    with pytest.raises(DeployError, match="expected a scenario with a leader"):
        make_plan(load_scenario(TOPOLOGIES / "directed_stabilization.toml"), "x.toml")
    ex2 = make_plan(load_scenario(TOPOLOGIES / "example2.toml"), "example2.toml")
    assert len(ex2.services) == 13 and ex2.service("follower-10").address == "10.213.0.14"


def test_plain_plan_with_udp_links_joins_quic_and_plain_udp_and_refuses_tls() -> None:
    """links="udp": the router listens on reliable QUIC without TLS at its port and on plain UDP at
    the next, every client opens both into one transport (allOf, the reliable link first) with room
    for two links and 1 s per open attempt; a secure plan refuses it, naming why."""
    sc = load_scenario(EX1)
    plan = make_plan(sc, "example1.toml", duration=30.0, links="udp")
    cfg = {name: json5_body(text) for name, text in plan.generated}
    router, client = cfg["zenoh-router.json5"], cfg["zenoh-client.json5"]
    assert router["listen"]["endpoints"] == ["udp/0.0.0.0:7447?rel=1", "udp/0.0.0.0:7448"]
    assert router["transport"]["unicast"]["max_links"] == 2 and "tls" not in json.dumps(router)
    assert client["connect"]["endpoints"] == [
        {"strategy": "allOf", "locators": ["udp/10.213.0.2:7447?rel=1", "udp/10.213.0.2:7448"]}]
    assert client["transport"]["unicast"] == {"max_links": 2, "open_timeout": 1000}
    assert plan.transport == "quic+udp" and plan.router_endpoint == "udp/10.213.0.2:7447?rel=1" and not plan.secure
    assert make_plan(sc, "example1.toml").transport == "quic"
    assert make_plan(sc, "example1.toml", secure=True).transport == "quic+tls"
    with pytest.raises(DeployError, match="links udp: expected a plan without TLS"):
        make_plan(sc, "example1.toml", links="udp", secure=True)
    with pytest.raises(DeployError, match="links: expected one of quic, udp, got 'tcp'"):
        make_plan(sc, "example1.toml", links="tcp")  # type: ignore[arg-type]
    # the CLI's --links: plain links by default with --insecure, QUIC otherwise; udp needs --insecure
    from argparse import Namespace

    from tvf_mesh.cli.deploy import _data_links
    from tvf_mesh.errors import TvfError

    assert _data_links(Namespace(links=None, insecure=True)) == "udp"
    assert _data_links(Namespace(links=None, insecure=False)) == "quic"
    assert _data_links(Namespace(links="quic", insecure=True)) == "quic"
    with pytest.raises(TvfError, match="--links udp: expected --insecure with it"):
        _data_links(Namespace(links="udp", insecure=False))


def _compose(plan: Any) -> dict[str, Any]:
    sources = {c: f"./cfg/{c}" for c in plan.configs}
    secrets = {c: f"./cfg/{c}" for c in plan.secrets}
    text = to_yaml(compose_document(plan, context=".", config_sources=sources, secret_sources=secrets), ["test"])
    doc = yaml.safe_load(text)
    assert isinstance(doc, dict)
    return doc


def test_compose_round_trip_against_the_topology(ex1_plan: Any) -> None:
    sc = load_scenario(EX1)
    doc = _compose(ex1_plan)
    svcs = doc["services"]
    assert set(svcs) == {"router", "recorder", "leader", *(f"follower-{i}" for i in sc.graph.followers)}
    for s in ex1_plan.services:
        c = svcs[s.name]
        assert c["command"] == list(s.args)
        assert c["networks"]["tvf"]["ipv4_address"] == s.address
        assert c["working_dir"] == WORKDIR and c["stop_signal"] == "SIGINT"
        assert c["build"] == {"context": ".", "dockerfile": "deploy/Dockerfile", "args": {"BASE": BASE_IMAGE}}
        assert c["image"] == IMAGE == "${TVF_IMAGE:-tvf-mesh:latest}"
        assert [m["target"] for m in c["configs"]] == [f"{WORKDIR}/{n}" for n in s.configs]
        assert c.get("depends_on", {}) == {d: {"condition": cond} for d, cond in s.depends_on}
        # the agents tick SCHED_FIFO and the router raises its niceness; nothing else asks for it
        # (least privilege) ...
        assert c.get("cap_add") == (["SYS_NICE"] if s.role in ("leader", "follower", "router") else None), s.name
        # ... and only the agents get a real-time budget (cgroup v1 grants a container none by default)
        rt = s.role in ("leader", "follower")
        assert c.get("cpu_rt_runtime") == (agent_rt_runtime(7) if rt else None), s.name
        assert c.get("cpu_rt_period") == (AGENT_RT_PERIOD_US if rt else None), s.name
        # the recorder takes the launcher's clock from the environment (startup_s)
        assert c.get("environment") == ({"TVF_LAUNCHED_NS": "${TVF_LAUNCHED_NS:-}"} if s.role == "recorder" else None)
        # a follower that dies is started again, with its plant state on a volume of its own
        assert c.get("restart") == ("on-failure" if s.role == "follower" else None), s.name
        if s.role == "follower":
            assert c["volumes"] == [f"state-{s.name}:{WORKDIR}/state"]
    # followers' ids and their in-neighbours all come from the topology
    ids = {int(c["command"][c["command"].index("--id") + 1]) for n, c in svcs.items() if n.startswith("follower-")}
    assert ids == set(sc.graph.followers)
    assert svcs["router"]["healthcheck"]["test"][:3] == ["CMD", "python", "-c"]
    assert svcs["recorder"]["volumes"] == [f"recording:{WORKDIR}/data"]
    assert svcs["recorder"]["command"][svcs["recorder"]["command"].index("--out") + 1].startswith("data/")
    assert doc["volumes"] == {"recording": {}, **{f"state-follower-{i}": {} for i in sc.graph.followers}}
    assert doc["networks"]["tvf"]["ipam"]["config"] == [{"subnet": "10.213.0.0/24"}]
    assert doc["configs"] == {"zenoh-router": {"file": "./cfg/zenoh-router.json5"},
                              "example1": {"file": "./cfg/example1.toml"},
                              "zenoh-client": {"file": "./cfg/zenoh-client.json5"}}


def test_yaml_writer_round_trips_awkward_strings() -> None:
    doc = {"a": {"b": ["x: y", "it's", 'say "hi"', "#no", "", "- dash", "ünï"], "c": 3, "d": True, "e": 0.5},
           "list": [{"k": "v", "n": {"deep": ["1"]}}, {"k": "w"}], "empty": {}, "none": []}
    assert yaml.safe_load(to_yaml(doc, ["header: with colon"])) == doc


def test_committed_compose_and_configs_equal_the_generators_output() -> None:
    files = compose_files(load_scenario(EX1), EX1, ROOT / "docker-compose.yml", 60.0)
    # secure by default: the router's config (TLS + ACL) and one client config per other service
    clients = ["recorder", *(f"follower-{i}" for i in range(1, 7)), "leader"]
    assert set(files) == {ROOT / "docker-compose.yml", ROOT / "deploy" / ROUTER_CONFIG,
                          *(ROOT / "deploy" / client_config_name(c) for c in clients)}
    for path, text in files.items():
        assert path.read_text() == text, f"{path.relative_to(ROOT)} is stale: run `tvf compose topologies/example1.toml --duration 60`"
    doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert doc["configs"]["example1"]["file"] == "./topologies/example1.toml"
    for cfg in doc["configs"].values():
        assert (ROOT / cfg["file"]).is_file()
    assert (ROOT / "deploy" / "Dockerfile").read_text().startswith("#")
    # the base image is a build argument: the official one by default, a local one behind a firewall
    assert "ARG BASE=python:3.11-slim" in (ROOT / "deploy" / "Dockerfile").read_text()


def test_the_dockerfiles_python_names_what_the_package_has() -> None:
    """The image's build runs `python -c "..."` against the installed package: every name it imports
    must exist (the layout of issue 15 moved tvf_mesh.design and tvf_mesh.topology under model/)."""
    import ast
    import importlib
    import re

    snippets = re.findall(r'python -c "([^"]+)"', (ROOT / "deploy" / "Dockerfile").read_text())
    assert snippets
    for code in snippets:
        for node in ast.walk(ast.parse(code)):
            if isinstance(node, ast.ImportFrom):
                assert node.module is not None
                mod = importlib.import_module(node.module)
                for alias in node.names:
                    assert hasattr(mod, alias.name), f"deploy/Dockerfile: {node.module} has no {alias.name}"


def test_tvf_compose_writes_a_loadable_file_elsewhere(tmp_path: Path) -> None:
    out = tmp_path / "sub" / "compose.yml"
    assert cli.main(["compose", str(EX1), "--out", str(out)]) == 0
    doc = yaml.safe_load(out.read_text())
    assert (out.parent / Path(doc["configs"]["example1"]["file"])).resolve() == EX1.resolve()
    assert (out.parent / Path(doc["services"]["router"]["build"]["context"])).resolve() == ROOT.resolve()
    f1 = json5_body((out.parent / "deploy" / "zenoh-follower-1.json5").read_text())
    assert f1["connect"]["endpoints"] == [QUIC]
    assert "--duration" not in doc["services"]["leader"]["command"]
    # the certificates the compose file names were made beside it, a private key per service
    for secret in doc["secrets"].values():
        assert (out.parent / secret["file"]).is_file(), secret
    assert (out.parent / "deploy" / "certs" / "ca.key").is_file()  # kept: later certificates reuse the CA
    assert [m["target"] for m in doc["services"]["follower-1"]["secrets"]] == [
        f"{WORKDIR}/certs/ca.pem", f"{WORKDIR}/certs/follower-1.pem", f"{WORKDIR}/certs/follower-1.key"]


def test_compose_and_lab_run_the_same_plan() -> None:
    """Equivalence by construction, checked: the lab's processes, addresses and files are the
    compose services' commands, ipv4 addresses and mounted configs."""
    sc = load_scenario(EX1)
    prof = {"kind": "lab", "default": Netem(0.01, 0, 0.05).to_json()}
    plan = make_plan(sc, "example1.toml", duration=30.0, compensation="exp", impairment=prof, recording="../r.mcap")
    doc = _compose(plan)
    lay = layout(plan, "tvflab-1")
    cmds = setup_commands(lay)
    addr_of = {c[2]: c[5] for c in cmds if c[3:5] == ["addr", "add"]}  # netns -> address/len
    for h in lay.hosts:
        c = doc["services"][h.service.name]
        argv = spawn_argv(lay, h.service.name, "/py")
        assert argv[:6] == ["ip", "netns", "exec", h.netns, "/py", "-m"] and argv[6] == "tvf_mesh.cli"
        assert argv[7:] == c["command"]
        assert addr_of[h.netns] == f"{c['networks']['tvf']['ipv4_address']}/24"
        # the lab writes the plan's files into its working dir under the names compose mounts
        assert [Path(m["target"]).name for m in c["configs"]] == list(h.service.configs)
    written = {n for n, _ in plan.generated} | {plan.topology}
    assert written == {Path(m["target"]).name for s in doc["services"].values() for m in s["configs"]}
    assert doc["networks"]["tvf"]["ipam"]["config"][0]["subnet"] == plan.subnet


def test_lab_layout_names_and_setup_commands() -> None:
    plan = make_plan(load_scenario(EX1), "example1.toml")
    lay = layout(plan, "tvflab-42")
    assert lay.hub == "tvflab-42-hub"
    assert lay.namespaces == ("tvflab-42-hub", *(f"tvflab-42-{s.name}" for s in plan.services))
    assert all(len(h.veth) <= 15 for h in lay.hosts)  # IFNAMSIZ
    cmds = setup_commands(lay)
    adds = [c[3] for c in cmds if c[:3] == ["ip", "netns", "add"]]
    assert adds == list(lay.namespaces)
    # every namespace is made before a link goes into it; veth ends are born inside namespaces
    for k, c in enumerate(cmds):
        for ns in lay.namespaces:
            if ns in c and c[:3] != ["ip", "netns", "add"]:
                assert ["ip", "netns", "add", ns] in cmds[:k]
        if "veth" in c:
            assert c[:3] == ["ip", "-n", lay.hub] and c[-2:][0] == "netns"
    with pytest.raises(LabError, match="expected a name starting with 'tvflab-'"):
        layout(plan, "other")


def test_impairments_default_spares_the_router_and_links_override() -> None:
    plan = make_plan(load_scenario(EX1), "example1.toml")
    d = Netem(0.01, 0.0, 0.05)
    imp = impairments(plan, d, {"follower-3": Netem(0.02, 0.0, 0.1), "router": Netem(0.001)})
    assert set(imp) == {s.name for s in plan.services}
    assert imp["leader"] == d and imp["follower-3"] == Netem(0.02, 0.0, 0.1) and imp["router"] == Netem(0.001)
    assert set(impairments(plan, d, {})) == {s.name for s in plan.services} - {"router"}
    assert impairments(plan, Netem(), {}) == {}
    assert set(impairments(plan, Netem(), {"follower-1": Netem(0.005)})) == {"follower-1"}
    with pytest.raises(LabError, match=r"expected a host of the plan \(router, recorder, .*\), got 'follower-9'"):
        impairments(plan, d, {"follower-9": d})
    with pytest.raises(LabError, match="expected delay >= 0"):
        Netem(-1.0)
    prof = impairment_profile(plan, imp, d, "queue", 3)
    assert prof["hosts"]["follower-3"] == {"delay_ms": 20.0, "jitter_ms": 0.0, "loss": 0.1}
    # where a host loses packets, every agent's session lingers after its final statistics (the
    # recorder waits for them): the leader's and each follower's command carry it
    from tvf_mesh.deploy.lab import LOSSY_LINGER_S, linger_for

    assert linger_for(imp) == LOSSY_LINGER_S and linger_for({"router": Netem(0.001)}) is None
    lossy = make_plan(load_scenario(EX1), "example1.toml", linger=linger_for(imp))
    for svc in lossy.services:
        if svc.role in ("leader", "follower"):
            i = svc.args.index("--linger")
            assert float(svc.args[i + 1]) == LOSSY_LINGER_S, svc.args
    assert all("--linger" not in svc.args for svc in plan.services)
    assert prof["default"] == {"delay_ms": 10.0, "jitter_ms": 0.0, "loss": 0.05} and prof["seed"] == 3
    json.dumps(prof)


def test_netem_and_queue_commands() -> None:
    assert Netem(0.01, 0.002, 0.05).tc_args() == ["netem", "delay", "10000us", "2000us", "loss", "5%"]
    assert Netem(0.0, 0.0, 0.005).tc_args() == ["netem", "loss", "0.5%"]
    plan = make_plan(load_scenario(EX1), "example1.toml")
    lay = layout(plan, "tvflab-7")
    imp = {"follower-2": Netem(0.01, 0.0, 0.05), "leader": Netem(0.02)}
    tc = impair_commands(lay, imp, "netem")
    assert tc[0] == ["tc", "-n", "tvflab-7-follower-2", "qdisc", "add", "dev", "eth0", "root", "netem", "delay",
                     "10000us", "loss", "5%"]
    q = impair_commands(lay, imp, "queue")
    rules = [c for c in q if "iptables" in c]
    assert [(c[c.index("--physdev-in") + 1], c[c.index("--queue-num") + 1]) for c in rules] == [
        (lay.host("follower-2").veth, str(lay.host("follower-2").queue)), (lay.host("leader").veth, str(lay.host("leader").queue))]
    argv = queue_argv(lay, imp, "/py", 5, "/s.json")
    assert argv[:7] == ["ip", "netns", "exec", "tvflab-7-hub", "/py", "-m", "tvf_mesh.deploy.netqueue"]
    profs = [QueueProfile.parse(a) for a in argv[-2:]]
    assert profs == [QueueProfile(lay.host("follower-2").queue, 10000, 0, 0.05), QueueProfile(lay.host("leader").queue, 20000, 0, 0.0)]
    assert QueueProfile.parse(profs[0].arg()) == profs[0]
    with pytest.raises(ValueError, match="expected K=DELAY_US/JITTER_US/LOSS"):
        QueueProfile.parse("3=10ms")
    with pytest.raises(LabError, match="expected netem or queue"):
        impair_commands(lay, imp, "tbf")


def test_tvf_lab_refuses_without_root(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr("os.geteuid", lambda: 1000)
    assert cli.main(["lab", str(EX1), "--duration", "5", "--delay", "10ms"]) == 2
    err = capsys.readouterr().err
    assert "expected to run as root" in err and "got uid 1000" in err
    assert cli.main(["lab", "--cleanup"]) == 2
    assert cli.main(["lab", str(EX1)]) == 2  # no --duration
    assert "expected a topology FILE and --duration T" in capsys.readouterr().err


def test_link_flag_parsing() -> None:
    ap = cli.build_parser()
    a = ap.parse_args(["lab", "x.toml", "--duration", "5", "--link", "follower-3=20ms/10%/2ms", "--link", "leader=5ms"])
    assert a.link == [("follower-3", 0.02, 0.1, 0.002), ("leader", 0.005, 0.0, 0.0)]
    with pytest.raises(SystemExit):
        ap.parse_args(["lab", "x.toml", "--link", "follower-3"])


def test_secure_plan_tls_only_router_with_acl_and_one_identity_per_service() -> None:
    sc = load_scenario(EX1)
    p = make_plan(sc, "example1.toml", duration=60.0, secure=True)
    assert p.secure and p.router_endpoint == QUIC
    assert [pr.service for pr in p.principals] == [s.name for s in p.services]
    router = p.service("router")
    # the command line's --listen replaces the default listener: QUIC (TLS) on the router's address only
    assert router.args == ("router", "--zenoh-config", ROUTER_CONFIG, "--listen", QUIC)
    assert router.healthcheck is not None and "port = 7447;" in router.healthcheck
    gen = dict(p.generated)
    rcfg = json5_body(gen[ROUTER_CONFIG])
    assert rcfg["listen"]["endpoints"] == [QUIC]
    assert rcfg["transport"]["link"]["tls"] == {
        "root_ca_certificate": "certs/ca.pem", "listen_private_key": "certs/router.key",
        "listen_certificate": "certs/router.pem", "enable_mtls": True, "close_link_on_expiration": True}
    assert rcfg["access_control"]["default_permission"] == "deny"
    for s in p.services:
        if s.role == "router":
            continue
        cfg = client_config_name(s.name)
        assert s.args[-4:] == ("--mode", "client", "--zenoh-config", cfg) and cfg in s.configs
        assert s.secrets == ("certs/ca.pem", f"certs/{s.name}.pem", f"certs/{s.name}.key")
        body = json5_body(gen[cfg])
        assert body["connect"]["endpoints"] == [QUIC]
        assert body["transport"]["link"]["tls"] == {
            "root_ca_certificate": "certs/ca.pem", "connect_private_key": f"certs/{s.name}.key",
            "connect_certificate": f"certs/{s.name}.pem", "enable_mtls": True, "verify_name_on_connect": True,
            "close_link_on_expiration": True}
    assert CLIENT_CONFIG not in gen  # no shared identity
    assert p.secrets[0] == "certs/ca.pem" and len(p.secrets) == 1 + 2 * 9
    # the same plan on loopback (the integration test): the port follows everywhere
    lo = make_plan(sc, "example1.toml", secure=True, subnet="127.213.0.0/24", port=17447)
    assert lo.router_endpoint == "quic/127.213.0.2:17447?mixed_rel=1" and "17447" in (lo.service("router").healthcheck or "")
    with pytest.raises(DeployError, match="router port: expected 1-65535, got 0"):
        make_plan(sc, "example1.toml", secure=True, port=0)


def test_secure_compose_and_lab_run_the_same_plan() -> None:
    """The secure plan's compose rendering mounts each service's certificates (secrets) at the
    paths its Zenoh config names, relative to the working directory the lab uses."""
    plan = make_plan(load_scenario(EX1), "example1.toml", duration=30.0, secure=True, recording="../r.mcap")
    doc = _compose(plan)
    lay = layout(plan, "tvflab-1")
    gen = dict(plan.generated)
    for h in lay.hosts:
        c = doc["services"][h.service.name]
        assert spawn_argv(lay, h.service.name, "/py")[7:] == c["command"]
        assert [Path(m["target"]).relative_to(WORKDIR).as_posix() for m in c["secrets"]] == list(h.service.secrets)
        cfg = json5_body(gen[client_config_name(h.service.name) if h.service.role != "router" else ROUTER_CONFIG])
        tls = cfg["transport"]["link"]["tls"]
        named = {v for k, v in tls.items() if k.endswith(("_certificate", "_private_key"))}
        assert named == set(h.service.secrets)  # the config names exactly the files mounted
    assert set(doc["secrets"]) == {Path(n).name.replace(".", "-") for n in plan.secrets}
    with pytest.raises(DeployError, match=r"compose secrets: expected a source file for certs/ca.pem"):
        compose_document(plan, context=".", config_sources={c: c for c in plan.configs})


def test_real_time_budgets_fit_the_engines_for_any_swarm_size() -> None:
    """The router's budget plus every agent's never exceeds what the engine holds (a container asking
    for more than is left is refused by the engine), and no agent gets more than AGENT_RT_RUNTIME_US."""
    for n in (1, 2, 7, 12, 40):
        each = agent_rt_runtime(n)
        assert 0 < each <= AGENT_RT_RUNTIME_US, n
        assert ROUTER_RT_RUNTIME_US + n * each <= ENGINE_RT_BUDGET_US, n
    assert agent_rt_runtime(7) == AGENT_RT_RUNTIME_US


def test_the_schedulers_real_time_groups_are_read_throttled_and_used() -> None:
    """The compose check's watch on the containers' real-time budgets (engine.RtWatch) reads the
    scheduler's debug file: per group, throttled on any CPU and the most used in a period."""
    from tvf_mesh.deploy.engine import parse_rt_groups

    text = """cfs_rq[0]:/docker/abc
  .exec_clock                    : 0.000000
  .throttled                     : 1

rt_rq[0]:/
  .rt_nr_running                 : 0
  .rt_throttled                  : 0
  .rt_time                       : 551.400000
  .rt_runtime                    : 950.000000

rt_rq[0]:/docker/abc
  .rt_nr_running                 : 2
  .rt_throttled                  : 0
  .rt_time                       : 106.500000
  .rt_runtime                    : 120.000000

dl_rq[0]:
  .dl_nr_running                 : 0

rt_rq[1]:/docker/abc
  .rt_nr_running                 : 1
  .rt_throttled                  : 1
  .rt_time                       : 120.200000
  .rt_runtime                    : 120.000000

rt_rq[1]:/docker/def
  .rt_throttled                  : 0
  .rt_time                       : 12.0
"""
    got = parse_rt_groups(text)
    assert got == {"/": (False, 551.4), "/docker/abc": (True, 120.2), "/docker/def": (False, 12.0)}, got
    assert parse_rt_groups("") == {}
