"""Deployment plan of a swarm: one Zenoh router, the recorder, the leader, one service per follower.

The plan is pure data derived from a scenario: every service's name, role, address on a private
subnet, the `tvf` command line it runs (relative to one working directory), the config files it
reads, its start dependencies and the router's health check. `tvf compose` renders it to
docker-compose YAML and `tvf lab` (tvf_mesh.deploy.lab) runs it in network namespaces; both read the same
plan, so the two deployments have the same services, commands, endpoints and configs by construction.

Static addresses (not compose's DNS names) keep the endpoints literally identical in both. The
default subnet 10.213.0.0/24 is unlikely to collide with a host's networks; the lab's bridge lives
in a namespace of its own, so there it cannot collide at all.

A secure plan (``secure=True``; what `tvf compose` and `tvf lab` run) adds mutual TLS and the
router's access control (tvf_mesh.deploy.security): the router listens on ``quic/<its address>:<port>``
only, with the topology's ACL in its config; every other service has a Zenoh config of its own
(``zenoh-<service>.json5``) naming its certificate, and reads the CA certificate, its certificate and
its key from ``certs/`` (compose: secrets; the lab: files made for the run).
"""

from __future__ import annotations

import ipaddress
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from tvf_mesh.deploy import security
from tvf_mesh.errors import DeployError
from tvf_mesh.model.scenario import Scenario
from tvf_mesh.net.transport import (
    CLIENT_CONNECT_TIMEOUT_MS,
    CLIENT_RETRY,
    PLAIN_MAX_LINKS,
    PLAIN_OPEN_TIMEOUT_MS,
    data_endpoint,
    plain_endpoints,
)

SUBNET = "10.213.0.0/24"
ZENOH_PORT = 7447
WORKDIR = "/tvf"  # compose: every container's working directory; the lab uses a run folder instead
DATA_DIR = "data"  # the recording's folder under WORKDIR (compose: the named volume)
ROUTER_CONFIG = "zenoh-router.json5"
CLIENT_CONFIG = "zenoh-client.json5"
IMPAIRMENT_CONFIG = "impairment.json"
# compose interpolates these: ./dev compose-check runs the image it built (tagged by content) on
# the base it found or made; `docker compose up --build` alone builds tvf-mesh:latest on the official base
IMAGE = "${TVF_IMAGE:-tvf-mesh:latest}"
BASE_IMAGE = "${TVF_BASE:-python:3.11-slim}"
# how long members wait for each other in a container deployment: containers start at the engine's
# pace, not together (the leader waits for every member this long, bounded and logged, then runs)
COMPOSE_WAIT_S = 300.0
# Real-time budgets (cgroup v1 gives a container none). The engine holds ENGINE_RT_BUDGET_US of the
# host's 950 ms of SCHED_FIFO per second (dockerd --cpu-rt-runtime; tvf_mesh.deploy.engine) and the
# compose file hands it out per container, per second per CPU: each agent an equal share, at most
# AGENT_RT_RUNTIME_US (a follower's tick takes ~0.5 ms of 5). The router gets none: with 150 ms its
# threads (every routed sample, TLS included) ran out of it every second and were throttled until
# the next period (the leader's samples stopped ~0.2 s each second, every link lost 13.5 %); at the
# normal policy with nice -10 (tvf_mesh.net.router.ROUTER_NICE; SYS_NICE permits it) it forwards
# ahead of everything but the agents' real-time threads. The recorder gets none either: its lag at
# the normal policy stays inside its bound, and its statistics say it ran without.
ENGINE_RT_BUDGET_US = 950_000
ROUTER_RT_RUNTIME_US = 0
AGENT_RT_RUNTIME_US = 120_000
AGENT_RT_PERIOD_US = 1_000_000


def agent_rt_runtime(n_agents: int) -> int:
    """Each agent container's real-time budget (us per period) when n_agents share the engine's."""
    share = (ENGINE_RT_BUDGET_US - ROUTER_RT_RUNTIME_US) // max(1, n_agents)
    return min(AGENT_RT_RUNTIME_US, share // 1000 * 1000)
STATE_DIR = "state"  # a follower's plant state across restarts (compose: a volume per follower)

Role = Literal["router", "recorder", "leader", "follower"]
Links = Literal["quic", "udp"]
LINKS: tuple[Links, ...] = ("quic", "udp")


def router_health(port: int = ZENOH_PORT) -> str:
    """The router is healthy once its UDP port is bound in its own host: its QUIC listener holds
    it, and a UDP port cannot be probed by connecting. The kernel's socket table names the port
    whatever address it is bound to."""
    return (f"import sys; port = {port}; sys.exit(0 if any(l.split()[1].endswith(':%04X' % port) "
            "for l in list(open('/proc/net/udp'))[1:]) else 1)")


ROUTER_HEALTH = router_health()


@dataclass(frozen=True)
class Service:
    name: str
    role: Role
    agent_id: int | None
    address: str
    args: tuple[str, ...]  # the command line after `tvf`, paths relative to the working directory
    configs: tuple[str, ...]  # config files (names in the working directory) the command reads
    depends_on: tuple[tuple[str, str], ...]  # (service, compose condition), in start order
    healthcheck: str | None = None  # Python source that exits 0 when the service is ready
    secrets: tuple[str, ...] = ()  # certificate files it reads (names relative to the working directory)


@dataclass(frozen=True)
class Plan:
    swarm: str
    topology: str  # the topology's file name in the working directory
    subnet: str
    router_endpoint: str
    recording: str  # the recorder's --out, relative to the working directory
    services: tuple[Service, ...]  # in start order
    generated: tuple[tuple[str, str], ...]  # (config name, text) of the configs the plan writes
    impairment: Mapping[str, Any] | None = None
    principals: tuple[security.Principal, ...] = ()  # certificate holders of a secure plan (else empty)
    links: Links = "quic"  # make_plan's `links`

    @property
    def transport(self) -> str:
        """What carries the plan's traffic: ``quic+tls``, ``quic`` or ``quic+udp`` (reliable QUIC
        without TLS beside plain UDP datagrams)."""
        return "quic+udp" if self.links == "udp" else "quic+tls" if self.secure else "quic"

    @property
    def secure(self) -> bool:
        return bool(self.principals)

    @property
    def addresses(self) -> dict[str, str]:
        return {s.name: s.address for s in self.services}

    def service(self, name: str) -> Service:
        for s in self.services:
            if s.name == name:
                return s
        raise DeployError(f"service: expected one of {', '.join(s.name for s in self.services)}, got {name!r}")

    @property
    def configs(self) -> tuple[str, ...]:
        """Every config file any service reads (topology first)."""
        return tuple(dict.fromkeys(c for s in self.services for c in s.configs))

    @property
    def secrets(self) -> tuple[str, ...]:
        """Every certificate file any service reads (CA first)."""
        return tuple(dict.fromkeys(c for s in self.services for c in s.secrets))


_NO_SCOUTING = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def _json5(what: str, body: Mapping[str, Any]) -> str:
    return f"// Zenoh {what} of a tvf_mesh deployment (generated by tvf_mesh.deploy)\n" + json.dumps(body, indent=2) + "\n"


def zenoh_router_config(listen: str | Sequence[str] = data_endpoint("0.0.0.0", ZENOH_PORT, secure=False),
                        tls: Mapping[str, Any] | None = None, acl: Mapping[str, Any] | None = None) -> str:
    """The router's Zenoh config (JSON5): listen on `listen` (default: every address, plain QUIC;
    several endpoints: a plain plan's pair, transport.plain_endpoints), no multicast or gossip
    scouting (clients are told the router's endpoint; scouting across hosts is neither needed nor
    wanted); a secure plan adds its TLS settings and access control."""
    eps = [listen] if isinstance(listen, str) else list(listen)
    body: dict[str, Any] = {"mode": "router", "listen": {"endpoints": eps}, "scouting": _NO_SCOUTING}
    if len(eps) > 1:
        body["transport"] = {"unicast": {"max_links": PLAIN_MAX_LINKS}}
    if tls is not None:
        body.setdefault("transport", {})["link"] = {"tls": dict(tls)}
    if acl is not None:
        body["access_control"] = dict(acl)
    return _json5("router", body)


def zenoh_client_config(router_endpoint: str | Sequence[str], tls: Mapping[str, Any] | None = None) -> str:
    """Every other service's Zenoh config (JSON5): client of the one router, retrying its first
    connection for 20 s and reconnecting within 0.5 s of the router's return should it restart
    (transport.CLIENT_RETRY, CLIENT_CONNECT_TIMEOUT_MS), no scouting; several endpoints are a
    plain plan's pair, opened in that order into one transport (strategy allOf); a secure
    plan adds the service's own certificate."""
    ep: Any = router_endpoint if isinstance(router_endpoint, str) else {
        "strategy": "allOf", "locators": list(router_endpoint)}
    body: dict[str, Any] = {"mode": "client", "connect": {"endpoints": [ep], "retry": dict(CLIENT_RETRY),
                                                          "timeout_ms": CLIENT_CONNECT_TIMEOUT_MS},
                            "scouting": _NO_SCOUTING}
    if not isinstance(router_endpoint, str):
        body["transport"] = {"unicast": {"max_links": PLAIN_MAX_LINKS, "open_timeout": PLAIN_OPEN_TIMEOUT_MS}}
    if tls is not None:
        body.setdefault("transport", {})["link"] = {"tls": dict(tls)}
    return _json5("client", body)


def client_config_name(service: str) -> str:
    """A secure plan's per-service client config."""
    return f"zenoh-{service}.json5"


def _addresses(subnet: str, count: int) -> list[str]:
    try:
        net = ipaddress.IPv4Network(subnet)
    except ValueError as e:
        raise DeployError(f"subnet: expected an IPv4 network like {SUBNET}, got {subnet!r} ({e})") from None
    hosts = list(net.hosts())
    # .1 stays free (a gateway, if anyone adds one); services from .2 on
    if len(hosts) < count + 1:
        raise DeployError(f"subnet {subnet}: expected room for {count} services, got {len(hosts) - 1} addresses")
    return [str(h) for h in hosts[1 : count + 1]]


def _fmt(x: float) -> str:
    return repr(float(x))


def make_plan(
    scenario: Scenario,
    topology: str,
    *,
    duration: float | None = None,
    recording: str = f"{DATA_DIR}/run.mcap",
    subnet: str = SUBNET,
    rate: float | None = None,
    variant: str | None = None,
    compensation: str | None = None,
    impairment: Mapping[str, Any] | None = None,
    start_lead: float | None = None,
    wait: float | None = None,
    secure: bool = False,
    links: Links = "quic",
    port: int = ZENOH_PORT,
    skews: Mapping[str, float] | None = None,
    max_clock_offset: float | None = None,
    linger: float | None = None,
    adaptation_delay: float | None = None,
    state_dir: str | None = None,
) -> Plan:
    """The deployment of `scenario`, whose topology file is called `topology` in the working
    directory. Options left None are not passed (the CLI's defaults apply); `impairment` is
    recorded in the run's manifest via the recorder's --impairment-json. `secure`: mutual TLS and
    the topology's access control (module docstring); `port`: the router's. `skews`: service name
    (`leader`, `follower-<id>`) -> an injected clock offset in s (`--clock-offset`; testing the check).
    `max_clock_offset`: the followers' `--max-clock-offset` (the lab widens it by the delay it
    injects, which the beacon's receive - send includes). `linger`: the agents' --linger (the lab
    lengthens it where its hosts lose packets). `state_dir`: the followers' --state-dir
    (relative to the working directory), so a restarted follower takes its plant from where it was.
    `links`: ``quic`` (one QUIC connection per client, observer outputs as its datagrams; TLS when
    secure) or ``udp`` (a plain plan only: a reliable QUIC link and a plain UDP link per client,
    transport.plain_endpoints)."""
    if links not in LINKS:
        raise DeployError(f"links: expected one of {', '.join(LINKS)}, got {links!r}")
    if links == "udp" and secure:
        raise DeployError("links udp: expected a plan without TLS (--insecure): plain UDP carries no "
                          "certificate, so the secure deployment runs on QUIC")
    if not topology or "/" in topology:
        raise DeployError(f"topology: expected a file name in the working directory, got {topology!r}")
    if scenario.graph.leader is None:
        raise DeployError(f"{scenario.name}: expected a scenario with a leader (tracking protocols run "
                          f"networked), got none")
    if not 0 < port < 65536:
        raise DeployError(f"router port: expected 1-65535, got {port}")
    fol = list(scenario.graph.followers)
    names = ["router", "recorder", "leader", *(f"follower-{i}" for i in fol)]
    skews = dict(skews or {})
    bad = sorted(set(skews) - set(names[2:]))
    if bad:
        raise DeployError(f"clock skew: expected agent services ({', '.join(names[2:])}), got {', '.join(bad)}")

    def skew(name: str) -> tuple[str, ...]:
        return ("--clock-offset", _fmt(skews[name])) if name in skews else ()

    addr = dict(zip(names, _addresses(subnet, len(names)), strict=True))
    who = {p.service: p for p in security.principals(scenario)} if secure else {}
    endpoint = data_endpoint(addr["router"], port, secure=secure)
    # what the clients connect to: the QUIC endpoint, or the plain plan's pair
    connect: str | tuple[str, ...] = plain_endpoints(addr["router"], port) if links == "udp" else endpoint
    if links == "udp":
        endpoint = connect[0]

    def client(name: str) -> tuple[tuple[str, ...], str, tuple[str, ...]]:
        """(network flags, Zenoh config, certificate files) of a client service."""
        cfg = client_config_name(name) if secure else CLIENT_CONFIG
        return ("--mode", "client", "--zenoh-config", cfg), cfg, (who[name].files if secure else ())

    common: tuple[str, ...] = ()
    if rate is not None:
        common += ("--rate", _fmt(rate))
    if variant is not None:
        common += ("--variant", variant)
    if wait is not None:
        common += ("--wait", _fmt(wait))
    timed = common + (("--duration", _fmt(duration)) if duration is not None else ())
    healthy = (("router", "service_healthy"),)
    net, cfg, certs = client("recorder")
    rec_cfg: tuple[str, ...] = (topology, cfg)
    # the age of neighbour data the followers' adaptive law is sized for (the lab knows its links'
    # delay, the agents do not); the recorder gets it too, to record the law they run
    adapt = ("--adaptation-delay", _fmt(adaptation_delay)) if adaptation_delay is not None else ()
    rec_args = ("record", topology, "--out", recording, *common, *adapt, *net)
    if impairment is not None:
        rec_cfg += (IMPAIRMENT_CONFIG,)
        rec_args += ("--impairment-json", IMPAIRMENT_CONFIG)
    if secure:  # QUIC + TLS on the router's own address only: no plain listener anywhere
        router = Service("router", "router", None, addr["router"],
                         ("router", "--zenoh-config", ROUTER_CONFIG, "--listen", endpoint), (ROUTER_CONFIG,), (),
                         router_health(port), who["router"].files)
    else:
        router = Service("router", "router", None, addr["router"], ("router", "--zenoh-config", ROUTER_CONFIG),
                         (ROUTER_CONFIG,), (), router_health(port))
    services = [router, Service("recorder", "recorder", None, addr["recorder"], rec_args, rec_cfg, healthy,
                                secrets=certs)]
    comp = ("--compensation", compensation) if compensation is not None else ()
    offset = ("--max-clock-offset", _fmt(max_clock_offset)) if max_clock_offset is not None else ()
    stay = ("--linger", _fmt(linger)) if linger is not None else ()
    # followers start after the recorder and the leader after everyone, so compose stops them in the
    # reverse order, like the lab and `tvf swarm`: leader, followers, recorder (final stats recorded)
    for i in fol:
        net, cfg, certs = client(f"follower-{i}")
        services.append(Service(
            f"follower-{i}", "follower", i, addr[f"follower-{i}"],
            ("agent", topology, "--id", str(i), *timed, *comp, *adapt, *skew(f"follower-{i}"), *offset, *stay,
             *(("--state-dir", state_dir) if state_dir is not None else ()), *net),
            (topology, cfg),
            (*healthy, ("recorder", "service_started")), secrets=certs))
    lead = ("--start-lead", _fmt(start_lead)) if start_lead is not None else ()
    members = ",".join([*(str(i) for i in fol), "recorder"])
    after = tuple((s.name, "service_started") for s in services if s.role in ("recorder", "follower"))
    net, cfg, certs = client("leader")
    services.append(Service(
        "leader", "leader", scenario.graph.leader, addr["leader"],
        ("leader", topology, *timed, "--await", members, *lead, *skew("leader"), *stay, *net), (topology, cfg), healthy + after,
        secrets=certs))
    generated: tuple[tuple[str, str], ...]
    if secure:
        generated = ((ROUTER_CONFIG, zenoh_router_config(endpoint, security.tls_listen(who["router"]),
                                                         security.access_control(scenario))),
                     *((client_config_name(s.name), zenoh_client_config(endpoint, security.tls_connect(who[s.name])))
                       for s in services if s.role != "router"))
    else:
        listen = plain_endpoints("0.0.0.0", port) if links == "udp" else data_endpoint("0.0.0.0", port, secure=False)
        generated = ((ROUTER_CONFIG, zenoh_router_config(listen)), (CLIENT_CONFIG, zenoh_client_config(connect)))
    if impairment is not None:
        generated += ((IMPAIRMENT_CONFIG, json.dumps(dict(impairment), indent=1, sort_keys=True) + "\n"),)
    return Plan(scenario.name, topology, subnet, endpoint, recording, tuple(services), generated,
                dict(impairment) if impairment is not None else None,
                tuple(who[s.name] for s in services) if secure else (), links)


# --- docker-compose ---------------------------------------------------------------------------

def _config_key(name: str) -> str:
    # compose config names: the file name without its extension ("zenoh-client", "example1")
    return name.rsplit(".", 1)[0] if "." in name else name


def _secret_key(name: str) -> str:
    # compose secret names: "certs/follower-3.key" -> "follower-3-key"
    return name.rsplit("/", 1)[-1].replace(".", "-")


def compose_document(plan: Plan, *, context: str, config_sources: Mapping[str, str],
                     secret_sources: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The compose file of `plan` as a mapping. `context` is the build context (the project root,
    relative to the compose file); `config_sources` maps each config name to its file, relative to
    the compose file, and `secret_sources` each certificate file of a secure plan (each service
    gets its own key and certificate and the CA's certificate as secrets, mounted where its Zenoh
    config names them). The recording goes to the named volume `recording` at WORKDIR/data."""
    for what, names, sources in (("configs", plan.configs, config_sources),
                                 ("secrets", plan.secrets, secret_sources or {})):
        missing = [c for c in names if c not in sources]
        if missing:
            raise DeployError(f"compose {what}: expected a source file for {', '.join(missing)}, got "
                              f"{sorted(sources)}")
    build = {"context": context, "dockerfile": "deploy/Dockerfile", "args": {"BASE": BASE_IMAGE}}
    services: dict[str, Any] = {}
    for s in plan.services:
        svc: dict[str, Any] = {
            "image": IMAGE,
            "build": build,
            "command": list(s.args),
            "working_dir": WORKDIR,
            "networks": {"tvf": {"ipv4_address": s.address}},
            "configs": [{"source": _config_key(c), "target": f"{WORKDIR}/{c}"} for c in s.configs],
            # the lab stops with SIGINT too: agents first (compose stops dependants first), then the recorder
            "stop_signal": "SIGINT",
            "stop_grace_period": "20s",
        }
        if s.depends_on:
            svc["depends_on"] = {d: {"condition": cond} for d, cond in s.depends_on}
        if s.healthcheck is not None:
            svc["healthcheck"] = {"test": ["CMD", "python", "-c", s.healthcheck], "interval": "1s",
                                  "timeout": "2s", "retries": 30, "start_period": "2s"}
        if s.secrets:
            svc["secrets"] = [{"source": _secret_key(c), "target": f"{WORKDIR}/{c}"} for c in s.secrets]
        if s.role == "recorder":
            svc["volumes"] = [f"recording:{WORKDIR}/{DATA_DIR}"]
        if s.role in ("leader", "follower"):
            # SCHED_FIFO for the tick (--realtime auto) and the network threads; a container
            # without the capability or a real-time budget is refused it and runs at the normal
            # policy (its statistics say so)
            svc["cap_add"] = ["SYS_NICE"]
            svc["cpu_rt_runtime"] = agent_rt_runtime(sum(1 for x in plan.services if x.role in ("leader", "follower")))
            svc["cpu_rt_period"] = AGENT_RT_PERIOD_US
        if s.role == "router":
            # nice -10 for its threads (no real-time budget: SCHED_FIFO is refused, see above)
            svc["cap_add"] = ["SYS_NICE"]
        if s.role == "recorder":
            # `tvf swarm` passes the command's wall clock; compose-check sets it before `up` (startup_s)
            svc["environment"] = {"TVF_LAUNCHED_NS": "${TVF_LAUNCHED_NS:-}"}
        if s.role == "follower":
            # a follower that dies (not one stopped by compose or `docker kill`, which the engine
            # counts as stopped by hand) is started again and rejoins with its plant state
            svc["restart"] = "on-failure"
            svc["volumes"] = [f"state-{s.name}:{WORKDIR}/{STATE_DIR}"]
        services[s.name] = svc
    doc = {
        "name": f"tvf-{plan.swarm}".lower().replace(".", "-").replace("_", "-"),
        "services": services,
        "networks": {"tvf": {"ipam": {"config": [{"subnet": plan.subnet}]}}},
        "volumes": {"recording": {}, **{f"state-{s.name}": {} for s in plan.services if s.role == "follower"}},
        "configs": {_config_key(c): {"file": config_sources[c]} for c in plan.configs},
    }
    if plan.secrets:
        doc["secrets"] = {_secret_key(c): {"file": (secret_sources or {})[c]} for c in plan.secrets}
    return doc


_PLAIN_KEY = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


def _scalar(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return json.dumps(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a YAML double-quoted scalar
    raise DeployError(f"compose value: expected a string, number or bool, got {type(v).__name__}")


def _key(k: str) -> str:
    return k if k and set(k) <= _PLAIN_KEY and not k[0].isdigit() else json.dumps(k)


def _yaml(v: object, indent: int) -> list[str]:
    pad = "  " * indent
    out: list[str] = []
    if isinstance(v, Mapping):
        for k, x in v.items():
            if isinstance(x, Mapping) and x:
                out.append(f"{pad}{_key(str(k))}:")
                out += _yaml(x, indent + 1)
            elif isinstance(x, Mapping):
                out.append(f"{pad}{_key(str(k))}: {{}}")
            elif isinstance(x, list) and x and all(not isinstance(e, Mapping | list) for e in x):
                out.append(f"{pad}{_key(str(k))}: [{', '.join(_scalar(e) for e in x)}]")  # flow: one line
            elif isinstance(x, list) and x:
                out.append(f"{pad}{_key(str(k))}:")
                out += _yaml(x, indent + 1)
            elif isinstance(x, list):
                out.append(f"{pad}{_key(str(k))}: []")
            else:
                out.append(f"{pad}{_key(str(k))}: {_scalar(x)}")
        return out
    if isinstance(v, list):
        for x in v:
            inner = _yaml(x, indent + 1) if isinstance(x, Mapping | list) else [f"{pad}  {_scalar(x)}"]
            out.append(f"{pad}- {inner[0].lstrip()}")
            out += inner[1:]
        return out
    return [pad + _scalar(v)]


def to_yaml(doc: Mapping[str, Any], header: Sequence[str] = ()) -> str:
    """Block YAML of a mapping of mappings, lists and scalars (strings double-quoted as JSON), so
    the output is deterministic and needs no YAML library to write."""
    return "".join(f"# {h}\n" for h in header) + "\n".join(_yaml(doc, 0)) + "\n"


def compose_yaml(plan: Plan, *, context: str, config_sources: Mapping[str, str], command: str,
                 secret_sources: Mapping[str, str] | None = None) -> str:
    header = [f"generated by `{command}` (tvf_mesh.deploy); do not edit by hand",
              "run: docker compose up --build; stop the agents first, then the recorder (docs/deploy.md)"]
    if plan.secure:
        header.append(f"mutual TLS + access control: certificates in ./deploy/{security.CERTS_DIR}/ (made by "
                      f"`tvf compose` or deploy/make_certs.sh, kept out of git)")
    return to_yaml(compose_document(plan, context=context, config_sources=config_sources,
                                    secret_sources=secret_sources), header)


# --- the file edge of `tvf compose` ----------------------------------------------------------

def project_root() -> Path:
    """The source checkout this package runs from (the image's build context)."""
    root = Path(__file__).resolve().parents[2]
    if not (root / "deploy" / "Dockerfile").is_file() or not (root / "pyproject.toml").is_file():
        raise DeployError(f"tvf compose: expected a source checkout with deploy/Dockerfile (the build context), "
                          f"got none at {root}")
    return root


def _rel(target: Path, base: Path) -> str:
    r = os.path.relpath(target.resolve(), base.resolve())
    return r if r.startswith("..") else f"./{r}" if r != "." else "."


def compose_files(scenario: Scenario, topology: Path, out: Path, duration: float | None,
                  secure: bool = True) -> dict[Path, str]:
    """Every file `tvf compose` writes but the certificates: the compose file and the Zenoh configs
    it mounts (under deploy/ beside it), paths in the compose file relative to its folder. Secure
    by default; the certificates it names are under deploy/certs/ (:func:`write_compose`)."""
    base = out.parent
    plan = make_plan(scenario, topology.name, duration=duration, secure=secure, wait=COMPOSE_WAIT_S, state_dir=STATE_DIR)
    sources = {plan.topology: _rel(topology, base)}
    files: dict[Path, str] = {}
    for name, text in plan.generated:
        files[base / "deploy" / name] = text
        sources[name] = f"./deploy/{name}"
    cmd = f"tvf compose {_rel(topology, base).removeprefix('./')}" + (
        f" --duration {duration:g}" if duration is not None else "")
    files[out] = compose_yaml(plan, context=_rel(project_root(), base), config_sources=sources, command=cmd,
                              secret_sources={c: f"./deploy/{c}" for c in plan.secrets})
    return files


def write_compose(topology: str, out: str, duration: float | None, secure: bool = True) -> list[Path]:
    """Write the compose files and, for a secure plan, make the certificates it names that are
    missing (deploy/certs/ beside the compose file: a CA kept there for later certificates, one
    certificate per service; existing ones are kept). Returns every file written."""
    from tvf_mesh.model.topology import load_scenario

    sc = load_scenario(topology)
    files = compose_files(sc, Path(topology), Path(out), duration, secure)
    for p, text in files.items():
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    written = list(files)
    if secure:
        plan = make_plan(sc, Path(topology).name, secure=True)
        written += security.make_certs(Path(out).parent / "deploy" / security.CERTS_DIR, plan.principals,
                                       plan.addresses, sc.name)
    return written


__all__ = [
    "AGENT_RT_PERIOD_US",
    "AGENT_RT_RUNTIME_US",
    "BASE_IMAGE",
    "CLIENT_CONFIG",
    "COMPOSE_WAIT_S",
    "ENGINE_RT_BUDGET_US",
    "IMAGE",
    "IMPAIRMENT_CONFIG",
    "ROUTER_CONFIG",
    "ROUTER_RT_RUNTIME_US",
    "STATE_DIR",
    "SUBNET",
    "WORKDIR",
    "ZENOH_PORT",
    "Plan",
    "Service",
    "agent_rt_runtime",
    "client_config_name",
    "compose_document",
    "compose_files",
    "compose_yaml",
    "make_plan",
    "router_health",
    "to_yaml",
    "write_compose",
    "zenoh_client_config",
    "zenoh_router_config",
]
