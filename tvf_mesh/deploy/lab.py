"""`tvf lab`: the deployment plan (tvf_mesh.deploy.plan) run on one machine, each service in its own
Linux network namespace, with real delay and loss on the links.

Layout (every name starts with the run's prefix ``tvflab-<pid>``): a hub namespace ``<prefix>-hub``
holds a bridge ``br0``; each service gets a namespace ``<prefix>-<service>`` whose ``eth0`` is one end
of a veth pair, the other end (``v<k>``) on the bridge, and the plan's address on the plan's subnet.
Both veth ends are created directly inside namespaces, so nothing of the lab ever appears in the
root namespace (no routes, no firewall rules, no address collisions with the host), and deleting the
namespaces deletes every link and the bridge with them.

Impairments act on a host's egress (packets it sends). By default they apply to every host but the
router, so each message between two members crosses exactly one impaired link (its sender's) and the
profile is each message's end-to-end profile; ``--link NAME=...`` sets one host's own (the router's
too). Two backends with the same semantics: ``tc netem`` on the host's eth0 where the kernel has
sch_netem, otherwise ``queue``: iptables in the hub sends the host's packets to an NFQUEUE and
tvf_mesh.deploy.netqueue holds their verdicts (this project's VMs have no sch_netem).

Zenoh runs over QUIC (the deployment's transport, tvf_mesh.net.transport.data_endpoint): reliable
traffic on a QUIC stream, observer outputs as QUIC datagrams. A lost datagram is a lost sample (a
sequence gap, counted in the receiver's delivery); a lost stream packet is retransmitted by QUIC
(loss detection in about one round trip, not TCP's 200 ms timeout). Without TLS the plan's links
are plain by default (``data_links="udp"``: a reliable QUIC link and a plain UDP link per client,
observer outputs as plain datagrams with no congestion window, tvf_mesh.net.transport.plain_endpoints). The hub counts every host's
packets per transport protocol (iptables count rules, whatever the backend: ``lab_wire_packets`` in
the report), so what is on the wire is measured, not assumed.

Links can be cut at run time (``cuts``: 100 % loss on one host's egress from swarm time T0 for a
duration, then its own profile again). The lab learns the epoch from the leader's log and hands the
timed changes to tvf_mesh.deploy.netqueue's schedule, so cuts need the queue backend (auto picks it). With
every packet the host sends dropped, its datagrams are lost and its QUIC stream stalls (its
acknowledgements are dropped too); every publisher drops rather than blocks on a full queue, so the
cut host's ticks keep their schedule, and after the restore QUIC's next probe resumes the stream.

Secure by default, like `tvf compose`: the plan's mutual TLS and access control (tvf_mesh.deploy.plan,
tvf_mesh.deploy.security), with a CA made for the run in ``<run>.lab/certs/`` whose key is deleted once the
run's certificates are signed (``secure=False`` runs the plan without TLS).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tvf_mesh.agents.launch import Child, failure_tails, replace_earlier_run, stop_children
from tvf_mesh.deploy import security
from tvf_mesh.deploy.plan import Links, Plan, Service, make_plan
from tvf_mesh.errors import LabError
from tvf_mesh.protocols.params import exchange_age

if TYPE_CHECKING:
    from tvf_mesh.deploy.netqueue import Change, QueueProfile

log = logging.getLogger(__name__)

PREFIX = "tvflab-"
BRIDGE = "br0"
HOST_IF = "eth0"
CERT_DAYS = 7  # the lab's CA and certificates live for one run; a week covers a long experiment
_EPOCH_LINE = re.compile(r"leader \d+: epoch (\d+) ")


@dataclass(frozen=True)
class Netem:
    """One link's impairment: constant delay, uniform jitter (± around it) and Bernoulli loss."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0

    def __post_init__(self) -> None:
        if not (self.delay_s >= 0 and self.jitter_s >= 0 and 0 <= self.loss < 1):
            raise LabError(f"impairment: expected delay >= 0, jitter >= 0, loss in [0, 1), got {self}")

    @property
    def active(self) -> bool:
        return self.delay_s > 0 or self.jitter_s > 0 or self.loss > 0

    def tc_args(self) -> list[str]:
        """`tc qdisc ... netem` arguments (microseconds: exact for any input)."""
        args = ["netem"]
        if self.delay_s > 0 or self.jitter_s > 0:
            args += ["delay", f"{round(self.delay_s * 1e6)}us"]
            if self.jitter_s > 0:
                args.append(f"{round(self.jitter_s * 1e6)}us")
        if self.loss > 0:
            args += ["loss", f"{self.loss * 100:.6g}%"]
        return args

    def to_json(self) -> dict[str, float]:
        return {"delay_ms": self.delay_s * 1e3, "jitter_ms": self.jitter_s * 1e3, "loss": self.loss}


@dataclass(frozen=True)
class LinkCut:
    """One host's link cut at run time: every packet it sends dropped from swarm time `start_t` for
    `duration_s` seconds, then its own profile again."""

    host: str
    start_t: float
    duration_s: float

    def __post_init__(self) -> None:
        if not (self.host and math.isfinite(self.start_t) and self.start_t >= 0 and math.isfinite(self.duration_s)
                and self.duration_s > 0):
            raise LabError(f"link cut: expected a host, a start time >= 0 and a duration > 0 (swarm seconds), "
                           f"got {self}")

    def to_json(self) -> dict[str, Any]:
        return {"host": self.host, "from_t": self.start_t, "duration_s": self.duration_s, "loss": 1.0}


def parse_cut(s: str) -> LinkCut:
    """`HOST:T0:DURATION` (swarm seconds, an optional trailing s), e.g. ``leader:10:5``."""
    parts = s.split(":")
    try:
        if len(parts) != 3:
            raise ValueError
        return LinkCut(parts[0], float(parts[1].removesuffix("s")), float(parts[2].removesuffix("s")))
    except (ValueError, LabError):
        raise LabError(f"--cut: expected HOST:T0:DURATION in swarm seconds like leader:10:5, got {s!r}") from None


@dataclass(frozen=True)
class LabHost:
    service: Service
    netns: str
    veth: str  # the bridge-side end, in the hub namespace
    queue: int  # NFQUEUE number of this host's egress (queue backend)


@dataclass(frozen=True)
class Layout:
    prefix: str
    hub: str
    hosts: tuple[LabHost, ...]
    prefix_len: int

    @property
    def namespaces(self) -> tuple[str, ...]:
        return (self.hub, *(h.netns for h in self.hosts))

    def host(self, name: str) -> LabHost:
        for h in self.hosts:
            if h.service.name == name:
                return h
        raise LabError(f"lab host: expected one of {', '.join(h.service.name for h in self.hosts)}, got {name!r}")


def layout(plan: Plan, prefix: str) -> Layout:
    if not prefix.startswith(PREFIX):
        raise LabError(f"lab prefix: expected a name starting with {PREFIX!r}, got {prefix!r}")
    hosts = tuple(LabHost(s, f"{prefix}-{s.name}", f"v{k}", k + 1) for k, s in enumerate(plan.services))
    return Layout(prefix, f"{prefix}-hub", hosts, int(plan.subnet.rsplit("/", 1)[1]))


def adaptation_age(imp: Mapping[str, Netem], rate: float = 200.0) -> float | None:
    """The age of neighbour data a follower's adaptive law is sized for in this lab: a sample
    crosses its sender's egress and the router's (tvf_mesh.protocols.params.exchange_age); None
    without impairment (the agents' own default then holds)."""
    if not imp:
        return None
    senders = [n for n in imp if n != "router"]
    worst = max((imp[n].delay_s + imp[n].jitter_s for n in senders), default=0.0)
    router = imp["router"].delay_s + imp["router"].jitter_s if "router" in imp else 0.0
    return exchange_age(worst + router, 0.0, 1.0 / rate)


def impairments(plan: Plan, default: Netem, links: Mapping[str, Netem]) -> dict[str, Netem]:
    """Each host's egress impairment: `default` on every host but the router, `links` override."""
    names = [s.name for s in plan.services]
    for n in links:
        if n not in names:
            raise LabError(f"--link {n}=...: expected a host of the plan ({', '.join(names)}), got {n!r}")
    out = {s.name: (default if s.role != "router" else Netem()) for s in plan.services}
    out.update(links)
    return {n: v for n, v in out.items() if v.active}


def setup_commands(lay: Layout) -> list[list[str]]:
    """Every command that builds the lab's network, in order (each namespace before its links)."""
    cmds = [["ip", "netns", "add", lay.hub], ["ip", "-n", lay.hub, "link", "set", "lo", "up"],
            ["ip", "-n", lay.hub, "link", "add", BRIDGE, "type", "bridge"],
            ["ip", "-n", lay.hub, "link", "set", BRIDGE, "up"]]
    for h in lay.hosts:
        cmds += [
            ["ip", "netns", "add", h.netns],
            ["ip", "-n", h.netns, "link", "set", "lo", "up"],
            ["ip", "-n", lay.hub, "link", "add", h.veth, "type", "veth", "peer", "name", HOST_IF, "netns", h.netns],
            ["ip", "-n", lay.hub, "link", "set", h.veth, "master", BRIDGE],
            ["ip", "-n", lay.hub, "link", "set", h.veth, "up"],
            ["ip", "-n", h.netns, "addr", "add", f"{h.service.address}/{lay.prefix_len}", "dev", HOST_IF],
            ["ip", "-n", h.netns, "link", "set", HOST_IF, "up"],
        ]
    return cmds


COUNTED = ("udp", "tcp")
_COUNT_LINE = re.compile(r"^\[(\d+):\d+\] -A FORWARD (.*)$")


def count_commands(lay: Layout) -> list[list[str]]:
    """Count-only iptables rules (no target) in the hub: every host's sent packets per transport
    protocol, whatever the impairment backend. They come before the queue's rules, which end a
    packet's walk through the chain. Read back by :func:`parse_protocol_counts`: what is on the wire
    (QUIC datagrams are UDP; a TCP packet would be a reliable link)."""
    cmds = [["ip", "netns", "exec", lay.hub, "sysctl", "-qw", "net.bridge.bridge-nf-call-iptables=1"]]
    for h in lay.hosts:
        for proto in COUNTED:
            cmds.append(["ip", "netns", "exec", lay.hub, "iptables", "-A", "FORWARD", "-m", "physdev",
                         "--physdev-in", h.veth, "-p", proto])
    return cmds


def parse_protocol_counts(saved: str, lay: Layout) -> dict[str, dict[str, int]]:
    """host -> {protocol: packets sent} from ``iptables-save -c`` of the hub (count_commands' rules)."""
    by_veth = {h.veth: h.service.name for h in lay.hosts}
    out: dict[str, dict[str, int]] = {}
    for line in saved.splitlines():
        m = _COUNT_LINE.match(line.strip())
        if m is None:
            continue
        words = m.group(2).split()
        if "-j" in words or "-p" not in words or "--physdev-in" not in words:
            continue  # a rule with a target (the queue's), or not one of ours
        proto = words[words.index("-p") + 1]
        name = by_veth.get(words[words.index("--physdev-in") + 1])
        if name is not None and proto in COUNTED:
            out.setdefault(name, dict.fromkeys(COUNTED, 0))[proto] += int(m.group(1))
    return out


def impair_commands(lay: Layout, imp: Mapping[str, Netem], backend: str) -> list[list[str]]:
    """The commands that impair the hosts in `imp` with `backend` ('netem' or 'queue')."""
    if backend == "netem":
        return [["tc", "-n", lay.host(n).netns, "qdisc", "add", "dev", HOST_IF, "root", *v.tc_args()]
                for n, v in imp.items()]
    if backend != "queue":
        raise LabError(f"impairment backend: expected netem or queue, got {backend!r}")
    if not imp:
        return []
    cmds = [["ip", "netns", "exec", lay.hub, "sysctl", "-qw", "net.bridge.bridge-nf-call-iptables=1"]]
    for n in imp:
        h = lay.host(n)
        # --queue-bypass: should the daemon be gone, packets pass instead of piling up
        cmds.append(["ip", "netns", "exec", lay.hub, "iptables", "-A", "FORWARD", "-m", "physdev", "--physdev-in",
                     h.veth, "-j", "NFQUEUE", "--queue-num", str(h.queue), "--queue-bypass"])
    return cmds


def _queue_profile(lay: Layout, name: str, v: Netem, loss: float | None = None) -> QueueProfile:
    from tvf_mesh.deploy.netqueue import QueueProfile

    return QueueProfile(lay.host(name).queue, round(v.delay_s * 1e6), round(v.jitter_s * 1e6),
                        v.loss if loss is None else loss)


def queue_argv(lay: Layout, imp: Mapping[str, Netem], python: str, seed: int, stats: str,
               schedule: str | None = None) -> list[str]:
    sched = ["--schedule", schedule] if schedule else []
    return ["ip", "netns", "exec", lay.hub, python, "-m", "tvf_mesh.deploy.netqueue", "--seed", str(seed),
            "--stats", stats, *sched, *(_queue_profile(lay, n, v).arg() for n, v in imp.items())]


def cut_changes(lay: Layout, imp: Mapping[str, Netem], cuts: Sequence[LinkCut], epoch_ns: int) -> list[Change]:
    """netqueue's schedule of `cuts` for a run whose t = 0 is `epoch_ns`: 100 % loss at each cut's
    start, the host's own profile (`imp`, default none) at its end."""
    from tvf_mesh.deploy.netqueue import Change

    out: list[Change] = []
    for c in cuts:
        own = imp.get(c.host, Netem())
        out.append(Change(epoch_ns + round(c.start_t * 1e9), _queue_profile(lay, c.host, own, 1.0)))
        out.append(Change(epoch_ns + round((c.start_t + c.duration_s) * 1e9), _queue_profile(lay, c.host, own)))
    return sorted(out, key=lambda ch: ch.at_ns)


def epoch_of_leader_log(path: Path) -> int | None:
    """The epoch (ns) the leader fixed, from its log line ("leader 0: epoch <ns> (t = 0 in ...")."""
    try:
        m = _EPOCH_LINE.search(path.read_text(errors="replace"))
    except OSError:
        return None
    return int(m.group(1)) if m else None


def spawn_argv(lay: Layout, name: str, python: str) -> list[str]:
    """How the lab starts a plan service: its plan command in its namespace."""
    h = lay.host(name)
    return ["ip", "netns", "exec", h.netns, python, "-m", "tvf_mesh.cli", *h.service.args]


def health_argv(lay: Layout, name: str, python: str) -> list[str] | None:
    h = lay.host(name)
    if h.service.healthcheck is None:
        return None
    return ["ip", "netns", "exec", h.netns, python, "-c", h.service.healthcheck]


# what a lost packet can add to the epoch beacon's delay on a lossy host: the beacon is reliable,
# and early in a connection QUIC's probe timeout (its first round-trip estimate) is ~1 s. Measured:
# at 50 ms and 30 % loss a follower's best of three beacons came +134 ms and, in another run, +921 ms
LOSSY_BEACON_S = 1.0


# how long an agent's session stays open after its final statistics where a host loses packets:
# at 20 ms / 30 % the default 0.5 s lost a follower's final statistics (its session closed before
# QUIC retransmitted them; its liveliness token never left either) while another's token took
# 3.4 s; the recorder waits up to its LINGER_MAX_S (6 s) for them
LOSSY_LINGER_S = 3.0


def linger_for(imp: Mapping[str, Netem]) -> float | None:
    """The agents' --linger in a lab whose hosts lose packets (None: the default stands)."""
    return LOSSY_LINGER_S if any(v.loss > 0 for v in imp.values()) else None


def clock_bound(imp: Mapping[str, Netem]) -> float | None:
    """The followers' clock-offset bound in a lab that delays the epoch beacon: the default plus
    the delay and jitter of the hosts it crosses (the leader's egress, the router's), plus
    LOSSY_BEACON_S when one of them loses packets; None: the default stands. The lab's hosts share
    one clock, so only the network can look like skew here. Measured: at 50 ms the default
    refused every follower (+51.5-51.8 ms)."""
    from tvf_mesh.agents.runtime import DEFAULT_MAX_CLOCK_OFFSET

    path = [imp[h] for h in ("leader", "router") if h in imp]
    extra = sum(v.delay_s + v.jitter_s for v in path) + (LOSSY_BEACON_S if any(v.loss > 0 for v in path) else 0.0)
    return DEFAULT_MAX_CLOCK_OFFSET + extra if extra > 0 else None


def impairment_profile(plan: Plan, imp: Mapping[str, Netem], default: Netem, backend: str,
                       seed: int, cuts: Sequence[LinkCut] = ()) -> dict[str, Any]:
    """What the run's manifest records about the network (the recorder's --impairment-json)."""
    extra = {"cuts": [c.to_json() for c in cuts]} if cuts else {}
    return {
        "kind": "lab", "backend": backend, "seed": seed, "transport": plan.transport,
        "security": "mtls+acl" if plan.secure else "none", "subnet": plan.subnet,
        "router": plan.router_endpoint,
        "applies_to": "egress of each host's link; default on every host but the router",
        "default": default.to_json(),
        "hosts": {n: v.to_json() for n, v in imp.items()},
        "addresses": {s.name: s.address for s in plan.services},
        **extra,
    }


# --- I/O edge ---------------------------------------------------------------------------------

def require_root() -> None:
    if os.geteuid() != 0:
        raise LabError(f"tvf lab: expected to run as root (network namespaces, veth pairs and traffic "
                       f"control need CAP_NET_ADMIN), got uid {os.geteuid()}; run it with sudo")


def require_tools(backend_tools: Sequence[str] = ()) -> None:
    missing = [t for t in ("ip", *backend_tools) if shutil.which(t) is None]
    if missing:
        raise LabError(f"tvf lab: expected {', '.join(missing)} on PATH (apt-get install iproute2 iptables), "
                       f"got none")


def _run(argv: Sequence[str], check: bool = True) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(list(argv), capture_output=True, text=True, timeout=30)
    if check and r.returncode != 0:
        raise LabError(f"{' '.join(argv)}: expected exit 0, got {r.returncode}: {r.stderr.strip()[-300:]}")
    return r


def list_namespaces() -> list[str]:
    r = _run(["ip", "netns", "list"], check=False)
    return [ln.split()[0] for ln in r.stdout.splitlines() if ln.strip()]


def delete_namespace(ns: str) -> None:
    """Kill whatever still runs in `ns`, then delete it (its links go with it)."""
    for pid in _run(["ip", "netns", "pids", ns], check=False).stdout.split():
        with contextlib.suppress(ProcessLookupError, ValueError):
            os.kill(int(pid), signal.SIGKILL)
    _run(["ip", "netns", "del", ns], check=False)


def netem_supported(probe_ns: str, made: list[str]) -> bool:
    """Whether this kernel has sch_netem (tried on a scratch namespace's loopback)."""
    _run(["ip", "netns", "add", probe_ns])
    made.append(probe_ns)
    try:
        return _run(["tc", "-n", probe_ns, "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms"],
                    check=False).returncode == 0
    finally:
        delete_namespace(probe_ns)
        made.remove(probe_ns)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def cleanup_leftovers(prefix: str = PREFIX) -> tuple[list[str], list[str]]:
    """Delete namespaces named `prefix`... whose lab process is gone. Returns (deleted, kept live)."""
    require_root()
    deleted: list[str] = []
    kept: list[str] = []
    for ns in list_namespaces():
        if not ns.startswith(prefix):
            continue
        pid_txt = ns[len(PREFIX):].split("-", 1)[0] if ns.startswith(PREFIX) else ""
        if pid_txt.isdigit() and int(pid_txt) != os.getpid() and _alive(int(pid_txt)):
            kept.append(ns)
            continue
        delete_namespace(ns)
        deleted.append(ns)
    return deleted, kept


@dataclass
class LabResult:
    out: Path
    run_dir: Path
    codes: dict[str, int | None]
    wall_s: float
    prefix: str
    backend: str
    impairment: dict[str, Any]
    logs: dict[str, str] = field(default_factory=dict)
    interrupted: bool = False
    packets: dict[str, dict[str, int]] = field(default_factory=dict)  # queue backend: host -> packets, dropped
    protocols: dict[str, dict[str, int]] = field(default_factory=dict)  # host -> {udp, tcp: packets sent}
    udp_errors: dict[str, dict[str, int]] = field(default_factory=dict)  # host -> its UDP error counters (UDP_ERRORS)
    epoch_ns: int | None = None  # t = 0 of the run (known to the lab when it scheduled cuts)
    # cuts: host -> the profile changes netqueue applied, each {"t": swarm s, "planned_t", "loss",
    # "first_packet_t": when the host's next packet came (None: none did)}
    changes: dict[str, list[dict[str, float | None]]] = field(default_factory=dict)


def _queue_stats(path: Path) -> dict[str, Any]:
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return raw if isinstance(raw, dict) else {}


def _queue_counts(path: Path, lay: Layout) -> dict[str, dict[str, int]]:
    """host -> packets its queue saw, dropped by the profile, and dropped in the kernel without a
    verdict (``kernel_dropped``: the queue full or its message to netqueue undelivered; -1 where
    the counters could not be read): loss the profile did not ask for, on any link of the host."""
    names = {str(h.queue): h.service.name for h in lay.hosts}
    out: dict[str, dict[str, int]] = {}
    for q, c in _queue_stats(path).items():
        k = c.get("kernel")
        kernel = int(k["queue_full"]) + int(k["undelivered"]) if isinstance(k, dict) else -1
        out[names.get(q, q)] = {"packets": int(c["packets"]), "dropped": int(c["dropped"]), "kernel_dropped": kernel}
    return out


UDP_ERRORS = ("InErrors", "RcvbufErrors", "SndbufErrors", "MemErrors")


def parse_udp_errors(snmp: str) -> dict[str, int]:
    """The UDP error counters of ``/proc/net/snmp`` (a header line and a value line, both "Udp:")."""
    rows = [line.split()[1:] for line in snmp.splitlines() if line.startswith("Udp:")]
    if len(rows) < 2 or len(rows[0]) != len(rows[1]):
        return {}
    got = dict(zip(rows[0], rows[1], strict=True))
    return {k: int(got[k]) for k in UDP_ERRORS if k in got and got[k].lstrip("-").isdigit()}


def _udp_errors(lay: Layout) -> dict[str, dict[str, int]]:
    """host -> its namespace's UDP error counters since the lab made it (a receive buffer that
    overflowed drops datagrams no queue saw: the receiving process did not read in time)."""
    out: dict[str, dict[str, int]] = {}
    for h in lay.hosts:
        try:
            r = subprocess.run(["ip", "netns", "exec", h.netns, "cat", "/proc/net/snmp"], capture_output=True,
                               text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired) as e:
            log.warning("lab: UDP counters of %s not read: %s", h.netns, e)
            continue
        if r.returncode == 0:
            out[h.service.name] = parse_udp_errors(r.stdout)
    return out


def _queue_changes(path: Path, lay: Layout, epoch_ns: int) -> dict[str, list[dict[str, float | None]]]:
    names = {str(h.queue): h.service.name for h in lay.hosts}
    def t(ns: object) -> float | None:
        return (int(ns) - epoch_ns) / 1e9 if isinstance(ns, int) else None

    return {names.get(q, q): [{"t": t(ch["applied_ns"]), "planned_t": t(ch["at_ns"]), "loss": float(ch["loss"]),
                               "first_packet_t": t(ch.get("first_packet_ns"))}
                              for ch in c.get("changes", [])]
            for q, c in _queue_stats(path).items() if c.get("changes")}


class _Stop(Exception):
    pass


def run_lab(
    path: str, out: str, duration: float, *, default: Netem = Netem(), links: Mapping[str, Netem] | None = None,
    compensation: str | None = None, record_impairment: bool = True, backend: str = "auto", seed: int = 0,
    prefix: str | None = None, grace_s: float = 20.0, wait: float = 30.0, start_lead: float = 1.0,
    secure: bool = True, cuts: Sequence[LinkCut] = (), skews: Mapping[str, float] | None = None,
    data_links: Links | None = None,
) -> LabResult:
    """Run the plan of topology `path` for `duration` s in namespaces; every namespace it made is
    deleted before this returns or raises (SIGINT/SIGTERM stop the run early, also during setup).
    `secure`: mutual TLS and the topology's access control (the default). `data_links`: the plan's
    links (plan.make_plan; default ``quic`` with TLS, ``udp`` without). `cuts`: links cut at run
    time (module docstring; the queue backend)."""
    from tvf_mesh.agents.launch import warm_compiled
    from tvf_mesh.agents.runtime import RunSettings
    from tvf_mesh.model.checks import require_assumptions
    from tvf_mesh.model.design import design
    from tvf_mesh.model.topology import load_scenario

    require_root()
    t0 = time.monotonic()
    data_links = data_links or ("quic" if secure else "udp")
    sc = load_scenario(path)
    gains = design(sc)
    require_assumptions(sc, gains.K1)
    prefix = prefix or f"{PREFIX}{os.getpid()}"
    outp = Path(out).resolve()
    run_dir = outp.parent
    topo = Path(path)
    # the plan without impairment names the hosts; the impairment is then recorded in the real plan
    probe = make_plan(sc, topo.name, duration=duration, recording=f"../{outp.name}", secure=secure, skews=skews,
                      links=data_links)
    imp = impairments(probe, default, links or {})
    names = [sv.name for sv in probe.services]
    for c in cuts:
        if c.host not in names:
            raise LabError(f"--cut {c.host}:...: expected a host of the plan ({', '.join(names)}), got {c.host!r}")
    # a cut host's packets go through the queue even when it has no impairment of its own
    queued = {**{c.host: Netem() for c in cuts}, **imp}
    stopping = False
    kids: list[Child] = []

    def on_signal(_sig: int, _frm: object) -> None:
        nonlocal stopping
        stopping = True
        for k in kids:  # agents first: their final statistics still reach the recorder
            if k.name not in ("recorder", "router", "netqueue") and k.proc is not None and k.proc.poll() is None:
                k.proc.send_signal(signal.SIGINT)

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    made: list[str] = []
    profile: dict[str, Any] = {}
    epoch_ns: int | None = None
    lay: Layout | None = None
    stats_path = sched_path = Path()
    protocols: dict[str, dict[str, int]] = {}
    udp_errors: dict[str, dict[str, int]] = {}
    try:
        if cuts and backend not in ("auto", "queue"):
            raise LabError(f"lab cuts: expected the queue backend (netqueue changes profiles at run time), got "
                           f"{backend!r}")
        if cuts:
            backend = "queue"
        elif imp and backend == "auto":
            require_tools(("tc",))
            backend = "netem" if netem_supported(f"{prefix}-probe", made) else "queue"
        elif not imp:
            backend = "none"
        require_tools(("tc",) if backend == "netem" else ("iptables",) if backend == "queue" else ())
        profile = impairment_profile(probe, imp, default, backend, seed, cuts)
        plan = make_plan(sc, topo.name, duration=duration, recording=f"../{outp.name}", compensation=compensation,
                         impairment=profile if record_impairment else None, wait=wait, start_lead=start_lead,
                         secure=secure, links=data_links, skews=skews, max_clock_offset=clock_bound(imp),
                         linger=linger_for(imp), adaptation_delay=adaptation_age(imp))
        lay = layout(plan, prefix)
        run_dir.mkdir(parents=True, exist_ok=True)
        work = run_dir / f"{outp.stem}.lab"
        log_dir = run_dir / f"{outp.stem}.logs"
        work.mkdir(exist_ok=True)
        log_dir.mkdir(exist_ok=True)
        shutil.copyfile(topo, work / topo.name)
        for name, text in plan.generated:
            (work / name).write_text(text)
        if plan.secure:
            certs = work / security.CERTS_DIR
            shutil.rmtree(certs, ignore_errors=True)  # a new CA for every run
            security.make_certs(certs, plan.principals, plan.addresses, sc.name, days=CERT_DAYS, keep_ca_key=False)
        replace_earlier_run(outp)
        (run_dir / f"{outp.stem}.impairment.json").write_text(json.dumps(profile, indent=1) + "\n")
        stats_path = run_dir / f"{outp.stem}.netqueue.json"
        stats_path.unlink(missing_ok=True)
        sched_path = run_dir / f"{outp.stem}.schedule.json"
        sched_path.unlink(missing_ok=True)
        warm_compiled(sc, gains, RunSettings())  # compile once, before the processes race to
        counting = shutil.which("iptables") is not None and shutil.which("iptables-save") is not None
        cmds = (setup_commands(lay) + (count_commands(lay) if counting else [])
                + (impair_commands(lay, queued, backend) if backend != "none" else []))
        for argv in cmds:
            if stopping:
                raise _Stop
            _run(argv)
            if argv[:3] == ["ip", "netns", "add"]:
                made.append(argv[3])  # only what this run made: a name taken by someone else stays theirs
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}

        def start(name: str, argv: list[str]) -> Child:
            k = Child(name, argv, log_dir / f"{name}.log")
            with open(k.log_path, "wb") as fh:
                k.proc = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=work,
                                          start_new_session=True)
            kids.append(k)
            return k

        py = sys.executable
        if backend == "queue":
            start("netqueue", queue_argv(lay, queued, py, seed, str(stats_path), str(sched_path) if cuts else None))
        for s in plan.services:
            if stopping:
                raise _Stop
            start(s.name, spawn_argv(lay, s.name, py))
            hc = health_argv(lay, s.name, py)
            if hc is not None:
                _await_healthy(s.name, hc, kids[-1], 20.0, lambda: stopping)
            if s.role == "recorder":
                time.sleep(0.3)  # its subscriptions first; the leader awaits its token anyway
        agents = [k for k in kids if k.name not in ("recorder", "router", "netqueue")]
        deadline = time.monotonic() + wait + start_lead + duration + grace_s
        while not stopping and time.monotonic() < deadline:
            if all(k.proc is not None and k.proc.poll() is not None for k in agents):
                break
            if any(k.proc is not None and k.proc.poll() not in (None, 0) for k in kids):
                break  # one failed: stop the rest
            if cuts and epoch_ns is None:
                epoch_ns = epoch_of_leader_log(log_dir / "leader.log")
                if epoch_ns is not None:  # t = 0 is start_lead ahead: the schedule is there before it
                    from tvf_mesh.deploy.netqueue import write_schedule

                    write_schedule(str(sched_path), cut_changes(lay, imp, cuts, epoch_ns))
                    log.info("lab: cuts scheduled %s (epoch %d)", [c.to_json() for c in cuts], epoch_ns)
            time.sleep(0.1)
    except _Stop:
        pass
    finally:
        try:
            _stop_all(kids)
            if lay is not None and lay.hub in made:
                protocols = _protocol_counts(lay)
                udp_errors = _udp_errors(lay)
        finally:
            for ns in reversed(made):
                delete_namespace(ns)
            for sig, handler in old.items():
                signal.signal(sig, handler)
    res = LabResult(outp, run_dir, {k.name: k.code for k in kids}, time.monotonic() - t0, prefix, backend,
                    profile, {k.name: str(k.log_path) for k in kids}, stopping, epoch_ns=epoch_ns,
                    protocols=protocols, udp_errors=udp_errors)
    if backend == "queue" and lay is not None:
        res.packets = _queue_counts(stats_path, lay)
        if epoch_ns is not None:
            res.changes = _queue_changes(stats_path, lay, epoch_ns)
    if not stopping and any(c != 0 for c in res.codes.values()):
        raise LabError("lab: expected every process to exit 0, got " + failure_tails(kids))
    return res


def _protocol_counts(lay: Layout) -> dict[str, dict[str, int]]:
    """The hub's per-protocol counters (count_commands); empty when they cannot be read."""
    try:
        r = subprocess.run(["ip", "netns", "exec", lay.hub, "iptables-save", "-c", "-t", "filter"],
                           capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as e:
        log.warning("lab: per-protocol packet counts not read: %s", e)
        return {}
    if r.returncode != 0:
        log.warning("lab: per-protocol packet counts not read: %s", r.stderr.strip()[-300:])
        return {}
    return parse_protocol_counts(r.stdout, lay)


def _await_healthy(name: str, argv: list[str], k: Child, timeout: float, stopping: Any) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end and not stopping():
        if k.proc is not None and k.proc.poll() is not None:
            raise LabError(f"lab: expected {name} to stay up, got exit {k.proc.returncode} (log {k.log_path})")
        if _run(argv, check=False).returncode == 0:
            return
        time.sleep(0.2)
    if not stopping():
        raise LabError(f"lab: expected {name} healthy within {timeout:g} s, got no answer (log {k.log_path})")


def _stop_all(kids: list[Child]) -> None:
    """SIGINT the agents, then (after their last messages) the recorder, the router, the queue."""
    order = [[k for k in kids if k.name not in ("recorder", "router", "netqueue")],
             [k for k in kids if k.name == "recorder"], [k for k in kids if k.name == "router"],
             [k for k in kids if k.name == "netqueue"]]
    for n, group in enumerate(order):
        stop_children(group)
        if n == 0:
            time.sleep(0.5)  # last messages in flight reach the recorder


__all__ = ["PREFIX", "LabResult", "Layout", "LinkCut", "Netem", "cleanup_leftovers", "cut_changes", "epoch_of_leader_log",
           "impair_commands", "impairment_profile", "impairments", "layout", "parse_cut", "run_lab", "setup_commands",
           "spawn_argv"]
